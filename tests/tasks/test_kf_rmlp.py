"""Tests of KFRMLPTask: the EKF-trained self-recurrent MLP on cached features, its bands, and its checkpoints."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, cast

import lightning.pytorch as pl
import pytest
import torch
from helpers import ONE_SHORT_EPOCH, cli_args
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader

from dlfd_lightning.core import constants as K
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.io import zoo_registry
from dlfd_lightning.io.checkpoints import write_calibrated_checkpoint
from dlfd_lightning.io.pretrained import load_pretrained
from dlfd_lightning.main import main
from dlfd_lightning.optim.ekf import ExtendedKalmanFilter
from dlfd_lightning.tasks.kf_rmlp import KFRMLPTask

REPO = Path(__file__).resolve().parents[2]
CONFIGS = [str(REPO / "configs" / "synthetic" / "kf_rmlp.yaml"), str(REPO / "configs" / "dlfd" / "kf_rmlp.yaml")]


@pytest.fixture(scope="module")
def encoder(quickstart_ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The session's 2-batch quickstart F-CNN fit on tiny data (as in test_sequence.py). Returns (its last.ckpt,
    read-only; this module's work dir)."""
    return quickstart_ckpt, tmp_path_factory.mktemp("kf_rmlp")


def _datamodule(
    encoder: tuple[Path, Path], tiny_root: Path, kind: type[DLfDDataModule] = DLfDDataModule
) -> DLfDDataModule:
    ckpt, tmp_path = encoder
    return kind.from_config({
        "source": {"root": str(tiny_root)},
        "loader": {"cache_dir": str(tmp_path / "cache"), "cache_workers": 0, "batch_size": 8},
        "frames": {"image_size": (24, 32), "encoder_ckpt": str(ckpt)},
        "windows": {"window": 3},
    })  # fmt: skip


def _task(dm: DLfDDataModule, **kwargs: Any) -> KFRMLPTask:
    pl.seed_everything(0, verbose=False)
    return KFRMLPTask(spec=dm.spec, **kwargs)


def _trainer(max_epochs: int, **kwargs: Any) -> pl.Trainer:
    kwargs.setdefault("enable_checkpointing", False)
    return pl.Trainer(
        max_epochs=max_epochs,
        accelerator="cpu",
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,  # validation does not change the filter
        deterministic=True,
        **kwargs,
    )


class EpochLosses(pl.Callback):
    """Mean a-priori training loss of every epoch."""

    def __init__(self) -> None:
        self.epochs: list[float] = []
        self._batches: list[float] = []

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, *_: Any) -> None:
        self._batches.append(float(outputs["loss"]))

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.epochs.append(sum(self._batches) / len(self._batches))
        self._batches = []


class InOrder(DLfDDataModule):
    """Training windows unshuffled: the test is about the filter's state, not about resuming a shuffle."""

    def train_dataloader(self) -> DataLoader:  # type: ignore[type-arg]
        return self._loader("train", shuffle=False)


@pytest.mark.parametrize("config", CONFIGS, ids=["synthetic", "dlfd"])
def test_configs_fit_and_test_with_fast_dev_run(
    config: str,
    encoder: tuple[Path, Path],
    quickstart_state_ckpt: Path,
    tiny_root: Path,
    caplog: pytest.LogCaptureFixture,
) -> None:
    ckpt, tmp_path = encoder
    if config == CONFIGS[0]:  # the synthetic config reads the quickstart's encoder, on the quickstart's state
        ckpt = quickstart_state_ckpt
    with caplog.at_level("INFO"):
        main(
            cli_args(
                "fit",
                config,
                tiny_root,
                tmp_path,
                "fast",
                "--data.frames.encoder_ckpt",
                str(ckpt),
                "--trainer.fast_dev_run",
                "true",
            )
        )
    # test_after_fit calibrated the band on validation (in memory: a fast_dev_run saves no checkpoint), then
    # printed the tables with the raw and the calibrated band
    assert "cover95_cal" in caplog.text and "band calibrated on the validation trials" in caplog.text
    assert "mode 'global' over n = 1787 weights" in caplog.text  # the paper's 80 -> 20 -> 7 RMLP


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_a_fit_then_test_logs_the_coverage_of_the_band(
    encoder: tuple[Path, Path], quickstart_state_ckpt: Path, tiny_root: Path, caplog: pytest.LogCaptureFixture
) -> None:
    _, tmp_path = encoder
    ckpt = quickstart_state_ckpt  # CONFIGS[0], the synthetic config, reads the quickstart's encoder and state
    args = ("--data.frames.encoder_ckpt", str(ckpt), "--data.windows.window", "3")
    main(cli_args("fit", CONFIGS[0], tiny_root, tmp_path, "kf", *args, *ONE_SHORT_EPOCH, "--test_after_fit", "false"))
    head = next((tmp_path / "kf").rglob("last.ckpt"))
    saved = torch.load(head, map_location="cpu", weights_only=True)
    assert bool(saved["state_dict"]["fusion_loaded"])  # the encoder's fusion travels in the checkpoint
    assert not any(k.startswith("encoder.") for k in saved["state_dict"])
    with caplog.at_level("INFO"):
        main(cli_args("test", CONFIGS[0], tiny_root, tmp_path, "kf", *args, "--ckpt_path", str(head)))
    assert "cover95" in caplog.text
    metrics = json.loads(next((tmp_path / "kf").rglob("test_metrics.json")).read_text())
    assert 0.0 <= metrics["model"]["cover95"] <= 100.0 and metrics["model"]["width_mm"] > 0
    assert "cover95" not in metrics["persistence"]
    assert "cover95_cal" not in metrics["model"]  # never calibrated: only the raw band is reported


def test_training_reduces_the_loss_and_predict_gives_mean_and_std(encoder: tuple[Path, Path], tiny_root: Path) -> None:
    dm = _datamodule(encoder, tiny_root)
    model = _task(dm)
    losses = EpochLosses()
    trainer = _trainer(3, callbacks=[losses])
    trainer.fit(model, datamodule=dm)
    # the target is the correction to last_command, mostly the set-point's white jitter: it learns what it can
    assert losses.epochs[-1] < 0.9 * losses.epochs[0], losses.epochs

    preds = cast(list[dict[str, torch.Tensor]], trainer.predict(model, datamodule=dm))
    pose = torch.cat([p["pose"] for p in preds])  # (S, H, 7)
    std = torch.cat([p["std"] for p in preds])[:, 0]  # (S, 7): the one horizon step
    assert pose.shape == (len(dm.datasets["test"]), 1, 7) and std.shape == (len(dm.datasets["test"]), 7)
    assert torch.isfinite(pose).all() and torch.isfinite(std).all()
    moves = model.normalizer.residual_scale()[0] > 0  # the position; the orientation residual is constant
    assert moves[K.POS_SLICE].all() and (std[:, moves] > 0).all()

    # the same weights under the prior P0 (the filter's state forgotten): the data narrowed the bands. Not an
    # untrained model: its output layer starts at zero, so its linearised band sees no hidden-weight spread
    model._filter_state, model._eval_filter = None, None
    prior_preds = cast(list[dict[str, torch.Tensor]], _trainer(1).predict(model, datamodule=dm))
    prior = torch.cat([p["std"] for p in prior_preds])[:, 0]
    assert (std[:, moves].mean() < prior[:, moves].mean()).item()


def test_resuming_gives_the_weights_and_covariance_of_an_uninterrupted_run(
    encoder: tuple[Path, Path], tiny_root: Path, tmp_path: Path
) -> None:
    dm = _datamodule(encoder, tiny_root, InOrder)
    straight = _task(dm)
    straight_trainer = _trainer(2, limit_train_batches=3)
    straight_trainer.fit(straight, datamodule=dm)

    first = _task(dm)
    saver = ModelCheckpoint(dirpath=tmp_path, save_last=True)
    _trainer(1, enable_checkpointing=True, limit_train_batches=3, callbacks=[saver]).fit(first, datamodule=dm)
    last = tmp_path / "last.ckpt"
    cov_on_disk = torch.load(last, map_location="cpu", weights_only=True)["optimizer_states"][0]["state"][0]
    assert cov_on_disk["covariance"].dtype == torch.float64
    resumed = _task(dm)
    resumed_trainer = _trainer(2, limit_train_batches=3)
    resumed_trainer.fit(resumed, datamodule=dm, ckpt_path=last)

    for (name, a), b in zip(straight.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    ekf_a, ekf_b = straight_trainer.optimizers[0], resumed_trainer.optimizers[0]
    assert isinstance(ekf_a, ExtendedKalmanFilter) and isinstance(ekf_b, ExtendedKalmanFilter)
    assert ekf_b.state[ekf_b.params[0]]["step"] == 6
    p_a, p_b = ekf_a.dense_covariance(), ekf_b.dense_covariance()
    assert p_b.dtype == torch.float64
    assert torch.equal(p_a, p_b)


class PoisonOneBatch(pl.Callback):
    """Put a NaN into the features of batch 1 and record the RMLP weights and P around its step."""

    def __init__(self) -> None:
        self.before: dict[str, torch.Tensor] = {}
        self.after: dict[str, torch.Tensor] = {}

    def _snapshot(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> dict[str, torch.Tensor]:
        ekf = trainer.optimizers[0]
        assert isinstance(ekf, ExtendedKalmanFilter)
        state = {k: v.clone() for k, v in pl_module.state_dict().items()}
        return {**state, "P": ekf.dense_covariance()}

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any, idx: int) -> None:
        if idx == 1:
            batch[K.IMAGES] = batch[K.IMAGES].clone()
            batch[K.IMAGES][0, -1, 0, 0] = float("nan")  # the last step of a window is never padding
            self.before = self._snapshot(trainer, pl_module)

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, *args: Any) -> None:
        if args[-1] == 1:
            self.after = self._snapshot(trainer, pl_module)


def test_a_non_finite_batch_is_skipped_and_reported(encoder: tuple[Path, Path], tiny_root: Path) -> None:
    dm = _datamodule(encoder, tiny_root)
    model = _task(dm)
    poison = PoisonOneBatch()
    trainer = _trainer(1, limit_train_batches=3, callbacks=[poison])
    with pytest.warns(RuntimeWarning, match="skipped update"):
        trainer.fit(model, datamodule=dm)
    for name, value in poison.before.items():
        assert torch.equal(value, poison.after[name]), name
    ekf = trainer.optimizers[0]
    assert isinstance(ekf, ExtendedKalmanFilter)
    assert ekf.state[ekf.params[0]]["skipped"] == 1 and ekf.state[ekf.params[0]]["step"] == 2
    assert float(trainer.callback_metrics["train/skipped"]) == 1.0
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert torch.isfinite(trainer.callback_metrics["train/loss"])  # the last (good) batch's, not a NaN


def test_bands_after_loading_a_checkpoint_are_those_of_the_trained_filter(
    encoder: tuple[Path, Path], tiny_root: Path, tmp_path: Path
) -> None:
    dm = _datamodule(encoder, tiny_root, InOrder)
    trained = _task(dm)
    saver = ModelCheckpoint(dirpath=tmp_path, save_last=True)
    _trainer(2, enable_checkpointing=True, limit_train_batches=3, callbacks=[saver]).fit(trained, datamodule=dm)

    def stds(model: KFRMLPTask, **kwargs: Any) -> torch.Tensor:
        preds = cast(list[dict[str, torch.Tensor]], _trainer(1).predict(model, datamodule=dm, **kwargs))
        return torch.cat([p["std"] for p in preds])[:, 0]  # (S, 7)

    live = stds(trained)  # the weights and P held at the end of fit
    restored = stds(_task(dm), ckpt_path=str(tmp_path / "last.ckpt"))  # what `predict --ckpt_path` does
    loaded = stds(KFRMLPTask.load_from_checkpoint(tmp_path / "last.ckpt"))
    prior = stds(_task(dm))  # P0: what a model that lost its filter state would show
    moves = trained.normalizer.residual_scale()[0] > 0
    torch.testing.assert_close(restored, live, rtol=1e-9, atol=0)
    torch.testing.assert_close(loaded, live, rtol=1e-9, atol=0)
    assert not torch.allclose(prior[:, moves], live[:, moves], rtol=1e-3)

    # a calibrated copy predicts the calibrated std; the original stays as it was
    assert trained.bands is not None
    trained.bands.scale.fill_(2.0)
    trained.bands.calibrated.fill_(True)
    calibrated = write_calibrated_checkpoint(tmp_path / "last.ckpt", {"bands.": trained.bands})
    assert calibrated == tmp_path / "last-calibrated.ckpt"
    torch.testing.assert_close(stds(_task(dm), ckpt_path=str(calibrated)), 2 * live, rtol=1e-9, atol=0)
    torch.testing.assert_close(stds(_task(dm), ckpt_path=str(tmp_path / "last.ckpt")), live, rtol=1e-9, atol=0)
    # a checkpoint written before bands were calibrated (no bands.* entries) loads with the raw band
    old = torch.load(tmp_path / "last.ckpt", map_location="cpu", weights_only=True)
    old["state_dict"] = {k: v for k, v in old["state_dict"].items() if not k.startswith("bands.")}
    torch.save(old, tmp_path / "old.ckpt")
    torch.testing.assert_close(stds(_task(dm), ckpt_path=str(tmp_path / "old.ckpt")), live, rtol=1e-9, atol=0)


def test_coverage_is_the_share_of_label_positions_inside_the_predicted_band(
    encoder: tuple[Path, Path], tiny_root: Path, tmp_path: Path
) -> None:
    dm = _datamodule(encoder, tiny_root)
    model = _task(dm)
    _trainer(1, limit_train_batches=3).fit(model, datamodule=dm)
    trainer = _trainer(1, default_root_dir=tmp_path)  # where test writes test_metrics.json
    coverage = trainer.test(model, datamodule=dm, verbose=False)[0]["test/model/cover95"]
    preds = cast(list[dict[str, torch.Tensor]], trainer.predict(model, datamodule=dm))  # test windows, in order
    pose, std = (torch.cat([p[key] for p in preds])[:, 0] for key in ("pose", "std"))  # (S, 7) each
    windows = dm.datasets["test"]
    label = windows.__getitems__(list(range(len(windows))))[K.NEXT_POSE][:, 0]  # (S, 7)
    moves = model.normalizer.residual_scale()[0, K.POS_SLICE] > 0
    inside = (label - pose)[:, K.POS_SLICE].abs() <= 1.959963984540054 * std[:, K.POS_SLICE]  # (S, 3)
    expected = 100 * inside[:, moves].double().mean().item()
    assert expected > 0.0  # a band that holds no label at all would be a broken band
    assert coverage == pytest.approx(expected, abs=1e-4)


def test_a_zoo_entry_of_kf_rmlp_keeps_the_band_of_its_trained_filter(
    encoder: tuple[Path, Path], tiny_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dataclasses import replace

    from dlfd_lightning.io import zoo

    dm = _datamodule(encoder, tiny_root, InOrder)
    trained = _task(dm)
    saver = ModelCheckpoint(dirpath=tmp_path, save_last=True)
    _trainer(2, enable_checkpointing=True, limit_train_batches=3, callbacks=[saver]).fit(trained, datamodule=dm)
    monkeypatch.setenv(zoo.ZOO_DIR_VARIABLE, str(tmp_path / "zoo"))
    registered = {}
    for name, ckpt in (("tiny_encoder", encoder[0]), ("tiny_kf", tmp_path / "last.ckpt")):
        main(["zoo", "export", str(ckpt), str(tmp_path / "zoo" / name)])
        registered[name] = zoo.file_sha256(tmp_path / "zoo" / name / zoo.WEIGHTS_FILE)
    spec = trained.spec
    kf_class = "dlfd_lightning.tasks.kf_rmlp.KFRMLPTask"
    kf = zoo_registry.Weights("tiny_kf", registered["tiny_kf"], kf_class, tuple(spec.views),
                              spec.window, tuple(spec.image_size), 1, "tiny", encoder="tiny_encoder")  # fmt: skip
    monkeypatch.setitem(zoo_registry.REGISTRY, "tiny_kf", kf)
    cnn = "dlfd_lightning.tasks.regression.CNNRegressionTask"
    encoder_entry = replace(kf, name="tiny_encoder", sha256=registered["tiny_encoder"], task_class=cnn, window=1)
    encoder_entry = replace(encoder_entry, encoder=None)
    monkeypatch.setitem(zoo_registry.REGISTRY, "tiny_encoder", encoder_entry)

    def stds(model: KFRMLPTask) -> torch.Tensor:
        preds = cast(list[dict[str, torch.Tensor]], _trainer(1).predict(model, datamodule=dm))
        return torch.cat([p["std"] for p in preds])[:, 0]  # (S, 7)

    live, loaded = stds(trained), stds(load_pretrained("tiny_kf"))
    moves = trained.normalizer.residual_scale()[0] > 0
    # P is stored in float32: the band agrees to float32's precision, not bit for bit
    torch.testing.assert_close(loaded, live, rtol=1e-5, atol=1e-12)
    assert not torch.allclose(stds(_task(dm))[:, moves], live[:, moves], rtol=1e-3)  # not the prior's band
    # the other entries' files hold no optimizer state: a gradient-trained model's Adam state is not shipped
    assert zoo.read_entry("tiny_encoder")[1]["optimizer_state"] is None
    assert zoo.read_entry("tiny_kf")[1]["optimizer_state"] is not None
