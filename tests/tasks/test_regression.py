"""Tests of CNNRegressionTask's auxiliary cross target (the pose path is covered through the CLI tests)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from helpers import QUICKSTART, cli_args
from torch.nn import functional as F

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.main import main
from dlfd_lightning.tasks.regression import CNNRegressionTask

B, N, V, H, W = 4, 2, 2, 24, 32
SMALL = {
    "encoder": {"backbone": "fcnn", "kwargs": {"widths": [4, 8], "spatial_softmax": True}},
    "spec": DataSpec(window=N),
}


def _batch() -> dict[str, torch.Tensor]:
    return {
        K.IMAGES: torch.randint(0, 256, (B, N, V, 3, H, W), dtype=torch.uint8),
        K.STATE: torch.randn(B, N, 13),
        K.CALIBRATION: torch.randn(B, V, 24),
        K.PAD_MASK: torch.zeros(B, N, dtype=torch.bool),
        K.CURRENT_POSE: torch.randn(B, 7, dtype=torch.float64),
        K.NEXT_POSE: torch.randn(B, 7, dtype=torch.float64),
        K.CROSS: torch.rand(B, V, 2) * 2 - 1,
    }


def test_without_cross_weight_there_is_no_cross_head() -> None:
    task = CNNRegressionTask(**SMALL)  # type: ignore[arg-type]
    assert task.cross_head is None
    assert not any(key.startswith("cross_head") for key in task.state_dict())
    _, auxiliary = task.output_and_auxiliary_losses(_batch())
    assert auxiliary == {}
    with pytest.raises(ValueError, match="cross_weight must be >= 0"):
        CNNRegressionTask(cross_weight=-1.0, **SMALL)  # type: ignore[arg-type]


def test_cross_loss_is_a_linear_map_of_the_last_steps_features_per_view() -> None:
    torch.manual_seed(0)
    task = CNNRegressionTask(cross_weight=0.5, **SMALL).eval()  # type: ignore[arg-type]
    batch = _batch()
    output, auxiliary = task.output_and_auxiliary_losses(batch)
    assert output.shape == (B, 1, 7) and set(auxiliary) == {"cross_loss"}
    with torch.no_grad():
        features = task.encoder(batch[K.IMAGES])  # (B, N, V*F)
        last = features[:, -1].reshape(B, V, -1)  # (B, V, F): view-major, the frames of step t
        expected = 0.5 * F.mse_loss(task.cross_head(last), batch[K.CROSS])  # type: ignore[misc]
    torch.testing.assert_close(auxiliary["cross_loss"], expected)
    # prediction needs no cross track; training without one is refused rather than silently unsupervised
    without = {k: v for k, v in batch.items() if k != K.CROSS}
    torch.testing.assert_close(task(without), output)
    with pytest.raises(KeyError, match=r"cross_weight is 0\.5 but the batch has no 'cross'"):
        task.output_and_auxiliary_losses(without)
    # the cross loss trains the encoder, not only its own linear map
    auxiliary["cross_loss"].backward()
    first_conv = next(p for name, p in task.encoder.named_parameters() if name.endswith("weight"))
    assert first_conv.grad is not None and float(first_conv.grad.abs().sum()) > 0


def test_fit_with_the_cross_target_logs_its_loss(tiny_root: Path, tmp_path: Path) -> None:
    args = ["--model.init_args.cross_weight", "1.0", "--trainer.max_epochs", "1", "--trainer.log_every_n_steps", "1"]
    logger = (
        f'{{"class_path": "lightning.pytorch.loggers.CSVLogger", "init_args": {{"save_dir": "{tmp_path / "out"}"}}}}'
    )
    main(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "out", *args, "--trainer.logger", logger))
    rows = list(csv.DictReader(next((tmp_path / "out").rglob("metrics.csv")).open()))
    train = [float(r["train/cross_loss"]) for r in rows if r.get("train/cross_loss")]
    val = [float(r["val/cross_loss"]) for r in rows if r.get("val/cross_loss")]
    assert train and val and all(v > 0 for v in train + val)
    saved = torch.load(next((tmp_path / "out").rglob("last.ckpt")), map_location="cpu", weights_only=False)
    assert saved["state_dict"]["cross_head.weight"].shape[0] == 2
