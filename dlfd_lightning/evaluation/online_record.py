"""The online rule one sample at a time, for a controller: one trial's record, each step all-or-nothing.

:class:`OnlineRecord` is :meth:`~dlfd_lightning.evaluation.online.OnlineRule.apply` (and its band's
:meth:`~dlfd_lightning.evaluation.online.OnlineRule.band_std`) run as the trial's commands are sent: at sample t,
:meth:`OnlineRecord.step` takes the command ``f[t-1]`` (the label of earlier forecasts, now known) and window t's
model and ``last_command`` poses, and returns the shipped poses and std, equal to the whole-trial rule's. Its parts
are those of the rule: the :class:`~dlfd_lightning.evaluation.online_adapt.OnlineAdaptation`'s forgetting-weighted
least squares, the :class:`~dlfd_lightning.evaluation.online_gate.OnlineGate`'s summed errors, the
:class:`~dlfd_lightning.evaluation.online_band.OnlineBand`'s multiplier.

The whole horizon is one array operation per quantity, and the last H windows live in one ring buffer that a
label reads in one indexing pass, so a step costs the same whatever H is, in numpy calls.

A record never takes in a value that is not finite: a step whose label, forecast or std holds a NaN or an inf, or
whose answer would, is refused with the error naming it, and the record stays exactly as it was (what a step
learns is computed aside and kept only once the answer is known to be finite). :meth:`OnlineRecord.skip` moves
the record on by one sample that brought nothing: no label and no forecast, both left out as if they had never
been part of the trial. numpy alone.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from dlfd_lightning.core.constants import POS_SLICE, Z95
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.evaluation.deferral import shrink_toward
from dlfd_lightning.evaluation.online_adapt import WEIGHT_RANGE, OnlineAdaptation
from dlfd_lightning.evaluation.online_band import LOG_LIMIT, MISS_RATE, OnlineBand
from dlfd_lightning.evaluation.online_gate import OnlineGate

# What a window keeps in the ring, per horizon step (columns): the adaptation's label-free part of its next row of
# the record, [c.c, c, -c.r, -r, 1] (c the model's position correction, r the baseline's position), which a label
# y completes to [c.c, c, c.(y - r), y - r, 1]; c again (for c.y); the gate's input and the baseline's positions;
# the shipped positions and the model's own std; and whether the window was made at all (0: a skipped sample).
_ADAPT, _C, _GATE, _SHIPPED, _STD, _PRESENT = slice(0, 9), slice(9, 12), slice(12, 18), slice(18, 21), slice(21, 24), 24
_RING: Final = 25
# The record's state, (H, 13), one column per quantity: the adaptation's forgetting-weighted sums (columns 0-8:
# c.c, c, c.(y - r), y - r, the known labels n); the gate's summed position errors of its input and of the
# baseline and its known labels (9-11); the log of the band's multiplier (12).
_N, _OWN, _BASE, _KNOWN, _LOG_M = 8, 9, 10, 11, 12
_STATE: Final = 13


class OnlineRecord:
    """One trial's record of the online rule made of ``adaptation``, ``gate`` and ``band`` (each may be None).

    At sample t: :meth:`step` with ``f[t-1]`` (None at the trial's first sample) and window t's (H, 7) poses; or
    :meth:`skip` for a sample that brought nothing. The poses equal :meth:`OnlineRule.apply` on the same trial's
    windows, the std :meth:`OnlineRule.band_std`; a skipped sample is a window whose labels never arrive and a
    label ``f[t-1]`` that never arrives (``Predictions.mask`` False there).

    Args:
        adaptation: the adaptation of the model's correction, or None.
        gate: the gate toward the baseline, or None.
        band: the online re-scaling of the band, or None.
        horizon: the steps H, where no part gives it (a rule of kind ``none``).
    """

    def __init__(
        self,
        adaptation: OnlineAdaptation | None = None,
        gate: OnlineGate | None = None,
        band: OnlineBand | None = None,
        horizon: int | None = None,
    ) -> None:
        lengths = {len(p) for p in (adaptation and adaptation.forgetting, gate and gate.width, band and band.rate) if p}
        if horizon is not None:
            lengths.add(horizon)
        if len(lengths) != 1:
            raise ValueError(f"an online record needs one horizon for its parts, got {sorted(lengths)}")
        h = self.horizon = lengths.pop()
        self.adaptation, self.gate, self.band = adaptation, gate, band
        self.offset = adaptation is not None and adaptation.offset
        forgetting = np.asarray(adaptation.forgetting if adaptation else (1.0,) * h, dtype=float)
        self._forgetting = np.repeat(forgetting[:, None], 9, axis=1)  # (H, 9) per row of the adaptation's sums
        self._prior = np.asarray(adaptation.prior if adaptation else (1.0,) * h, dtype=float)  # (H,)
        width = np.asarray(gate.width if gate else (0.0,) * h, dtype=float)  # (H,)
        self._switch = width == 0  # (H,) steps whose share is a switch at ratio 1
        self._inverse_width = 1.0 / np.where(self._switch, 1.0, width)  # (H,) the falling share's slope elsewhere
        self._warmup = np.asarray(gate.warmup if gate else (0,) * h)  # (H,)
        self._ones = np.ones((h, 1))
        self._rate = np.asarray(band.rate if band else (0.0,) * h, dtype=float)  # (H,)
        self._ring = np.zeros((h * h, _RING))  # (slot * H + step, column): the last H windows
        # row k of _arriving[i]: the ring row of window t-1-k at step k + 1, when window t would go to slot i
        steps = np.arange(h)
        self._arriving = ((np.arange(h)[:, None] - 1 - steps) % h) * h + steps  # (H slots, H)
        self._next, self._kept = 0, 0  # the slot window t goes to; windows kept (at most H)
        self.time = 0  # the samples stepped or skipped: the next one is sample ``time``
        self._state = np.zeros((h, _STATE))

    # The controller's calls --------------------------------------------------------------------------------
    def step(
        self, command: np.ndarray | None, model: np.ndarray, base: np.ndarray, std: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Sample t: the command ``f[t-1]`` (7,) or None, window t's (H, 7) model and baseline poses and std.

        Returns:
            The (H, 7) shipped poses and the (H, 7) std sent with them (``std`` re-scaled by the band's record;
            None without one).

        Raises:
            DatasetError: For a value that is not finite or of the wrong shape, or an answer that would not be
                finite; the record is then as it was.
        """
        model, base = self._shaped("forecast", model), self._shaped("baseline", base)
        own_std = None if std is None else self._shaped("std", std)
        label = None if command is None else self._shaped("command", command)
        total = model.sum() + base.sum() + (0.0 if own_std is None else own_std.sum())
        if not math.isfinite(total + (0.0 if label is None else label.sum())):  # NaN and inf propagate through sums
            self._refuse_nonfinite({"forecast": model, "baseline": base, "std": own_std, "command": label})
        state = self._learn(label[POS_SLICE]) if label is not None else self._state
        pose, gated, sent_std = self._answer(state, model, base, own_std)
        if not math.isfinite(pose.sum() + (0.0 if sent_std is None else sent_std.sum())):
            raise DatasetError(
                f"sample {self.time}: the online rule's answer is not finite from finite inputs; "
                "the record is kept as it was"
            )
        self._state = state
        self._keep(model, base, gated, pose, own_std)
        return pose, sent_std

    def skip(self) -> None:
        """A sample that brought nothing: its label ``f[t-1]`` and its forecast are left out of the record."""
        if self._kept:  # the label never arrives: the adaptation's sums fade as for a label past a trial's end
            self._state = self._state.copy()
            self._state[: self._kept, :9] *= self._forgetting[: self._kept]
        self._ring[self._slot()] = 0.0  # no forecast: every column 0, _PRESENT included
        self._advance()

    # Internals -----------------------------------------------------------------------------------------------
    def _shaped(self, name: str, value: np.ndarray) -> np.ndarray:
        value = np.asarray(value, dtype=np.float64)
        want = (7,) if name == "command" else (self.horizon, 7)
        if value.shape != want:
            raise DatasetError(f"sample {self.time}: the online record's {name} must be {want}, got {value.shape}")
        return value

    def _refuse_nonfinite(self, values: dict[str, np.ndarray | None]) -> None:
        for name, value in values.items():
            if value is None:
                continue
            bad = np.argwhere(~np.isfinite(value))
            if len(bad):
                where = bad[0].tolist()
                raise DatasetError(
                    f"sample {self.time}: the online record's {name} holds {value[tuple(where)]} at {where}: "
                    "refused, the record is kept as it was"
                )

    def _slot(self) -> slice:
        return slice(self._next * self.horizon, (self._next + 1) * self.horizon)

    def _advance(self) -> None:
        self._next = (self._next + 1) % self.horizon
        self._kept = min(self._kept + 1, self.horizon)
        self.time += 1

    def _keep(
        self, model: np.ndarray, base: np.ndarray, gated: np.ndarray, pose: np.ndarray, std: np.ndarray | None
    ) -> None:
        """Window t's ring rows (see the columns above), written into its slot."""
        r = base[:, POS_SLICE]  # (H, 3)
        c = model[:, POS_SLICE] - r
        ones = self._ones
        columns = [(c * c).sum(1, keepdims=True), c, -(c * r).sum(1, keepdims=True), -r, ones, c]
        columns += [gated[:, POS_SLICE], r, pose[:, POS_SLICE], r if std is None else std[:, POS_SLICE], ones]
        self._ring[self._slot()] = np.concatenate(columns, axis=1)  # (H, 25)
        self._advance()

    def _learn(self, y: np.ndarray) -> np.ndarray:
        """The state once ``f[t-1]`` (position ``y``) is known: the label of window ``t - 1 - h`` at step ``h + 1``."""
        if not self._kept:
            return self._state
        r = self._kept
        rows = self._ring[self._arriving[self._next, :r]]  # (R, 25), a copy
        present = rows[:, _PRESENT]  # (R,) 1 for a window that was made
        state = self._state.copy()
        learnt = state[:r]  # (R, 13), a view: row h the step-(h + 1) record
        if self.adaptation is not None:
            new = rows[:, _ADAPT]  # (R, 9) completed by the label, in place
            new[:, 4] += rows[:, _C] @ y  # c.(y - r)
            new[:, 5:8] += present[:, None] * y  # y - r
            learnt[:, :9] = self._forgetting[:r] * learnt[:, :9] + new
        if self.gate is not None:
            gap = rows[:, _GATE].reshape(r, 2, 3) - y  # (R, 2, 3) the gate input's and the baseline's misses
            gap *= gap
            learnt[:, _OWN : _BASE + 1] += np.sqrt(gap.sum(2)) * present[:, None]  # (R, 2) errors, mm; and ...
            learnt[:, _KNOWN] += present  # ... the known labels
        if self.band is not None:
            log_m = learnt[:, _LOG_M]
            now = rows[:, _STD] * np.exp(log_m)[:, None]  # (R, 3) those forecasts' bands, as they are now
            miss = (np.abs(rows[:, _SHIPPED] - y) > Z95 * now).sum(1) / 3.0  # (R,) the share of positions outside
            moved = log_m + self._rate[:r] * (miss - MISS_RATE) * present
            learnt[:, _LOG_M] = np.minimum(np.maximum(moved, -LOG_LIMIT), LOG_LIMIT)
        return state

    def _answer(
        self, state: np.ndarray, model: np.ndarray, base: np.ndarray, std: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Window t's shipped (H, 7) poses, the gate's input and the std sent, from the record ``state``."""
        pose = model
        if self.adaptation is not None:
            weight, offset = self._theta(state)  # (H,), (3, H)
            pose = shrink_toward(model[None], base[None], weight[None])[0]
            if self.offset:
                pose[:, POS_SLICE] += offset.T
        gated = pose
        if self.gate is not None:
            pose = shrink_toward(pose[None], base[None], self._share(state)[None])[0]
        if self.band is not None and std is not None:
            std = std * np.exp(state[:, _LOG_M])[:, None]
        return pose, gated, std

    def _share(self, state: np.ndarray) -> np.ndarray:
        """(H,) the gate's share of the correction kept, from the record's summed errors and known labels.

        :func:`~dlfd_lightning.evaluation.online_gate.kept_share`'s rule, with the width's two cases (a switch at
        ratio 1, a slope) told apart once per record rather than at every sample.
        """
        own, base = state[:, _OWN], state[:, _BASE]
        ratio = np.divide(own, base, out=np.zeros(self.horizon), where=base > 0)
        falling = np.minimum(np.maximum(1.0 - (ratio - 1.0) * self._inverse_width, 0.0), 1.0)
        return np.where(state[:, _KNOWN] < self._warmup, 1.0, np.where(self._switch, ratio <= 1.0, falling))

    def _theta(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H,) the weight on the correction and (3, H) the offset, solved in closed form per step.

        The normal equations of ``[w, b]`` are ``[[cc + L, c^T], [c, (n + prior) I]]`` with the prior's diagonal
        L0 of :mod:`~dlfd_lightning.evaluation.online_adapt` (``L = prior * cc / n`` for ``w``, ``prior`` for
        ``b``: the offset's energy per window is 1): its block is a multiple of the identity, so ``b`` eliminates
        to one scalar equation in ``w``. With nothing known (n = 0, every sum 0) it gives ``w = L / L = 1`` and
        ``b = 0``: the model as trained.
        """
        sums = state.T  # (13, H), a view
        cc, c, cy, y, n = sums[0], sums[1:4], sums[4], sums[5:8], sums[_N]
        energy = np.divide(cc, n, out=np.zeros(self.horizon), where=n > 0)
        precision = self._prior * np.maximum(energy, 1e-12)  # (H,) L for w
        if not self.offset:
            weight = (cy + precision) / (cc + precision)
            return np.minimum(np.maximum(weight, WEIGHT_RANGE[0]), WEIGHT_RANGE[1]), np.zeros((3, self.horizon))
        s = n + self._prior  # (H,) the offset block's diagonal
        weight = (cy + precision - (c * y).sum(0) / s) / (cc + precision - (c * c).sum(0) / s)
        offset = (y - c * weight) / s  # (3, H), from the unclipped weight, as the solver gives it
        return np.minimum(np.maximum(weight, WEIGHT_RANGE[0]), WEIGHT_RANGE[1]), offset
