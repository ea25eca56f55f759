"""Export a task as ONNX graphs that :class:`~dlfd_lightning.apps.deploy.onnx_policy.OnnxPolicy` runs without torch.

The frame encoder and the head are separate graphs: a streaming policy encodes each frame once, when it
arrives, and hands the head a window of features (:class:`~dlfd_lightning.apps.deploy.stream.StreamingPolicy`), so a
window of N steps does not encode N frames a step. The head graph holds all the task does between the window
and the poses: the normaliser's statistics, the fusion and head, an ensemble's members with their mean and
spread, KF-RMLP's Jacobian against the filter's covariance P, the band's calibration, and the baseline the
output corrects. ``policy.json`` beside them says what the graphs cannot: the data spec (view order, window,
state fields, image size) and, for people and tools, the statistics and calibration the graph was written with.

Each export checks itself before it is written: onnxruntime's outputs on a window of the model's own statistics
must equal the task's within :data:`PARITY_MM`, else nothing is written.
"""

from __future__ import annotations

import json
import warnings
from importlib import metadata
from pathlib import Path
from typing import Any, Final, cast

import numpy as np
import torch
from torch import Tensor, nn

from dlfd_lightning.apps.deploy.onnx_policy import (
    ENCODER_FILE,
    EXPORT_FORMAT,
    FORMAT_VERSION,
    HEAD_FILE,
    HEAD_INPUTS,
    HEAD_OUTPUTS,
    META_FILE,
    OPSET,
    inference_session,
    sha256_of,
)
from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.files import atomic_folder
from dlfd_lightning.models.encoder import FrozenEncoder, ViewEncoder, pixels_to_input
from dlfd_lightning.tasks.base import PoseTask

PARITY_MM: Final = 1e-5
"""The largest difference, pose units (mm; quaternion components), of onnxruntime's outputs from the task's
on the export's own check window."""


class EncoderGraph(nn.Module):
    """One sample's frames -> features: (V, C, H, W) uint8 -> (V, F) float32, each view through its backbone.

    Args:
        backbones: each view's backbone, in the model's view order (the same module repeated when shared).
    """

    def __init__(self, backbones: list[nn.Module]) -> None:
        super().__init__()
        self.backbones = nn.ModuleList(backbones)
        self.shared = all(b is backbones[0] for b in backbones)

    def forward(self, frames: Tensor) -> Tensor:
        """(V, C, H, W) uint8 -> (V, F) float32."""
        x = pixels_to_input(frames)  # (V, C, H, W) float, the scaling every encoder is trained on
        if self.shared:
            return self.backbones[0](x)  # (V, F): one pass over the views
        return torch.cat([b(x[i : i + 1]) for i, b in enumerate(self.backbones)])  # (V, F)


class HeadGraph(nn.Module):
    """One window -> the task's poses, its baseline's, and its band's std, as ``predict_step`` gives them.

    Args:
        task: the trained task.
        input_key: where the window's inputs go in the batch: ``images`` ((1, N, V, F) features of a feature
            model, or (1, N, V, C, H, W) frames) or ``frame_features`` (the task's own encoder's, (1, N, V, F)).
    """

    def __init__(self, task: PoseTask, input_key: str) -> None:
        super().__init__()
        self.task = task
        self.input_key = input_key
        bands = task.bands
        if bands is not None:  # the band's calibration as a constant: a graph cannot branch on `calibrated`
            scale = bands.scale if bool(bands.calibrated) else torch.ones_like(bands.scale)
            self.register_buffer("band_scale", scale.clone())  # (H, 7) float64

    def forward(
        self,
        inputs: Tensor,
        state: Tensor,
        calibration: Tensor,
        pad_mask: Tensor,
        current_pose: Tensor,
        previous_pose: Tensor,
        last_command: Tensor,
    ) -> tuple[Tensor, ...]:
        """The :data:`HEAD_INPUTS` of one window -> its :data:`HEAD_OUTPUTS` (see the class)."""
        batch = {
            K.STATE: state,  # (1, N, D)
            K.CALIBRATION: calibration,  # (1, V, C)
            K.PAD_MASK: pad_mask,  # (1, N)
            K.CURRENT_POSE: current_pose,  # (1, 7)
            K.PREVIOUS_POSE: previous_pose,
            K.LAST_COMMAND: last_command,
        }
        batch[self.input_key] = inputs.flatten(2) if self.input_key == K.FRAME_FEATURES else inputs
        task = self.task
        reference = task.reference(batch)  # (1, H, 7)
        if task.bands is None:
            return task.predict_pose(batch, task(batch)), reference
        output, std = task.output_and_std(batch)  # (1, H, 7), raw std
        return task.predict_pose(batch, output), reference, std * cast(Tensor, self.band_scale)


def frame_encoder(task: PoseTask, encoder: FrozenEncoder | None) -> EncoderGraph | None:
    """The encoder graph of a task: its frozen encoder's (feature model), its own (CNN task), or None."""
    views = list(task.spec.views)
    if task.spec.serves_features:
        if encoder is None:
            raise CheckpointError("the model reads cached features: export it with its encoder (encoder_ckpt)")
        if encoder.identity != task.spec.encoder_hash:
            raise CheckpointError(
                f"the encoder's features ({encoder.identity[:12]}) are not those the model was trained on "
                f"({task.spec.encoder_hash[:12]})"
            )
        return EncoderGraph([encoder.encoder.backbones[encoder.backbone_index(v)] for v in views])
    own = getattr(task, "encoder", None)
    if not isinstance(own, ViewEncoder):
        return None  # the head reads the frames of every window step (an ensemble of CNNs, say)
    shared = len(own.backbones) == 1
    return EncoderGraph([own.backbones[0 if shared else i] for i in range(len(views))])


def check_window(task: PoseTask, encoder_graph: EncoderGraph | None) -> dict[str, np.ndarray]:
    """A window to trace and check the graphs on, near the training data's.

    Frames of a fixed seed (their features where the head reads features), the training statistics' mean state
    and calibration, the window's first half padded, and poses a step apart.

    Returns:
        The head graph's inputs (:data:`HEAD_INPUTS`) and the encoder graph's ``frames`` ((V, C, H, W) uint8).
    """
    spec = task.spec
    rng = np.random.default_rng(0)
    n, v = spec.window, spec.num_views
    frames = rng.integers(0, 256, (n, v, spec.in_chans, *spec.image_size), dtype=np.uint8)  # (N, V, C, H, W)
    inputs = frames[None]
    if encoder_graph is not None:
        with torch.no_grad():
            inputs = torch.stack([encoder_graph(torch.from_numpy(f)) for f in frames])[None].numpy()  # (1, N, V, F)
    normalizer = task.normalizer
    state = normalizer.state_mean.numpy() + 0.1 * normalizer.state_std.numpy() * rng.normal(size=(1, n, spec.state_dim))
    calibration = np.broadcast_to(normalizer.calibration_mean.numpy(), (1, v, spec.calibration_dim))
    pose = np.array([[0.1, 0.2, 0.3, 0.9, 10.0, 20.0, 30.0]])
    pose[:, :4] /= np.linalg.norm(pose[:, :4])
    return {
        "frames": frames[-1],
        "inputs": inputs,
        "state": state.astype(np.float32),
        "calibration": np.ascontiguousarray(calibration, dtype=np.float32),
        "pad_mask": np.arange(n)[None] < n // 2,  # (1, N): the padded start of a trial's first windows
        "current_pose": pose,
        "previous_pose": pose - np.array([[0, 0, 0, 0, 0.1, -0.2, 0.05]]),
        "last_command": pose + np.array([[0, 0, 0, 0, 0.02, 0.01, -0.03]]),
    }


def _export(module: nn.Module, args: tuple[Tensor, ...], path: Path, inputs: list[str], outputs: list[str]) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's notes on its own internals, not the user's model
        program = torch.onnx.export(
            module, args, dynamo=True, opset_version=OPSET, input_names=inputs, output_names=outputs, verbose=False
        )
    if program is None:
        raise CheckpointError(f"torch.onnx.export wrote no graph for {path.name}")
    program.save(str(path))


def _parity(expected: list[np.ndarray], got: list[np.ndarray], names: list[str], graph: str) -> float:
    worst = 0.0
    for name, want, have in zip(names, expected, got, strict=True):
        diff = float(np.abs(want.astype(np.float64) - have.astype(np.float64)).max())
        if not diff <= PARITY_MM:
            raise CheckpointError(
                f"the exported {graph} graph's {name!r} differs from the model's by {diff:.3g} (> {PARITY_MM}); "
                "nothing was written"
            )
        worst = max(worst, diff)
    return worst


def export_onnx(task: PoseTask, out: str | Path, encoder: FrozenEncoder | None = None, source: str = "") -> Path:
    """Write the task as an export folder (see the module docstring); it must not exist.

    Args:
        task: the trained task.
        out: the folder to create. Nothing is left there if the export fails.
        encoder: the frozen encoder of a feature-reading task (whose features it was trained on).
        source: where the task came from (``zoo:NAME``, a checkpoint path), recorded in ``policy.json``.

    Returns:
        The folder.

    Raises:
        CheckpointError: For a feature model without its encoder, a graph that does not reproduce the task, or
            an ``out`` that exists.
    """
    if Path(out).exists():  # before the export's minutes: nothing already there is replaced
        raise CheckpointError(f"{out} exists; give export onnx a new --out folder (nothing there is replaced)")
    task = task.eval()
    encoder_graph = frame_encoder(task, encoder)
    if encoder_graph is not None:
        encoder_graph.eval()
    input_key = K.IMAGES if task.spec.serves_features or encoder_graph is None else K.FRAME_FEATURES
    head = HeadGraph(task, input_key).eval()
    window = check_window(task, encoder_graph)
    # the encoder's features of the window's last frames, computed there: what its graph must give on them
    feature_dim = int(window["inputs"].shape[-1]) if encoder_graph is not None else None
    head_args = tuple(torch.from_numpy(np.ascontiguousarray(window[name])) for name in HEAD_INPUTS)
    outputs = list(HEAD_OUTPUTS if task.bands is not None else HEAD_OUTPUTS[:2])
    with torch.no_grad():
        expected_head = [t.numpy() for t in head(*head_args)]
    with atomic_folder(out) as staging:
        checks: dict[str, float] = {}
        if encoder_graph is not None:
            expected_features = window["inputs"][0, -1]  # (V, F)
            _export(
                encoder_graph, (torch.from_numpy(window["frames"]),), staging / ENCODER_FILE, ["frames"], ["features"]
            )
            got = inference_session(staging / ENCODER_FILE, None).run(None, {"frames": window["frames"]})
            checks["encoder"] = _parity([expected_features], got, ["features"], "encoder")
        _export(head, head_args, staging / HEAD_FILE, list(HEAD_INPUTS), outputs)
        got = inference_session(staging / HEAD_FILE, None).run(None, {name: window[name] for name in HEAD_INPUTS})
        checks["head"] = _parity(expected_head, got, outputs, "head")
        graphs = {"encoder": ENCODER_FILE if encoder_graph is not None else None, "head": HEAD_FILE}
        meta = _meta(task, source, graphs, outputs, feature_dim, checks)
        meta["sha256"] = {name: sha256_of(staging / name) for name in graphs.values() if name is not None}
        (staging / META_FILE).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return Path(out)


def export_onnx_from(source: str, out: str | Path, encoder_ckpt: str | None = None) -> Path:
    """Load ``source`` (``zoo:NAME`` or a task checkpoint, with its encoder) and write its export folder at ``out``.

    What ``export onnx`` runs: it prints the folder written (``wrote OUT``) and returns it.

    Raises:
        CheckpointError: For a source that cannot be loaded or exported, or an existing ``out``.
    """
    from dlfd_lightning.apps.deploy.policy import load_model

    task, encoder = load_model(source, encoder_ckpt)
    written = export_onnx(task, out, encoder, source=source)
    print(f"wrote {written}")
    return written


def _meta(
    task: PoseTask,
    source: str,
    graphs: dict[str, str | None],
    outputs: list[str],
    feature_dim: int | None,
    checks: dict[str, float],
) -> dict[str, Any]:
    """``policy.json``: what the graphs do not hold, and what they were written with."""
    bands = task.bands
    band: dict[str, Any] | None = None
    if bands is not None:
        deferral = bands.deferral() if bands.defers and bool(bands.calibrated) else None
        band = {
            "calibrated": bool(bands.calibrated),
            "scale": bands.scale.tolist(),  # (H, 7): the graph's std is the raw std times this, once calibrated
            "deferral": None if deferral is None else {"trust": list(deferral.trust), "kappa": list(deferral.kappa)},
        }
    return {
        "format": EXPORT_FORMAT,
        "format_version": FORMAT_VERSION,
        "opset": OPSET,
        "package_version": metadata.version("dlfd_lightning"),  # installed metadata: the entry module is a layer above
        "torch_version": torch.__version__,
        "source": source,
        "task": type(task).__name__,
        "spec": task.spec.to_dict(),
        "views": list(task.spec.views),
        "residual_to": task.residual_to,
        "graphs": graphs,
        "feature_dim": feature_dim,
        "inputs": {
            "frames": "(V, C, H, W) uint8, one sample's frames in the order of views (the encoder graph)",
            "head": list(HEAD_INPUTS),
        },
        "outputs": outputs,
        "normalizer": {k: v.tolist() for k, v in task.normalizer.state_dict().items()},
        "band": band,
        "online": task.online_rule().as_dict(),  # run by the policy on each trial's record (numpy)
        "parity_checked": checks,  # the largest difference from the task on the export's check window
    }
