"""The benchmark command: every row of the quick config end to end on tiny data, re-runs, a killed run, the tables."""

from __future__ import annotations

import csv
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from helpers import REPO

from dlfd_lightning.apps.benchmark.run import BASELINE_NAMES, format_results, load_benchmark
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.datamodules.settings import flatten_settings
from dlfd_lightning.main import main

QUICK = REPO / "configs" / "benchmark" / "quick_synthetic.yaml"
BENCHMARKS = sorted((REPO / "configs" / "benchmark").glob("*.yaml"))


def tiny(root: Path, work: Path, *extra: str) -> list[str]:
    """The quick synthetic benchmark on the tiny data, one seed, a budget of a few batches."""
    return ["benchmark", "--config", str(QUICK), "--out", str(work / "bench"), "--seeds", "[0]",
            "--data.source.root", str(root), "--data.loader.cache_dir", str(work / "cache"),
            "--data.loader.cache_workers", "0",
            "--data.loader.batch_size", "8", "--trainer.max_epochs", "2", "--trainer.limit_train_batches", "2",
            "--trainer.limit_val_batches", "2", *extra]  # fmt: skip


@pytest.mark.parametrize("config", BENCHMARKS, ids=[p.name for p in BENCHMARKS])
def test_every_benchmark_config_loads_with_the_papers_rows(config: Path) -> None:
    bench = load_benchmark(config)
    names = [row.name for row in bench.rows]
    paper = ["LeNet", "AlexNet", "VGG19", "ResNet18", "GoogLeNet", "F-CNN", "LSTM", "GRU", "RNN", "CNN-Ensemble",
             "GRU-Ensemble", "KF-RMLP"]  # fmt: skip
    assert [n for n in names if n in paper] == paper
    assert any(row.blank_images for row in bench.rows), "the blanked-image ablation"
    data = flatten_settings(bench.data)
    assert len(bench.seeds) >= 1 and data["image_size"] and data["sample_stride"] >= 1


@pytest.mark.slow  # the command end to end: every row of the quick benchmark trained
def test_the_quick_benchmark_end_to_end_on_tiny_data(
    tiny_root: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    main(tiny(tiny_root, tmp_path))
    out = tmp_path / "bench"
    bench = load_benchmark(QUICK)
    with (out / "results.csv").open() as file:
        lines = list(csv.DictReader(file))
    models = {row.name for row in bench.rows}
    assert {line["model"] for line in lines} == models | set(BASELINE_NAMES)
    for name in models:  # every row at every reported step of its horizon, with its time and size
        mine = [line for line in lines if line["model"] == name]
        steps = [int(line["step"]) for line in mine]
        assert steps == ([1] if name == "KF-RMLP" else [1, 5, 10]), name
        assert all(float(line["pos_mm"]) > 0 and float(line["fit_s"]) > 0 and int(line["params"]) > 0 for line in mine)
        assert all(float(line["infer_ms"]) > 0 for line in mine), name
    banded = {line["model"] for line in lines if line["cover95_cal"]}
    assert banded == {"CNN-Ensemble", "GRU-Ensemble", "KF-RMLP"}
    table = (out / "results.md").read_text()
    assert "**feed-forward models**" in table and "**recurrent models**" in table
    assert all(f"| {name} |" in table for name in models | set(BASELINE_NAMES))
    plots = {p.name for p in (out / "plots").iterdir()}
    assert {"error_by_horizon.png", "error_by_horizon_relative.png"} <= plots
    banded = ("trajectory_cnn_ensemble_trial", "trajectory_gru_ensemble_trial", "trajectory_kf_rmlp_trial")
    assert any(p.startswith(banded) for p in plots)  # the best row with a band, beside the best row
    assert {"CNN-Ensemble_s0_error_by_size.png", "GRU-Ensemble_s0_error_by_size.png"} <= plots
    # a banded row's checkpoint is the calibrated one its tables scored (and its trajectory plot draws)
    for slug in ("cnn_ensemble", "gru_ensemble", "kf_rmlp"):
        assert json.loads((out / "rows" / f"{slug}-s0.json").read_text())["checkpoint"].endswith("-calibrated.ckpt")
    # the recurrent rows read the F-CNN row's features: its best checkpoint of the same seed
    gru = yaml.safe_load((out / "runs" / "gru-s0" / "config.yaml").read_text())
    assert gru["data"]["frames"]["encoder_ckpt"].startswith(str(out / "runs" / "f_cnn-s0"))  # the grouped form
    gru_data = flatten_settings(gru["data"])
    assert gru_data["window"] == 5 and gru_data["image_size"] == [32, 40]

    finished = {p.name: p.stat().st_mtime_ns for p in (out / "rows").iterdir()}
    predicted = sorted(out.rglob("predictions.csv"))
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="dlfd_lightning.apps.benchmark.run"):
        main(tiny(tiny_root, tmp_path))  # a re-run trains nothing
    assert caplog.text.count("done in an earlier run") == len(bench.rows)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "rows").iterdir()} == finished
    assert sorted(out.rglob("predictions.csv")) == predicted  # nor predicts again for the plots
    with pytest.raises(SystemExit) as exc:  # rows of other rules are not mixed in
        main(tiny(tiny_root, tmp_path, "--data.windows.sample_stride", "2"))
    assert exc.value.code == 2


@pytest.mark.slow  # the command in a subprocess, killed and run again
def test_a_killed_benchmark_resumes_at_the_row_it_was_on(tiny_root: Path, tmp_path: Path) -> None:
    args = tiny(tiny_root, tmp_path, "--only", "[LeNet, AlexNet]")
    env = {**os.environ, "PYTHONPATH": str(REPO / "tests")}
    second = tmp_path / "bench" / "runs" / "alexnet-s0"
    with subprocess.Popen([sys.executable, "-m", "dlfd_lightning", *args], env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL, start_new_session=True) as process:  # fmt: skip
        deadline = time.monotonic() + 300
        while not list(second.rglob("last.ckpt")) and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        os.killpg(process.pid, signal.SIGKILL)  # inside the second row: its first epoch is written
    assert (tmp_path / "bench" / "rows" / "lenet-s0.json").is_file()
    killed_mid_row = not (tmp_path / "bench" / "rows" / "alexnet-s0.json").is_file()
    done = subprocess.run([sys.executable, "-m", "dlfd_lightning", *args], env=env, capture_output=True, text=True,
                          timeout=600, check=True)  # fmt: skip
    assert "LeNet seed 0 done in an earlier run" in done.stderr
    if killed_mid_row:  # it went on from the killed row's newest epoch
        assert "AlexNet seed 0 resumes from" in done.stderr
    assert (tmp_path / "bench" / "rows" / "alexnet-s0.json").is_file()


def test_a_difference_smaller_than_the_spread_is_not_significant() -> None:
    def run(name: str, seed: int, pos: float) -> dict[str, object]:
        model = {"MAE": 0.1, "AE": 0.01, "MSE": 0.001, "E>0.01": 5.0, "pos_mm": pos}
        baselines = {b: {"MAE": 0.1, "AE": 0.01, "MSE": 0.001, "E>0.01": 5.0, "pos_mm": 1.0} for b in BASELINE_NAMES}
        return {"name": name, "table": "feed-forward", "seed": seed, "fit_s": 1.0, "params": 10,
                "test": {"model": model, **baselines}}  # fmt: skip

    runs = [run("close", 0, 0.98), run("close", 1, 1.04), run("far", 0, 0.80), run("far", 1, 0.82)]
    table = format_results(runs, [1])
    close = next(line for line in table.splitlines() if line.startswith("| close |"))
    far = next(line for line in table.splitlines() if line.startswith("| far |"))
    assert "1.01 ± 0.042 (n.s.)" in close and "(n.s.)" not in far and "0.81 ± 0.014" in far


def test_bad_benchmark_configs_are_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    for content, message in (
        ({"rows": []}, "no rows"),
        ({"rows": [{"name": "A"}]}, "row 1: needs a name and a model section"),
        ({"rows": [{"name": "A", "model": {}, "encoder": "B"}]}, "its encoder row 'B' must come before it"),
        ({"rows": [{"name": "A", "model": {}, "table": "other"}]}, "table must be one of"),
        ({"rows": [{"name": "A", "model": {}}], "budget": 1}, r"unknown key\(s\) \['budget'\]"),
        (
            {"rows": [{"name": "A", "model": {}, "data": {"frames": {"image_size": [8, 8]}}}]},
            r"\['image_size'\] are the",
        ),
        (
            {"rows": [{"name": "A", "model": {}, "data": {"image_size": [8, 8]}}]},
            "write image_size as frames.image_size",
        ),
        ({"data": {"root": "x"}, "rows": [{"name": "A", "model": {}}]}, r"data: .* 1\.0: write root as source\.root"),
    ):
        bad.write_text(yaml.safe_dump(content))
        with pytest.raises(DatasetError, match=message):
            load_benchmark(bad)
