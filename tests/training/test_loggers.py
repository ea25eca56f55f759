"""TensorBoard by default, CSV beside it: a fit's scalars in both, the validation plots as images every epoch."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from helpers import ONE_SHORT_EPOCH, QUICKSTART, cli_args, only
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from dlfd_lightning.main import main


def _events(folder: Path) -> dict[str, EventAccumulator]:
    out = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        events = EventAccumulator(str(path), size_guidance={"images": 0, "scalars": 0})
        events.Reload()
        out[path.name] = events
    return out


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_a_fit_logs_to_tensorboard_and_csv_in_one_folder_with_the_plots_as_images(
    tiny_root: Path, tmp_path: Path, recwarn: pytest.WarningsRecorder
) -> None:
    epochs = ["--trainer.max_epochs", "2", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "2",
              "--trainer.log_every_n_steps", "1"]  # fmt: skip
    main(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "run", *epochs, "--data.windows.horizon", "3"))
    folder = only(tmp_path / "run", "metrics.csv").parent
    assert (
        folder == tmp_path / "run" / "lightning_logs" / "version_0" and (folder / "checkpoints" / "best.ckpt").is_file()
    )
    fit = next(iter(_events(folder).values()))  # the fit's writer (validate and test after it add their own)
    assert "train/loss" in fit.Tags()["scalars"] and "val/model/AE" in fit.Tags()["scalars"]
    for tag in ("val/error_by_trial", "val/error_by_horizon"):
        images = fit.Images(tag)
        assert [image.step for image in images] == [2, 4]  # one per validation epoch, at the trainer's step
        assert images[0].width > 100 and images[0].height > 100
    # the two loggers share the folder without CSV's warning that it deletes earlier logs there
    assert not [w for w in recwarn if "exists and is not empty" in str(w.message)]
    rows = list(csv.DictReader((folder / "metrics.csv").open()))
    # both epochs, and the validation after the fit (test_after_fit) at the epoch count
    assert {row["epoch"] for row in rows if row.get("val/model/AE")} == {"0", "1", "2"}


def test_a_configured_logger_replaces_the_default(tiny_root: Path, tmp_path: Path) -> None:
    main(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "run", *ONE_SHORT_EPOCH, "--trainer.logger", "false"))
    assert not list((tmp_path / "run").rglob("events.out.tfevents.*"))
    assert not list((tmp_path / "run").rglob("metrics.csv"))
