"""What a trained predictor does with a trial's own record as it runs: the rule shipped with the model.

An :class:`OnlineRule` is one of :data:`ONLINE_KINDS`:

- ``none``: the model's poses as they are;
- ``gate``: the :class:`~dlfd_lightning.evaluation.online_gate.OnlineGate` toward ``last_command``;
- ``adapt``: the :class:`~dlfd_lightning.evaluation.online_adapt.OnlineAdaptation` of the model's correction;
- ``adapt_gate``: the adaptation, then a gate on the adapted forecasts' own record;
- ``adapt_offset``, ``adapt_offset_gate``: the same with the adaptation's steady offset learnt too.

A model with a band ships an :class:`~dlfd_lightning.evaluation.online_band.OnlineBand` with any of them: the
band around the shipped poses re-scaled by its own misses on the trial. Its settings are chosen on the
validation trials (:func:`choose_online_rule`) when the model is fitted, and
travel with it: in the checkpoint and the zoo entry (as the task's buffers), in an ONNX export's sidecar (as
:meth:`OnlineRule.as_dict`). The same rule runs on whole trials (:meth:`OnlineRule.apply`: the tables, ``cv``,
``predict``) and one sample at a time (:meth:`OnlineRule.record`, an
:class:`~dlfd_lightning.evaluation.online_record.OnlineRecord`: the policies), with equal poses. numpy alone.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Final

import numpy as np

from dlfd_lightning.evaluation.online_adapt import OnlineAdaptation, choose_adaptation
from dlfd_lightning.evaluation.online_band import OnlineBand, choose_band
from dlfd_lightning.evaluation.online_gate import OnlineGate, choose_gate
from dlfd_lightning.evaluation.online_record import OnlineRecord
from dlfd_lightning.evaluation.out_of_fold import Predictions

ONLINE_KINDS: Final = ("none", "gate", "adapt", "adapt_gate", "adapt_offset", "adapt_offset_gate")
"""The rules a fit can ship, in the order of their codes in a checkpoint (append only)."""
REFERENCE: Final = "last_command"
"""The baseline the rules fall back to and adapt around: the bar the model has to clear."""


@dataclasses.dataclass(frozen=True)
class OnlineRule:
    """A trained predictor's online rule and its chosen settings.

    Attributes:
        kind: One of :data:`ONLINE_KINDS`.
        gate: The gate (``gate`` and ``adapt_gate``), else None.
        adaptation: The adaptation (``adapt`` and ``adapt_gate``), else None.
        band: The online re-scaling of the band around the shipped poses (a model with a band), else None.
    """

    kind: str = "none"
    gate: OnlineGate | None = None
    adaptation: OnlineAdaptation | None = None
    band: OnlineBand | None = None

    def __post_init__(self) -> None:
        if self.kind not in ONLINE_KINDS:
            raise ValueError(f"online must be one of {list(ONLINE_KINDS)}, got {self.kind!r}")
        if ("gate" in self.kind) != (self.gate is not None) or ("adapt" in self.kind) != (self.adaptation is not None):
            raise ValueError(f"an online rule {self.kind!r} needs exactly its own settings")
        if self.adaptation is not None and self.adaptation.offset != ("offset" in self.kind):
            raise ValueError(f"an online rule {self.kind!r} learns an offset exactly when its kind says so")
        if self.kind == "none" and self.band is not None:
            raise ValueError("the online rule none keeps the band as it is")
        lengths = {len(x) for x in (self.gate and self.gate.width, self.adaptation and self.adaptation.forgetting,
                                    self.band and self.band.rate) if x}  # fmt: skip
        if len(lengths) > 1:
            raise ValueError("an online rule's parts cover different horizons")

    @property
    def horizon(self) -> int | None:
        """The steps its settings cover (None for ``none``)."""
        if self.gate is not None:
            return len(self.gate.width)
        return len(self.adaptation.forgetting) if self.adaptation is not None else None

    def apply(self, pred: Predictions, model: str = "model", reference: str = REFERENCE) -> np.ndarray:
        """(N, H, 7) the shipped poses of ``pred``'s windows (whole trials, any order), from each trial's record."""
        pose = pred.poses[model]
        if self.adaptation is not None:
            pose = self.adaptation.apply(pred, model, reference)
        if self.gate is not None:
            pose = self.gate.apply(pred.with_pose("adapted", pose), "adapted", reference)
        return pose

    def band_std(self, pred: Predictions, pose: np.ndarray) -> np.ndarray | None:
        """(N, H, 7) the std sent around the shipped ``pose`` (:meth:`apply`'s): ``pred.std``, re-scaled online."""
        if self.band is None or pred.std is None:
            return pred.std
        scale = self.band.multipliers(pred.with_pose("shipped", pose), "shipped")  # (N, H)
        return pred.std * scale[..., None]

    def record(self, horizon: int | None = None) -> OnlineRecord:
        """A fresh trial's :class:`~dlfd_lightning.evaluation.online_record.OnlineRecord`, one sample at a time.

        Args:
            horizon: the steps, for a rule of kind ``none`` (whose settings do not tell).
        """
        return OnlineRecord(self.adaptation, self.gate, self.band, horizon)

    def as_dict(self) -> dict[str, Any]:
        """The rule as plain data (JSON): the kind and each part's per-step settings."""
        out: dict[str, Any] = {"kind": self.kind}
        if self.gate is not None:
            out["gate"] = {"width": list(self.gate.width), "warmup": list(self.gate.warmup)}
        if self.band is not None:
            out["band"] = {"rate": list(self.band.rate)}
        if self.adaptation is not None:
            adaptation = self.adaptation
            out["adaptation"] = {
                "forgetting": list(adaptation.forgetting), "prior": list(adaptation.prior), "offset": adaptation.offset,
            }  # fmt: skip
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OnlineRule:
        """The rule :meth:`as_dict` wrote."""
        gate, adaptation, band = data.get("gate"), data.get("adaptation"), data.get("band")
        return cls(
            str(data.get("kind", "none")),
            OnlineGate(tuple(float(w) for w in gate["width"]), tuple(int(w) for w in gate["warmup"])) if gate else None,
            OnlineAdaptation(
                tuple(float(v) for v in adaptation["forgetting"]),
                tuple(float(v) for v in adaptation["prior"]),
                bool(adaptation["offset"]),
            )
            if adaptation
            else None,
            OnlineBand(tuple(float(v) for v in band["rate"])) if band else None,
        )

    def describe(self) -> str:
        """One line for a user: the kind and its settings at steps 1, 10 and the last."""
        if self.kind == "none":
            return "none (the model's poses as they are)"
        parts = [self.kind]
        horizon = len(
            (self.gate.width if self.gate else None) or (self.adaptation.forgetting if self.adaptation else ())
        )
        steps = sorted({1, min(10, horizon), horizon})
        if self.adaptation is not None:
            a = self.adaptation
            settings = ", ".join(f"h{s} {a.forgetting[s - 1]:g}/{a.prior[s - 1]:g}" for s in steps)
            parts.append(f"adaptation forgetting/prior {settings}" + (" with offset" if a.offset else ""))
        if self.gate is not None:
            g = self.gate
            parts.append("gate width/warmup " + ", ".join(f"h{s} {g.width[s - 1]:g}/{g.warmup[s - 1]}" for s in steps))
        if self.band is not None:
            parts.append("band rate " + ", ".join(f"h{s} {self.band.rate[s - 1]:g}" for s in steps))
        return "; ".join(parts)


def choose_online_rule(
    pred: Predictions, kind: str, model: str = "model", reference: str = REFERENCE, worst_limit: float = 0.05
) -> OnlineRule:
    """The rule ``kind`` with its settings chosen on ``pred``'s trials (the validation trials), per step.

    ``adapt_gate`` chooses the adaptation first, then the gate on the adapted forecasts; a model with a band
    (``pred.std``) then its :class:`~dlfd_lightning.evaluation.online_band.OnlineBand` around the shipped poses.
    """
    if kind not in ONLINE_KINDS:
        raise ValueError(f"online must be one of {list(ONLINE_KINDS)}, got {kind!r}")
    offset = "offset" in kind
    adaptation = choose_adaptation(pred, model, reference, worst_limit, offset) if "adapt" in kind else None
    gated = pred
    if adaptation is not None:
        gated = pred.with_pose("adapted", adaptation.apply(pred, model, reference))
    gate = (
        choose_gate(gated, "adapted" if adaptation is not None else model, reference, worst_limit)
        if "gate" in kind
        else None
    )
    rule = OnlineRule(kind, gate, adaptation)
    if kind == "none" or pred.std is None:
        return rule
    shipped = pred.with_pose("shipped", rule.apply(pred, model, reference))
    return dataclasses.replace(rule, band=choose_band(shipped, "shipped"))
