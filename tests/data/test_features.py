"""Tests of the feature cache: per-frame features of a frozen encoder, keyed by its weights, written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import make_datamodule, save_task_checkpoint

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.files import TEMP_MARKER
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.dlfd.reader import read_trial
from dlfd_lightning.data.features import FeatureCache, FeatureJob
from dlfd_lightning.data.frames import FrameCache, FrameSpec, VideoJob
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.io.encoders import encoder_hash, load_encoder
from dlfd_lightning.tasks.regression import CNNRegressionTask

VIEWS = ("p1_left", "p2_left")
SIZE = (24, 32)


def make_encoder_task(shared: bool = True, seed: int = 0) -> CNNRegressionTask:
    """A tiny F-CNN task whose BatchNorm running statistics are not the defaults (so eval mode shows)."""
    torch.manual_seed(seed)
    task = CNNRegressionTask(
        encoder={"backbone": "fcnn", "kwargs": {"widths": [4, 8]}, "shared": shared},
        spec=DataSpec(views=VIEWS, image_size=SIZE),
    )
    for name, buffer in task.encoder.named_buffers():
        if name.endswith("running_mean"):
            buffer.normal_()
    return task


save_checkpoint = save_task_checkpoint


def checkpoint_cache(root: Path, frames: FrameCache, ckpt: Path, batch_size: int = 256) -> FeatureCache:
    """The feature cache of the encoder in ``ckpt``, as the DataModule builds it."""
    encoder, _ = load_encoder(ckpt, batch_size=batch_size)
    return FeatureCache(root, frames, encoder, encoder.identity, encoder.feature_dim, progress=False)


def feature_jobs(root: Path, trial: int = 1) -> list[FeatureJob]:
    t = read_trial(root, trial, VIEWS)
    return [FeatureJob(VideoJob(t.videos[v], tuple(int(i) for i in t.frame_index)), v) for v in VIEWS]


@pytest.fixture
def frame_cache(tmp_path: Path) -> FrameCache:
    return FrameCache(tmp_path / "frames", FrameSpec(image_size=SIZE), progress=False)


@pytest.mark.parametrize("shared", [True, False])
def test_features_are_the_encoder_run_on_the_cached_frames(
    tiny_root: Path, tmp_path: Path, frame_cache: FrameCache, shared: bool
) -> None:
    task = make_encoder_task(shared)
    ckpt = save_checkpoint(task, tmp_path / "enc.ckpt")
    cache = checkpoint_cache(tmp_path / "features", frame_cache, ckpt, batch_size=7)
    jobs = feature_jobs(tiny_root)
    cache.build(jobs)
    features = [cache.open(job) for job in jobs]  # V x (K, F)
    frames = torch.from_numpy(np.stack([np.array(frame_cache.open(job.video)) for job in jobs], axis=1))
    with torch.no_grad():
        expected = task.encoder.eval()(frames[None])[0]  # (K, V*F) from (1, K, V, C, H, W)
    f = cache.feature_dim
    assert f == task.encoder.features_per_view
    for v, values in enumerate(features):
        assert isinstance(values, np.memmap) and values.dtype == np.float32 and values.shape == (frames.shape[0], f)
        np.testing.assert_allclose(values, expected[:, v * f : (v + 1) * f].numpy(), rtol=1e-5, atol=1e-5)
    assert cache.identity == encoder_hash(task)  # the live task and its checkpoint are one encoder


def test_a_second_build_does_no_work(
    tiny_root: Path, tmp_path: Path, frame_cache: FrameCache, monkeypatch: pytest.MonkeyPatch
) -> None:
    ckpt = save_checkpoint(make_encoder_task(), tmp_path / "enc.ckpt")
    jobs = feature_jobs(tiny_root)
    checkpoint_cache(tmp_path / "features", frame_cache, ckpt).build(jobs)

    def no_work(*args: object) -> None:
        raise AssertionError("the second build encoded frames again")

    monkeypatch.setattr(FeatureCache, "fill", no_work)
    again = checkpoint_cache(tmp_path / "features", frame_cache, ckpt)
    again.build(jobs)
    assert again.open(jobs[0]).shape[0] == len(jobs[0].video.frame_indices)


def test_other_weights_make_other_entries(tiny_root: Path, tmp_path: Path, frame_cache: FrameCache) -> None:
    task = make_encoder_task()
    job = feature_jobs(tiny_root)[0]
    first = checkpoint_cache(tmp_path / "f", frame_cache, save_checkpoint(task, tmp_path / "a.ckpt"))
    same = checkpoint_cache(tmp_path / "f", frame_cache, save_checkpoint(task, tmp_path / "b.ckpt"))
    assert same.path_for(job) == first.path_for(job)
    with torch.no_grad():
        next(task.encoder.parameters()).view(-1)[0] += 1e-3
    changed = checkpoint_cache(tmp_path / "f", frame_cache, save_checkpoint(task, tmp_path / "c.ckpt"))
    assert changed.identity != first.identity and changed.path_for(job) != first.path_for(job)
    # the architecture is part of the identity too, not only the weights
    encoder = load_encoder(tmp_path / "a.ckpt")[0].encoder
    hparams = dict(task.hparams)
    assert encoder_hash(encoder, hparams) == first.identity
    other = {**hparams["encoder"], "kwargs": {"widths": [4, 8], "pool_size": [1, 1]}}
    assert encoder_hash(encoder, {**hparams, "encoder": other}) != first.identity
    assert encoder_hash(encoder, {**hparams, "spec": {**hparams["spec"], "in_chans": 1}}) != first.identity


def test_a_failed_build_leaves_no_entry(
    tiny_root: Path, tmp_path: Path, frame_cache: FrameCache, monkeypatch: pytest.MonkeyPatch
) -> None:
    ckpt = save_checkpoint(make_encoder_task(), tmp_path / "enc.ckpt")
    cache = checkpoint_cache(tmp_path / "features", frame_cache, ckpt, batch_size=4)
    jobs = feature_jobs(tiny_root)
    frame_cache.build([job.video for job in jobs])  # before the write breaks: the frame cache writes too
    real_flush = np.memmap.flush

    def full_disk(self: np.memmap) -> None:  # type: ignore[type-arg]
        real_flush(self)
        raise OSError("disk full")

    monkeypatch.setattr(np.memmap, "flush", full_disk)
    with pytest.raises(OSError, match="disk full"):
        cache.build(jobs)
    monkeypatch.undo()
    assert not list((tmp_path / "features").glob("*.npy"))
    # an error in the middle of encoding leaves nothing either
    calls = {"n": 0}
    backbone = cache.encode.encoder.backbones[0]  # type: ignore[attr-defined]
    forward = backbone.forward

    def failing_forward(x: torch.Tensor) -> torch.Tensor:
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("killed")
        return forward(x)

    monkeypatch.setattr(backbone, "forward", failing_forward)
    with pytest.raises(RuntimeError, match="killed"):
        cache.build(jobs)
    assert not list((tmp_path / "features").glob("*.npy")) and not list(
        (tmp_path / "features").glob(f"*{TEMP_MARKER}*")
    )
    monkeypatch.undo()
    cache.build(jobs)
    assert len(list((tmp_path / "features").glob("*.npy"))) == len(jobs)


def _dm(root: Path, tmp_path: Path, ckpt: Path, **kwargs: object) -> DLfDDataModule:
    args: dict[str, object] = {
        "root": str(root),
        "views": list(VIEWS),
        "window": 3,
        "image_size": SIZE,
        "batch_size": 4,
        "cache_dir": str(tmp_path / "cache"),
        "cache_workers": 0,
        "encoder_ckpt": str(ckpt),
    }
    args.update(kwargs)
    return make_datamodule(**args)


def test_the_datamodule_serves_windows_of_features(tiny_root: Path, tmp_path: Path) -> None:
    task = make_encoder_task()
    dm = _dm(tiny_root, tmp_path, save_checkpoint(task, tmp_path / "enc.ckpt"))
    f = task.encoder.features_per_view
    assert (dm.spec.feature_dim, dm.spec.encoder_hash) == (f, encoder_hash(task))
    dm.prepare_data()
    assert len(list((tmp_path / "cache" / "features").glob("*.npy"))) == 6 * 2  # every trial and view, once
    dm.setup("fit")
    assert dm.datasets["train"].sequences[0].frames[0].shape[1:] == (f,)
    batch = next(iter(dm.train_dataloader()))
    assert batch[K.IMAGES].shape == (4, 3, 2, f) and batch[K.IMAGES].dtype == torch.float32
    frames_only = _dm(tiny_root, tmp_path, tmp_path / "unused", encoder_ckpt=None)
    assert (frames_only.spec.feature_dim, frames_only.spec.encoder_hash) == (0, "")


def test_bad_encoders_are_refused_with_the_reason(tiny_root: Path, tmp_path: Path) -> None:
    ckpt = save_checkpoint(make_encoder_task(), tmp_path / "enc.ckpt")
    with pytest.raises(CheckpointError, match=r"image_size \[24, 32\], grayscale False, but .* image_size \[20, 32\]"):
        _dm(tiny_root, tmp_path, ckpt, image_size=(20, 32))
    with pytest.raises(CheckpointError, match=r"grayscale False, but .* grayscale True"):
        _dm(tiny_root, tmp_path, ckpt, grayscale=True)
    with pytest.raises(CheckpointError, match="is not a file"):
        _dm(tiny_root, tmp_path, tmp_path / "missing.ckpt")
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read as a checkpoint"):
        _dm(tiny_root, tmp_path, tmp_path / "junk.ckpt")
    per_view = save_checkpoint(make_encoder_task(shared=False), tmp_path / "per_view.ckpt")
    with pytest.raises(CheckpointError, match=r"one backbone per view, trained for \['p1_left', 'p2_left'\]"):
        _dm(tiny_root, tmp_path, per_view, views=["p1_left", "p3_left"])
