"""The LightningDataModule of windowed multi-view needle-insertion sequences."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset

from dlfd_lightning.core.errors import CheckpointError, DatasetError
from dlfd_lightning.core.settings import as_plain
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.dlfd.reader import Trial, cross_position
from dlfd_lightning.data.features import FeatureCache, FeatureJob
from dlfd_lightning.data.frames import FrameCache, FrameSpec, VideoJob
from dlfd_lightning.data.lerobot.layout import is_lerobot_root
from dlfd_lightning.data.lerobot.reader import LeRobotFeatures
from dlfd_lightning.data.sampling import EpochSampler, ResumableLoader, evaluation_sampler, global_seed
from dlfd_lightning.data.sources import TrialSource, open_source
from dlfd_lightning.data.state import robot_state, state_fields
from dlfd_lightning.data.stats import fit_stats
from dlfd_lightning.data.windows import TrialSequence, WindowDataset, collate_windows
from dlfd_lightning.datamodules.settings import (
    GROUPS,
    Frames,
    Loader,
    Source,
    Split,
    State,
    Synthetic,
    Windows,
    build_groups,
    group_settings,
)
from dlfd_lightning.datamodules.split import resolve_split, split_trials
from dlfd_lightning.datamodules.synthetic_root import note_existing_root, write_on_first_use
from dlfd_lightning.io.checkpoints import read_checkpoint
from dlfd_lightning.io.encoders import load_encoder

__all__ = ["CALIBRATION_DIM", "DLfDDataModule", "default_cache_dir", "split_trials"]

log = logging.getLogger(__name__)

CALIBRATION_DIM = 24


def default_cache_dir() -> Path:
    """Where decoded frames go unless told otherwise: ``$DLFD_CACHE_DIR`` or ``~/.cache/dlfd_lightning``."""
    return Path(os.environ.get("DLFD_CACHE_DIR", Path.home() / ".cache" / "dlfd_lightning"))


class DLfDDataModule(pl.LightningDataModule):
    """Windows of N past steps of V camera views plus robot state, split by trial.

    Each item is a dict (keys in :mod:`dlfd_lightning.core.constants`): ``images`` (N, V, C, H, W) uint8,
    ``state`` (N, D), ``calibration`` (V, 24), ``pad_mask`` (N,), the current and previous pose of Arm 2 and
    the command sent at t-1, the labels (the next H commands, (H, 7), with their ``target_mask`` (H,)), the
    red cross's position at t in each view (``cross`` (V, 2), from g; an optional auxiliary target), and the
    trial number and sample index t. Normalisation statistics are fitted on the training trials
    (:meth:`statistics`) and handed to the model, which keeps them in its checkpoint.

    Two-stage training: with ``encoder_ckpt`` set, :meth:`prepare_data` also runs the frozen encoder of that
    checkpoint once over every cached frame (:class:`~dlfd_lightning.data.features.FeatureCache`) and
    ``images`` holds its features (N, V, F) float32 instead of pixels.

    :attr:`spec` (a :class:`~dlfd_lightning.core.spec.DataSpec`) is all a model learns of the data: views, window,
    image size and channels, the state fields, calibration size, and which encoder's features it serves.

    The settings come in eight groups (:mod:`~dlfd_lightning.datamodules.settings`, each field documented
    there and in ``--help``): ``source`` (root, views, sync, format), ``synthetic`` (data written on first
    use), ``split`` (the trials of train/val/test), ``frames`` (size, colour, blank or an encoder's features),
    ``windows`` (window, stride, horizon), ``state`` (the robot-state fields), ``loader`` (batches and caches)
    and ``lerobot`` (which features of a LeRobotDataset are the views, the state and the action). A config's
    ``data`` section holds one mapping per group; :meth:`from_config` builds the module
    from one (or from a checkpoint's ``datamodule_hyper_parameters``, an earlier release's flat ones too).
    """

    def __init__(
        self,
        source: Source = Source(),
        synthetic: Synthetic = Synthetic(),
        split: Split = Split(),
        frames: Frames = Frames(),
        windows: Windows = Windows(),
        state: State = State(),
        loader: Loader = Loader(),
        lerobot: LeRobotFeatures = LeRobotFeatures(),
    ) -> None:
        super().__init__()
        self.source, self.synthetic, self.split = source, synthetic, split
        self.frames, self.windows, self.state, self.loader = frames, windows, state, loader
        self.lerobot = lerobot
        # plain data, one mapping per group: checkpoints are read with weights_only=True (see load_from_checkpoint)
        self.save_hyperparameters({name: as_plain(getattr(self, name)) for name in GROUPS})
        self.root = Path(source.root)
        self._root_noted = False  # the notes on an existing root are printed once
        self._split_note = ""  # the split last printed
        self.views = list(source.views)
        try:
            self.state_fields = state_fields(
                state.include_arm1,
                state.include_velocity,
                state.command_history,
                state.include_progress,
                state.include_pose,
            )
        except ValueError as err:
            raise DatasetError(f"the state fields: {err}") from err
        cache_dir = Path(loader.cache_dir) if loader.cache_dir else None
        self.cache = FrameCache(
            cache_dir or default_cache_dir() / "frames",
            FrameSpec(image_size=frames.image_size, grayscale=frames.grayscale),
            workers=loader.cache_workers,
        )
        self.features = self._feature_cache(frames.encoder_ckpt, cache_dir)
        self._statistics: dict[str, dict[str, np.ndarray]] = {}
        self._calibration: np.ndarray | None = None
        self.splits: dict[str, list[int]] = {}
        self.datasets: dict[str, WindowDataset] = {}
        self._trials: dict[int, Trial] = {}
        self._reader: TrialSource | None = None
        # a bagging member's resample of the training windows (see resample_training); None: each once
        self._train_indices: np.ndarray | None = None

    @classmethod
    def from_config(cls, section: Mapping[str, Any], where: str = "the data settings") -> DLfDDataModule:
        """The module of a config's ``data`` section, one mapping per group (``_`` keys, Lightning's, ignored).

        A flat key of 0.x is an error naming its grouped key (an earlier release's checkpoint is grouped first:
        :meth:`load_from_checkpoint`, :func:`~dlfd_lightning.datamodules.settings.group_settings`).

        Raises:
            DatasetError: For an unknown group or setting, or a flat key, naming it.
        """
        return cls(**build_groups(section, where))

    @classmethod
    def load_from_checkpoint(  # type: ignore[override]
        cls, checkpoint_path: str | Path, map_location: Any = None, hparams_file: Any = None, **kwargs: Any
    ) -> DLfDDataModule:
        """The module a fit checkpoint's ``datamodule_hyper_parameters`` describe, ``kwargs`` replacing groups.

        Read without unpickling objects (:func:`~dlfd_lightning.io.checkpoints.read_checkpoint`) and built by
        :meth:`from_config`, so the flat hyperparameters of earlier releases load too (``kwargs`` must be grouped);
        ``map_location`` and ``hparams_file`` are not used (the module holds no tensors).
        """
        checkpoint = read_checkpoint(checkpoint_path, "checkpoint_path")
        hparams = dict(checkpoint.get(cls.CHECKPOINT_HYPER_PARAMS_KEY) or {})
        where = f"the datamodule_hyper_parameters of {checkpoint_path}"
        hparams = group_settings(hparams, where, strict=False)  # an earlier release wrote them flat
        module = cls.from_config({**hparams, **group_settings(kwargs, "load_from_checkpoint's arguments")}, where)
        if cls.__qualname__ in checkpoint:
            module.load_state_dict(checkpoint[cls.__qualname__])
        return module

    @property
    def spec(self) -> DataSpec:
        """What a model reads from this data (the CLI links it into the task's ``spec``)."""
        return DataSpec(
            views=tuple(self.views),
            window=self.windows.window,
            image_size=self.frames.image_size,
            in_chans=self.cache.spec.channels,
            state_fields=self.state_fields,
            calibration_dim=CALIBRATION_DIM,
            feature_dim=self.features.feature_dim if self.features is not None else 0,
            encoder_hash=self.features.identity if self.features is not None else "",
            horizon=self.windows.horizon,
        )

    @property
    def reader(self) -> TrialSource:
        """The reader of ``source.root`` in ``source.format``, opened on first use (after synthetic data is written)."""
        if self._reader is None:
            self._reader = open_source(self.root, self.source.format, self.lerobot, self.source.sync)
        return self._reader

    # Lightning hooks -----------------------------------------------------------------------------------
    def prepare_data(self) -> None:
        """Write synthetic data if asked and absent, decode every needed video into the cache, then encode it.

        The encoding (only with ``encoder_ckpt``) runs after all videos are decoded, so the decoding keeps
        its worker processes and the encoder its threads.
        """
        self._ensure_root()
        train, val, test = resolve_split(self.reader, self.split)
        trials = [self._trial(t) for t in [*train, *val, *test]]
        self.cache.build([job for trial in trials for job in self._jobs(trial)])
        if self.features is not None:
            self.features.build([job for trial in trials for job in self._feature_jobs(trial)])

    def setup(self, stage: str | None = None) -> None:
        """Split by trial and build the window datasets (statistics: :meth:`statistics`)."""
        self._ensure_root()
        train, val, test = resolve_split(self.reader, self.split)
        self.splits = {"train": train, "val": val, "test": test}
        calibration = self.reader.calibration(self.views)  # (V, 24)
        self._calibration = calibration
        self._statistics = {}
        train_sequences = [self._sequence(t) for t in train]
        windows, blank = self.windows, self.frames.blank_images
        for name, numbers in self.splits.items():
            sequences = train_sequences if name == "train" else [self._sequence(t) for t in numbers]
            self.datasets[name] = WindowDataset(
                sequences, calibration, windows.window, windows.sample_stride, blank, windows.horizon
            )
        sizes = {k: len(v) for k, v in self.datasets.items()}
        note = f"trials: train {train}, val {val}, test {test}; windows: {sizes}"
        if note != self._split_note:  # once a fit, not at every stage's setup
            log.info(note)
            self._split_note = note

    def statistics(self, reference: str = "last_command") -> dict[str, np.ndarray]:
        """Normalisation statistics of the training trials, for a target that is the residual to ``reference``.

        Fitted on the training trials only, once per reference (see
        :func:`~dlfd_lightning.data.stats.fit_stats`); a task takes them at its setup unless its checkpoint
        brought its own.

        Raises:
            RuntimeError: Before :meth:`setup`.
        """
        if "train" not in self.datasets or self._calibration is None:
            raise RuntimeError("DLfDDataModule.setup() must run before its statistics are asked for")
        if reference not in self._statistics:
            self._statistics[reference] = fit_stats(
                self.datasets["train"].sequences, self._calibration, reference, self.windows.horizon
            )
        return self._statistics[reference]

    def train_window_trials(self) -> np.ndarray:
        """(W,) the trial number of every training window, in the training dataset's order.

        Raises:
            RuntimeError: Before :meth:`setup`.
        """
        if "train" not in self.datasets:
            raise RuntimeError("DLfDDataModule.setup() must run before its training windows are asked for")
        dataset = self.datasets["train"]
        numbers = np.array([seq.number for seq in dataset.sequences], dtype=np.int64)
        return numbers[dataset.index[:, 0]]

    def resample_training(self, indices: np.ndarray | None) -> None:
        """Serve these training windows (indices into :meth:`train_window_trials`, repeats allowed) from now on.

        A bagging member's bootstrap resample (see :mod:`~dlfd_lightning.data.bagging`); None serves every
        window once again. Only the training loader changes: the normalisation statistics stay those of
        all training trials, so every member of an ensemble shares them.

        Raises:
            ValueError: For an index outside the training windows.
        """
        if indices is not None:
            indices = np.asarray(indices, dtype=np.int64)
            count = len(self.train_window_trials())
            if indices.size and (indices.min() < 0 or indices.max() >= count):
                raise ValueError(
                    f"training window indices must lie in [0, {count}), got {indices.min()}..{indices.max()}"
                )
        self._train_indices = indices

    def train_dataloader(self) -> DataLoader:  # type: ignore[type-arg]
        """Shuffled training windows (a bagging member's resample of them, if one is set)."""
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:  # type: ignore[type-arg]
        """Validation windows in trial order."""
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:  # type: ignore[type-arg]
        """Test windows in trial order."""
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader | list[DataLoader]:  # type: ignore[type-arg]
        """The windows of the splits ``split.predict`` names (default the test split), for ``predict``."""
        loaders = [self._loader(name, shuffle=False) for name in self.split.predict]
        return loaders[0] if len(loaders) == 1 else loaders

    # Internals ---------------------------------------------------------------------------------------
    def _loader(self, split: str, shuffle: bool) -> DataLoader:  # type: ignore[type-arg]
        """The loader of ``split``: training in the seeded, resumable order; the others sharded without repeats.

        Every loader has a generator of its own, so creating its iterator (which seeds the worker processes)
        draws nothing from the global random state that augmentation uses (see :mod:`~dlfd_lightning.data.sampling`).
        """
        if split not in self.datasets:
            raise RuntimeError("DLfDDataModule.setup() must run before its dataloaders are asked for")
        dataset: Dataset = self.datasets[split]  # type: ignore[type-arg]
        if split == "train" and self._train_indices is not None:
            dataset = Subset(dataset, self._train_indices.tolist())
        world, rank = self._processes()
        seed = global_seed() or 0
        common: dict[str, Any] = {
            "batch_size": self.loader.batch_size,
            "num_workers": self.loader.num_workers,
            "persistent_workers": self.loader.num_workers > 0,
            "collate_fn": collate_windows,
            "generator": torch.Generator().manual_seed(seed),
        }
        if shuffle:
            sampler = EpochSampler(dataset, num_replicas=world, rank=rank, seed=seed)
            # the epoch the trainer is at: a resumed run's first iterator (and its workers) reads the sampler
            # before Lightning's set_epoch
            sampler.set_epoch(self._epochs_done())
            return ResumableLoader(dataset, sampler, self._batches_processed, **common)
        return DataLoader(dataset, sampler=evaluation_sampler(dataset, world, rank), **common)

    def _processes(self) -> tuple[int, int]:
        """(world size, global rank) of the trainer this module serves; (1, 0) outside one."""
        trainer = self.trainer
        if trainer is None:
            return 1, 0
        return int(trainer.world_size), int(trainer.global_rank)

    def _epochs_done(self) -> int:
        """Training epochs the trainer has finished (0 outside a fit): the epoch its next iterator serves."""
        trainer = self.trainer
        if trainer is None:
            return 0
        return int(cast(Any, trainer.fit_loop.epoch_progress.current).processed)

    def _batches_processed(self) -> int:
        """Training batches of the current epoch the trainer's loop has processed (0 outside a fit)."""
        trainer = self.trainer
        if trainer is None:
            return 0
        # the tracker is a _ProcessedTracker at run time; its annotation names the base class
        return int(cast(Any, trainer.fit_loop.epoch_loop.batch_progress.current).processed)

    def _ensure_root(self) -> None:
        """Write the quickstart's synthetic data on first use, else note a root of other trials (once)."""
        if self.synthetic.trials <= 0:
            return
        if not self.root.exists():
            write_on_first_use(self.root, self.synthetic, self.loader.cache_workers or 1)
        elif not is_lerobot_root(self.root) and not self._root_noted:  # once per data module, not every stage
            note_existing_root(self.root, self.synthetic.trials)
            self._root_noted = True

    def _trial(self, number: int) -> Trial:
        if number not in self._trials:
            self._trials[number] = self.reader.read(number, self.views)
        return self._trials[number]

    def _jobs(self, trial: Trial) -> list[VideoJob]:
        return self.reader.jobs(trial, self.views)

    def _feature_jobs(self, trial: Trial) -> list[FeatureJob]:
        return [FeatureJob(job, view) for view, job in zip(self.views, self._jobs(trial), strict=True)]

    def _sequence(self, number: int) -> TrialSequence:
        trial = self._trial(number)
        if self.features is not None:
            frames = [self.features.open(job) for job in self._feature_jobs(trial)]  # V x (T, F) float32
        else:
            frames = [self.cache.open(job) for job in self._jobs(trial)]  # V x (T, C, H, W) uint8
        return TrialSequence(
            number=number,
            state=robot_state(trial, self.state_fields),
            current_pose=trial.arm2_pose,
            next_pose=trial.arm2_next,
            frames=frames,
            cross=cross_position(trial, self.views),
        )

    def _feature_cache(self, encoder_ckpt: str | None, cache_dir: Path | None) -> FeatureCache | None:
        """The cache of ``encoder_ckpt``'s features of the frames; None when the model reads the frames."""
        if encoder_ckpt is None:
            return None
        # loaded here, not in prepare_data: the spec the model is built from needs it, and a mismatch
        # should stop the run before any video is decoded
        encoder, trained_on = load_encoder(encoder_ckpt)
        self._check_encoder(encoder_ckpt, trained_on)
        for view in self.views:
            encoder.backbone_index(view)  # refuses a view a per-view encoder has no backbone for
        return FeatureCache(
            (cache_dir or default_cache_dir()) / "features",
            self.cache,
            encoder,
            encoder.identity,
            encoder.feature_dim,
            source=f"encoder_ckpt {encoder_ckpt}",
        )

    def _check_encoder(self, path: str, trained_on: DataSpec) -> None:
        """Refuse an encoder trained on frames of another size or colour than this data module decodes."""
        grey, size = trained_on.in_chans == 1, list(trained_on.image_size)
        mine, my_grey = list(self.frames.image_size), self.frames.grayscale
        if size != mine or grey != my_grey:
            raise CheckpointError(
                f"encoder_ckpt {path} was trained on frames of image_size {size}, grayscale {grey}, but the "
                f"data is set to image_size {mine}, grayscale {my_grey}; set --data.frames.image_size '{size}' "
                f"--data.frames.grayscale {str(grey).lower()} to match the encoder"
            )
