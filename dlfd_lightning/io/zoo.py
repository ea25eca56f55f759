"""The model zoo: named trained models, shipped in the repository's ``zoo/`` folder, verified, loaded without pickle.

Every entry is one folder of ``zoo/``: ``weights.safetensors`` (the task's tensors, with its class and
hyperparameters as the file's string metadata: nothing is unpickled), its card ``README.md`` (what it is,
the data and split, the figures beside the baselines, the command that made it) and the ``config.yaml`` it
was trained with. The registry below (:data:`REGISTRY`, one :class:`Weights` per entry, in the style of
torchvision's weight enums) names each file with its sha256; loading refuses a file whose bytes differ.

The folder is package data (``dlfd_lightning.zoo_files``, mapped onto ``zoo/`` by ``pyproject.toml``), so
an installed package finds it wherever it runs; ``DLFD_ZOO_DIR`` points elsewhere (a folder of the same
layout). An entry with a ``url`` and no file is downloaded to ``<cache>/zoo`` on first use and verified the
same way.

    from dlfd_lightning.io.zoo import list_pretrained, load_pretrained
    list_pretrained()                       # ['fcnn_synthetic_p1p2']
    task = load_pretrained("fcnn_synthetic_p1p2")  # eval mode, its DataSpec in task.spec
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.resources
import json
import os
import shutil
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.evaluation.metrics import step_key
from dlfd_lightning.io.checkpoints import read_checkpoint
from dlfd_lightning.io.encoders import load_encoder
from dlfd_lightning.io.format import CHECKPOINT_FORMAT, ZOO_PREFIX, class_path_of, import_task_class
from dlfd_lightning.io.weights import read_state_dict

if TYPE_CHECKING:  # the tasks import this module's readers: a type only
    from dlfd_lightning.tasks.base import PoseTask

__all__ = [
    "REGISTRY",
    "Weights",
    "check_input",
    "check_output",
    "entry_metadata",
    "file_sha256",
    "get_weights",
    "list_pretrained",
    "load_pretrained",
    "pos_mm_figures",
    "read_entry",
    "save_entry",
    "verify",
    "zoo_dir",
]

ZOO_PACKAGE: Final = "dlfd_lightning.zoo_files"
WEIGHTS_FILE: Final = "weights.safetensors"
ZOO_DIR_VARIABLE: Final = "DLFD_ZOO_DIR"
OPTIMIZER_PREFIX: Final = "optimizer_state."
"""Weights-file keys of the optimizer state a task's predictions need (KF-RMLP's band: its filter's ``P``)."""


@dataclass(frozen=True)
class Weights:
    """One zoo entry: where its weights are, what they are for, and what they scored.

    Attributes:
        name: ``arch_dataset_views``, the name :func:`load_pretrained` takes; the entry's folder.
        sha256: hex digest of the weights file; loading refuses other bytes.
        task_class: the task that wrote them (``module.Class``).
        views: the camera views it reads, in its order.
        window: steps per window.
        image_size: (height, width) of its frames.
        horizon: future commands it predicts.
        data: the data and split it was trained on.
        figures: its mean position error (mm) and the baselines' on validation and test, by the names the
            tables log (``val/model/pos_mm``, ``test/last_command/pos_mm@25``, ...).
        url: where to download the file when the zoo folder lacks it (None: shipped only).
        encoder: for a model of cached features, the zoo entry whose image encoder wrote them (its frames go
            through that encoder first: ``--data.encoder_ckpt zoo:<encoder>``, :meth:`Policy.from_pretrained`).
    """

    name: str
    sha256: str
    task_class: str
    views: tuple[str, ...]
    window: int
    image_size: tuple[int, int]
    horizon: int
    data: str
    figures: Mapping[str, float] = field(default_factory=dict)
    url: str | None = None
    encoder: str | None = None

    @property
    def file(self) -> str:
        """The weights' path inside the zoo folder (and the download cache): ``<name>/weights.safetensors``."""
        return f"{self.name}/{WEIGHTS_FILE}"


def pos_mm_figures(steps: Sequence[int], **tables: Sequence[float]) -> dict[str, float]:
    """An entry's figures by the names the tables log, from ``<stage>_<predictor>=(value at each step)``.

    ``pos_mm_figures((1, 25), val_model=(0.0116, 0.82))`` is ``{"val/model/pos_mm": 0.0116,
    "val/model/pos_mm@25": 0.82}``: the mean position error (mm) of a predictor on validation or test.
    """
    figures = {}
    for key, values in tables.items():
        stage, _, predictor = key.partition("_")
        for step, value in zip(steps, values, strict=True):
            figures[f"{stage}/{predictor}/{step_key('pos_mm', step)}"] = float(value)
    return figures


REGISTRY: Final[dict[str, Weights]] = {
    w.name: w
    for w in (
        Weights(
            name="fcnn_synthetic_p1p2",
            sha256="1d837b34946f935112d22bff543acdd6a452c473264b523a812966b26e167a2e",
            task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
            views=("p1_left", "p2_left"),
            window=1,
            image_size=(61, 78),
            horizon=1,
            data="configs/quickstart.yaml's 80 synthetic trials (seed 0), split by trial: 45 train, 19 val, 16 test",
            figures=pos_mm_figures(
                (1,),
                val_model=(0.01499,),
                val_last_command=(0.01507,),
                test_model=(0.01492,),
                test_last_command=(0.01485,),
            ),
        ),
        Weights(
            name="fcnn_synthetic_p1p2_h10",
            sha256="0ff39b8ad2a657039d43d81a35254f46a3674fcc053c34c6b61c2c9790c27e02",
            task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
            views=("p1_left", "p2_left"),
            window=1,
            image_size=(61, 78),
            horizon=10,
            data="configs/quickstart.yaml's 80 synthetic trials over 10 steps, the last 2 commands in the state",
            figures=pos_mm_figures(
                (1, 10),
                val_model=(0.01484, 0.1633),
                val_last_command=(0.01507, 0.1853),
                test_model=(0.01478, 0.1542),
                test_last_command=(0.01485, 0.1720),
            ),
        ),
        Weights(
            name="fcnn_dlfd_p1",
            sha256="63365041027cc80cf09cc5e83ea33f4795b194db853fabb8f72a27adaac0c508",
            task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
            views=("p1_left",),
            window=2,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train), 41-45 (validation), 46-50 (test); configs/dlfd/best.yaml on p1_left",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01163, 0.2544, 0.8166),
                val_last_command=(0.01184, 0.2700, 0.9037),
                test_model=(0.01201, 0.2245, 0.8331),
                test_last_command=(0.01240, 0.2373, 0.9331),
            ),
        ),
        Weights(
            name="fcnn_dlfd_p1pair",
            sha256="8314e20c7586eb231357673092ff3f1826b9221457811641bd3457700dc7f46a",
            task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
            views=("p1_left", "p1_right"),
            window=2,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train), 41-45 (validation), 46-50 (test); configs/dlfd/best.yaml on the P1 pair",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01154, 0.2533, 0.8121),
                val_last_command=(0.01184, 0.2700, 0.9037),
                test_model=(0.01196, 0.2230, 0.8280),
                test_last_command=(0.01240, 0.2373, 0.9331),
            ),
        ),
        Weights(
            name="fcnn_dlfd_4views",
            sha256="b21c917d9a14695315a79bfa01bf219d8d72e19720f604fed6352020e34248b6",
            task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
            views=("p1_left", "p1_right", "p2_left", "p2_right"),
            window=2,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train), 41-45 (validation), 46-50 (test); configs/dlfd/best.yaml on 4 views",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01163, 0.2536, 0.8209),
                val_last_command=(0.01184, 0.2700, 0.9037),
                test_model=(0.01197, 0.2226, 0.8178),
                test_last_command=(0.01240, 0.2373, 0.9331),
            ),
        ),
        Weights(
            name="gru_dlfd_p1",
            sha256="89fa46022a78b53401031a698427f09184a54cae1849e04ce344b70d69202c66",
            task_class="dlfd_lightning.tasks.sequence.RecurrentTask",
            views=("p1_left",),
            window=10,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train), 41-45 (validation), 46-50 (test); configs/dlfd/best_gru.yaml",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01255, 0.2552, 0.8075),
                val_last_command=(0.01283, 0.2663, 0.8872),
                test_model=(0.01227, 0.2205, 0.8180),
                test_last_command=(0.01259, 0.2318, 0.9110),
            ),
            encoder="fcnn_dlfd_p1",
        ),
        Weights(
            name="gru_ensemble_dlfd_p1",
            sha256="3c878731942a72519fe9daf23b73fda5ceb6258349d13588415d30e3f3cb778e",
            task_class="dlfd_lightning.tasks.ensemble.EnsembleTask",
            views=("p1_left",),
            window=10,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train, resampled per member), 41-45 (validation), 46-50 (test)",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01258, 0.2540, 0.8028),
                val_last_command=(0.01283, 0.2663, 0.8872),
                test_model=(0.01225, 0.2196, 0.8164),
                test_last_command=(0.01259, 0.2318, 0.9110),
            ),
            encoder="fcnn_dlfd_p1",
        ),
        Weights(
            name="dense_ensemble_dlfd_p1",
            sha256="a100ec783bb5b5303ed31f84ab5078c9bef922b7d771b58d98675346e5583bcb",
            task_class="dlfd_lightning.tasks.ensemble.EnsembleTask",
            views=("p1_left",),
            window=25,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train, resampled per member), 41-45 (validation), 46-50 (test); "
            "configs/dlfd/best_history_ensemble.yaml",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01225, 0.2173, 0.64468),
                val_last_command=(0.012984, 0.26854, 0.87982),
                test_model=(0.011169, 0.19962, 0.67531),
                test_last_command=(0.011914, 0.23546, 0.92111),
            ),
            encoder="fcnn_dlfd_p1",
        ),
        Weights(
            name="kf_rmlp_dlfd_p1",
            sha256="9f7d6c6718eb04c1ddaf0d46963c2938ce7121b3b121bb637d0f73934d4b8ecf",
            task_class="dlfd_lightning.tasks.kf_rmlp.KFRMLPTask",
            views=("p1_left",),
            window=10,
            image_size=(61, 78),
            horizon=1,
            data="d-lfd trials 1-40 (train), 41-45 (validation), 46-50 (test); configs/dlfd/best_kf_rmlp.yaml",
            figures=pos_mm_figures(
                (1,),
                val_model=(0.011832,),
                val_last_command=(0.011835,),
                test_model=(0.012311,),
                test_last_command=(0.012402,),
            ),
            encoder="fcnn_dlfd_p1",
        ),
    )
}
"""Every zoo entry by name: the one place entries are listed."""


def list_pretrained() -> list[str]:
    """The names of the zoo's entries."""
    return sorted(REGISTRY)


def get_weights(name: str) -> Weights:
    """The registry entry ``name`` (a leading ``zoo:`` is accepted).

    Raises:
        CheckpointError: For a name the zoo does not have, listing those it has.
    """
    key = name.removeprefix(ZOO_PREFIX)
    if key not in REGISTRY:
        raise CheckpointError(f"the zoo has no entry {key!r}; it has {list_pretrained()}")
    return REGISTRY[key]


def zoo_dir() -> Path:
    """The zoo folder: ``$DLFD_ZOO_DIR`` if set, else the package's own (``zoo/`` of the repository)."""
    override = os.environ.get(ZOO_DIR_VARIABLE)
    if override:
        return Path(override)
    try:
        return Path(str(importlib.resources.files(ZOO_PACKAGE)))
    except ModuleNotFoundError:  # a checkout on PYTHONPATH, or an install made before the zoo existed
        checkout = Path(__file__).resolve().parents[2] / "zoo"
        if checkout.is_dir():
            return checkout
        raise CheckpointError(
            f"the zoo's files ({ZOO_PACKAGE}) are not installed: reinstall the package (pip install -e . in a "
            f"checkout) or set {ZOO_DIR_VARIABLE}"
        ) from None


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _cache_dir() -> Path:
    root = os.environ.get("DLFD_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "dlfd_lightning") / "zoo"


def _local_file(weights: Weights) -> Path:
    """The entry's file in the zoo folder, else in the download cache (fetched there first if it has a url)."""
    shipped = zoo_dir() / weights.file
    if shipped.is_file():
        return shipped
    cached = _cache_dir() / weights.file
    if cached.is_file():
        return cached
    if weights.url is None:
        raise CheckpointError(
            f"zoo entry {weights.name!r}: {shipped} is missing and the entry has no url to download it from; "
            f"reinstall the package or set {ZOO_DIR_VARIABLE} to a folder that holds it"
        )
    cached.parent.mkdir(parents=True, exist_ok=True)
    # checked before it gets the entry's name: a broken or foreign download leaves nothing behind
    with atomic_path(cached) as tmp:
        with urllib.request.urlopen(weights.url, timeout=60) as response, tmp.open("wb") as file:
            shutil.copyfileobj(response, file)
        _check_sha256(weights, tmp, f"the download of {weights.url}")
    return cached


def _check_sha256(weights: Weights, path: Path, what: str) -> None:
    actual = file_sha256(path)
    if actual != weights.sha256:
        raise CheckpointError(
            f"zoo entry {weights.name!r}: {what} has sha256 {actual}, the registry expects {weights.sha256}; the "
            "file is damaged or was replaced: reinstall the package (or delete it from the download cache)"
        )


def verify(name: str) -> Path:
    """The entry's weights file, after checking its sha256 against the registry.

    Raises:
        CheckpointError: If the file is missing, or its bytes are not those the registry names.
    """
    weights = get_weights(name)
    path = _local_file(weights)
    _check_sha256(weights, path, str(path))
    return path


def entry_metadata(path: str | Path) -> dict[str, Any]:
    """The task class, hyperparameters and format a weights file records (read without loading its tensors)."""
    with safe_open(str(path), framework="pt") as file:
        meta = file.metadata() or {}
    try:
        return {
            "task_class": meta["task_class"],
            "hyper_parameters": json.loads(meta["hyper_parameters"]),
            "format": int(meta["format"]),
            **({"optimizer_param_groups": meta["optimizer_param_groups"]} if "optimizer_param_groups" in meta else {}),
        }
    except (KeyError, ValueError) as err:
        raise CheckpointError(f"{path}: not a zoo weights file of this package (metadata {sorted(meta)})") from err


def save_entry(task: PoseTask, folder: str | Path) -> tuple[Path, str]:
    """Write ``task``'s tensors and hyperparameters as ``<folder>/weights.safetensors``; return (path, sha256).

    Beside the state dict the file holds the optimizer state the task's predictions need, if any
    (:meth:`~dlfd_lightning.tasks.base.PoseTask.prediction_optimizer_state`: KF-RMLP's filter, whose
    covariance ``P`` gives its band), as ``optimizer_state.*`` tensors; covariances are stored in float32
    (half the bytes; the band moves by a relative 1e-7) and loaded back as float64. The file is what the
    registry then names (paste the sha256 into its :class:`Weights`).
    """
    hparams = {k: v for k, v in dict(getattr(task, "hparams", {})).items() if not k.startswith("_")}
    metadata = {
        "task_class": class_path_of(task),
        "hyper_parameters": json.dumps(hparams),
        "format": str(CHECKPOINT_FORMAT),
    }
    tensors = {k: v.detach().cpu().contiguous() for k, v in task.state_dict().items()}
    optimizer_state = task.prediction_optimizer_state()
    if optimizer_state is not None:
        flat, metadata["optimizer_param_groups"] = _flatten_optimizer_state(optimizer_state)
        tensors.update(flat)
    target = Path(folder) / WEIGHTS_FILE
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(target) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    target.chmod(0o644)  # package data: readable by whoever installs it
    return target, file_sha256(target)


def _flatten_optimizer_state(state: Mapping[str, Any]) -> tuple[dict[str, torch.Tensor], str]:
    """An optimizer's ``state_dict()`` as named tensors (numbers as 0-d ones) and its param groups as JSON."""
    tensors = {}
    for index, entry in state["state"].items():
        for key, value in entry.items():
            name = f"{OPTIMIZER_PREFIX}{index}.{key}"
            if isinstance(value, torch.Tensor):
                value = value.detach().cpu()
                tensors[name] = (value.float() if key == "covariance" else value).contiguous()
            elif isinstance(value, int | float):
                tensors[name] = torch.tensor(value, dtype=torch.int64 if isinstance(value, int) else torch.float64)
            else:
                raise TypeError(f"optimizer state {name} is a {type(value).__name__}: a weights file holds tensors")
    return tensors, json.dumps(state["param_groups"])


def _unflatten_optimizer_state(tensors: Mapping[str, torch.Tensor], param_groups: str) -> dict[str, Any]:
    """The inverse of :func:`_flatten_optimizer_state`: an optimizer ``state_dict()``."""
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        index, _, key = name.removeprefix(OPTIMIZER_PREFIX).partition(".")
        state.setdefault(int(index), {})[key] = value if value.dim() else value.item()
    return {"state": state, "param_groups": json.loads(param_groups)}


def read_entry(name: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The verified state dict and metadata (:func:`entry_metadata`) of zoo entry ``name``.

    The metadata's ``optimizer_state`` is the optimizer state the file holds for the task's predictions
    (an optimizer ``state_dict()``), else None.

    Raises:
        CheckpointError: For an unknown name, a missing or altered file, or a file of another format.
    """
    weights = get_weights(name)
    path = verify(weights.name)
    meta = entry_metadata(path)
    if meta["task_class"] != weights.task_class or meta["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"zoo entry {weights.name!r}: {path} holds a {meta['task_class']} of format {meta['format']}; the "
            f"registry expects a {weights.task_class} of format {CHECKPOINT_FORMAT}"
        )
    tensors = dict(read_state_dict(path))
    optimizer = {k: tensors.pop(k) for k in [k for k in tensors if k.startswith(OPTIMIZER_PREFIX)]}
    groups = meta.pop("optimizer_param_groups", None)
    meta["optimizer_state"] = _unflatten_optimizer_state(optimizer, groups) if groups is not None else None
    return tensors, meta


def load_pretrained(name: str) -> Any:
    """The zoo entry ``name`` as its task, in eval mode, on the CPU; ``task.spec`` is the input it expects.

    Raises:
        CheckpointError: For an unknown name, a missing or altered file, or a file whose task or format is
            not the registry's.
    """
    weights = get_weights(name)
    checkpoint = read_checkpoint(f"{ZOO_PREFIX}{weights.name}", f"zoo entry {weights.name!r}")
    hparams = {k: v for k, v in checkpoint["hyper_parameters"].items() if k != "init_from"}  # its weights are here
    task = import_task_class(weights.task_class, f"zoo entry {weights.name!r}")(**hparams)
    task.on_load_checkpoint(checkpoint)  # as load_from_checkpoint does: checks, and the filter state of KF-RMLP
    task.load_state_dict(checkpoint["state_dict"], strict=True)
    spec = task.spec
    if tuple(spec.views) != weights.views or spec.window != weights.window or spec.horizon != weights.horizon:
        raise CheckpointError(
            f"zoo entry {weights.name!r}: its file was built for views {list(spec.views)}, window {spec.window}, "
            f"horizon {spec.horizon}; the registry says {list(weights.views)}, {weights.window}, {weights.horizon}"
        )
    if spec.serves_features:
        _check_encoder_link(weights, spec)
    return task.eval().requires_grad_(False).to(torch.device("cpu"))


def _check_encoder_link(weights: Weights, spec: DataSpec) -> None:
    """Refuse a feature model whose registry entry names no encoder, or one whose features are not its own."""
    if weights.encoder is None:
        raise CheckpointError(
            f"zoo entry {weights.name!r} reads cached features but the registry names no encoder entry for them"
        )
    identity = load_encoder(f"{ZOO_PREFIX}{weights.encoder}", f"zoo entry {weights.name!r}'s encoder")[0].identity
    if identity != spec.encoder_hash:
        raise CheckpointError(
            f"zoo entry {weights.name!r} was trained on the features of encoder {spec.encoder_hash[:12]}, but its "
            f"encoder entry {weights.encoder!r} is {identity[:12]}"
        )


CHECK_FILE: Final = "check.json"
"""The entry's output on :func:`check_input`, committed beside its weights: the regression test's reference."""
CHECK_RTOL: Final = 1e-4
"""Relative tolerance of an entry's output on :func:`check_input` against its ``check.json``.

The networks run in float32, and another CPU (another SIMD width sums in another order) moves their outputs
by a few 1e-6 of their size; a wrong weight, statistic or view order moves them by far more.
"""
CHECK_ATOL: Final = 1e-6
"""Absolute tolerance beside :data:`CHECK_RTOL`, for output elements near zero (quaternion components)."""


def check_input(spec: DataSpec, batch: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """A fixed batch of ``batch`` windows for ``spec`` (seeded noise of the right shapes and dtypes).

    Not a realistic input: a reproducible one, on which a model's output must not change between versions.
    """
    g = torch.Generator().manual_seed(seed)
    n, v = spec.window, spec.num_views
    if spec.serves_features:
        images = torch.randn(batch, n, v, spec.feature_dim, generator=g)  # (B, N, V, F)
    else:
        images = torch.randint(0, 256, (batch, n, v, spec.in_chans, *spec.image_size), generator=g, dtype=torch.uint8)
    quat = torch.nn.functional.normalize(torch.randn(batch, 4, generator=g, dtype=torch.float64), dim=-1)
    pose = torch.cat([quat, torch.randn(batch, 3, generator=g, dtype=torch.float64)], dim=-1)  # (B, 7)
    step = torch.cat([torch.zeros(batch, 4, dtype=torch.float64), 0.01 * torch.randn(batch, 3, generator=g)], -1)
    return {
        K.IMAGES: images,
        K.STATE: torch.randn(batch, n, spec.state_dim, generator=g),
        K.CALIBRATION: torch.randn(batch, v, spec.calibration_dim, generator=g),
        K.PAD_MASK: torch.zeros(batch, n, dtype=torch.bool),
        K.CURRENT_POSE: pose,
        K.PREVIOUS_POSE: pose - step,
        K.LAST_COMMAND: pose + step,
        K.TRIAL: torch.zeros(batch, dtype=torch.int64),
        K.TIME: torch.arange(batch),
    }


def check_output(task: Any) -> list[list[list[float]]]:
    """The (B, H, 7) poses ``task`` predicts for :func:`check_input` of its spec, as nested lists."""
    with torch.no_grad():
        out = task.predict_step(check_input(task.spec), 0)
    return out[K.PRED_POSE].double().tolist()
