"""The feature cache: the latent vector of a frozen encoder for every cached frame, written once.

The second stage of two-stage training (train a feed-forward CNN, freeze it, then train recurrent heads on
its features) reads each frame's encoding many times; running the CNN again at every epoch would cost
nearly as much as the first stage. So every frame-cache entry ``(K, C, H, W)`` uint8 of a (trial, view) is
run once through the encoder's backbone and stored as a ``(K, F)`` float32 ``.npy`` file beside it, opened
as a read-only memory map like the frames, which :class:`~dlfd_lightning.data.windows.WindowDataset`
serves as ``(N, V, F)`` windows unchanged.

An entry is named by a hash of the frame-cache entry's key parts (source video, frame indices, image size,
colour), the encoder's identity (:func:`encoder_hash`: its weights and architecture) and
:data:`FEATURE_FORMAT_VERSION`, so retrained weights make new entries instead of silently reusing stale
ones. Entries are written with the frame cache's atomic helpers: a build killed half-way leaves no entry.

Example::

    frames = FrameCache("cache", FrameSpec(image_size=(61, 78)))
    features = FeatureCache.from_checkpoint("cache/features", frames, "outputs/fcnn/last.ckpt")
    job = FeatureJob(VideoJob(Path("Data/1/p1_left.mp4"), (0, 1, 1, 2)), "p1_left")
    features.build([job])  # decodes and encodes what is missing
    latent = features.open(job)  # (4, F) float32, read-only memory map
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from dlfd_lightning.data.errors import DatasetError
from dlfd_lightning.data.frames import (
    FrameCache,
    VideoJob,
    atomic_save_npy,
    atomic_write_text,
    cache_key,
    clean_stale_temps,
    open_npy,
)
from dlfd_lightning.models.policy import ViewEncoder, pixels_to_input

__all__ = [
    "ENCODER_HPARAMS",
    "FEATURE_FORMAT_VERSION",
    "FeatureCache",
    "FeatureJob",
    "checkpoint_features",
    "encoder_hash",
    "load_encoder",
]

FEATURE_FORMAT_VERSION: Final = 1
"""Bump when the encoding (pixel scaling, eval mode) or the stored layout changes."""

ENCODER_HPARAMS: Final = ("backbone", "backbone_kwargs", "shared_encoder", "in_chans")
"""The hyperparameters that, with the weights, decide what an encoder computes (part of its identity)."""

_ENCODER_PREFIX: Final = "encoder."  # where a task keeps its ViewEncoder in its state dict


def encoder_hash(source: nn.Module | Mapping[str, Tensor], hparams: Mapping[str, Any] | None = None) -> str:
    """The identity of an encoder: sha256 of its state-dict tensors and its backbone hyperparameters.

    Equal weights and architecture give the equal hash whether the encoder sits in a live task or was read
    back from its checkpoint, so a head trained on features can check that it meets the same encoder's.

    Args:
        source: A task that owns an ``encoder`` (e.g. a CNNRegressionTask; its ``hparams`` are then used
            when ``hparams`` is None), a :class:`~dlfd_lightning.models.policy.ViewEncoder`, or the encoder's
            state dict with keys relative to the encoder (as ``ViewEncoder.state_dict()`` gives them).
        hparams: Hyperparameters of the task; only :data:`ENCODER_HPARAMS` are used, missing ones are left
            out.

    Returns:
        64 hex digits.
    """
    if isinstance(source, nn.Module):
        if hasattr(source, "encoder"):
            owned = source.encoder
            if not isinstance(owned, nn.Module):
                raise ValueError(f"{type(source).__name__} has no image encoder (encoder is {owned!r})")
            if hparams is None:
                hparams = getattr(source, "hparams", None)
            source = owned
        state: Mapping[str, Tensor] = source.state_dict()
    else:
        state = source
    spec = {k: hparams[k] for k in ENCODER_HPARAMS if k in hparams} if hparams is not None else {}
    digest = hashlib.sha256(cache_key({"hparams": spec}).encode("ascii"))
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
        # through a byte view: numpy has no bfloat16, and the bytes are what decide the outputs
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def load_encoder(path: str | Path) -> tuple[ViewEncoder, dict[str, Any]]:
    """Rebuild the frozen encoder of a trained task from its checkpoint, without unpickling objects.

    The encoder is built from the checkpoint's hyperparameters (``backbone``, ``backbone_kwargs``,
    ``shared_encoder``, ``num_views``, ``in_chans``) and filled strictly from the ``encoder.*`` weights, so
    any task that owns a ViewEncoder (CNNRegressionTask, RecurrentTask with a backbone) can serve.

    Args:
        path: A Lightning checkpoint of a task with an ``encoder`` (e.g. ``last.ckpt`` of an F-CNN fit).

    Returns:
        The encoder in eval mode with gradients off, and the checkpoint's hyperparameters.

    Raises:
        DatasetError: If the file is missing, not a checkpoint readable with ``weights_only=True``, or holds
            no image encoder whose weights fit its hyperparameters.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"encoder_ckpt {path} is not a file; give the .ckpt of a trained CNN (e.g. last.ckpt)")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # UnpicklingError, RuntimeError, EOFError, ... depending on the damage
        raise DatasetError(
            f"encoder_ckpt {path} cannot be read as a checkpoint with weights_only=True ({err})"
        ) from err
    hparams = checkpoint.get("hyper_parameters") if isinstance(checkpoint, Mapping) else None
    state = checkpoint.get("state_dict") if isinstance(checkpoint, Mapping) else None
    if not isinstance(hparams, Mapping) or not isinstance(state, Mapping):
        raise DatasetError(f"encoder_ckpt {path} is not a Lightning checkpoint (no hyper_parameters/state_dict)")
    if hparams.get("backbone") is None:
        raise DatasetError(
            f"encoder_ckpt {path} holds no image encoder (its task has backbone=None: a head trained on "
            "features); give the checkpoint of the CNN that wrote those features"
        )
    weights = {k[len(_ENCODER_PREFIX) :]: v for k, v in state.items() if k.startswith(_ENCODER_PREFIX)}
    try:
        encoder = ViewEncoder(
            int(hparams["num_views"]),
            int(hparams["in_chans"]),
            str(hparams["backbone"]),
            hparams.get("backbone_kwargs"),
            weights=None,  # the checkpoint has the trained weights; the original file may be long gone
            shared=bool(hparams.get("shared_encoder", True)),
        )
        encoder.load_state_dict(weights, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise DatasetError(f"encoder_ckpt {path}: cannot rebuild its encoder from the checkpoint ({err})") from err
    return encoder.eval().requires_grad_(False), dict(hparams)


def checkpoint_features(path: str | Path | None) -> tuple[int, str]:
    """``(feature_dim, encoder_hash)`` of the encoder in a checkpoint; ``(0, "")`` for None (frames).

    What a model reading cached features must be built for; the CLI links it from ``data.encoder_ckpt``.
    Cached per file version, so the links and the data module do not all read the checkpoint again.

    Raises:
        DatasetError: As :func:`load_encoder`.
    """
    if path is None:
        return 0, ""
    resolved = Path(path).resolve()
    stat = resolved.stat() if resolved.is_file() else None
    return _checkpoint_features(str(resolved), stat.st_mtime_ns if stat else 0, stat.st_size if stat else 0)


@functools.lru_cache(maxsize=8)
def _checkpoint_features(path: str, mtime_ns: int, size: int) -> tuple[int, str]:
    encoder, hparams = load_encoder(path)  # mtime and size are only the cache key: a rewritten file reloads
    return encoder.features_per_view, encoder_hash(encoder, hparams)


@dataclass(frozen=True)
class FeatureJob:
    """One feature-cache entry: the frames of a video job, encoded for one camera view.

    Args:
        video: The frame-cache job whose frames are encoded.
        view: The camera view the video shows; it picks the backbone of an encoder with one per view.
    """

    video: VideoJob
    view: str


class FeatureCache:
    """Per-frame encoder features per (video, frame indices, view), as read-only float32 memory maps.

    Entries live in ``root`` as ``<trial>_<view>-<key>.npy`` (plus a ``.json`` sidecar with the key's
    inputs); missing frame-cache entries are built first through ``frames``.

    Args:
        root: The feature cache folder; created on the first build.
        frames: The frame cache the encoded frames come from (its image size must be the encoder's).
        encoder: The frozen encoder; it is put in eval mode (BatchNorm uses its running statistics).
        hparams: Hyperparameters of the encoder's task: :data:`ENCODER_HPARAMS` enter its identity,
            ``views`` names the view of each backbone of an encoder with one per view, and ``image_size``
            is what the frames must match.
        batch_size: Frames per forward pass.
        device: Where the encoder runs; None takes CUDA when available, else the CPU.
        progress: Show a tqdm progress bar (in frames) while building.
        source: What the encoder came from, for error messages (the checkpoint path).

    Raises:
        DatasetError: If ``batch_size`` is below 1.
    """

    def __init__(
        self,
        root: str | Path,
        frames: FrameCache,
        encoder: ViewEncoder,
        hparams: Mapping[str, Any],
        batch_size: int = 256,
        device: str | None = None,
        progress: bool = True,
        source: str = "the encoder",
    ) -> None:
        if batch_size < 1:
            raise DatasetError(f"FeatureCache batch_size must be >= 1, got {batch_size}")
        self.root = Path(root)
        self.frames = frames
        self.hparams = dict(hparams)
        self.identity = encoder_hash(encoder, self.hparams)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.encoder = encoder.eval().requires_grad_(False)  # on the CPU until a build needs it
        self.batch_size = batch_size
        self.progress = progress
        self.source = source
        self._opened: dict[FeatureJob, np.memmap[Any, Any]] = {}

    @classmethod
    def from_checkpoint(cls, root: str | Path, frames: FrameCache, path: str | Path, **kwargs: Any) -> FeatureCache:
        """A cache of the features of the encoder in a task checkpoint (see :func:`load_encoder`).

        Args:
            root: The feature cache folder.
            frames: The frame cache the encoded frames come from.
            path: The checkpoint.
            **kwargs: Further :class:`FeatureCache` arguments (``batch_size``, ``device``, ``progress``).
        """
        encoder, hparams = load_encoder(path)
        return cls(root, frames, encoder, hparams, source=f"encoder_ckpt {path}", **kwargs)

    def __repr__(self) -> str:
        return f"FeatureCache(root={str(self.root)!r}, encoder={self.identity[:16]}, dim={self.feature_dim})"

    @property
    def feature_dim(self) -> int:
        """Features F per frame of one view."""
        return self.encoder.features_per_view

    def backbone_index(self, view: str) -> int:
        """The encoder backbone that encodes ``view``: 0 when shared, else the view's place in training.

        Raises:
            DatasetError: If the encoder has one backbone per view and none was trained for ``view``.
        """
        if len(self.encoder.backbones) == 1:
            return 0
        views = list(self.hparams.get("views", ()))
        if view not in views:
            raise DatasetError(
                f"{self.source} has one backbone per view, trained for {views}; view {view!r} has none "
                "(use those views, or an encoder trained with shared_encoder=true)"
            )
        return views.index(view)

    def key_parts(self, job: FeatureJob) -> dict[str, object]:
        """Everything that decides the content of ``job``'s entry, as hashed into its key.

        Raises:
            DatasetError: If the video file does not exist, or the view has no backbone.
        """
        return {
            "kind": "features",
            "format_version": FEATURE_FORMAT_VERSION,
            "frames": self.frames.key_parts(job.video),
            "encoder": self.identity,
            "backbone_index": self.backbone_index(job.view),
        }

    def path_for(self, job: FeatureJob) -> Path:
        """The entry file of ``job``, whether it exists yet or not."""
        label = self.frames.path_for(job.video).stem.rsplit("-", 1)[0]  # the frame entry's <trial>_<view>
        return self.root / f"{label}-{cache_key(self.key_parts(job))}.npy"

    def build(self, jobs: Sequence[FeatureJob]) -> None:
        """Encode and write the entries of ``jobs`` that are missing; present ones are not touched.

        Args:
            jobs: The entries wanted. Duplicates are built once.

        Raises:
            DatasetError: If a frame-cache entry cannot be built. Entries finished before stay valid.
        """
        missing = {self.path_for(job): job for job in jobs}
        missing = {target: job for target, job in missing.items() if not target.exists()}
        if not missing:
            return
        self.frames.build([job.video for job in missing.values()])
        self.root.mkdir(parents=True, exist_ok=True)
        clean_stale_temps(self.root)
        total = sum(len(job.video.frame_indices) for job in missing.values())
        # on the device only while building: a process that merely reads features never touches the GPU
        self.encoder.to(self.device)
        bar = tqdm(total=total, desc="feature cache", unit="frame", disable=not self.progress)
        try:
            for target, job in missing.items():
                features = self._encode(self.frames.open(job.video), self.backbone_index(job.view), bar)  # (K, F)
                atomic_save_npy(target, features)
                # the .npy is the commit point; the sidecar is for humans and comes second
                sidecar = {"parts": self.key_parts(job), "shape": list(features.shape), "source": self.source}
                atomic_write_text(target.with_suffix(".json"), json.dumps(sidecar, indent=1) + "\n")
        finally:
            bar.close()
            self.encoder.cpu()

    def _encode(self, frames: npt.NDArray[np.uint8], index: int, bar: tqdm[Any]) -> npt.NDArray[np.float32]:
        """(K, C, H, W) uint8 frames -> (K, F) float32 features of backbone ``index``."""
        backbone = self.encoder.backbones[index]
        out = np.empty((len(frames), self.feature_dim), dtype=np.float32)  # (K, F)
        with torch.inference_mode():
            for start in range(0, len(frames), self.batch_size):
                chunk = torch.from_numpy(np.array(frames[start : start + self.batch_size]))  # (b, C, H, W) uint8
                x = pixels_to_input(chunk.to(self.device))  # the scaling ViewEncoder.forward applies
                out[start : start + len(chunk)] = backbone(x).float().cpu().numpy()  # (b, F)
                bar.update(len(chunk))
        return out

    def open(self, job: FeatureJob) -> np.memmap[Any, Any]:
        """The features of ``job`` as a read-only ``(K, F)`` float32 memory map, built first if missing.

        Raises:
            DatasetError: If the entry cannot be built, or an existing entry is damaged or has an unexpected
                shape or dtype.
        """
        features = self._opened.get(job)
        if features is not None:
            return features
        target = self.path_for(job)
        if not target.exists():
            self.build([job])
        features = open_npy(target)
        expected = (len(job.video.frame_indices), self.feature_dim)
        if features.shape != expected or features.dtype != np.float32:
            raise DatasetError(
                f"feature cache entry {target} holds {features.dtype} {features.shape}, expected float32 "
                f"{expected}; delete it and the next build writes it again"
            )
        self._opened[job] = features
        return features
