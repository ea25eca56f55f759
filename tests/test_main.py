from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import ONE_SHORT_EPOCH, QUICKSTART, cli_args, make_datamodule

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.datamodules.settings import Split
from dlfd_lightning.io.format import CHECKPOINT_FORMAT
from dlfd_lightning.main import LIGHTNING_SUBCOMMANDS, SUBCOMMANDS, VERBS, main
from dlfd_lightning.tasks.regression import CNNRegressionTask
from dlfd_lightning.training.cli import build_cli

REPO = Path(__file__).resolve().parents[1]


def _args(sub: str, root: Path, tmp_path: Path, *extra: str) -> list[str]:
    return cli_args(sub, QUICKSTART, root, tmp_path, "out", *extra)


@pytest.mark.slow
def test_help_runs_as_a_module_and_lists_every_subcommand() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "dlfd_lightning", "--help"], capture_output=True, text=True, check=True, cwd=REPO
    )
    lines = out.stdout.splitlines()
    listed = [line.split()[0] for line in lines if line.startswith("  ") and line[2] != " " and line[2:4] != "--"]
    assert listed == [*LIGHTNING_SUBCOMMANDS, *SUBCOMMANDS]
    assert "__main__" not in out.stdout and out.stderr == ""
    for sub in SUBCOMMANDS:  # every one answers its own --help, under the package's name
        help_ = subprocess.run([sys.executable, "-m", "dlfd_lightning", sub, "--help"], capture_output=True, text=True)
        assert help_.returncode == 0 and f"python -m dlfd_lightning {sub}" in help_.stdout, sub
    fit = subprocess.run([sys.executable, "-m", "dlfd_lightning", "fit", "--help"], capture_output=True, text=True)
    assert fit.returncode == 0 and "usage: python -m dlfd_lightning" in fit.stdout


@pytest.mark.slow
def test_a_fit_from_the_shell_prints_each_line_once(tiny_root: Path, tmp_path: Path) -> None:
    # as a user runs it: the package's own logs and Lightning's tables, each once, and no warning of ours
    args = cli_args("fit", QUICKSTART, tiny_root, tmp_path, "shell", "--trainer.fast_dev_run", "true")
    args += ["--trainer.enable_progress_bar", "true"]  # the bars too: on stderr, never between the tables
    run = subprocess.run([sys.executable, "-m", "dlfd_lightning", *args], capture_output=True, text=True, cwd=REPO)
    assert run.returncode == 0, run.stderr[-2000:]
    printed = run.stdout + run.stderr
    assert printed.count("test trials: paper metrics") == 1
    assert printed.count("writing") <= 1 and "INFO: " not in printed
    assert "LightningCLI's args parameter" not in printed
    assert "test trials: paper metrics" in run.stdout and "trials: train" in run.stderr  # results / logs
    assert "Epoch 0" in run.stderr and "Epoch 0" not in run.stdout


def test_the_help_lists_every_sub_verb_and_the_version_prints(capsys: pytest.CaptureFixture[str]) -> None:
    from dlfd_lightning import __version__
    from dlfd_lightning.commands import export, zoo

    main(["--help"])
    listed = [line.split()[:2] for line in capsys.readouterr().out.splitlines() if line.startswith("      ")]
    assert listed == [[sub, verb] for sub, verbs in VERBS.items() for verb in verbs]
    for sub, module in (("export", export), ("zoo", zoo)):  # each listed verb is one its parser takes
        for verb in VERBS[sub]:
            with pytest.raises(SystemExit) as exit_:
                module.run([verb, "--help"])
            assert exit_.value.code == 0, (sub, verb)
            assert f"{sub} {verb}" in capsys.readouterr().out
    main(["--version"])
    assert capsys.readouterr().out == f"dlfd_lightning {__version__}\n"


def test_an_unknown_subcommand_is_one_error_with_a_did_you_mean(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["fitt"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("error: invalid choice: 'fitt'") and err[1:] == [
        "did you mean fit?",
        "run `python -m dlfd_lightning --help` for the options",
    ]


def test_a_fit_prints_no_warning_of_the_package(
    tiny_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, recwarn: pytest.WarningsRecorder
) -> None:
    # as from a shell: sys.argv holds the command line, and the package hands LightningCLI its part of it
    epoch = ("--trainer.max_epochs", "1", "--trainer.limit_train_batches", "1", "--trainer.limit_val_batches", "1")
    args = cli_args("fit", QUICKSTART, tiny_root, tmp_path, "w", *epoch, "--test_after_fit", "false")
    monkeypatch.setattr(sys, "argv", ["dlfd_lightning", *args])
    main(args)
    ours = [
        str(w.message)
        for w in recwarn
        if "LightningCLI's args parameter" in str(w.message) or "dlfd_lightning" in w.filename
    ]
    assert ours == []


def test_a_fast_dev_run_fit_raises_no_warning_and_prints_no_tip_or_repeated_notice(
    tiny_root: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    recwarn: pytest.WarningsRecorder,
    capfd: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    # any warning at all fails here, the third parties' included: a new one is silenced at its source
    # (dlfd_lightning.core.quiet) or fixed, not left for every user to read at every fit
    args = cli_args("fit", QUICKSTART, tiny_root, tmp_path, "quiet", "--trainer.fast_dev_run", "true")
    monkeypatch.setattr(sys, "argv", ["dlfd_lightning", *args])
    with caplog.at_level("INFO"):
        main(args)
    assert [f"{w.filename}:{w.lineno}: {w.message}" for w in recwarn] == []
    printed = capfd.readouterr()
    assert "Tip:" not in printed.out + printed.err + caplog.text
    assert caplog.text.count("trials: train") == 1  # the split, once a fit rather than at every stage
    # the results on stdout, the logs on stderr: `> results.txt` keeps the tables alone
    assert "test trials: paper metrics" in printed.out and "test trials: paper metrics" not in printed.err
    assert "trials: train" not in printed.out


def test_fit_then_test_prints_the_model_beside_the_baselines(
    tiny_root: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level("INFO"):
        main(_args("fit", tiny_root, tmp_path, "--trainer.max_epochs", "1"))
    # test_after_fit scored the best checkpoint on the validation trials too, and printed that table once
    assert caplog.text.count("validation trials: paper metrics") == 1
    last = caplog.records[-1].getMessage()  # the run's last line names the folder its tables went to
    assert last.startswith("run folder: ") and (Path(last.removeprefix("run folder: ")) / "val_metrics.json").is_file()
    val = json.loads(next((tmp_path / "out").rglob("val_metrics.json")).read_text())
    assert set(val) == {"model", "persistence", "constant_velocity", "last_command"}
    assert val["model"]["AE"] > 0
    caplog.clear()
    ckpt = next((tmp_path / "out").rglob("last.ckpt"))
    saved = torch.load(ckpt, map_location="cpu", weights_only=False)
    # the checkpoint carries what rebuilds and runs the model
    assert saved["dlfd_format"] == CHECKPOINT_FORMAT
    assert bool(saved["state_dict"]["normalizer.fitted"])
    assert saved["hyper_parameters"]["spec"]["views"] == ["p1_left", "p2_left"]
    assert saved["hyper_parameters"]["spec"]["image_size"] == [24, 32]
    with caplog.at_level("INFO"):
        main(_args("test", tiny_root, tmp_path, "--ckpt_path", str(ckpt)))
    assert all(name in caplog.text for name in ("persistence", "constant_velocity", "last_command"))
    assert caplog.records[-1].getMessage().startswith("run folder: ")
    metrics = json.loads(next((tmp_path / "out").rglob("test_metrics.json")).read_text())
    assert set(metrics) == {"model", "persistence", "constant_velocity", "last_command"}
    assert metrics["persistence"]["pos_mm"] > 0


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_a_checkpoint_refuses_other_views(tiny_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    main(_args("fit", tiny_root, tmp_path, "--trainer.max_epochs", "1"))
    ckpt = next((tmp_path / "out").rglob("last.ckpt"))
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(_args("test", tiny_root, tmp_path, "--data.source.views", "[p2_left, p1_left]", "--ckpt_path", str(ckpt)))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "views: model ['p1_left', 'p2_left'], data ['p2_left', 'p1_left']" in err and "Traceback" not in err


def test_user_mistakes_get_one_clear_message(
    tiny_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(_args("fit", tmp_path / "nowhere", tmp_path, "--data.synthetic.trials", "0"))
    assert exc.value.code == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(_args("fit", tiny_root, tmp_path, "--data.source.views", "[p1_left, p3_left]"))
    assert exc.value.code == 2
    assert "views ['p3_left'] have no video" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(_args("fit", tiny_root, tmp_path, "--model.init_args.no_such_option", "3"))
    assert exc.value.code != 0
    assert "no_such_option" in capsys.readouterr().err


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_predict_writes_a_table_of_poses(tiny_root: Path, tmp_path: Path) -> None:
    main(_args("fit", tiny_root, tmp_path, "--trainer.max_epochs", "1", "--test_after_fit", "false"))
    ckpt = next((tmp_path / "out").rglob("last.ckpt"))
    out = tmp_path / "pred.csv"
    main(
        _args(
            "predict",
            tiny_root,
            tmp_path,
            "--ckpt_path",
            str(ckpt),
            "--trainer.callbacks+=dlfd_lightning.training.callbacks.PredictionWriter",
            f"--trainer.callbacks.path={out}",
        )
    )
    rows = list(csv.reader(out.open()))
    assert rows[0] == ["trial", "t", "step", "qx", "qy", "qz", "qw", "x", "y", "z"]
    body = [[float(v) for v in r] for r in rows[1:]]
    assert [r[:3] for r in body] == sorted(r[:3] for r in body) and {r[2] for r in body} == {1.0}
    # one row per test window, in trial and sample order, each the model's pose for that window
    task = CNNRegressionTask.load_from_checkpoint(ckpt, map_location="cpu").eval()
    dm = make_datamodule(  # the quickstart's windows and state
        root=str(tiny_root),
        image_size=(24, 32),
        include_velocity=True,
        command_history=3,
        cache_dir=str(tmp_path / "cache"),
        cache_workers=0,
    )
    dm.setup("predict")
    windows = dm.datasets["test"]
    assert len(body) == len(windows)
    batch = windows.__getitems__(list(range(len(windows))))
    with torch.no_grad():
        expected = task.predict_pose(batch, task(batch))[:, 0]  # (S, 7): the one horizon step
    order = sorted(range(len(windows)), key=lambda i: (int(batch["trial"][i]), int(batch["t"][i])))
    assert [r[:2] for r in body] == [[float(batch["trial"][i]), float(batch["t"][i])] for i in order]
    np.testing.assert_allclose([r[3:] for r in body], expected[order].numpy(), rtol=1e-6, atol=1e-9)
    assert all(abs(sum(v * v for v in r[3:7]) - 1) < 1e-6 for r in body)  # unit quaternions


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_predict_writes_the_splits_asked_for_and_says_which(
    tiny_root: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    split = ("--data.split.train_trials", "[1, 2, 3]", "--data.split.val_trials", "[4]")
    split += ("--data.split.test_trials", "[5, 6]")
    main(_args("fit", tiny_root, tmp_path, *split, *ONE_SHORT_EPOCH, "--test_after_fit", "false"))
    ckpt = next((tmp_path / "out").rglob("last.ckpt"))
    out = tmp_path / "pred.csv"
    writer = (
        "--trainer.callbacks+=dlfd_lightning.training.callbacks.PredictionWriter",
        f"--trainer.callbacks.path={out}",
    )
    with caplog.at_level("INFO"):
        main(_args("predict", tiny_root, tmp_path, *split, "--ckpt_path", str(ckpt), *writer,
                   "--data.split.predict", "[val, test]"))  # fmt: skip
    rows = list(csv.reader(out.open()))[1:]
    assert {int(float(r[0])) for r in rows} == {4, 5, 6}  # every window of both splits, none of train
    assert f"wrote {out}: one row per window and horizon step of val (trials [4]), test (trials [5, 6])" in caplog.text
    with pytest.raises(DatasetError, match=r"split.predict must name train, val or test, each once"):
        Split(predict=("test", "tset"))


def test_the_checkpoints_statistics_win_at_test_time(tiny_root: Path, tmp_path: Path) -> None:
    fit_split = ("--data.split.train_trials", "[1, 2, 3]", "--data.split.val_trials", "[4]")
    fit_split += ("--data.split.test_trials", "[5, 6]")
    test_split = ("--data.split.train_trials", "[4, 5, 6]", "--data.split.val_trials", "[1]")
    test_split += ("--data.split.test_trials", "[2, 3]")
    epoch = ("--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--test_after_fit", "false")
    fit_args = cli_args("fit", QUICKSTART, tiny_root, tmp_path, "a", *fit_split, *epoch)
    build_cli(fit_args)
    ckpt = next((tmp_path / "a").rglob("last.ckpt"))
    saved = torch.load(ckpt, map_location="cpu", weights_only=True)["state_dict"]

    cli = build_cli(cli_args("test", QUICKSTART, tiny_root, tmp_path, "b", *test_split, "--ckpt_path", str(ckpt)))
    data_stats = cli.datamodule.statistics(cli.model.residual_to)
    for name in ("pose_mean", "pose_std", "state_mean", "residual_std"):
        ours = getattr(cli.model.normalizer, name)
        torch.testing.assert_close(ours, saved[f"normalizer.{name}"], rtol=0, atol=0)
        assert not np.allclose(ours.numpy(), data_stats[name]), name  # the other split's would differ

    # the printed persistence row: this split's test windows in the CHECKPOINT's label z-units
    table = json.loads(next((tmp_path / "b").rglob("test_metrics.json")).read_text())
    windows = cli.datamodule.datasets["test"]
    batch = windows.__getitems__(list(range(len(windows))))
    mean, std = saved["normalizer.pose_mean"].numpy(), saved["normalizer.pose_std"].numpy()
    safe = np.where(std > 1e-9, std, 1.0)
    z = lambda pose: np.where(std > 1e-9, (pose.numpy() - mean) / safe, 0.0)  # noqa: E731
    expected = np.abs(z(batch[K.CURRENT_POSE]) - z(batch[K.NEXT_POSE][:, 0])).mean()
    assert table["persistence"]["AE"] == pytest.approx(expected, rel=1e-6)
