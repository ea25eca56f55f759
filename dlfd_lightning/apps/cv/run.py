"""``python -m dlfd_lightning cv``: a recipe cross-validated by trial, every trial scored once, out of fold.

The trials (default: every trial under the root) are drawn into ``folds`` disjoint outer folds. For fold k
the held-out trials are the test split and never seen before it is scored; the fold's validation trials
(early stopping, the band's calibration) are drawn from its own training trials, and so are the normalisation
statistics. A two-stage recipe (a frozen encoder's features) retrains its encoder inside each fold from the
encoder's own recipe: the zoo's encoder saw trials that are held out in some fold. Every run is the command
line's ``fit`` in ``<out>/fold-<k>/<row>/``:

- ``encoder``: stage 1 on the fold's split (two-stage recipes only; ``--encoders_from DIR`` reads each fold's
  from an earlier cross-validation of the same folds instead, so a stage-2 variant trains its heads alone);
- ``model``: the recipe, its encoder this fold's;
- ``blank``: the recipe on zero frames (or zero features), the images' ablation (``--blank``).

After each run, every window of the fold's validation and held-out trials is predicted once
(``<out>/predictions/fold-<k>-<row>-{val,test}.npz``: the model's poses, the band's std, the baselines' poses
and the labels; ``fold-<k>-<row>-online.json``: the online rule the fit shipped), and every figure is computed
from these files (:mod:`~dlfd_lightning.apps.cv.report`). A finished run (``<out>/rows/fold-<k>-<row>.json``)
is kept on a re-run; a killed one resumes from its newest epoch (an ensemble member by member).
"""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path
from typing import Any

from dlfd_lightning.apps.cv.config import STAGES, CrossValidation, predictions_path, rule_path
from dlfd_lightning.apps.cv.report import write_report
from dlfd_lightning.apps.runs import claim, fit_run, read_row, write_row, write_text
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.datamodules.settings import flatten_settings, group_settings
from dlfd_lightning.evaluation.out_of_fold import Predictions
from dlfd_lightning.io.checkpoints import load_task
from dlfd_lightning.training.predicting import predict_loader

log = logging.getLogger(__name__)


def fold_config(recipe: dict[str, Any], split: dict[str, list[int]], folder: Path, **data: Any) -> dict[str, Any]:
    """One run's fit config: the recipe with the fold's split, ``data``'s flat settings and its folder."""
    config = copy.deepcopy(recipe)
    flat = {**flatten_settings(config["data"]), **split, **data}
    config["data"] = group_settings(flat, strict=False)
    config["trainer"] = {**config["trainer"], "default_root_dir": str(folder), "enable_progress_bar": False}
    config["test_after_fit"] = True
    config.setdefault("seed_everything", 0)
    return config


def predict_windows(task: Any, data: dict[str, Any]) -> dict[str, Predictions]:
    """Every window of the validation and test trials of ``data``, predicted by ``task`` (its raw model)."""
    datamodule = DLfDDataModule.from_config(data)
    datamodule.prepare_data()
    datamodule.setup("fit")
    datamodule.setup("test")
    loaders = {"val": datamodule.val_dataloader(), "test": datamodule.test_dataloader()}
    return {stage: predict_loader(task, loader) for stage, loader in loaders.items()}


def _run(cv: CrossValidation, fold: int, row: str, config: dict[str, Any]) -> dict[str, Any]:
    """Fit one run of a fold (or keep the finished one) and predict its windows; its row."""
    key = f"fold-{fold}-{row}"
    done = read_row(cv.out, key)
    if done is None:
        log.info("cv: fold-%d (%d of %d), %s", fold, fold + 1, cv.folds, row)
        done = {"fold": fold, "row": row, **fit_run(config, cv.out / f"fold-{fold}" / row, f"cv: fold-{fold} {row}")}
        write_row(cv.out, key, done)
    else:
        log.info("cv: fold-%d %s done in an earlier run, kept", fold, row)
    paths = [predictions_path(cv.out, fold, row, stage) for stage in STAGES]
    rule = rule_path(cv.out, fold, row)
    if not all(p.is_file() for p in [*paths, rule]):
        paths[0].parent.mkdir(parents=True, exist_ok=True)
        task = load_task(done["checkpoint"]).eval()
        for stage, pred in predict_windows(task, config["data"]).items():
            pred.save(predictions_path(cv.out, fold, row, stage))
        write_text(rule, json.dumps(task.online_rule().as_dict(), indent=1))  # what the fold's fit shipped
    return done


def borrowed_encoder(cv: CrossValidation, fold: int) -> str:
    """The checkpoint of fold ``fold``'s encoder in the cross-validation ``cv.encoders_from``.

    Raises:
        DatasetError: If that folder is not a cross-validation of the same folds, or the fold's encoder has
            not finished there.
    """
    source = Path(cv.encoders_from or "")
    claim_path = source / "cv.json"
    if not claim_path.is_file():
        raise DatasetError(f"--encoders_from {source}: no cross-validation there (no cv.json)")
    earlier = json.loads(claim_path.read_text())
    differs = [k for k, v in cv.folds_of().items() if earlier.get(k) != v]
    if differs:
        raise DatasetError(f"--encoders_from {source}: its folds differ ({', '.join(differs)}; see {claim_path})")
    row = read_row(source, f"fold-{fold}-encoder")
    if row is None:
        raise DatasetError(f"--encoders_from {source}: fold {fold}'s encoder has not finished there")
    return str(row["checkpoint"])


def run_cv(cv: CrossValidation) -> list[dict[str, Any]]:
    """Run every fold's runs not yet finished, predict their windows, then write the report; returns the rows.

    Raises:
        DatasetError: If the output folder holds rows of another cross-validation.
    """
    claim(cv.out, "cv.json", cv.settings(), "a cross-validation")
    rows: list[dict[str, Any]] = []
    for fold in cv.held_out():
        split = cv.split(fold)
        folder = cv.out / f"fold-{fold}"
        extra: dict[str, Any] = {}
        if cv.encoders_from is not None:
            extra["encoder_ckpt"] = borrowed_encoder(cv, fold)
        elif cv.encoder is not None:
            encoder = _run(cv, fold, "encoder", fold_config(dict(cv.encoder), split, folder / "encoder"))
            extra["encoder_ckpt"] = encoder["checkpoint"]
            rows.append(encoder)
        rows.append(_run(cv, fold, "model", fold_config(dict(cv.config), split, folder / "model", **extra)))
        if cv.blank:
            blank = fold_config(dict(cv.config), split, folder / "blank", blank_images=True, **extra)
            rows.append(_run(cv, fold, "blank", blank))
    write_report(cv)
    return rows
