"""A streaming policy's trial so far: kinematics, each sample's model input and robot state (numpy only).

Rows are appended into arrays that double when full, so a step costs the same at every sample of a trial
(amortised) and a window is a slice of them, not a stack of per-sample pieces. Each sample's robot state row is
built once, when the sample arrives: it reads what is known at t (the measurements up to t, the commands up to
t-1) and nothing that arrives later changes it, so the window's state is the rows it spans.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, cast

import numpy as np

from dlfd_lightning.data.state import robot_state


class TrialHistory:
    """The trial's samples as (T, k) columns (what :func:`robot_state` reads of a trial), inputs and state rows.

    Args:
        state_fields: the model's state fields (``DataSpec.state_fields``).

    Attributes:
        length: the samples kept.
    """

    NAMES = ("arm2_pose", "arm2_joints", "arm1_pose", "arm1_joints", "arm2_next")

    def __init__(self, state_fields: Sequence[tuple[str, int]]) -> None:
        self.state_fields = tuple(state_fields)
        self.length = 0
        self._columns: dict[str, np.ndarray] = {}
        self._inputs = np.empty(0)  # (capacity, V, ...) each sample's model input
        self._states = np.empty(0, dtype=np.float32)  # (capacity, D) each sample's robot state
        self._carried = np.empty(0, dtype=bool)  # (capacity,) True where the sample was carried forward
        self._undo: np.ndarray | None = None  # the placeholder f[t-1] the last append replaced
        self._unpadded = np.zeros(0, dtype=bool)  # the pad of a window that starts inside the trial

    def __getattr__(self, name: str) -> np.ndarray:
        if name in TrialHistory.NAMES:
            return self._columns[name][: self.length]  # (T, k), a view
        raise AttributeError(name)

    def append(
        self, rows: Mapping[str, np.ndarray], sent: np.ndarray | None, inputs: np.ndarray, carried: bool = False
    ) -> None:
        """Keep sample t; its robot state row is built here.

        Args:
            rows: its kinematics, each of :data:`NAMES` but ``arm2_next``.
            sent: the command ``f[t-1]``, now known (None at a trial's first sample).
            inputs: its model input.
            carried: whether it is the sample before carried forward.
        """
        if not self._columns:
            self._allocate(rows, inputs)
        elif self.length == len(self._carried):  # full: double, so appends stay O(1) amortised
            self._grow()
        t = self.length
        columns = self._columns
        for name in self.NAMES[:-1]:
            columns[name][t] = rows[name]
        columns["arm2_next"][t] = rows["arm2_pose"]  # placeholder for f[t]: never read for sample t
        self._undo = None
        if t and sent is not None:
            self._undo = columns["arm2_next"][t - 1].copy()
            columns["arm2_next"][t - 1] = sent  # the command of t-1, now known
        self._inputs[t] = inputs
        self._carried[t] = carried
        self.length = t + 1
        state = robot_state(cast(Any, self), self.state_fields, rows=np.array([t]))[0]  # (D,) float64
        with np.errstate(over="ignore"):  # a value past float32's range becomes inf, which the policy refuses
            self._states[t] = state

    def pop(self) -> None:
        """Forget the sample the last :meth:`append` kept (once): the history is as it was before it."""
        self.length -= 1
        if self._undo is not None:
            self._columns["arm2_next"][self.length - 1] = self._undo
            self._undo = None

    def state(self, t: int) -> np.ndarray:
        """Sample t's (D,) float32 robot state row (a view)."""
        return self._states[t]

    def inputs(self, t: int) -> np.ndarray:
        """Sample t's model input (a copy)."""
        return self._inputs[t].copy()

    def rows(self, t: int) -> dict[str, np.ndarray]:
        """Sample t's kinematics rows (copies), as :meth:`append` takes them."""
        return {name: self._columns[name][t].copy() for name in self.NAMES[:-1]}

    def window(self, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The last ``size`` samples' (N, V, ...) inputs, (N, D) float32 state, (N,) pad and (N,) carried flags.

        Where the window reaches before the trial's first sample, that sample is repeated and ``pad`` is True;
        else the arrays are views of the history's (no copy).
        """
        t = self.length - 1
        if t + 1 >= size:
            span = slice(t + 1 - size, t + 1)
            if len(self._unpadded) != size:
                self._unpadded = np.zeros(size, dtype=bool)  # shared by every full window (the models only read it)
            return self._inputs[span], self._states[span], self._unpadded, self._carried[span]
        steps = np.arange(t - size + 1, t + 1)  # (N,)
        pad = steps < 0
        steps = np.maximum(steps, 0)  # the first sample repeated where the window starts before the trial
        return self._inputs[steps], self._states[steps], pad, self._carried[steps]

    def _allocate(self, rows: Mapping[str, np.ndarray], inputs: np.ndarray, capacity: int = 64) -> None:
        self._columns = {name: np.empty((capacity, len(rows["arm2_pose" if name == "arm2_next" else name])))
                         for name in self.NAMES}  # fmt: skip
        self._inputs = np.empty((capacity, *inputs.shape), dtype=inputs.dtype)
        self._states = np.empty((capacity, sum(size for _, size in self.state_fields)), dtype=np.float32)
        self._carried = np.zeros(capacity, dtype=bool)

    def _grow(self) -> None:
        def doubled(a: np.ndarray) -> np.ndarray:
            return np.concatenate([a, np.empty_like(a)])

        self._columns = {name: doubled(a) for name, a in self._columns.items()}
        self._inputs, self._states, self._carried = doubled(self._inputs), doubled(self._states), doubled(self._carried)
