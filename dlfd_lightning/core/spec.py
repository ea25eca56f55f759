"""The data contract: what a DataModule serves and what every task is built for, in one frozen record.

:class:`DataSpec` is the only thing the data tells a model. ``DLfDDataModule.spec`` builds it; the CLI links it
into the task's ``spec`` argument; the task keeps it in its hyperparameters as plain data (:meth:`to_dict`), so
a checkpoint loads with ``torch.load(..., weights_only=True)`` and a model that meets other data is refused
with the fields that differ (:meth:`differences`). A new input or target changes this record, not every task.

Example::

    spec = DataSpec(views=("p1_left", "p2_left"), window=10, feature_dim=768, encoder_hash="9f2c...")
    spec.state_dim  # 13: Arm 2's pose (7) and joints (6)
    DataSpec.from_dict(spec.to_dict()) == spec  # True
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Final

from dlfd_lightning.core import constants as K

__all__ = ["ARM2_STATE", "DataSpec", "SpecLike"]

ARM2_STATE: Final = (("arm2_pose", K.POSE_DIM), ("arm2_joints", 6))
"""The default robot state: Arm 2's measured pose (quaternion xyzw, mm) and its six joints."""


@dataclass(frozen=True)
class DataSpec:
    """Shapes and identity of the data a model reads and predicts.

    Args:
        views: Camera view names, in the order the model sees them.
        window: Steps N per window (the label is that of the last step).
        image_size: ``(height, width)`` of the frames.
        in_chans: Image channels (3 colour, 1 grey).
        state_fields: ``(name, size)`` of each part of the robot-state vector, in order.
        calibration_dim: Length of one view's calibration vector.
        feature_dim: Features F per view when the data serves a frozen encoder's cached features; 0 when it
            serves frames.
        encoder_hash: Identity (sha256) of the encoder that wrote those features; empty for frames.
        horizon: Future steps of the target (1: the next commanded pose, the paper's target).

    Raises:
        ValueError: If a field is out of range (no views, a window below 1, a feature size without an
            encoder identity, ...).
    """

    views: tuple[str, ...] = ("p1_left", "p2_left")
    window: int = 1
    image_size: tuple[int, int] = (61, 78)
    in_chans: int = 3
    state_fields: tuple[tuple[str, int], ...] = ARM2_STATE
    calibration_dim: int = 24
    feature_dim: int = 0
    encoder_hash: str = ""
    horizon: int = 1

    def __post_init__(self) -> None:
        # lists from YAML or JSON become tuples, so specs compare and hash by value
        object.__setattr__(self, "views", tuple(str(v) for v in self.views))
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "state_fields", tuple((str(n), int(s)) for n, s in self.state_fields))
        problems = []
        if not self.views or len(set(self.views)) != len(self.views):
            problems.append(f"views must be distinct names, got {list(self.views)}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            problems.append(f"image_size must be (height, width), got {list(self.image_size)}")
        for name in ("window", "in_chans", "horizon"):
            if int(getattr(self, name)) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if any(size < 1 for _, size in self.state_fields):
            problems.append(f"every state field needs a size >= 1, got {list(self.state_fields)}")
        if self.calibration_dim < 0 or self.feature_dim < 0:
            problems.append("calibration_dim and feature_dim must be >= 0")
        if (self.feature_dim > 0) != bool(self.encoder_hash):
            problems.append(
                f"feature_dim {self.feature_dim} and encoder_hash {self.encoder_hash!r} go together: features "
                "need the identity of the encoder that wrote them, frames have neither"
            )
        if problems:
            raise ValueError("DataSpec: " + "; ".join(problems))

    @property
    def num_views(self) -> int:
        """Number of camera views V."""
        return len(self.views)

    @property
    def state_dim(self) -> int:
        """Length D of a robot-state vector."""
        return sum(size for _, size in self.state_fields)

    @property
    def serves_features(self) -> bool:
        """True when ``images`` holds cached encoder features ``(N, V, F)`` rather than frames."""
        return self.feature_dim > 0

    def to_dict(self) -> dict[str, Any]:
        """The spec as plain lists, ints and strings (what a checkpoint's hyperparameters hold)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = [list(v) for v in value] if f.name == "state_fields" else _plain(value)
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> DataSpec:
        """Rebuild a spec from :meth:`to_dict`'s output.

        Raises:
            ValueError: If a key is unknown or a value is out of range.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"DataSpec has no field(s) {unknown}; known: {sorted(known)}")
        return cls(**dict(values))

    @classmethod
    def coerce(cls, value: SpecLike | None) -> DataSpec:
        """A spec from a spec, its dict, or None (the default spec: a model built before it meets data)."""
        if value is None:
            return cls()
        if isinstance(value, DataSpec):
            return value
        return cls.from_dict(value)

    def differences(self, other: DataSpec, ignore: Sequence[str] = ()) -> list[tuple[str, Any, Any]]:
        """``(field, self's value, other's value)`` for every field in which ``other`` differs (``ignore`` aside)."""
        mine, theirs = self.to_dict(), other.to_dict()
        return [(name, mine[name], theirs[name]) for name in mine if name not in ignore and mine[name] != theirs[name]]


SpecLike = DataSpec | Mapping[str, Any]
"""A :class:`DataSpec` or the plain dict of one (as a checkpoint stores it)."""


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value
