"""The DLfDDataModule's settings: eight small frozen dataclasses, one per concern, and the old flat names.

A config's ``data`` section holds one mapping per group (LightningCLI and jsonargparse build the dataclasses;
``--print_config`` shows the groups, ``--help`` each field's line below):

.. code-block:: yaml

    data:
      source: {root: ../shared/d-lfd, views: [p1_left, p2_left]}
      split: {trials: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]}
      windows: {window: 2, sample_stride: 2}
      loader: {batch_size: 32}

and one field is set from the command line as ``--data.split.val_trials '[4]'``.

In earlier releases the 30 settings were flat keyword arguments (``data: {root: ..., window: 2}``,
``--data.window 2``); 1.0 removed them. :data:`FLAT_KEYS` maps every flat name to its group and field:
:func:`group_settings` uses it to refuse a flat key in a config or a command line, naming its grouped key, to
read checkpoints' ``datamodule_hyper_parameters`` of earlier releases in groups, and :func:`flatten_settings`
to merge settings in one namespace (the benchmark's rows, the cross-validation's folds).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Final

from dlfd_lightning.core.constants import ALL_VIEWS
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.settings import flatten, group_flat
from dlfd_lightning.data.lerobot.reader import LeRobotFeatures
from dlfd_lightning.data.sources import FORMATS, TrialSource, open_source


def _ints(values: Iterable[Any] | None) -> tuple[int, ...] | None:
    return None if values is None else tuple(int(v) for v in values)


@dataclass(frozen=True)
class Source:
    """Where the trials come from.

    Attributes:
        root: Dataset root: a d-lfd folder (the one that holds ``Data/``) or a LeRobotDataset (the one that
            holds ``meta/info.json``).
        views: Camera views, in the order the model sees them (a LeRobotDataset's: its video features
            ``observation.images.<view>``, see the ``lerobot`` group).
        sync: Where d-lfd's video sync offsets come from: ``auto``, ``dlfd``, ``derive`` or a CSV path.
        format: ``auto`` (a LeRobotDataset if ``meta/info.json`` exists, else d-lfd), ``dlfd`` or ``lerobot``.
    """

    root: str = "data/synthetic"
    views: tuple[str, ...] = ("p1_left", "p2_left")
    sync: str = "auto"
    format: str = "auto"

    def __post_init__(self) -> None:
        """Check the views (distinct; d-lfd's named as in :data:`~dlfd_lightning.core.constants.ALL_VIEWS`)."""
        views = tuple(self.views)
        unknown = [v for v in views if v not in ALL_VIEWS] if self.format == "dlfd" else []
        if not views or unknown or len(set(views)) != len(views):
            raise DatasetError(f"views must be distinct names (d-lfd's: from {list(ALL_VIEWS)}), got {list(views)}")
        if self.format not in FORMATS:
            raise DatasetError(f"source.format must be one of {list(FORMATS)}, got {self.format!r}")
        object.__setattr__(self, "views", views)


@dataclass(frozen=True)
class Synthetic:
    """Synthetic data written to ``source.root`` when that folder does not exist.

    Attributes:
        trials: Write this many synthetic trials (0: never; the quickstart makes its data on first use this way).
        seed: Seed of the synthetic data.
        samples: Inclusive range of samples per synthetic trial.
        camera_offset: (azimuth deg, elevation deg, distance mm) added to every camera pair: camera poses the
            default rig never shows (see :func:`~dlfd_lightning.data.synthetic.dataset.write_synthetic_dataset`).
    """

    trials: int = 0
    seed: int = 0
    samples: tuple[int, int] = (129, 220)
    camera_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        """Normalise the ranges to tuples; the offset must have three values (the generator checks them)."""
        if len(self.samples) != 2 or len(self.camera_offset) != 3:
            raise DatasetError(
                f"synthetic samples must be (first, last) and camera_offset (azimuth deg, elevation deg, distance "
                f"mm), got {list(self.samples)} and {list(self.camera_offset)}"
            )
        object.__setattr__(self, "samples", (int(self.samples[0]), int(self.samples[1])))
        object.__setattr__(self, "camera_offset", tuple(float(v) for v in self.camera_offset))


@dataclass(frozen=True)
class Split:
    """Which trials train, validate and test: never frames, as frames of one trial are near-duplicates.

    Attributes:
        trials: The pool the seeded split draws from (default: every trial under ``source.root``).
        train_trials: Explicit training trials; with ``val_trials`` and ``test_trials`` it replaces the seeded
            split.
        val_trials: Explicit validation trials.
        test_trials: Explicit test trials.
        test_fraction: Share of the pool held out for test.
        val_fraction: Share of the remaining trials used for validation.
        seed: Seed of the split.
        predict: The splits whose windows ``predict`` writes (``train``, ``val``, ``test``), in this order.
    """

    trials: tuple[int, ...] | None = None
    train_trials: tuple[int, ...] | None = None
    val_trials: tuple[int, ...] | None = None
    test_trials: tuple[int, ...] | None = None
    test_fraction: float = 0.2
    val_fraction: float = 0.3
    seed: int = 0
    predict: tuple[str, ...] = ("test",)

    def __post_init__(self) -> None:
        """All three explicit splits or none; the fractions in [0, 1); ``predict`` names splits, each once."""
        explicit = [self.train_trials, self.val_trials, self.test_trials]
        if any(s is not None for s in explicit) and not all(s is not None for s in explicit):
            raise DatasetError("give all three of train_trials, val_trials and test_trials, or none of them")
        for name, value in (("test_fraction", self.test_fraction), ("val_fraction", self.val_fraction)):
            if not 0 <= value < 1:
                raise DatasetError(f"{name} must lie in [0, 1), got {value}")
        for name in ("trials", "train_trials", "val_trials", "test_trials"):
            object.__setattr__(self, name, _ints(getattr(self, name)))
        predict = tuple(str(v) for v in self.predict)
        if not predict or len(set(predict)) != len(predict) or not set(predict) <= {"train", "val", "test"}:
            raise DatasetError(f"split.predict must name train, val or test, each once, got {list(predict)}")
        object.__setattr__(self, "predict", predict)

    @property
    def explicit(self) -> bool:
        """Whether the three splits are given (else the seeded split draws them)."""
        return self.train_trials is not None


@dataclass(frozen=True)
class Frames:
    """What the model sees of each camera frame.

    Attributes:
        image_size: (height, width) frames are resized to.
        grayscale: Decode frames to one grey channel.
        blank_images: Serve zero images (the ablation that measures what the images add).
        encoder_ckpt: Checkpoint of a trained task with an image encoder (e.g. the ``last.ckpt`` of an F-CNN
            fit): serve its per-frame features instead of frames. ``image_size`` and ``grayscale`` must be
            those it was trained with. Features are cached in ``<loader.cache_dir>/features``.
    """

    image_size: tuple[int, int] = (61, 78)
    grayscale: bool = False
    blank_images: bool = False
    encoder_ckpt: str | None = None

    def __post_init__(self) -> None:
        """Check the image size: (height, width) of at least 8 px."""
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            raise DatasetError(f"image_size must be (height, width) of at least 8 px, got {list(self.image_size)}")
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))


@dataclass(frozen=True)
class Windows:
    """The items: windows of past steps and the commands they are labelled with.

    Attributes:
        window: Steps N per window (the label is that of the last step).
        sample_stride: Label every k-th sample (thins the items; windows stay contiguous).
        horizon: Future commands H of the target, f[t] .. f[t+H-1] (1: the paper's next command); labels past
            a trial's end are masked.
    """

    window: int = 1
    sample_stride: int = 1
    horizon: int = 1

    def __post_init__(self) -> None:
        """Every count at least 1."""
        if min(self.window, self.sample_stride, self.horizon) < 1:
            raise DatasetError(
                f"window, sample_stride and horizon must be >= 1 (got {self.window}, {self.sample_stride}, "
                f"{self.horizon})"
            )


@dataclass(frozen=True)
class State:
    """The robot state of each step (see :func:`~dlfd_lightning.data.state.state_fields`).

    Attributes:
        include_arm1: Add Arm 1's pose and joints.
        include_velocity: Add Arm 2's pose change since the previous sample.
        command_history: Add the last K commands of Arm 2 (f[t-1] .. f[t-K], as offsets from its pose at t):
            what the controller sent, known at t.
        include_progress: Add both arms' displacement since the trial's first sample and the samples elapsed.
        include_pose: Keep Arm 2's absolute pose and joints (False: a state relative to the trial, which
            generalises better across trials; it then needs another state field).
    """

    include_arm1: bool = False
    include_velocity: bool = False
    command_history: int = 0
    include_progress: bool = False
    include_pose: bool = True


@dataclass(frozen=True)
class Loader:
    """How batches are served and frames cached: speed, not what is measured (``batch_size`` aside).

    Attributes:
        batch_size: Windows per batch.
        num_workers: DataLoader worker processes.
        cache_dir: Folder of the frame cache (default ``$DLFD_CACHE_DIR`` or ``~/.cache/dlfd_lightning``).
        cache_workers: Videos decoded at once when the cache is built (threads), and processes that write
            synthetic data.
    """

    batch_size: int = 32
    num_workers: int = 0
    cache_dir: str | None = None
    cache_workers: int = 2

    def __post_init__(self) -> None:
        """A batch of at least one window."""
        if self.batch_size < 1:
            raise DatasetError(f"batch_size must be >= 1, got {self.batch_size}")


GROUPS: Final[dict[str, type[Any]]] = {
    "source": Source,
    "synthetic": Synthetic,
    "split": Split,
    "frames": Frames,
    "windows": Windows,
    "state": State,
    "loader": Loader,
    "lerobot": LeRobotFeatures,
}
"""The DLfDDataModule's arguments, in order: group name and its dataclass."""
_NEVER_FLAT: Final = (
    "lerobot",
    "source.format",
    "split.predict",
)  # settings that came after the flat form: no flat name

_RENAMED: Final = {"split_seed": ("split", "seed")} | {
    f"synthetic_{f.name}": ("synthetic", f.name) for f in dataclasses.fields(Synthetic)
}
FLAT_KEYS: Final[dict[str, tuple[str, str]]] = {
    **{
        f.name: (group, f.name)
        for group, cls in GROUPS.items()
        for f in dataclasses.fields(cls)
        if (group, f.name) not in _RENAMED.values()
        and group not in _NEVER_FLAT
        and f"{group}.{f.name}" not in _NEVER_FLAT
    },
    **_RENAMED,
}
"""Every flat argument of earlier releases (``root``, ``split_seed``, ...): its (group, field) now."""


def group_settings(section: Mapping[str, Any], where: str = "the data settings", strict: bool = True) -> dict[str, Any]:
    """A data section in the grouped form: a flat key of :data:`FLAT_KEYS` refused (strict) or moved into its group.

    Grouped keys, Lightning's own (``_instantiator``) and unknown keys (for the parser to name) are kept (see
    :func:`~dlfd_lightning.core.settings.group_flat`: strict for what a user wrote, not for a checkpoint of an
    earlier release or the package's own flat namespace).

    Raises:
        DatasetError: For a flat key (strict), or one setting given both flat and grouped with different values.
    """
    return group_flat(section, FLAT_KEYS, where, "dlfd_lightning.datamodules.settings", DatasetError, strict)


def build_groups(section: Mapping[str, Any], where: str = "the data settings") -> dict[str, Any]:
    """The settings objects of a data section: the DataModule's arguments (see :func:`group_settings`).

    Raises:
        DatasetError: For an unknown group or setting, or a flat key, naming it.
    """
    grouped = group_settings(section, where)
    unknown = sorted(k for k in grouped if k not in GROUPS and not k.startswith("_"))
    if unknown:
        raise DatasetError(f"{where}: unknown key(s) {unknown}; the groups are {list(GROUPS)}")
    groups: dict[str, Any] = {}
    for name, values in grouped.items():
        if name in GROUPS:
            try:
                groups[name] = values if isinstance(values, GROUPS[name]) else GROUPS[name](**values)
            except TypeError as err:
                known = [f.name for f in dataclasses.fields(GROUPS[name])]
                raise DatasetError(f"{where}: {name}: {err}; its settings are {known}") from err
    return groups


def flatten_settings(section: Mapping[str, Any]) -> dict[str, Any]:
    """A data section as flat keys (``split.seed``: ``split_seed``): one namespace to merge and compare in.

    Flat keys pass through, grouped and dotted ones (``split.seed``) are read as their group's; keys starting
    with ``_`` (Lightning's) are dropped.
    """
    return {k: v for k, v in flatten(section, FLAT_KEYS).items() if not k.startswith("_")}


def configured_source(section: Mapping[str, Any]) -> TrialSource:
    """The reader a data section (grouped or flat) points at: its root, format, LeRobot mapping and sync."""
    flat = flatten_settings(section)
    mapping = flat.get("lerobot") or {}
    features = mapping if isinstance(mapping, LeRobotFeatures) else LeRobotFeatures(**mapping)
    return open_source(
        flat.get("root", Source.root), flat.get("source.format", "auto"), features, flat.get("sync", Source.sync)
    )
