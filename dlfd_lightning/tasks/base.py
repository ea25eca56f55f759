"""The LightningModule base every model shares: normalisation, loss, metrics, baselines, prediction.

A concrete task implements :meth:`PoseTask.forward` (a batch dict -> (B, 7) standardised pose delta) and
its optimisers; everything that decides how a result is measured lives here, once.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import lightning.pytorch as pl
from lightning.pytorch.trainer.states import TrainerFn
from lightning.pytorch.utilities import rank_zero_info
from torch import Tensor, nn

from dlfd_lightning import constants as K
from dlfd_lightning.baselines import BASELINES
from dlfd_lightning.data.stats import Normalizer
from dlfd_lightning.metrics import METRIC_NAMES, PoseErrors

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 1
# What a checkpoint must match. feature_dim and encoder_hash are hyperparameters of the tasks that read cached
# features (RecurrentTask): a head must never meet features of another encoder than it was trained on.
DATA_KEYS = ("views", "window", "image_size", "in_chans", "state_dim", "feature_dim", "encoder_hash")
# A task without a feature_dim hyperparameter (CNNRegressionTask) takes frames: it is refused feature data.
IMAGE_TASK_DEFAULTS = {"feature_dim": 0}


def list_or_value(value: Any) -> Any:
    """Tuples and lists compare alike (YAML gives lists, Python code tuples)."""
    return list(value) if isinstance(value, (list, tuple)) else value


PREDICTORS = ("model", *BASELINES)
# Title of the printed table of each stage.
STAGE_TITLES = {"val": "validation", "test": "test"}


class PoseTask(pl.LightningModule):
    """Predict the next commanded pose of Arm 2 from a window of views and robot state.

    The arguments describe the data the model is built for; the CLI links them from the DataModule, and
    they are saved in every checkpoint so that a mismatch is refused when the model meets other data.

    Args:
        num_views: number of camera views V.
        in_chans: image channels (3 colour, 1 grey).
        state_dim: length of a robot-state vector.
        calibration_dim: length of a view's calibration vector.
        window: steps N per window.
        views: names of the views, in order.
        image_size: (height, width) of the frames.
    """

    def __init__(
        self,
        num_views: int = 2,
        in_chans: int = 3,
        state_dim: int = 13,
        calibration_dim: int = 24,
        window: int = 1,
        views: Sequence[str] = ("p1_left", "p2_left"),
        image_size: Sequence[int] = (61, 78),
    ) -> None:
        super().__init__()
        self.normalizer = Normalizer(state_dim, calibration_dim)
        self.metrics = nn.ModuleDict(
            {stage: nn.ModuleDict({p: PoseErrors() for p in PREDICTORS}) for stage in ("val", "test")}
        )
        self.loss_fn = nn.MSELoss()

    # What a concrete task provides ---------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """(batch dict) -> (B, 7) predicted delta in standardised units."""
        raise NotImplementedError

    def extra_metrics(self, stage: str) -> dict[str, float]:
        """Hook: further metrics of the model for the end of a ``val`` or ``test`` epoch; none by default.

        For what only some models can measure (e.g. how often a confidence band holds the label). The task
        accumulates them itself and resets them here; each value is logged as ``{stage}/model/{name}`` and
        joins the model's row of the printed table and of ``test_metrics.json`` (baselines show ``-``).

        Args:
            stage: ``val`` or ``test``.

        Returns:
            ``{name: value}`` for the epoch just ended.
        """
        return {}

    # Shared machinery ----------------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        """Take normalisation statistics from the DataModule unless a checkpoint brought them."""
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is None:
            return
        self.check_data_compatible(datamodule)
        if not bool(self.normalizer.fitted) and getattr(datamodule, "stats", None) is not None:
            self.normalizer.load_stats(datamodule.stats)

    def check_data_compatible(self, datamodule: Any) -> None:
        """Refuse data that differs from what the model was built for (views, window, image size, encoder)."""
        self._refuse_mismatch(
            {**IMAGE_TASK_DEFAULTS, **self.hparams},
            {k: getattr(datamodule, k) for k in DATA_KEYS if hasattr(datamodule, k)},
            "data",
        )

    def _refuse_mismatch(self, expected: Any, actual: Any, what: str) -> None:
        diff = []
        for key in DATA_KEYS:
            if key in expected and key in actual and list_or_value(expected[key]) != list_or_value(actual[key]):
                diff.append(f"{key}: model {list_or_value(expected[key])}, {what} {list_or_value(actual[key])}")
        if diff:
            hint = (
                "serve what the model was trained on: frames (no data.encoder_ckpt) for feature_dim 0, else the "
                "features of its encoder (data.encoder_ckpt = that encoder's checkpoint)"
                if any(d.startswith(("encoder_hash", "feature_dim")) for d in diff)
                else "adapt the model to new views with dlfd_lightning.transfer"
            )
            raise ValueError(
                f"the model was built for other data ({'; '.join(diff)}); configure the data to match, or {hint}"
            )

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Stamp the checkpoint format, so later versions can refuse or convert old files."""
        checkpoint["dlfd_format"] = CHECKPOINT_FORMAT

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse checkpoints of an unknown format."""
        version = checkpoint.get("dlfd_format")
        if version != CHECKPOINT_FORMAT:
            raise ValueError(f"checkpoint format {version!r} is not supported (expected {CHECKPOINT_FORMAT})")
        # the model may have been built from the current data's links: the checkpoint's own record decides
        self._refuse_mismatch(checkpoint.get("hyper_parameters", {}), self.hparams, "data")

    def predict_pose(self, batch: dict[str, Tensor], output: Tensor) -> Tensor:
        """(B, 7) standardised output -> (B, 7) predicted next pose (float64)."""
        return self.normalizer.pose_from_output(batch[K.CURRENT_POSE], output)

    def output_and_auxiliary_losses(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """The (B, 7) standardised output and any weighted auxiliary losses by name (none here).

        A task with an auxiliary target overrides this to compute both from one pass of its encoder;
        the step adds the auxiliary losses to the pose loss it optimises and logs each of them.
        """
        return self(batch), {}

    def _shared_step(self, batch: dict[str, Tensor], stage: str) -> Tensor:
        output, auxiliary = self.output_and_auxiliary_losses(batch)  # (B, 7), {name: ()}
        target = self.normalizer.target(batch[K.CURRENT_POSE], batch[K.NEXT_POSE])  # (B, 7)
        loss = self.loss_fn(output, target)
        batch_size = output.shape[0]
        # {stage}/loss stays the pose loss alone, comparable across tasks with and without auxiliary targets
        self.log(f"{stage}/loss", loss, batch_size=batch_size, prog_bar=stage != "test")
        for name, value in auxiliary.items():
            self.log(f"{stage}/{name}", value, batch_size=batch_size)
            loss = loss + value
        if stage in self.metrics:
            self.update_metrics(stage, batch, self.predict_pose(batch, output))
        return loss

    def update_metrics(self, stage: str, batch: dict[str, Tensor], pred_pose: Tensor) -> None:
        """Score the model's poses and both baselines' on the same batch."""
        true = batch[K.NEXT_POSE]
        true_z = self.normalizer.pose_z(true)
        preds = {"model": pred_pose}
        preds.update({name: fn(batch[K.CURRENT_POSE], batch[K.PREVIOUS_POSE]) for name, fn in BASELINES.items()})
        for name, pose in preds.items():
            self._metric(stage, name).update(self.normalizer.pose_z(pose), true_z, pose, true)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        """One optimisation step's loss."""
        return self._shared_step(batch, "train")

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        """Loss and metrics on validation trials."""
        self._shared_step(batch, "val")

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        """Loss and metrics on test trials."""
        self._shared_step(batch, "test")

    def predict_step(self, batch: dict[str, Tensor], batch_idx: int) -> dict[str, Tensor]:
        """Predicted next pose of every window, with its trial and sample index."""
        pose = self.predict_pose(batch, self(batch))
        return {K.TRIAL: batch[K.TRIAL], K.TIME: batch[K.TIME], "pose": pose}

    def on_validation_epoch_end(self) -> None:
        """Log validation metrics of the model and the baselines; print them after ``validate``.

        Inside ``fit`` the table would repeat every epoch, so only the ``validate`` entry point prints it
        (and writes ``val_metrics.json``).
        """
        table = self._log_metrics("val")
        if self.trainer.state.fn == TrainerFn.VALIDATING:
            self._report(table, "val")

    def on_test_epoch_end(self) -> None:
        """Log test metrics and print them as a table, model beside the baselines."""
        self._report(self._log_metrics("test"), "test")

    def _report(self, table: dict[str, dict[str, float]], stage: str) -> None:
        """Print ``table`` and write it to ``<log_dir>/<stage>_metrics.json``."""
        rank_zero_info(format_table(table, title=f"{STAGE_TITLES[stage]} trials"))
        if self.trainer.log_dir and self.trainer.is_global_zero:
            path = Path(self.trainer.log_dir) / f"{stage}_metrics.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(table, indent=2))

    def _metric(self, stage: str, predictor: str) -> PoseErrors:
        return cast(PoseErrors, self.metrics[stage][predictor])  # type: ignore[index]

    def _log_metrics(self, stage: str) -> dict[str, dict[str, float]]:
        table: dict[str, dict[str, float]] = {}
        for name in PREDICTORS:
            metric = self._metric(stage, name)
            values = metric.compute()
            metric.reset()
            table[name] = {k: float(v) for k, v in values.items()}
            for key, value in values.items():
                self.log(f"{stage}/{name}/{key}", value.float(), sync_dist=False)
        for key, extra in self.extra_metrics(stage).items():
            table["model"][key] = float(extra)
            self.log(f"{stage}/model/{key}", float(extra), sync_dist=False)
        return table


def format_table(table: dict[str, dict[str, float]], title: str = "") -> str:
    """Render {predictor: {metric: value}} as a fixed-width text table.

    The columns are :data:`METRIC_NAMES`, then any further metric a row has (see
    :meth:`PoseTask.extra_metrics`); a row without one shows ``-`` there.
    """
    extra = [m for values in table.values() for m in values if m not in METRIC_NAMES]
    columns = {m: max(10, len(m) + 2) for m in [*METRIC_NAMES, *extra]}  # name -> width, in order
    header = f"{'predictor':<18}" + "".join(f"{m:>{w}}" for m, w in columns.items())
    lines = [f"{title}: paper metrics in label z-units over 7 outputs; pos in mm, rot in degrees", header]
    for name, values in table.items():
        cells = (f"{values[m]:>{w}.4g}" if m in values else f"{'-':>{w}}" for m, w in columns.items())
        lines.append(f"{name:<18}" + "".join(cells))
    return "\n".join(lines)
