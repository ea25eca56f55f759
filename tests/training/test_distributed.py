"""Every kind of task under Lightning's DDP on two CPU processes (gloo) scores as one process does.

Each test runs the real command line in a subprocess, as a user would (``--trainer.strategy ddp
--trainer.devices 2 --trainer.accelerator cpu``; Lightning launches the second process), then scores the
checkpoint it wrote with a plain one-process run. The figures must agree to float tolerance: each
validation window is scored once, on one rank (no padding), and every metric state sums over the ranks.
The extended Kalman filter must also stay one filter: the same P and weights on both ranks, and the same as
one process updating on the union of their batches.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import QUICKSTART, REPO, cli_args, only, run_cli

DDP = ("--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu")
GRU = str(REPO / "configs" / "synthetic" / "gru.yaml")
KF_RMLP = str(REPO / "configs" / "synthetic" / "kf_rmlp.yaml")
GRU_ENSEMBLE = str(REPO / "configs" / "synthetic" / "gru_ensemble.yaml")
# every test launches the command line, and its second rank, in subprocesses: CI's second tier
pytestmark = pytest.mark.slow
# two training batches, then every validation and test window (the comparison needs the whole split), on a
# split whose 13 validation and 11 test windows (every 2nd sample) do not divide by 2: Lightning's default
# sampler would repeat one
SHORT_FIT = (
    "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--data.windows.sample_stride", "2",
    "--data.split.train_trials", "[1, 2, 5, 6]", "--data.split.val_trials", "[3]", "--data.split.test_trials", "[4]",
)  # fmt: skip


def _table(folder: Path, name: str) -> dict[str, dict[str, float]]:
    """The one ``name`` table (``val_metrics.json``) written under ``folder``."""
    found = sorted(folder.rglob(name))
    assert len(found) == 1, f"expected one {name} under {folder}, found {found}"
    return json.loads(found[0].read_text())


def _assert_same_table(ddp: dict[str, dict[str, float]], single: dict[str, dict[str, float]]) -> None:
    """Equal to float32 tolerance: the networks run in float32 on other groupings of the windows into batches."""
    assert ddp.keys() == single.keys()
    for predictor in single:
        assert ddp[predictor].keys() == single[predictor].keys(), predictor
        for key, value in single[predictor].items():
            assert math.isclose(ddp[predictor][key], value, rel_tol=1e-6, abs_tol=1e-12), (predictor, key)


@pytest.fixture(scope="module")
def cnn_run(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quickstart CNN fitted for one short epoch under DDP (then validated and tested there)."""
    work = tmp_path_factory.mktemp("ddp")
    run_cli(cli_args("fit", QUICKSTART, tiny_root, work, "cnn", *SHORT_FIT, *DDP))
    return work


def _validate_alone(config: str, checkpoint: Path, tiny_root: Path, work: Path, *extra: str) -> dict:
    """The validation table of ``checkpoint`` scored by one process."""
    run_cli(cli_args("validate", config, tiny_root, work, "single", "--ckpt_path", str(checkpoint), *SHORT_FIT, *extra))
    return _table(work / "single", "val_metrics.json")


def test_a_cnn_trained_under_ddp_scores_as_one_process(cnn_run: Path, tiny_root: Path) -> None:
    checkpoint = only(cnn_run / "cnn", "best.ckpt")
    single = _validate_alone(QUICKSTART, checkpoint, tiny_root, cnn_run)
    ddp = _table(cnn_run / "cnn", "val_metrics.json")
    _assert_same_table(ddp, single)
    assert single["model"]["pos_mm"] != single["last_command"]["pos_mm"]  # a trained model, not its baseline
    # each trial's report gathers the windows of both ranks: the same counts and errors as one process
    by_trial = {name: _table(cnn_run / name, "val_metrics_by_trial.json") for name in ("cnn", "single")}
    assert by_trial["cnn"].keys() == by_trial["single"].keys() == {"3"}
    assert by_trial["cnn"]["3"]["windows"] == by_trial["single"]["3"]["windows"] == [13.0]
    np.testing.assert_allclose(by_trial["cnn"]["3"]["model"], by_trial["single"]["3"]["model"], rtol=1e-6)
    assert (cnn_run / "cnn" / "lightning_logs" / "version_0" / "test_metrics.json").is_file()
    # every test window predicted once over the two ranks: the table of one process, row for row
    tables = {}
    for name, extra in (("predict_ddp", DDP), ("predict_single", ())):
        run_cli(
            cli_args(
                "predict", QUICKSTART, tiny_root, cnn_run, name, "--ckpt_path", str(checkpoint), *SHORT_FIT, *extra
            )
        )
        tables[name] = np.loadtxt(only(cnn_run / name, "predictions.csv"), delimiter=",", skiprows=1)
    assert tables["predict_ddp"].shape == tables["predict_single"].shape == (11, 10)  # 11 test windows, once each
    np.testing.assert_allclose(tables["predict_ddp"], tables["predict_single"], rtol=1e-6)


def test_a_gru_on_features_trained_under_ddp_scores_as_one_process(cnn_run: Path, tiny_root: Path) -> None:
    encoder = ("--data.frames.encoder_ckpt", str(only(cnn_run / "cnn", "last.ckpt")))
    work = cnn_run / "gru"
    run_cli(cli_args("fit", GRU, tiny_root, work, "ddp", *encoder, *SHORT_FIT, *DDP))
    checkpoint = only(work / "ddp", "best.ckpt")
    _assert_same_table(
        _table(work / "ddp", "val_metrics.json"), _validate_alone(GRU, checkpoint, tiny_root, work, *encoder)
    )


def test_the_ekf_under_ddp_is_one_filter_on_all_ranks_batches(cnn_run: Path, tiny_root: Path) -> None:
    encoder = ("--data.frames.encoder_ckpt", str(only(cnn_run / "cnn", "last.ckpt")))
    work = cnn_run / "kf"
    probe = ("--trainer.callbacks+=probes.FilterSnapshot", "--trainer.callbacks.folder")
    run_cli(cli_args("fit", KF_RMLP, tiny_root, work, "ddp", *encoder, *SHORT_FIT, *DDP, *probe, str(work / "ranks")))
    ranks = [torch.load(work / "ranks" / f"rank{r}.pt") for r in (0, 1)]
    assert ranks[0]["step"] == ranks[1]["step"] == 2
    torch.testing.assert_close(ranks[0]["P"], ranks[1]["P"], rtol=0, atol=1e-12)
    torch.testing.assert_close(ranks[0]["weights"], ranks[1]["weights"], rtol=0, atol=1e-12)

    # one process on batches of 16: each holds exactly the windows of the two ranks' batches of 8 at that step
    alone = (*SHORT_FIT, "--data.loader.batch_size", "16", *probe, str(work / "alone"))
    run_cli(cli_args("fit", KF_RMLP, tiny_root, work, "alone", *encoder, *alone, "--test_after_fit", "false"))
    single = torch.load(work / "alone" / "rank0.pt")
    assert single["step"] == 2
    assert not torch.allclose(single["P"], torch.eye(len(single["P"]), dtype=torch.float64) * single["P"][0, 0])
    torch.testing.assert_close(ranks[0]["P"], single["P"], rtol=1e-7, atol=1e-10)
    torch.testing.assert_close(ranks[0]["weights"], single["weights"], rtol=1e-7, atol=1e-10)

    # the band was calibrated on both ranks' validation windows: the same table as one process
    calibrated = only(work / "ddp", "*-calibrated.ckpt")
    single_table = _validate_alone(KF_RMLP, calibrated, tiny_root, work / "check", *encoder)
    ddp_table = _table(work / "ddp", "val_metrics.json")
    assert "cover95_cal" in ddp_table["model"]
    _assert_same_table(ddp_table, single_table)


def test_an_ensemble_trained_under_ddp_scores_as_one_process(cnn_run: Path, tiny_root: Path) -> None:
    encoder = ("--data.frames.encoder_ckpt", str(only(cnn_run / "cnn", "last.ckpt")))
    work = cnn_run / "ensemble"
    two = ("--model.init_args.members", "2")
    run_cli(cli_args("fit", GRU_ENSEMBLE, tiny_root, work, "ddp", *encoder, *two, *SHORT_FIT, *DDP))
    calibrated = only(work / "ddp", "ensemble-calibrated.ckpt")
    ddp_table = _table(work / "ddp" / "lightning_logs", "val_metrics.json")
    single_table = _validate_alone(GRU_ENSEMBLE, calibrated, tiny_root, work, *encoder, *two)
    _assert_same_table(ddp_table, single_table)
