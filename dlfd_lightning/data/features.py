"""The feature cache: the latent vector of a frozen encoder for every cached frame, computed once.

The second stage of two-stage training (train a feed-forward CNN, freeze it, then train recurrent heads on
its features) reads each frame's encoding many times; running the CNN again at every epoch would cost
nearly as much as the first stage. So every frame-cache entry ``(K, C, H, W)`` uint8 of a (trial, view) is
run once through the encoder and stored as a ``(K, F)`` float32 entry of an
:class:`~dlfd_lightning.data.store.ArrayStore`, opened as a read-only memory map like the frames, which
:class:`~dlfd_lightning.data.windows.WindowDataset` serves as ``(N, V, F)`` windows unchanged.

The cache knows nothing of models: its caller hands it an ``encode`` function and the encoder's identity
(a hash of its weights and architecture). An entry's key holds the frame entry's key parts, that identity,
the view and :data:`FEATURE_FORMAT_VERSION`, so retrained weights make new entries instead of silently
reusing stale ones.

Example::

    frames = FrameCache("cache/frames", FrameSpec(image_size=(61, 78)))
    encoder = load_encoder("outputs/fcnn/last.ckpt")  # dlfd_lightning.io.checkpoints
    features = FeatureCache("cache/features", frames, encoder, encoder.identity, encoder.feature_dim)
    job = FeatureJob(VideoJob(Path("Data/1/p1_left.mp4"), (0, 1, 1, 2)), "p1_left")
    latent = features.open(job)  # decodes and encodes what is missing; (4, F) float32, read-only memory map
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.frames import FrameCache, VideoJob
from dlfd_lightning.data.store import ArrayStore

__all__ = ["FEATURE_FORMAT_VERSION", "Encode", "FeatureCache", "FeatureJob"]

FEATURE_FORMAT_VERSION: Final = 2
"""Bump when the encoding (pixel scaling, eval mode) or the stored layout changes."""

Encode = Callable[[np.ndarray, str], np.ndarray]
"""``encode(frames, view)``: ``(K, C, H, W)`` uint8 frames of one camera view -> ``(K, F)`` float32 features."""


@dataclass(frozen=True)
class FeatureJob:
    """One feature-cache entry: the frames of a video job, encoded for one camera view.

    Args:
        video: The frame-cache job whose frames are encoded.
        view: The camera view the video shows (an encoder with one backbone per view picks by it).
    """

    video: VideoJob
    view: str


class FeatureCache(ArrayStore[FeatureJob]):
    """Per-frame encoder features per (video, frame indices, view), as read-only float32 memory maps.

    Entries live in ``root`` as ``<trial>_<view>-<key>.npy`` (plus a ``.json`` sidecar); missing frame-cache
    entries are decoded first through ``frames``. Entries are encoded one after the other in the calling
    thread: the encoder has the cores (or the GPU) to itself.

    Args:
        root: The feature cache folder; created on the first build.
        frames: The frame cache the encoded frames come from.
        encode: The frozen encoder as a function (see :data:`Encode`).
        identity: What identifies ``encode``'s results (the encoder's hash): part of every key.
        feature_dim: Features F per frame of one view.
        progress: Show a tqdm progress bar (in entries) while building.
        source: What the encoder came from, for messages (the checkpoint path).

    Raises:
        DatasetError: If ``identity`` is empty or ``feature_dim`` below 1.
    """

    dtype = np.dtype(np.float32)
    what = "feature cache"

    def __init__(
        self,
        root: str | Path,
        frames: FrameCache,
        encode: Encode,
        identity: str,
        feature_dim: int,
        progress: bool = True,
        source: str = "the encoder",
    ) -> None:
        if not identity or feature_dim < 1:
            raise DatasetError(
                f"FeatureCache needs the encoder's identity and a feature_dim >= 1, got {identity!r}, {feature_dim}"
            )
        super().__init__(root, workers=0, progress=progress)
        self.frames = frames
        self.encode = encode
        self.identity = identity
        self.feature_dim = feature_dim
        self.source = source

    def __repr__(self) -> str:
        return f"FeatureCache(root={str(self.root)!r}, encoder={self.identity[:16]}, dim={self.feature_dim})"

    def key_parts(self, job: FeatureJob) -> dict[str, object]:
        """Everything that decides the content of ``job``'s entry, as hashed into its key.

        Raises:
            DatasetError: If the video file does not exist.
        """
        return {
            "kind": "features",
            "format_version": FEATURE_FORMAT_VERSION,
            "frames": self.frames.key_parts(job.video),
            "encoder": self.identity,
            "view": job.view,
        }

    def label(self, job: FeatureJob) -> str:
        """The frame entry's label: ``<trial>_<view>``."""
        return self.frames.label(job.video)

    def shape(self, job: FeatureJob) -> tuple[int, ...]:
        """``(K, F)``: one feature vector per frame."""
        return (len(job.video.frame_indices), self.feature_dim)

    def fill(self, job: FeatureJob, out: np.ndarray) -> None:
        """Encode the job's cached frames into ``out``.

        Raises:
            DatasetError: If the encoder returns another shape than ``(K, feature_dim)``.
        """
        features = self.encode(self.frames.open(job.video), job.view)  # (K, F)
        if features.shape != out.shape:
            raise DatasetError(
                f"{self.source} encoded {job.video.path} ({job.view}) to shape {features.shape}, expected {out.shape}"
            )
        out[:] = features

    def sidecar(self, job: FeatureJob) -> dict[str, object]:
        """Where the encoder came from."""
        return {"source": self.source}

    def build(self, jobs: Sequence[FeatureJob]) -> None:
        """Decode the frames that are missing, then encode the feature entries that are missing.

        All videos are decoded before the first frame is encoded, so the decoding keeps its threads and the
        encoder the cores.
        """
        missing = [job for job in jobs if not self.path_for(job).exists()]
        if missing:
            self.frames.build([job.video for job in missing])
            super().build(missing)
