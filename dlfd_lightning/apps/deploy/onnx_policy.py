"""An exported model in the control loop through onnxruntime: numpy, OpenCV and onnxruntime, no torch.

``python -m dlfd_lightning export onnx`` writes a folder of two graphs and what they do not hold
(:func:`~dlfd_lightning.apps.deploy.onnx_export.export_onnx`)::

    encoder.onnx   (V, C, H, W) uint8 frames of one sample -> (V, F) float32 features (absent for a model that
                   reads frames in every window)
    head.onnx      one window -> the poses, the baseline they correct, and the band's std where there is one
    policy.json    the data spec, view order, normalisation statistics, band calibration and deferral, the
                   baseline, the package, format and opset versions, and each graph's sha256

:class:`OnnxPolicy` reads it and steps like :class:`~dlfd_lightning.apps.deploy.policy.Policy` (the same
:class:`~dlfd_lightning.apps.deploy.stream.Measurement` in, the same
:class:`~dlfd_lightning.apps.deploy.stream.Action` out), from the same window building
(:class:`~dlfd_lightning.apps.deploy.stream.StreamingPolicy`)::

    policy = OnnxPolicy.from_export("export/gru", root="../shared/d-lfd")  # calibration from the root
    action = policy.step({"p1_left": bgr_frame}, measured)
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from dlfd_lightning.apps.deploy.checks import checked_output
from dlfd_lightning.apps.deploy.stream import StreamingPolicy, Window, calibration_of
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.evaluation.deferral import Deferral
from dlfd_lightning.evaluation.online import REFERENCE, OnlineRule

EXPORT_FORMAT: Final = "dlfd_lightning.onnx_policy"
FORMAT_VERSION: Final = 1
"""The layout of an export folder; a reader refuses another (re-export with this package)."""
OPSET: Final = 18
"""The ONNX opset the graphs are written in, and the one :class:`OnnxPolicy` reads."""
META_FILE: Final = "policy.json"
ENCODER_FILE: Final = "encoder.onnx"
HEAD_FILE: Final = "head.onnx"

HEAD_INPUTS: Final = ("inputs", "state", "calibration", "pad_mask", "current_pose", "previous_pose", "last_command")
"""The head graph's inputs, each with a batch axis of 1: (1, N, V, ...) inputs, (1, N, D) float32 state,
(1, V, C) float32 calibration, (1, N) bool pad mask, and three (1, 7) float64 poses."""
HEAD_OUTPUTS: Final = ("pose", "reference", "std")
"""The head graph's outputs, (1, H, 7) float64: the poses, the ``residual_to`` baseline's, and (a model with a
band only) the band's std, calibrated where the band is."""


@dataclass(frozen=True)
class ExportInfo:
    """What ``policy.json`` says of an export folder (:func:`read_export_info`).

    Attributes:
        folder: the export folder.
        spec: the data the model was trained on.
        reads_frames: True when the head reads each window's frames ((V, C, H, W) uint8 per step, no encoder
            graph); else each step holds the (V, F) features of the encoder graph.
        deferral: the band's deferral toward the baseline, applied after the head; None when it keeps the poses.
        online: the online rule shipped with the model (kind ``none`` in an export written before 0.12).
        values: the whole of ``policy.json``.
    """

    folder: Path
    spec: DataSpec
    reads_frames: bool
    deferral: Deferral | None
    online: OnlineRule
    values: dict[str, Any]


def sha256_of(path: Path) -> str:
    """The hex sha256 of a file's bytes."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_export_info(folder: str | Path) -> ExportInfo:
    """Read and check an export folder's ``policy.json`` and the graphs it names.

    Raises:
        CheckpointError: For a folder without ``policy.json``, one of another format, format version or opset,
            or a graph that is missing or not the one exported (its sha256).
    """
    folder = Path(folder)
    meta = folder / META_FILE
    if not meta.is_file():
        raise CheckpointError(
            f"{folder} is no ONNX export: it has no {META_FILE} "
            "(write one with python -m dlfd_lightning export onnx --from ... --out DIR)"
        )
    try:
        values = json.loads(meta.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{meta} is not JSON: {err}") from None
    if values.get("format") != EXPORT_FORMAT or values.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{meta} is format {values.get('format')!r} version {values.get('format_version')!r}; this package "
            f"reads {EXPORT_FORMAT!r} version {FORMAT_VERSION} (re-export the model with this package)"
        )
    if values.get("opset") != OPSET:
        raise CheckpointError(
            f"{meta}: its graphs are ONNX opset {values.get('opset')!r}; this package reads opset {OPSET} "
            "(re-export the model with this package)"
        )
    for role, name in values["graphs"].items():
        if name is None:
            continue
        path = folder / name
        if not path.is_file():
            raise CheckpointError(f"{folder}: the {role} graph {name} that {META_FILE} names is missing")
        if sha256_of(path) != values["sha256"][name]:
            raise CheckpointError(f"{path} is not the graph {META_FILE} was written with (its sha256 differs)")
    band = values.get("band")
    deferral = band.get("deferral") if band else None
    return ExportInfo(
        folder=folder,
        spec=DataSpec.from_dict(values["spec"]),
        reads_frames=values["graphs"]["encoder"] is None,
        deferral=Deferral(tuple(deferral["trust"]), tuple(deferral["kappa"])) if deferral else None,
        online=OnlineRule.from_dict(values.get("online") or {"kind": "none"}),
        values=values,
    )


def inference_session(path: Path, threads: int | None) -> Any:
    """An onnxruntime CPU session of one graph, on ``threads`` intra-op threads (None: onnxruntime's choice)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    # no spinning: a control loop calls the graphs once per frame, and workers spinning between calls take the
    # cores from the main thread (2 threads, 2 cores: step p99 4.7 ms spinning, 0.9 ms not; benchmarks/policy_step.py)
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.inter_op_num_threads = 1  # one sample's graph is a chain: parallel operators only add switching
    if threads is not None:
        options.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


class OnnxPolicy(StreamingPolicy):
    """An exported model run one sample at a time through onnxruntime (see the module docstring).

    Args:
        export: the export folder (``export onnx --out``), or what :func:`read_export_info` read of it.
        calibration: (V, C) calibration of the model's views, in its order (a data source's ``calibration``).
        online: the online rule, as :class:`~dlfd_lightning.apps.deploy.policy.Policy`'s; None: the one exported with
            the model (``policy.json``'s ``online``).
        threads: onnxruntime's intra-op threads per graph (None: its default, one per core).

    Raises:
        CheckpointError: For a bad export folder (see :func:`read_export_info`).
        DatasetError: For a calibration of the wrong shape.
    """

    def __init__(
        self,
        export: str | Path | ExportInfo,
        calibration: np.ndarray,
        online: OnlineRule | None = None,
        threads: int | None = None,
    ) -> None:
        self.info = export if isinstance(export, ExportInfo) else read_export_info(export)
        super().__init__(self.info.spec, calibration, online if online is not None else self.info.online)
        self._graphs, folder = self.info.values["graphs"], self.info.folder
        self._encoder = None if self.info.reads_frames else inference_session(folder / self._graphs["encoder"], threads)
        self._head = inference_session(folder / self._graphs["head"], threads)
        self._outputs = [o.name for o in self._head.get_outputs()]  # pose, reference[, std]
        self._reference_is_rules = self.info.values.get("residual_to") == REFERENCE

    @classmethod
    def from_export(
        cls,
        folder: str | Path,
        calibration: np.ndarray | None = None,
        root: str | Path | None = None,
        online: OnlineRule | None = None,
        threads: int | None = None,
    ) -> OnnxPolicy:
        """The policy of an export folder, its views' calibration given or read from ``root``.

        Args:
            folder: the export folder.
            calibration: (V, C) calibration of the model's views; or give ``root``.
            root: a d-lfd folder (its ``calibrationData.csv``) or a LeRobotDataset that holds the calibration.
            online: the online rule; None: the one exported with the model.
            threads: onnxruntime's intra-op threads per graph.

        Raises:
            CheckpointError: For a bad export folder.
            DatasetError: Without calibration or root.
        """
        info = read_export_info(folder)  # read and its graphs' sha256 checked once
        return cls(info, calibration_of(info.spec, calibration, root, "OnnxPolicy.from_export"), online, threads)

    def _encode(self, frames: np.ndarray) -> np.ndarray:
        if self._encoder is None:
            return frames  # (V, C, H, W): the head reads the window's frames
        features = self._encoder.run(None, {"frames": frames})[0]  # (V, F) float32
        checked_output(f"the encoder graph {self._graphs['encoder']}", self.sample, features=features)
        return features

    def _predict(self, window: Window) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        feeds = {
            "inputs": window.inputs[None],  # (1, N, V, ...)
            "state": window.state[None],  # (1, N, D)
            "calibration": self.calibration,  # (1, V, C)
            "pad_mask": window.pad[None],  # (1, N)
            "current_pose": window.current_pose[None],  # (1, 7) each
            "previous_pose": window.previous_pose[None],
            "last_command": window.last_command[None],
        }
        out = dict(zip(self._outputs, self._head.run(None, feeds), strict=True))
        checked_output(f"the head graph {self._graphs['head']}", window.time, **out)
        pose, std = out["pose"], out.get("std")  # (1, H, 7) each
        if self.info.deferral is not None:
            pose = self.info.deferral.apply(pose, out["reference"], std)
        # the graph's reference is the online rule's baseline where the model corrects last_command: not computed twice
        base = out["reference"][0] if self._reference_is_rules else None
        return pose[0], None if std is None else std[0], base
