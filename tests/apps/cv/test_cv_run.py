"""``cv`` end to end on the tiny data: no held-out trial reaches its fold, a killed fold resumes.

Slow: every fold trains an encoder and a recurrent head through the real CLI.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch
import yaml
from helpers import REPO

from dlfd_lightning.apps.cv.config import outer_folds, predictions_path
from dlfd_lightning.apps.runs import read_row
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.evaluation.out_of_fold import Predictions
from dlfd_lightning.io.checkpoints import read_checkpoint
from dlfd_lightning.main import main

pytestmark = pytest.mark.slow

TRIALS, FOLDS = list(range(1, 7)), 3


def cv_args(root: Path, out: Path, *extra: str, cache: Path | None = None) -> list[str]:
    """A two-stage cross-validation on the tiny data: the synthetic GRU over the quickstart F-CNN's features.

    The caches live beside ``out`` unless given, not in it: a copy of the folder is the same cross-validation.
    """
    return [
        "cv", "--config", str(REPO / "configs" / "synthetic" / "gru.yaml"),
        "--encoder_config", str(REPO / "configs" / "quickstart.yaml"),
        "--folds", str(FOLDS), "--val_trials", "1", "--trials", "1-6", "--out", str(out),
        "--data.source.root", str(root), "--data.loader.cache_dir", str(cache or out.parent / "cache"),
        "--data.loader.cache_workers", "0", "--data.frames.image_size", "[24, 32]", "--data.loader.batch_size", "8",
        "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1",
        *extra,
    ]  # fmt: skip


def move_arm(root: Path, trial: int) -> None:
    """Change a trial's kinematics: both arms' positions and the joints, every sample."""
    path = root / "Data" / str(trial) / "Data.mat"
    cells = scipy.io.loadmat(str(path))["Data"]
    for t in range(cells.shape[1]):
        for value in cells[0, t][0]:
            if value.shape == (4, 4):
                value[:3, 3] += 0.5 * np.sin(t)  # the rotation kept orthonormal
            elif value.shape == (6, 1):
                value += 0.01
    scipy.io.savemat(str(path), {"Data": cells})


def weights(out: Path, fold: int, row: str) -> dict[str, torch.Tensor]:
    record = read_row(out, f"fold-{fold}-{row}")
    assert record is not None
    return dict(read_checkpoint(record["checkpoint"])["state_dict"])


@pytest.fixture(scope="module")
def first_run(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cv") / "a"
    main(cv_args(tiny_root, out))
    return out


def test_the_report_covers_every_trial_once(first_run: Path) -> None:
    text = (first_run / "cv.md").read_text()
    assert "| 1 | model |" in text and "| 1 | last_command |" in text
    for trial in TRIALS:
        assert f"\n| {trial} |" in text
    for k in range(FOLDS):
        encoder = read_row(first_run, f"fold-{k}-encoder")
        assert encoder is not None
        # the fold's model read its own encoder's features, not another fold's or the recipe's
        config = yaml.safe_load((first_run / f"fold-{k}" / "model" / "config.yaml").read_text())
        assert config["data"]["frames"]["encoder_ckpt"] == encoder["checkpoint"]
        assert encoder["checkpoint"].startswith(str(first_run / f"fold-{k}" / "encoder"))
    assert (first_run / "cv_change_by_trial.png").is_file()


def test_a_held_out_trial_never_reaches_its_fold(first_run: Path, tiny_root: Path, tmp_path: Path) -> None:
    held = outer_folds(TRIALS, FOLDS, 0)[0]
    changed = Path(shutil.copytree(tiny_root, tmp_path / "changed"))
    move_arm(changed, held[0])
    out = tmp_path / "b"
    main(cv_args(changed, out))
    for row in ("encoder", "model"):
        a, b = weights(first_run, 0, row), weights(out, 0, row)
        assert a.keys() == b.keys()
        for key in a:  # bit for bit: training, validation, statistics and early stopping never saw the trial
            assert torch.equal(a[key], b[key]), f"fold 0 {row}: {key} differs"
    val_a = Predictions.load(predictions_path(first_run, 0, "model", "val"))
    val_b = Predictions.load(predictions_path(out, 0, "model", "val"))
    np.testing.assert_array_equal(val_a.poses["model"], val_b.poses["model"])
    # the change did reach the data: the held-out trial's labels differ, and a fold that trained on it differs
    test_a = Predictions.load(predictions_path(first_run, 0, "model", "test")).select([held[0]])
    test_b = Predictions.load(predictions_path(out, 0, "model", "test")).select([held[0]])
    assert not np.array_equal(test_a.true, test_b.true)
    other = next(k for k, trials in enumerate(outer_folds(TRIALS, FOLDS, 0)) if held[0] not in trials)
    trained_on_it = weights(out, other, "model")
    assert any(not torch.equal(v, trained_on_it[k]) for k, v in weights(first_run, other, "model").items())


def test_a_killed_fold_resumes_and_finished_folds_are_kept(
    first_run: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = Path(shutil.copytree(first_run, tmp_path / "killed"))
    report = (out / "cv.md").read_text()
    kept = (out / "rows" / "fold-0-model.json").stat().st_mtime_ns
    # killed after fold 1's model saved its last epoch, before its row and predictions were written
    (out / "rows" / "fold-1-model.json").unlink()
    for stage in ("val", "test"):
        predictions_path(out, 1, "model", stage).unlink()
    (out / "cv.md").unlink()
    with caplog.at_level(logging.INFO, logger="dlfd_lightning"):
        main(cv_args(tiny_root_of(first_run), out, cache=first_run.parent / "cache"))
    assert "cv: fold-1 model resumes from" in caplog.text
    assert "fold-1 model done in an earlier run" not in caplog.text
    assert "fold-1 encoder done in an earlier run, kept" in caplog.text
    assert (out / "rows" / "fold-0-model.json").stat().st_mtime_ns == kept
    assert (out / "cv.md").read_text() == report  # the same model, the same figures


def tiny_root_of(out: Path) -> Path:
    """The data root a finished cross-validation ran on (from its claim)."""
    import json

    claim = json.loads((out / "cv.json").read_text())
    return Path(claim["config"]["data"]["source"]["root"])


def test_another_recipe_in_the_same_folder_is_refused(
    first_run: Path, tiny_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(cv_args(tiny_root, first_run, "--seed", "1"))
    assert exit_info.value.code == 2
    assert "holds a cross-validation measured with other seed" in capsys.readouterr().err


def test_a_stage_2_variant_reads_the_folds_encoders(first_run: Path, tiny_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "variant"
    main(cv_args(tiny_root, out, "--encoders_from", str(first_run), "--model.init_args.hidden", "[8]"))
    assert not (out / "rows" / "fold-0-encoder.json").exists()  # no encoder trained
    for k in range(FOLDS):
        config = yaml.safe_load((out / f"fold-{k}" / "model" / "config.yaml").read_text())
        encoder = read_row(first_run, f"fold-{k}-encoder")
        assert encoder is not None and config["data"]["frames"]["encoder_ckpt"] == encoder["checkpoint"]
    assert (out / "cv.md").is_file()
    with pytest.raises(DatasetError, match="its folds differ"):
        run_cv_args(cv_args(tiny_root, tmp_path / "other", "--encoders_from", str(first_run), "--seed", "1"))


def run_cv_args(args: list[str]) -> None:
    """The command's own code, its errors raised rather than printed."""
    from dlfd_lightning.commands.cv import run

    run(args[1:])


def test_a_forward_cv_trains_on_the_past_and_scores_the_rule_its_fits_ship(tiny_root: Path, tmp_path: Path) -> None:
    recipe = yaml.safe_load((REPO / "configs" / "synthetic" / "gru.yaml").read_text())
    recipe["online"] = "adapt_gate"  # every fold's fit chooses it on the fold's validation trials and keeps it
    config = tmp_path / "gru_adapt_gate.yaml"
    config.write_text(yaml.safe_dump(recipe))
    out = tmp_path / "forward"
    args = cv_args(tiny_root, out, "--scheme", "forward", "--first", "2", "--block", "2")
    args[args.index("--config") + 1] = str(config)
    main(args)
    text = (out / "cv.md").read_text()
    assert "Forward in time: trials 1-6" in text and "| 5-6 | shipped |" in text
    for k, block in enumerate(([3, 4], [5, 6])):
        run = yaml.safe_load((out / f"fold-{k}" / "model" / "config.yaml").read_text())
        split = run["data"]["split"]
        assert split["test_trials"] == block and max(split["train_trials"] + split["val_trials"]) < block[0]
        assert split["val_trials"] == [block[0] - 1]  # the newest earlier trial validates
        record = read_row(out, f"fold-{k}-model")
        assert record is not None
        rule = json.loads((out / "predictions" / f"fold-{k}-model-online.json").read_text())
        assert rule["kind"] == "adapt_gate"
    from dlfd_lightning.apps.cv.config import CrossValidation
    from dlfd_lightning.apps.cv.report import collect

    cv = CrossValidation(config={}, encoder=None, trials=tuple(TRIALS), folds=2, seed=0, val_trials=1, blank=False,
                         out=out, source="x", scheme="forward", block=2, first=2)  # fmt: skip
    pred = collect(cv).pred
    # what the fits shipped is what cv chooses on the same validation windows: the adaptation, then the gate
    np.testing.assert_allclose(pred.poses["shipped"], pred.poses["adapted_gated"], rtol=0, atol=1e-9)
