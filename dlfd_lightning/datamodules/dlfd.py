"""The LightningDataModule of windowed multi-view needle-insertion sequences."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset

from dlfd_lightning.core.constants import ALL_VIEWS
from dlfd_lightning.core.errors import CheckpointError, DatasetError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.features import FeatureCache, FeatureJob
from dlfd_lightning.data.frames import FrameCache, FrameSpec, VideoJob
from dlfd_lightning.data.reader import (
    Trial,
    available_trials,
    check_trials,
    cross_position,
    read_calibration,
    read_trial,
)
from dlfd_lightning.data.sampling import EpochSampler, ResumableLoader, evaluation_sampler, global_seed
from dlfd_lightning.data.stats import fit_stats
from dlfd_lightning.data.windows import TrialSequence, WindowDataset, collate_windows, robot_state, state_fields
from dlfd_lightning.io.encoders import load_encoder

log = logging.getLogger(__name__)

CALIBRATION_DIM = 24


def default_cache_dir() -> Path:
    """Where decoded frames go unless told otherwise: ``$DLFD_CACHE_DIR`` or ``~/.cache/dlfd_lightning``."""
    return Path(os.environ.get("DLFD_CACHE_DIR", Path.home() / ".cache" / "dlfd_lightning"))


def _camera_offset(values: Sequence[float]) -> tuple[float, float, float]:
    """``synthetic_camera_offset`` as three floats (the generator checks their range)."""
    if len(values) != 3:
        raise DatasetError(f"synthetic_camera_offset must be (azimuth deg, elevation deg, distance mm), got {values}")
    return float(values[0]), float(values[1]), float(values[2])


def split_trials(
    trials: Sequence[int], test_fraction: float, val_fraction: float, seed: int
) -> tuple[list[int], list[int], list[int]]:
    """Split trial numbers (never frames: frames of one trial are near-duplicates) into train/val/test.

    ``test_fraction`` of all trials go to test, then ``val_fraction`` of the rest to validation (the
    paper's 80/20 with 30% of training for validation by default), drawn by a seeded permutation.
    """
    for name, value in (("test_fraction", test_fraction), ("val_fraction", val_fraction)):
        if not 0 <= value < 1:
            raise DatasetError(f"{name} must lie in [0, 1), got {value}")
    order = [int(t) for t in np.random.default_rng(seed).permutation(sorted(trials))]
    n_test = round(test_fraction * len(order))
    n_val = round(val_fraction * (len(order) - n_test))
    test, val, train = order[:n_test], order[n_test : n_test + n_val], order[n_test + n_val :]
    return sorted(train), sorted(val), sorted(test)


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

    Args:
        root: dataset root in the d-lfd layout (the folder that holds ``Data/``).
        views: camera views, in the order the model sees them.
        window: steps N per window (the label is that of the last step).
        image_size: (height, width) frames are resized to.
        grayscale: decode frames to one grey channel.
        train_trials: explicit training trials; with ``val_trials`` and ``test_trials`` it replaces the
            seeded split.
        val_trials: explicit validation trials.
        test_trials: explicit test trials.
        trials: the pool the seeded split draws from (default: every trial under ``root``).
        test_fraction: share of the pool held out for test.
        val_fraction: share of the remaining trials used for validation.
        split_seed: seed of the split.
        sample_stride: label every k-th sample (thins the items; windows stay contiguous).
        include_arm1: add Arm 1's pose and joints to the state.
        include_velocity: add Arm 2's pose change since the previous sample to the state.
        command_history: add the last K commands of Arm 2 (f[t-1] .. f[t-K], as offsets from its pose at t)
            to the state: what the controller sent, known at t.
        include_progress: add both arms' displacement since the trial's first sample and the samples elapsed.
        include_pose: keep Arm 2's absolute pose and joints in the state (False: a state relative to the trial,
            which generalises better across trials; it then needs another state field).
        horizon: future commands H of the target, f[t] .. f[t+H-1] (1: the paper's next command); labels past
            a trial's end are masked.
        blank_images: serve zero images (the ablation that measures what the images add).
        sync: where video sync offsets come from: ``auto``, ``dlfd``, ``derive`` or a CSV path.
        batch_size: windows per batch.
        num_workers: DataLoader worker processes.
        cache_dir: folder of the frame cache (default ``$DLFD_CACHE_DIR`` or ``~/.cache/dlfd_lightning``).
        cache_workers: videos decoded at once when the cache is built (threads), and processes that write
            synthetic data.
        synthetic_trials: when ``root`` does not exist, write this many synthetic trials there first
            (0: never; the quickstart makes its data on first use this way).
        synthetic_seed: seed of that synthetic data.
        synthetic_samples: inclusive range of samples per synthetic trial.
        synthetic_camera_offset: (azimuth deg, elevation deg, distance mm) added to every camera pair of that
            synthetic data: camera poses the default rig never shows (see
            :func:`~dlfd_lightning.data.synthetic.write_synthetic_dataset`).
        encoder_ckpt: checkpoint of a trained task with an image encoder (e.g. the ``last.ckpt`` of an
            F-CNN fit): serve its per-frame features instead of frames. ``image_size`` and ``grayscale``
            must be those it was trained with. Features are cached in ``<cache_dir>/features`` (default
            ``$DLFD_CACHE_DIR/features``).
    """

    def __init__(
        self,
        root: str = "data/synthetic",
        views: Sequence[str] = ("p1_left", "p2_left"),
        window: int = 1,
        image_size: Sequence[int] = (61, 78),
        grayscale: bool = False,
        train_trials: Sequence[int] | None = None,
        val_trials: Sequence[int] | None = None,
        test_trials: Sequence[int] | None = None,
        trials: Sequence[int] | None = None,
        test_fraction: float = 0.2,
        val_fraction: float = 0.3,
        split_seed: int = 0,
        sample_stride: int = 1,
        include_arm1: bool = False,
        include_velocity: bool = False,
        command_history: int = 0,
        include_progress: bool = False,
        include_pose: bool = True,
        horizon: int = 1,
        blank_images: bool = False,
        sync: str = "auto",
        batch_size: int = 32,
        num_workers: int = 0,
        cache_dir: str | None = None,
        cache_workers: int = 2,
        synthetic_trials: int = 0,
        synthetic_seed: int = 0,
        synthetic_samples: tuple[int, int] = (129, 220),
        synthetic_camera_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
        encoder_ckpt: str | None = None,
    ) -> None:
        super().__init__()
        unknown = [v for v in views if v not in ALL_VIEWS]
        if not views or unknown or len(set(views)) != len(views):
            raise DatasetError(f"views must be distinct names from {list(ALL_VIEWS)}, got {list(views)}")
        if min(window, sample_stride, batch_size, horizon) < 1:
            raise DatasetError(
                f"window, sample_stride, batch_size and horizon must be >= 1 (got {window}, {sample_stride}, "
                f"{batch_size}, {horizon})"
            )
        if len(image_size) != 2 or min(image_size) < 8:
            raise DatasetError(f"image_size must be (height, width) of at least 8 px, got {image_size}")
        explicit = [train_trials, val_trials, test_trials]
        if any(s is not None for s in explicit) and not all(s is not None for s in explicit):
            raise DatasetError("give all three of train_trials, val_trials and test_trials, or none of them")
        # normalised before they are saved, so the model's linked copies compare equal in the logged hparams
        views = list(views)
        image_size = [int(image_size[0]), int(image_size[1])]
        self.save_hyperparameters()
        self.root = Path(root)
        self.views = views
        self.window = window
        self.image_size = image_size
        try:
            self.state_fields = state_fields(
                include_arm1, include_velocity, command_history, include_progress, include_pose
            )
        except ValueError as err:
            raise DatasetError(f"the state fields: {err}") from err
        self.horizon = horizon
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.cache = FrameCache(
            Path(cache_dir) if cache_dir else default_cache_dir() / "frames",
            FrameSpec(image_size=(image_size[0], image_size[1]), grayscale=grayscale),
            workers=cache_workers,
        )
        self.features: FeatureCache | None = None
        if encoder_ckpt is not None:
            # loaded here, not in prepare_data: the spec the model is built from needs it, and a mismatch
            # should stop the run before any video is decoded
            encoder, trained_on = load_encoder(encoder_ckpt)
            self._check_encoder(encoder_ckpt, trained_on)
            for view in views:
                encoder.backbone_index(view)  # refuses a view a per-view encoder has no backbone for
            self.features = FeatureCache(
                (Path(cache_dir) if cache_dir else default_cache_dir()) / "features",
                self.cache,
                encoder,
                encoder.identity,
                encoder.feature_dim,
                source=f"encoder_ckpt {encoder_ckpt}",
            )
        self._statistics: dict[str, dict[str, np.ndarray]] = {}
        self._calibration: np.ndarray | None = None
        self.splits: dict[str, list[int]] = {}
        self.datasets: dict[str, WindowDataset] = {}
        self._trials: dict[int, Trial] = {}
        # a bagging member's resample of the training windows (see resample_training); None: each once
        self._train_indices: np.ndarray | None = None

    @property
    def spec(self) -> DataSpec:
        """What a model reads from this data (the CLI links it into the task's ``spec``)."""
        return DataSpec(
            views=tuple(self.views),
            window=self.window,
            image_size=(self.image_size[0], self.image_size[1]),
            in_chans=self.cache.spec.channels,
            state_fields=self.state_fields,
            calibration_dim=CALIBRATION_DIM,
            feature_dim=self.features.feature_dim if self.features is not None else 0,
            encoder_hash=self.features.identity if self.features is not None else "",
            horizon=self.horizon,
        )

    # Lightning hooks -----------------------------------------------------------------------------------
    def prepare_data(self) -> None:
        """Write synthetic data if asked and absent, decode every needed video into the cache, then encode it.

        The encoding (only with ``encoder_ckpt``) runs after all videos are decoded, so the decoding keeps
        its worker processes and the encoder its threads.
        """
        self._ensure_root()
        train, val, test = self._split()
        trials = [self._trial(t) for t in [*train, *val, *test]]
        self.cache.build([job for trial in trials for job in self._jobs(trial)])
        if self.features is not None:
            self.features.build([job for trial in trials for job in self._feature_jobs(trial)])

    def setup(self, stage: str | None = None) -> None:
        """Split by trial and build the window datasets (statistics: :meth:`statistics`)."""
        self._ensure_root()
        train, val, test = self._split()
        self.splits = {"train": train, "val": val, "test": test}
        calibration = read_calibration(self.root, self.views)  # (V, 24)
        self._calibration = calibration
        self._statistics = {}
        train_sequences = [self._sequence(t) for t in train]
        stride = int(self.hparams["sample_stride"])
        blank = bool(self.hparams["blank_images"])
        for name, numbers in self.splits.items():
            sequences = train_sequences if name == "train" else [self._sequence(t) for t in numbers]
            self.datasets[name] = WindowDataset(sequences, calibration, self.window, stride, blank, self.horizon)
        log.info(
            "trials: train %s, val %s, test %s; windows: %s",
            train,
            val,
            test,
            {k: len(v) for k, v in self.datasets.items()},
        )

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
                self.datasets["train"].sequences, self._calibration, reference, self.horizon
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

    def predict_dataloader(self) -> DataLoader:  # type: ignore[type-arg]
        """The test windows, for ``predict``."""
        return self._loader("test", shuffle=False)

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
            "batch_size": self.batch_size,
            "num_workers": self.num_workers,
            "persistent_workers": self.num_workers > 0,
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
        n = int(self.hparams["synthetic_trials"])
        if n > 0 and self.root.exists():
            found = len(available_trials(self.root)) if (self.root / "Data").is_dir() else 0
            if found != n:
                log.warning(
                    "%s already holds %d trials; synthetic_trials=%d applies only when the root does not exist "
                    "(delete it to write the configured dataset)",
                    self.root,
                    found,
                    n,
                )
        if n > 0 and not self.root.exists():
            from dlfd_lightning.data.synthetic import write_synthetic_dataset

            log.info("writing %d synthetic trials to %s (first use)", n, self.root)
            write_synthetic_dataset(
                self.root,
                trials=n,
                seed=int(self.hparams["synthetic_seed"]),
                samples=(int(self.hparams["synthetic_samples"][0]), int(self.hparams["synthetic_samples"][1])),
                workers=int(self.hparams["cache_workers"]) or 1,
                camera_offset=_camera_offset(self.hparams["synthetic_camera_offset"]),
            )

    def _split(self) -> tuple[list[int], list[int], list[int]]:
        hp = self.hparams
        if hp["train_trials"] is not None:
            train, val, test = (sorted(int(t) for t in hp[k]) for k in ("train_trials", "val_trials", "test_trials"))
            overlap = (set(train) & set(val)) | (set(train) & set(test)) | (set(val) & set(test))
            if overlap:
                raise DatasetError(f"trials {sorted(overlap)} appear in more than one of train/val/test")
            check_trials(self.root, [*train, *val, *test])
        else:
            pool = list(hp["trials"]) if hp["trials"] is not None else available_trials(self.root)
            check_trials(self.root, pool)
            train, val, test = split_trials(pool, hp["test_fraction"], hp["val_fraction"], hp["split_seed"])
        for name, numbers in (("train", train), ("val", val), ("test", test)):
            if not numbers:
                raise DatasetError(f"the {name} split is empty; give more trials or change test_fraction/val_fraction")
        return train, val, test

    def _trial(self, number: int) -> Trial:
        if number not in self._trials:
            self._trials[number] = read_trial(self.root, number, self.views, sync=self.hparams["sync"])
        return self._trials[number]

    def _jobs(self, trial: Trial) -> list[VideoJob]:
        return [VideoJob(trial.videos[v], tuple(int(i) for i in trial.frame_index)) for v in self.views]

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

    def _check_encoder(self, path: str, trained_on: DataSpec) -> None:
        """Refuse an encoder trained on frames of another size or colour than this data module decodes."""
        grey = trained_on.in_chans == 1
        if list(trained_on.image_size) != self.image_size or grey != bool(self.hparams["grayscale"]):
            size = list(trained_on.image_size)
            raise CheckpointError(
                f"encoder_ckpt {path} was trained on frames of image_size {size}, grayscale {grey}, but the "
                f"data is set to image_size {self.image_size}, grayscale {bool(self.hparams['grayscale'])}; "
                f"set --data.image_size '{size}' --data.grayscale {str(grey).lower()} to match the encoder"
            )
