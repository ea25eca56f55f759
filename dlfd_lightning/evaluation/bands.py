"""Confidence bands of the models that give a spread (KF-RMLP, ensembles): their scores and their calibration.

A band is ``pose +- Z95 * s * std`` per pose element and horizon step, with ``std`` the model's raw predictive
standard deviation (pose units: mm for the position) and ``s`` a calibration factor fitted on the validation
trials (1 before calibration). It is scored on the position elements, per horizon step:

* ``cover95``: % of label elements inside the nominal 95% band;
* ``width_mm``: the band's mean full width, ``2 * Z95 * s * std``;
* ``nll``: the mean Gaussian negative log-likelihood of the label elements, ``N(pose, (s * std)^2)``, in nats
  with the position in mm (lower is better; it rewards a band as narrow as the errors allow).

Calibration (:func:`fit_band_scale`) is split conformal prediction on the normalised error ``|e| / std``: per
horizon step and element, ``s`` is the ``ceil((n + 1) 0.95) / n`` empirical quantile of the n validation
ratios, divided by Z95, so that the calibrated band holds at least 95% of exchangeable new labels.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import torch
from torch import Tensor, nn
from torchmetrics import Metric
from torchmetrics.utilities.distributed import gather_all_tensors

from dlfd_lightning.core.constants import POS_SLICE, POSE_DIM, Z95
from dlfd_lightning.core.distributed import is_distributed
from dlfd_lightning.evaluation.deferral import Deferral, choose_deferral
from dlfd_lightning.evaluation.metrics import step_key
from dlfd_lightning.evaluation.out_of_fold import Predictions

LEVEL = 0.95
BAND_METRICS = ("cover95", "width_mm", "nll")
CALIBRATED_SUFFIX = "_cal"
"""Suffix of a band metric's name once the band is calibrated (``cover95_cal``)."""


class BandErrors(Metric):
    """Coverage, width and negative log-likelihood of a band on the position elements, per horizon step.

    ``update(pred_pose, std, true_pose, mask)`` takes (B, H, 7) predicted poses, their (B, H, 7) band std in
    pose units (already scaled by any calibration) and labels, and the (B, H) mask of the labels that exist.
    Elements whose std is 0 (a residual that never varies in training: no band) do not count.

    Args:
        horizon: steps H.
    """

    full_state_update = False
    inside: Tensor
    elements: Tensor
    sum_width: Tensor
    sum_nll: Tensor

    def __init__(self, horizon: int = 1) -> None:
        super().__init__()
        self.horizon = horizon
        for name in ("inside", "elements", "sum_width", "sum_nll"):
            self.add_state(name, torch.zeros(horizon, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred_pose: Tensor, std: Tensor, true_pose: Tensor, mask: Tensor) -> None:
        """Add a batch of (B, H, 7) predictions, band stds and labels; only the (B, H) ``mask``ed labels count."""
        if pred_pose.shape[1:] != (self.horizon, POSE_DIM) or std.shape != pred_pose.shape:
            raise ValueError(
                f"BandErrors(horizon={self.horizon}) takes (B, {self.horizon}, 7) poses and stds, "
                f"got {tuple(pred_pose.shape)} and {tuple(std.shape)}"
            )
        error = (pred_pose[..., POS_SLICE] - true_pose[..., POS_SLICE]).abs().to(torch.float64)  # (B, H, 3)
        sigma = std[..., POS_SLICE].to(torch.float64)  # (B, H, 3)
        counted = mask[..., None] & (sigma > 0)  # (B, H, 3)
        safe = torch.where(counted, sigma, torch.ones_like(sigma))
        nll = 0.5 * math.log(2 * math.pi) + safe.log() + 0.5 * (error / safe) ** 2
        self.inside += (counted & (error <= Z95 * sigma)).sum(dim=(0, 2))
        self.elements += counted.sum(dim=(0, 2))
        self.sum_width += torch.where(counted, 2 * Z95 * sigma, 0.0).sum(dim=(0, 2))
        self.sum_nll += torch.where(counted, nll, 0.0).sum(dim=(0, 2))

    def compute(self) -> dict[str, Tensor]:
        """``cover95`` (%), ``width_mm`` and ``nll``, each (H,), since the last reset."""
        elements = self.elements.clamp(min=1)
        return {
            "cover95": 100 * self.inside / elements,
            "width_mm": self.sum_width / elements,
            "nll": self.sum_nll / elements,
        }


def fit_band_scale(ratios: Tensor, counted: Tensor, level: float = LEVEL) -> Tensor:
    """Split-conformal calibration factors: (N, H, 7) ratios ``|e| / std`` -> (H, 7) factors ``s``.

    Args:
        ratios: normalised absolute errors of N validation windows.
        counted: (N, H, 7) bool, the ratios that exist (a label past the trial's end, or an element without
            a band, does not).
        level: the band's nominal coverage.

    Returns:
        (H, 7) float64: ``s = q / Z95`` with q the conformal quantile of the counted ratios, 1 where there are
        none, so ``Z95 * s * std`` holds ``level`` of the calibration labels.
    """
    if ratios.shape != counted.shape or ratios.dim() != 3:
        raise ValueError(
            f"ratios and counted must both be (N, H, 7), got {tuple(ratios.shape)} and {tuple(counted.shape)}"
        )
    scale = torch.ones(ratios.shape[1:], dtype=torch.float64)
    for h in range(ratios.shape[1]):
        for j in range(ratios.shape[2]):
            values = ratios[:, h, j][counted[:, h, j]].to(torch.float64)
            n = values.numel()
            if n == 0:
                continue
            rank = min(math.ceil((n + 1) * level), n)  # the finite-sample conformal rank, at most the largest
            quantile = values.sort().values[rank - 1]
            scale[h, j] = float(quantile) / Z95
    return scale


class Bands(nn.Module):
    """A task's band calibration (a buffer saved in its checkpoint) and its band metrics on validation and test.

    Before calibration ``scale`` is 1 and only the raw band is scored; once calibrated, every metric is
    reported raw and calibrated (``cover95`` beside ``cover95_cal``). With :attr:`fit_on_validation` set, the
    next validation epoch collects its normalised errors and fits the scale at its end (see :func:`fit_band_scale`).

    After :meth:`enable_deferral` the same calibration also chooses how much of the model's correction to its
    baseline to keep per step (:func:`~dlfd_lightning.evaluation.deferral.choose_deferral`, on the validation
    trials: every trial within 5% of the baseline where a setting allows it), kept in the ``trust`` and
    ``kappa`` buffers; the band's scale is then fitted around the deferred poses, and :meth:`defer` applies it.

    Args:
        horizon: steps H.
    """

    scale: Tensor
    calibrated: Tensor

    def __init__(self, horizon: int = 1) -> None:
        super().__init__()
        self.horizon = horizon
        self.register_buffer("scale", torch.ones(horizon, POSE_DIM, dtype=torch.float64))
        self.register_buffer("calibrated", torch.tensor(False))
        self.metrics = nn.ModuleDict(
            {
                stage: nn.ModuleDict({"raw": BandErrors(horizon), "cal": BandErrors(horizon)})
                for stage in ("val", "test")
            }
        )
        self.fit_on_validation = False
        self._ratios: list[Tensor] = []
        self._counted: list[Tensor] = []
        self._windows: list[dict[str, Tensor]] = []  # what the deferral is chosen on (with enable_deferral)

    def enable_deferral(self) -> None:
        """Choose a deferral toward the baseline at the next calibration, and apply it once chosen."""
        self.register_buffer("trust", torch.ones(self.horizon, dtype=torch.float64))
        self.register_buffer("kappa", torch.zeros(self.horizon, dtype=torch.float64))

    @property
    def defers(self) -> bool:
        """Whether this band's task defers toward its baseline (see :meth:`enable_deferral`)."""
        return hasattr(self, "trust")

    def deferral(self) -> Deferral:
        """The deferral chosen at calibration (the identity before, or without :meth:`enable_deferral`)."""
        if not self.defers:
            return Deferral.identity(self.horizon)
        trust = cast(Tensor, self.trust)
        kappa = cast(Tensor, self.kappa)
        return Deferral(tuple(trust.tolist()), tuple(kappa.tolist()))

    def defer(self, pose: Tensor, reference: Tensor, std: Tensor) -> Tensor:
        """(B, H, 7) poses, the baseline's and the band's std -> the poses with the chosen deferral applied."""
        if not self.defers or not bool(self.calibrated):
            return pose
        deferred = self.deferral().apply(*(x.detach().double().cpu().numpy() for x in (pose, reference, std)))
        return torch.from_numpy(deferred).to(pose.device, pose.dtype)

    def _metric(self, stage: str, kind: str) -> BandErrors:
        return cast(BandErrors, cast(nn.ModuleDict, self.metrics[stage])[kind])

    def band_std(self, std: Tensor) -> Tensor:
        """(B, H, 7) raw std -> the std the band uses: calibrated if :attr:`calibrated`."""
        return std * self.scale.to(std.device) if bool(self.calibrated) else std

    def update(
        self,
        stage: str,
        pred_pose: Tensor,
        std: Tensor,
        true_pose: Tensor,
        mask: Tensor,
        reference: Tensor | None = None,
        trial: Tensor | None = None,
    ) -> None:
        """Score a batch's raw (and, once calibrated, calibrated) band; collect its ratios when fitting.

        A band that defers also collects the windows (with the ``reference`` poses and each window's ``trial``)
        its deferral is chosen on.
        """
        self._metric(stage, "raw").update(pred_pose, std, true_pose, mask)
        if bool(self.calibrated):
            self._metric(stage, "cal").update(pred_pose, self.band_std(std), true_pose, mask)
        if stage == "val" and self.fit_on_validation:
            sigma = std.to(torch.float64)
            counted = mask[..., None] & (sigma > 0)  # (B, H, 7)
            ratio = (pred_pose - true_pose).abs().to(torch.float64) / torch.where(counted, sigma, 1.0)
            self._ratios.append(ratio.cpu())
            self._counted.append(counted.cpu())
            if self.defers:
                if reference is None or trial is None:
                    raise ValueError("a band that defers is calibrated with the reference poses and the trials")
                window = {"pose": pred_pose, "std": std, "true": true_pose, "mask": mask, "ref": reference}
                self._windows.append({k: v.detach().double().cpu() for k, v in window.items()})
                self._windows[-1]["trial"] = trial.detach().cpu()

    def finish_fit(self) -> Tensor | None:
        """At the end of a validation epoch with :attr:`fit_on_validation`: fit, store and return the scale."""
        if not self.fit_on_validation or not self._ratios:
            return None
        ratios, counted = torch.cat(self._ratios), torch.cat(self._counted)  # (N, H, 7) each
        if is_distributed():
            # every process holds its share of the validation windows: fit on all of them, on every rank
            # on the module's device: NCCL gathers CUDA tensors only
            device = self.scale.device
            ratios = torch.cat(gather_all_tensors(ratios.to(device))).cpu()
            counted = torch.cat(gather_all_tensors(counted.to(device, torch.uint8))).cpu().bool()
        scale = fit_band_scale(ratios, counted)
        if self.defers:
            scale = self._fit_deferral(scale)
        self.scale.copy_(scale)
        self.calibrated.fill_(True)
        self.fit_on_validation = False
        self._ratios, self._counted, self._windows = [], [], []
        return scale

    def _fit_deferral(self, scale: Tensor) -> Tensor:
        """Choose the deferral on the collected windows (their calibrated band), then refit the scale around it."""
        windows = {k: torch.cat([w[k] for w in self._windows]) for k in self._windows[0]}
        if is_distributed():
            device = self.scale.device
            windows = {k: torch.cat(gather_all_tensors(v.to(device))).cpu() for k, v in windows.items()}
        std = windows["std"] * scale  # (N, H, 7) the calibrated band
        found = Predictions(
            windows["trial"].numpy(),
            np.zeros(len(windows["trial"]), dtype=np.int64),
            windows["true"].numpy(),
            windows["mask"].bool().numpy(),
            {"model": windows["pose"].numpy(), "reference": windows["ref"].numpy()},
            std.numpy(),
        )
        chosen = choose_deferral(found, "reference")
        trust, kappa = cast(Tensor, self.trust), cast(Tensor, self.kappa)
        trust.copy_(torch.tensor(chosen.trust, dtype=torch.float64))
        kappa.copy_(torch.tensor(chosen.kappa, dtype=torch.float64))
        deferred = torch.from_numpy(chosen.apply(found.poses["model"], found.poses["reference"], found.std))
        sigma = windows["std"]
        counted = windows["mask"].bool()[..., None] & (sigma > 0)
        ratios = (deferred - windows["true"]).abs() / torch.where(counted, sigma, 1.0)
        return fit_band_scale(ratios, counted)

    def compute(self, stage: str, steps: list[int]) -> dict[str, float]:
        """The stage's band metrics at the 1-based ``steps``, then reset: ``cover95``, ``cover95@5``, ...

        Calibrated metrics carry :data:`CALIBRATED_SUFFIX`; they exist only once the band is calibrated.
        """
        out: dict[str, float] = {}
        kinds = ("raw", "cal") if bool(self.calibrated) else ("raw",)
        for kind in kinds:
            metric = self._metric(stage, kind)
            values = {k: v.reshape(-1) for k, v in metric.compute().items()}  # {name: (H,)}
            metric.reset()
            suffix = CALIBRATED_SUFFIX if kind == "cal" else ""
            for step in steps:
                for name in BAND_METRICS:
                    out[step_key(name + suffix, step)] = float(values[name][step - 1])
        return out
