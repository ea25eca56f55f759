"""Bagging ensembles of any task: m members on bootstrap resamples, their mean the prediction, their spread a band.

The paper bags its best CNN and its GRU. An :class:`EnsembleTask` holds the members of one task class and
configuration; :func:`~dlfd_lightning.training.ensemble_training.train_ensemble` (what ``python -m dlfd_lightning fit``
runs for an ensemble) trains them one after another, member ``k`` on the bootstrap resample of seed
``seed + k - 1`` (:mod:`~dlfd_lightning.data.bagging`), and saves the whole ensemble as one checkpoint. Validation,
test, predict, the metrics and the baselines are :class:`~dlfd_lightning.tasks.base.PoseTask`'s: the members
share the ensemble's normalisation statistics (those of all training trials), so their mean standardised output
is the ensemble's. The band is ``mean +- Z95 * s * std`` with ``std`` the members' spread (pose units) and ``s``
the calibration fitted on the validation trials (:mod:`~dlfd_lightning.evaluation.bands`). The test also scores the
ensembles of the first 1, 2, ..., m members (``test_metrics_by_size.json`` and ``test_error_by_size.png``).
"""

from __future__ import annotations

import importlib
import json
from typing import Any, cast

import torch
from lightning.pytorch.cli import instantiate_class
from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters
from torch import Tensor, nn

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.distributed import report_folder
from dlfd_lightning.core.results import report_result
from dlfd_lightning.core.spec import SpecLike
from dlfd_lightning.data.bagging import BOOTSTRAPS
from dlfd_lightning.evaluation.metrics import PoseErrors, reported_steps, step_key
from dlfd_lightning.evaluation.plots import plot_error_by_size
from dlfd_lightning.tasks.base import PoseTask

SIZE_METRICS = ("MSE", "pos_mm")
"""Metrics of the ensembles of the first k members that the test reports (at the reported horizon steps)."""


def member_class(class_path: str) -> type[PoseTask]:
    """The task class named by ``class_path`` (``dlfd_lightning.tasks.sequence.RecurrentTask``).

    Raises:
        ValueError: If it cannot be imported, or is not a task that can be a member.
    """
    module_name, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module_name), name) if module_name else None
    except (ImportError, AttributeError):
        cls = None
    if not (isinstance(cls, type) and issubclass(cls, PoseTask)) or issubclass(cls, EnsembleTask):
        raise ValueError(
            f"ensemble member class_path {class_path!r} is not a task class; give one such as "
            "dlfd_lightning.tasks.sequence.RecurrentTask or dlfd_lightning.tasks.regression.CNNRegressionTask"
        )
    return cls


class EnsembleTask(PoseTask):
    """A bagging ensemble of ``members`` models of one task (CNN, recurrent or KF-RMLP).

    Args:
        member: the members' task, as in a config's ``model``: ``{"class_path": ..., "init_args": {...}}``;
            ``init_args.optimizer`` may be a ``{"class_path", "init_args"}`` dict too. Plain data, saved in
            the checkpoint, so the ensemble loads with ``weights_only=True``.
        members: m, the bootstrap members (the paper: 5).
        bootstrap: what each resample draws with replacement: ``trial`` (the default; windows of one trial
            are not independent) or ``window``.
        full_member: add the paper's extra member trained on all training windows (m + 1 members then).
        seed: member k's resample and initial weights use seed ``seed + k - 1`` (the extra member: ``seed + m``).
        defer: when the band is calibrated on the validation trials, also choose how much of the members' mean
            correction to the baseline to keep at each step, so that no validation trial is more than 5% worse
            than the baseline where a setting allows it (:mod:`~dlfd_lightning.evaluation.deferral`), and
            predict with it from then on (tests, ``predict``, the streaming policy).
        spec: the data the members are built for (see :class:`PoseTask`; linked from the data).
        recency: with ``bootstrap: trial``, favour the newest training trials: a trial this many trials older
            than the newest is drawn half as often (None: every trial alike; see
            :func:`~dlfd_lightning.data.bagging.bootstrap_trials`).

    Raises:
        ValueError: For fewer than 1 member, an unknown bootstrap, a recency that is not positive, or a member
            that is not a task.
    """

    gives_band = True

    def __init__(
        self,
        member: dict[str, Any],
        members: int = 5,
        bootstrap: str = "trial",
        full_member: bool = False,
        seed: int = 1,
        defer: bool = False,
        spec: SpecLike | None = None,
        recency: float | None = None,
    ) -> None:
        member = _plain(member)  # the CLI may hand nested configs (the optimizer's) as jsonargparse Namespaces
        if "class_path" not in member:
            raise ValueError(f"ensemble member must name its task as class_path, got keys {sorted(member)}")
        cls = member_class(str(member["class_path"]))
        init_args = cls.group_hparams(member.get("init_args") or {}, "the ensemble member's init_args")
        member = {**member, "init_args": init_args}  # saved grouped
        init_args = dict(init_args)  # the members' arguments: the optimizer built, the spec the ensemble's
        super().__init__(spec, str(init_args.get("residual_to", "last_command")))
        if members < 1:
            raise ValueError(f"an ensemble needs members >= 1, got {members}")
        if bootstrap not in BOOTSTRAPS:
            raise ValueError(f"bootstrap must be one of {list(BOOTSTRAPS)}, got {bootstrap!r}")
        if recency is not None and recency <= 0:
            raise ValueError(f"recency must be a positive half-life in trials, got {recency}")
        self.save_hyperparameters()
        optimizer = init_args.pop("optimizer", None)
        if isinstance(optimizer, dict):
            # the parameters are the member's; a parsed config may carry a placeholder for them
            settings = {k: v for k, v in (optimizer.get("init_args") or {}).items() if k != "params"}
            config = {"class_path": optimizer["class_path"], "init_args": settings}
            init_args["optimizer"] = lambda params: instantiate_class(params, config)
        init_args.pop("spec", None)
        count = members + int(full_member)
        seeds = [self.member_seed(k) for k in range(1, count + 1)]
        self.members = nn.ModuleList(_build_members(cls, init_args, seeds, self.spec))
        if defer and self.bands is not None:
            self.bands.enable_deferral()
        # the test's ensembles of the first k members, k = 1 .. count
        self.by_size = nn.ModuleList([PoseErrors(self.spec.horizon) for _ in self.members])
        self._member_outputs: Tensor | None = None

    @classmethod
    def group_hparams(cls, hparams: Any, where: str = "", strict: bool = True) -> dict[str, Any]:
        """The arguments with the member's flat settings of earlier releases (``init_args``) in their groups."""
        grouped = dict(hparams)
        member = _plain(grouped.get("member"))
        if isinstance(member, dict) and "class_path" in member and member.get("init_args"):
            where = f"{where or 'the ensemble'}: member init_args"
            init_args = member_class(str(member["class_path"])).group_hparams(member["init_args"], where, strict)
            if init_args != member["init_args"]:
                grouped["member"] = {**member, "init_args": init_args}
        return grouped

    # Members -----------------------------------------------------------------------------------------------
    def member_seed(self, k: int) -> int:
        """The seed of member ``k`` (1-based): its resample's and its initial weights'."""
        return int(self.hparams["seed"]) + k - 1

    def member_recency(self) -> float | None:
        """The half-life in trials of the newest trials' extra weight in the resamples (None: none)."""
        recency = self.hparams.get("recency")
        return None if recency is None else float(recency)

    def member_bootstrap(self, k: int) -> str | None:
        """What member ``k`` resamples (see :func:`~dlfd_lightning.data.bagging.member_windows`); None: all data."""
        return None if k > int(self.hparams["members"]) else str(self.hparams["bootstrap"])

    def member(self, k: int) -> PoseTask:
        """Member ``k`` (1-based)."""
        return cast(PoseTask, self.members[k - 1])

    def share_statistics(self) -> None:
        """Give every member the ensemble's normalisation statistics (those of all training trials)."""
        for task in self.members:
            cast(PoseTask, task).normalizer.load_state_dict(self.normalizer.state_dict())

    def setup(self, stage: str) -> None:
        """The shared setup, then the ensemble's statistics into every member."""
        super().setup(stage)
        if bool(self.normalizer.fitted):
            self.share_statistics()

    # Model -------------------------------------------------------------------------------------------------
    def member_outputs(self, batch: dict[str, Tensor]) -> Tensor:
        """(batch dict) -> (M, B, H, 7) every member's standardised residual."""
        return torch.stack([cast(PoseTask, task)(batch) for task in self.members])

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """(batch dict) -> (B, H, 7) the members' mean standardised residual."""
        return self.member_outputs(batch).mean(dim=0)

    def output_and_std(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The (B, H, 7) mean output and the (B, H, 7) std of the members' poses (pose units; 0 for one member)."""
        outputs = self.member_outputs(batch)  # (M, B, H, 7)
        self._member_outputs = outputs
        reference = self.reference(batch)  # (B, H, 7)
        poses = torch.stack([self.normalizer.pose_from_output(reference, out) for out in outputs])  # (M, B, H, 7)
        std = poses.std(dim=0, correction=1) if len(outputs) > 1 else torch.zeros_like(poses[0])
        return outputs.mean(dim=0), std

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        """Refused: the members train one by one (:func:`~dlfd_lightning.training.ensemble_training.train_ensemble`)."""
        raise RuntimeError(
            "an EnsembleTask trains its members one after another: run `python -m dlfd_lightning fit` with it "
            "(or dlfd_lightning.training.ensemble_training.train_ensemble), not Trainer.fit"
        )

    def configure_optimizers(self) -> Any:
        """None: the ensemble itself has nothing to optimise (its members have their own optimisers)."""
        return None

    # Test: the ensembles of the first k members ------------------------------------------------------------
    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        """The shared test step, then the ensembles of the first 1, 2, ... members on the same batch.

        The shared step scores the band through :meth:`output_and_std`, which keeps the members' outputs of
        the batch: they are reused here rather than computed again.
        """
        super().test_step(batch, batch_idx)
        outputs, self._member_outputs = self._member_outputs, None
        if outputs is None:
            raise RuntimeError("EnsembleTask.test_step: the shared step did not score the band (output_and_std)")
        reference = self.reference(batch)
        true = batch[K.NEXT_POSE]
        for k, metric in enumerate(self.by_size, start=1):
            pose = self.normalizer.pose_from_output(reference, outputs[:k].mean(dim=0))  # (B, H, 7)
            cast(PoseErrors, metric).update(
                self.normalizer.pose_z(pose), self.normalizer.pose_z(true), pose, true, batch[K.TARGET_MASK]
            )

    def on_test_epoch_end(self) -> None:
        """The shared report, then the error against ensemble size: a table, a JSON file and a PNG."""
        super().on_test_epoch_end()
        steps = reported_steps(self.spec.horizon)
        by_size: dict[str, dict[str, float]] = {}
        for k, metric in enumerate(self.by_size, start=1):
            values = {name: v.reshape(-1) for name, v in cast(PoseErrors, metric).compute().items()}
            cast(PoseErrors, metric).reset()
            by_size[str(k)] = {step_key(m, s): float(values[m][s - 1]) for s in steps for m in SIZE_METRICS}
        report_result(format_size_table(by_size))
        folder = report_folder(self.trainer)
        if folder is not None:
            (folder / "test_metrics_by_size.json").write_text(json.dumps(by_size, indent=2))
            baselines = self._size_baselines(steps)
            plot_error_by_size(by_size, folder / "test_error_by_size.png", title="test trials", baselines=baselines)

    def _size_baselines(self, steps: list[int]) -> dict[str, dict[str, float]]:
        """Each baseline's test position error at the reported steps, from the curves the test just kept."""
        curves = self.scores.curves.get("test", {})
        return {
            name: {step_key("pos_mm", s): float(curves[name]["pos_mm"][s - 1]) for s in steps}
            for name in ("last_command", "constant_velocity")
            if name in curves
        }


def _plain(value: Any) -> Any:
    """A config as plain dicts and lists (a jsonargparse Namespace is not loadable with ``weights_only``)."""
    if hasattr(value, "as_dict"):
        value = value.as_dict()
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _build_members(cls: type[PoseTask], init_args: dict[str, Any], seeds: list[int], spec: Any) -> list[PoseTask]:
    """One member per seed, each from its own initial weights.

    A plain function, not part of ``EnsembleTask.__init__``: Lightning's ``save_hyperparameters`` collects the
    arguments of the ``__init__`` frames around it, and LightningCLI hands the hyperparameters of the module it
    instantiates (the ensemble) to every ``save_hyperparameters`` inside through a context variable; a member
    must record its own arguments alone, or its checkpoint would load as an ensemble.
    """
    token = _given_hyperparameters.set(None)
    try:
        built = []
        for seed in seeds:
            with torch.random.fork_rng():
                torch.manual_seed(seed)
                built.append(cls(spec=spec, **init_args))
        return built
    finally:
        _given_hyperparameters.reset(token)


def format_size_table(by_size: dict[str, dict[str, float]]) -> str:
    """Render {k: {metric: value}} as a fixed-width table: one row per ensemble of the first k members."""
    columns = list(next(iter(by_size.values())))
    width = max(12, *(len(c) + 2 for c in columns))
    lines = [
        "test trials, ensembles of the first k members: MSE in label z-units, pos in mm",
        f"{'members':<10}" + "".join(f"{c:>{width}}" for c in columns),
    ]
    lines += [f"{k:<10}" + "".join(f"{row[c]:>{width}.4g}" for c in columns) for k, row in by_size.items()]
    return "\n".join(lines)
