"""Tests of bagging ensembles: the members and their mean, one checkpoint, member-by-member training and resume."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import pytest
import torch
from helpers import ONE_SHORT_EPOCH, cli_args, make_datamodule
from jsonargparse import Namespace

from dlfd_lightning.apps.deploy.policy import Policy
from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.bagging import member_windows
from dlfd_lightning.io.checkpoints import read_checkpoint, write_task_checkpoint
from dlfd_lightning.main import main
from dlfd_lightning.tasks.ensemble import EnsembleTask
from dlfd_lightning.tasks.regression import CNNRegressionTask
from dlfd_lightning.tasks.sequence import RecurrentTask
from dlfd_lightning.training.ensemble_training import ENSEMBLE_CKPT, MEMBER_DONE, train_ensemble

REPO = Path(__file__).resolve().parents[2]
CNN_ENSEMBLE = str(REPO / "configs" / "synthetic" / "cnn_ensemble.yaml")
B, N, V, F = 3, 4, 2, 5
FEATURES = DataSpec(window=N, feature_dim=F, encoder_hash="abc")
GRU_MEMBER: dict[str, Any] = {
    "class_path": "dlfd_lightning.tasks.sequence.RecurrentTask",
    "init_args": {
        "hidden": [6],
        "dense": [3],
        "optimizer": {"class_path": "torch.optim.SGD", "init_args": {"lr": 0.1}},
    },
}
CNN_MEMBER: dict[str, Any] = {
    "class_path": "dlfd_lightning.tasks.regression.CNNRegressionTask",
    "init_args": {
        "encoder": {"backbone": "fcnn", "kwargs": {"widths": [4]}},
        "fusion": {"image_features": 4, "state_features": 4, "calibration_features": 0},
        "head_hidden": [4],
    },
}


def _batch() -> dict[str, torch.Tensor]:
    return {
        K.IMAGES: torch.randn(B, N, V, F),
        K.STATE: torch.randn(B, N, 13),
        K.CALIBRATION: torch.randn(B, V, 24),
        K.PAD_MASK: torch.zeros(B, N, dtype=torch.bool),
        K.CURRENT_POSE: torch.randn(B, 7, dtype=torch.float64),
        K.PREVIOUS_POSE: torch.randn(B, 7, dtype=torch.float64),
        K.LAST_COMMAND: torch.randn(B, 7, dtype=torch.float64),
        K.NEXT_POSE: torch.randn(B, 1, 7, dtype=torch.float64),
        K.TARGET_MASK: torch.ones(B, 1, dtype=torch.bool),
    }


def _moved(ensemble: EnsembleTask) -> EnsembleTask:
    """The ensemble with every member's output layer moved off zero (an untrained member is the baseline)."""
    with torch.no_grad():
        for k, member in enumerate(ensemble.members):
            for p in member.parameters():
                p.add_(0.05 * (k + 1) * torch.randn_like(p))
    ensemble.normalizer.residual_std.fill_(0.5)  # a residual spread, so outputs move poses
    ensemble.share_statistics()
    return ensemble.eval()


def test_members_are_built_from_plain_config_with_their_own_seeds() -> None:
    ensemble = EnsembleTask(member=GRU_MEMBER, members=3, full_member=True, seed=4, spec=FEATURES)
    assert len(ensemble.members) == 4 and all(isinstance(m, RecurrentTask) for m in ensemble.members)
    assert [ensemble.member_seed(k) for k in (1, 2, 3, 4)] == [4, 5, 6, 7]
    assert [ensemble.member_bootstrap(k) for k in (1, 2, 3, 4)] == ["trial", "trial", "trial", None]
    first = [next(m.parameters()).detach() for m in ensemble.members]
    assert not torch.equal(first[0], first[1])  # members start from different weights
    again = EnsembleTask(member=GRU_MEMBER, members=3, full_member=True, seed=4, spec=FEATURES)
    torch.testing.assert_close(next(again.members[2].parameters()), first[2])  # ... fixed by the seed
    # the member's optimizer config became a factory of that optimizer
    assert isinstance(ensemble.member(1).configure_optimizers(), torch.optim.SGD)
    assert ensemble.member(1).spec == FEATURES


def test_a_parsed_member_config_keeps_its_optimizer() -> None:
    # LightningCLI hands nested class configs as jsonargparse Namespaces, with a placeholder for the parameters
    optimizer = Namespace(class_path="torch.optim.AdamW", init_args=Namespace(params=None, lr=1e-4, weight_decay=0.01))
    member = {**GRU_MEMBER, "init_args": {**GRU_MEMBER["init_args"], "optimizer": optimizer}}
    ensemble = EnsembleTask(member=member, members=2, spec=FEATURES)
    chosen = ensemble.member(2).configure_optimizers()
    assert isinstance(chosen, torch.optim.AdamW)
    assert chosen.defaults["lr"] == 1e-4 and chosen.defaults["weight_decay"] == 0.01
    saved = ensemble.hparams["member"]["init_args"]["optimizer"]  # plain data in the checkpoint
    assert saved == {"class_path": "torch.optim.AdamW", "init_args": {"params": None, "lr": 1e-4, "weight_decay": 0.01}}


def test_the_prediction_is_the_equal_weight_mean_and_the_band_their_spread() -> None:
    torch.manual_seed(0)
    ensemble = _moved(EnsembleTask(member=GRU_MEMBER, members=3, spec=FEATURES))
    batch = _batch()
    with torch.no_grad():
        outputs = [member(batch) for member in ensemble.members]  # 3 x (B, 1, 7)
        mean, std = ensemble.output_and_std(batch)
        torch.testing.assert_close(ensemble(batch), sum(outputs) / 3)
        torch.testing.assert_close(mean, sum(outputs) / 3)
        poses = torch.stack([ensemble.predict_pose(batch, out) for out in outputs])  # (3, B, 1, 7)
    torch.testing.assert_close(std, poses.std(dim=0))
    assert float(std[..., K.POS_SLICE].min()) > 0
    alone = _moved(EnsembleTask(member=GRU_MEMBER, members=1, spec=FEATURES))
    with torch.no_grad():
        assert float(alone.output_and_std(batch)[1].abs().max()) == 0.0  # one member: no spread


def test_an_untrained_ensemble_is_its_baseline() -> None:
    ensemble = EnsembleTask(member=GRU_MEMBER, members=2, spec=FEATURES).eval()
    batch = _batch()
    with torch.no_grad():
        torch.testing.assert_close(ensemble.predict_pose(batch, ensemble(batch)), ensemble.reference(batch))


def test_bad_ensembles_are_refused() -> None:
    with pytest.raises(ValueError, match=r"'torch\.nn\.Linear' is not a task class"):
        EnsembleTask(member={"class_path": "torch.nn.Linear"}, spec=FEATURES)
    with pytest.raises(ValueError, match="is not a task class"):
        EnsembleTask(member={"class_path": "dlfd_lightning.tasks.ensemble.EnsembleTask"}, spec=FEATURES)
    with pytest.raises(ValueError, match="must name its task as class_path"):
        EnsembleTask(member={"init_args": {}}, spec=FEATURES)
    with pytest.raises(ValueError, match="members >= 1, got 0"):
        EnsembleTask(member=GRU_MEMBER, members=0, spec=FEATURES)
    with pytest.raises(ValueError, match=r"bootstrap must be one of \['trial', 'window'\]"):
        EnsembleTask(member=GRU_MEMBER, bootstrap="none", spec=FEATURES)
    with pytest.raises(RuntimeError, match="trains its members one after another"):
        EnsembleTask(member=GRU_MEMBER, spec=FEATURES).training_step(_batch(), 0)


def test_one_checkpoint_round_trip_with_weights_only(tmp_path: Path) -> None:
    torch.manual_seed(1)
    ensemble = _moved(EnsembleTask(member=GRU_MEMBER, members=2, spec=FEATURES))
    path = write_task_checkpoint(ensemble, tmp_path / "ensemble.ckpt")
    saved = torch.load(path, map_location="cpu", weights_only=True)  # plain data only
    assert saved["hyper_parameters"]["member"] == GRU_MEMBER and saved["hyper_parameters"]["members"] == 2
    loaded = EnsembleTask.load_from_checkpoint(path).eval()
    batch = _batch()
    with torch.no_grad():
        for mine, theirs in zip(ensemble.output_and_std(batch), loaded.output_and_std(batch), strict=True):
            torch.testing.assert_close(theirs, mine)


def test_a_deferring_ensemble_keeps_its_deferral_in_its_checkpoint(tmp_path: Path) -> None:
    torch.manual_seed(1)
    ensemble = _moved(EnsembleTask(member=GRU_MEMBER, members=2, defer=True, spec=FEATURES))
    assert ensemble.bands is not None and ensemble.bands.defers
    ensemble.bands.trust.fill_(0.0)  # type: ignore[operator]  # as a calibration that chose to defer entirely
    ensemble.bands.calibrated.fill_(True)
    loaded = EnsembleTask.load_from_checkpoint(write_task_checkpoint(ensemble, tmp_path / "e.ckpt")).eval()
    batch = {**_batch(), K.TRIAL: torch.zeros(B, dtype=torch.long), K.TIME: torch.zeros(B, dtype=torch.long)}
    with torch.no_grad():
        out = loaded.predict_step(batch, 0)
    assert torch.equal(out[K.PRED_POSE], loaded.reference(batch))  # defers: the baseline exactly
    plain = EnsembleTask.load_from_checkpoint(
        write_task_checkpoint(_moved(EnsembleTask(member=GRU_MEMBER, members=2, spec=FEATURES)), tmp_path / "p.ckpt")
    )
    assert plain.bands is not None and not plain.bands.defers


class Interrupt(pl.Callback):
    """Raise when a member's training reaches epoch ``epoch`` (a killed run, seen from inside)."""

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.current_epoch == self.epoch:
            raise RuntimeError("interrupted")


class Record(pl.Callback):
    """Note the epoch a member's training starts at and the trials of the windows it trains on."""

    def __init__(self, log: dict[str, Any], k: int) -> None:
        self.seen, self.k = log, k

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.seen.setdefault("started", []).append((self.k, trainer.current_epoch))

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any, i: int) -> None:
        self.seen.setdefault(self.k, set()).update(int(t) for t in batch[K.TRIAL])


def _factory(log: dict[str, Any], interrupt: dict[int, int]) -> Any:
    def make(k: int, folder: Path) -> pl.Trainer:
        callbacks: list[pl.Callback] = [
            pl.callbacks.ModelCheckpoint(monitor="val/model/AE", mode="min", save_last=True),
            Record(log, k),
        ]
        if k in interrupt:
            callbacks.append(Interrupt(interrupt[k]))
        return pl.Trainer(
            max_epochs=2,
            accelerator="cpu",
            logger=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            limit_train_batches=2,
            limit_val_batches=1,
            default_root_dir=str(folder),
            callbacks=callbacks,
        )

    return make


def test_members_train_on_their_resamples_and_resume_member_by_member(tiny_root: Path, tmp_path: Path) -> None:
    dm = make_datamodule(
        root=str(tiny_root), cache_dir=str(tmp_path / "cache"), cache_workers=0, image_size=(24, 32), batch_size=8
    )
    folder = tmp_path / "ensemble"

    def ensemble() -> EnsembleTask:
        return EnsembleTask(member=CNN_MEMBER, members=2, full_member=True, seed=3, spec=dm.spec)

    first: dict[str, Any] = {}
    with pytest.raises(RuntimeError, match="interrupted"):  # member 3 killed in its second epoch
        train_ensemble(ensemble(), dm, _factory(first, {3: 1}), folder)
    assert [(folder / f"member_{k}" / MEMBER_DONE).is_file() for k in (1, 2, 3)] == [True, True, False]
    assert not (folder / ENSEMBLE_CKPT).exists()
    assert dm._train_indices is None  # the resample does not outlive the run
    window_trials = dm.train_window_trials()
    for k, seed in ((1, 3), (2, 4)):
        drawn = {int(t) for t in window_trials[member_windows(window_trials, "trial", seed)]}
        assert first[k] <= drawn  # a member only ever sees the trials of its own resample
    done = {k: read_checkpoint(folder / f"member_{k}" / MEMBER_DONE)["state_dict"] for k in (1, 2)}

    second: dict[str, Any] = {}
    trained = ensemble()
    path = train_ensemble(trained, dm, _factory(second, {}), folder)
    assert second["started"] == [(3, 1)]  # members 1 and 2 loaded; member 3 resumed at the epoch it was on
    for k in (1, 2):
        for key, value in done[k].items():
            torch.testing.assert_close(trained.member(k).state_dict()[key], value)
    assert path == folder / ENSEMBLE_CKPT
    saved = read_checkpoint(path)["state_dict"]
    assert all(torch.equal(saved[f"members.0.{key}"], value) for key, value in done[1].items())
    # every member carries the ensemble's statistics of all training trials
    for member in trained.members:
        torch.testing.assert_close(member.normalizer.state_std, trained.normalizer.state_std)
    weights = [next(trained.member(k).encoder.parameters()) for k in (1, 2)]  # type: ignore[union-attr]
    assert not torch.equal(*weights)  # two members, not one model twice


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_the_cli_fits_tests_and_predicts_an_ensemble(
    tiny_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    args = ("--model.init_args.members", "2", *ONE_SHORT_EPOCH)
    with caplog.at_level("INFO"):
        main(cli_args("fit", CNN_ENSEMBLE, tiny_root, tmp_path, "ens", *args))
    folder = tmp_path / "ens" / "ensemble"
    assert (folder / ENSEMBLE_CKPT).is_file() and (folder / "ensemble-calibrated.ckpt").is_file()
    assert "cover95_cal" in caplog.text and "ensembles of the first k members" in caplog.text
    assert list((tmp_path / "ens").rglob("test_error_by_size.png"))
    # each member's checkpoint records the member, not the ensemble the CLI instantiated around it
    member = read_checkpoint(folder / "member_1" / MEMBER_DONE)
    assert member["hyper_parameters"]["encoder"]["backbone"] == "fcnn" and "members" not in member["hyper_parameters"]
    assert isinstance(Policy.from_checkpoint(folder / "member_1" / MEMBER_DONE, root=tiny_root).task, CNNRegressionTask)
    streaming = Policy.from_checkpoint(folder / "ensemble-calibrated.ckpt", root=tiny_root)
    assert isinstance(streaming.task, EnsembleTask) and bool(streaming.task.bands.calibrated)  # type: ignore[union-attr]
    calibrated = read_checkpoint(folder / "ensemble-calibrated.ckpt")["state_dict"]
    assert bool(calibrated["bands.calibrated"]) and not bool(
        read_checkpoint(folder / ENSEMBLE_CKPT)["state_dict"]["bands.calibrated"]
    )

    ckpt = ("--ckpt_path", str(folder / "ensemble-calibrated.ckpt"), "--model.init_args.members", "2")
    with caplog.at_level("INFO"):
        main(cli_args("predict", CNN_ENSEMBLE, tiny_root, tmp_path, "pred", *ckpt))
    csv = next((tmp_path / "pred").rglob("predictions.csv"))
    assert f"wrote {csv}" in caplog.text
    header, *rows = csv.read_text().splitlines()
    assert header.startswith("trial,t,step,") and "std_x" in header and rows

    with pytest.raises(SystemExit):
        main(
            cli_args("fit", CNN_ENSEMBLE, tiny_root, tmp_path, "ens", *args, "--ckpt_path", str(folder / ENSEMBLE_CKPT))
        )
    assert "resumes member by member" in capsys.readouterr().err
