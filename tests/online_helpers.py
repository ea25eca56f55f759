"""Windows of whole synthetic trials whose labels a known scale and offset of the model's correction explain."""

from __future__ import annotations

import numpy as np

from dlfd_lightning.evaluation.out_of_fold import Predictions

H = 4


def trial_predictions(
    trials: list[int], length: int = 60, scale: float = 0.5, offset: float = 0.0, seed: int = 0
) -> Predictions:
    """Windows of whole trials whose labels are ``r + scale * c + offset``, plus a little noise.

    Each window's step-h label is the command ``f[t + h]`` of one trajectory, so the record the streaming side
    sees (the commands as sent) is the labels the batch side reads.
    """
    rng = np.random.default_rng(seed)
    trial_col, t_col, true, ref, model, mask = [], [], [], [], [], []
    quat = np.array([0.0, 0.0, 0.0, 1.0])
    for trial in trials:
        commands = np.cumsum(rng.normal(scale=0.3, size=(length + H, 3)), axis=0)  # f[0 .. T+H-1], mm
        for t in range(length):
            base = commands[t - 1] if t > 0 else commands[0]
            r = np.repeat(base[None], H, 0)  # (H, 3) last_command: the newest command, held
            label = commands[t : t + H]  # (H, 3) f[t .. t+H-1]
            c = (label - r - offset) / scale + rng.normal(scale=0.01, size=(H, 3))  # the model's correction
            trial_col.append(trial)
            t_col.append(t)
            true.append(np.concatenate([np.tile(quat, (H, 1)), label], -1))
            ref.append(np.concatenate([np.tile(quat, (H, 1)), r], -1))
            model.append(np.concatenate([np.tile(quat, (H, 1)), r + c], -1))
            mask.append(t + np.arange(H) < length)
    true_a = np.array(true)
    poses = {"model": np.array(model), "last_command": np.array(ref)}
    return Predictions(np.array(trial_col), np.array(t_col), true_a, np.array(mask), poses, None)
