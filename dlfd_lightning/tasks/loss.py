"""The pose loss of the gradient-trained tasks, over the elements that exist and vary."""

from __future__ import annotations

from typing import Final

from torch import Tensor

LOSSES: Final = ("mse", "l1")
"""The pose losses: mean squared or mean absolute error of the standardised residual."""


def check_loss_kind(kind: str) -> None:
    """Refuse a loss name that is not one of :data:`LOSSES`.

    Raises:
        ValueError: For another name.
    """
    if kind not in LOSSES:
        raise ValueError(f"loss must be one of {list(LOSSES)}, got {kind!r}")


def pose_loss(output: Tensor, target: Tensor, mask: Tensor, kind: str = "mse", task: str = "the task") -> Tensor:
    """Mean squared (``kind`` ``l1``: absolute) error of the (B, H, 7) output against the target, where ``mask``.

    Only the labels that exist count, and only the elements whose residual varies in training. With the squared
    error the reference baseline's loss on the training trials is 1 by construction (the target is divided by
    its root mean square there), so a loss below 1 is a model better than its baseline.

    Args:
        output: (B, H, 7) the model's standardised output.
        target: (B, H, 7) the standardised residual of the labels to the reference.
        mask: (B, H, 7) the elements that count.
        kind: ``mse`` or ``l1``.
        task: The task's name, for the message of a wrong shape.

    Raises:
        ValueError: If the output is not the target's shape (a (B, 7) output would broadcast against it).
    """
    if output.shape != target.shape:
        b, h, d = target.shape
        raise ValueError(
            f"{task}.forward must return (B, H, 7) = ({b}, {h}, {d}), got {tuple(output.shape)}; reshape the "
            "head's (B, H * 7) output with as_steps()"
        )
    weight = mask.to(output.dtype)  # (B, H, 7)
    error = output - target  # (B, H, 7)
    per_element = error.abs() if kind == "l1" else error.square()
    return (per_element * weight).sum() / weight.sum().clamp(min=1)
