"""Every window of a loader predicted by a task, as :class:`~dlfd_lightning.evaluation.out_of_fold.Predictions`.

The windows' trials and samples, labels and masks, the model's poses (and band), and every baseline's poses
on the same windows: what the online rule is chosen on and applied to, and what ``cv`` scores.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import torch

from dlfd_lightning.core import constants as K
from dlfd_lightning.evaluation.baselines import BASELINES
from dlfd_lightning.evaluation.out_of_fold import Predictions


@torch.no_grad()
def predict_loader(task: Any, loader: Iterable[dict[str, torch.Tensor]]) -> Predictions:
    """The raw model's predictions (its ``predict_step`` without the online rule) of every window of ``loader``."""
    was_training = task.training
    task.eval()
    parts: dict[str, list[np.ndarray]] = {}
    device = next((p.device for p in task.parameters()), torch.device("cpu"))
    for batch in loader:
        batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        out = task.predict_step(batch, 0)
        known = (batch[K.CURRENT_POSE], batch[K.PREVIOUS_POSE], batch[K.LAST_COMMAND])
        arrays = {
            "trial": batch[K.TRIAL],
            "t": batch[K.TIME],
            "true": batch[K.NEXT_POSE],
            "mask": batch[K.TARGET_MASK],
            "pose/model": out[K.PRED_POSE],
            **{f"pose/{name}": fn(*known, task.spec.horizon) for name, fn in BASELINES.items()},
        }
        if K.PRED_STD in out:
            arrays["std"] = out[K.PRED_STD]
        for key, value in arrays.items():
            value = value.detach().cpu()
            parts.setdefault(key, []).append(value.double().numpy() if value.is_floating_point() else value.numpy())
    task.train(was_training)
    joined = {key: np.concatenate(value) for key, value in parts.items()}
    poses = {key.removeprefix("pose/"): v for key, v in joined.items() if key.startswith("pose/")}
    return Predictions(
        joined["trial"], joined["t"], joined["true"], joined["mask"].astype(bool), poses, joined.get("std")
    )
