"""Tests of RecurrentTask: heads on cached features, end-to-end on frames, and the two-stage CLI run."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from helpers import ONE_SHORT_EPOCH, cli_args

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.features import FeatureCache
from dlfd_lightning.io.encoders import load_encoder
from dlfd_lightning.main import main
from dlfd_lightning.tasks.sequence import RecurrentTask

REPO = Path(__file__).resolve().parents[2]
GRU = str(REPO / "configs" / "synthetic" / "gru.yaml")
B, N, V, F = 3, 4, 2, 5
FEATURES = DataSpec(window=N, feature_dim=F, encoder_hash="abc")  # windows of N steps of F cached features


def _batch(images: torch.Tensor) -> dict[str, torch.Tensor]:
    pad = torch.zeros(B, N, dtype=torch.bool)
    pad[0, :2] = True  # the first window starts before its trial
    return {
        K.IMAGES: images,
        K.STATE: torch.randn(B, N, 13),
        K.CALIBRATION: torch.randn(B, V, 24),
        K.PAD_MASK: pad,
        K.CURRENT_POSE: torch.randn(B, 7, dtype=torch.float64),
        K.PREVIOUS_POSE: torch.randn(B, 7, dtype=torch.float64),
        K.LAST_COMMAND: torch.randn(B, 7, dtype=torch.float64),
        K.NEXT_POSE: torch.randn(B, 1, 7, dtype=torch.float64),
        K.TARGET_MASK: torch.ones(B, 1, dtype=torch.bool),
    }


@pytest.mark.parametrize("head", ["lstm", "gru", "rnn", "dense"])
def test_heads_learn_from_windows_of_features(head: str) -> None:
    torch.manual_seed(0)
    task = RecurrentTask(
        head=head, hidden=(6, 4), dense=(3,), spec=FEATURES, optimizer=lambda p: torch.optim.Adam(p, lr=1e-2)
    )
    batch = _batch(torch.randn(B, N, V, F))  # (B, N, V, F) features
    assert task(batch).shape == (B, 1, 7)
    assert task.fusion.image[0].weight.shape == (30, V * F)
    assert task.hparams["spec"]["encoder_hash"] == "abc" and task.encoder is None
    # it learns: 100 Adam steps on one batch at least halve the loss against its standardised target
    optimizer = task.configure_optimizers()
    losses = []
    for _ in range(100):
        loss = task.pose_loss(task(batch), batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss))
    assert losses[-1] < 0.5 * losses[0], (losses[0], losses[-1])


def test_cnn_and_head_train_end_to_end_on_frames() -> None:
    task = RecurrentTask(
        encoder={"backbone": "fcnn", "kwargs": {"widths": [4]}}, hidden=(6,), dense=(3,), spec=DataSpec(window=N)
    )
    images = torch.randint(0, 256, (B, N, V, 3, 24, 32), dtype=torch.uint8)  # (B, N, V, C, H, W)
    batch = _batch(images)
    # the output layer starts at zero (the untrained model is the baseline), so one step moves it first
    optimizer = torch.optim.SGD(task.parameters(), lr=0.1)
    task.pose_loss(task(batch), batch).backward()
    optimizer.step()
    optimizer.zero_grad()
    out = task(batch)
    (out * torch.randn_like(out)).sum().backward()
    assert task.encoder is not None
    grad = next(task.encoder.parameters()).grad  # the first convolution: the CNN learns with the head
    assert grad is not None and float(grad.abs().sum()) > 0
    assert task.hparams["spec"]["feature_dim"] == 0  # it takes frames: data serving features is refused


def test_features_or_frames_must_be_chosen() -> None:
    with pytest.raises(ValueError, match=r"no inputs: give --data\.frames\.encoder_ckpt"):
        RecurrentTask()  # no backbone and no features: data.encoder_ckpt is missing
    with pytest.raises(ValueError, match="drop one of them"):
        RecurrentTask(encoder={"backbone": "fcnn"}, spec=FEATURES)
    with pytest.raises(ValueError, match="head must be one of"):
        RecurrentTask(head="transformer", spec=FEATURES)


@pytest.fixture(scope="module")
def encoder(quickstart_ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The session's 1-epoch quickstart F-CNN fit on tiny data: its last.ckpt (read-only) is the encoder.
    Returns (ckpt, this module's work dir)."""
    return quickstart_ckpt, tmp_path_factory.mktemp("two_stage")


def test_features_then_a_gru_fit_on_them(
    encoder: tuple[Path, Path], tiny_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ckpt, tmp_path = encoder
    # the encoder's own spec says it read frames
    assert torch.load(ckpt, map_location="cpu", weights_only=True)["hyper_parameters"]["spec"]["feature_dim"] == 0
    args = ("--data.frames.encoder_ckpt", str(ckpt), "--data.windows.window", "3")
    main(cli_args("features", GRU, tiny_root, tmp_path, "gru", *args))
    assert len(list((tmp_path / "cache" / "features").glob("*.npy"))) == 6 * 2

    def no_work(*_: object) -> None:
        raise AssertionError("fit encoded frames again instead of reading the feature cache")

    monkeypatch.setattr(FeatureCache, "fill", no_work)
    main(cli_args("fit", GRU, tiny_root, tmp_path, "gru", *args, "--trainer.fast_dev_run", "true"))


def test_a_head_refuses_features_of_another_encoder(
    encoder: tuple[Path, Path], tiny_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt, tmp_path = encoder
    own_args = ("--data.frames.encoder_ckpt", str(ckpt), "--data.windows.window", "3")
    main(cli_args("fit", GRU, tiny_root, tmp_path, "head", *own_args, *ONE_SHORT_EPOCH))
    head = next((tmp_path / "head").rglob("last.ckpt"))
    saved = torch.load(head, map_location="cpu", weights_only=True)
    assert saved["hyper_parameters"]["spec"]["encoder_hash"] == load_encoder(ckpt)[0].identity

    other = torch.load(ckpt, map_location="cpu", weights_only=True)  # the same CNN, one weight changed
    key = next(k for k in other["state_dict"] if k.startswith("encoder.") and k.endswith("weight"))
    other["state_dict"][key] = other["state_dict"][key] + 1e-3
    torch.save(other, tmp_path / "other.ckpt")
    other_args = ("--data.frames.encoder_ckpt", str(tmp_path / "other.ckpt"), "--data.windows.window", "3")
    with pytest.raises(SystemExit):
        main(cli_args("test", GRU, tiny_root, tmp_path, "head", *other_args, "--ckpt_path", str(head)))
    assert re.search(r"encoder_hash: model [0-9a-f]{64}, data [0-9a-f]{64}", capsys.readouterr().err)
