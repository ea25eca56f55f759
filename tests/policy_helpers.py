"""A recorded trial streamed through a policy sample by sample, as the control loop sees it (policy and zoo tests)."""

from __future__ import annotations

import numpy as np
from helpers import read_video

from dlfd_lightning.apps.deploy.stream import Measurement, StreamingPolicy
from dlfd_lightning.data.dlfd.reader import Trial


def camera_frames(trial: Trial, view: str) -> list[np.ndarray]:
    """The raw BGR video frame shown at each sample (the sync rule's frame index), as a camera would give it."""
    frames = read_video(trial.videos[view])
    return [frames[i] for i in trial.frame_index]


def stream_trial(policy: StreamingPolicy, trial: Trial) -> tuple[np.ndarray, np.ndarray | None]:
    """Run the policy over the trial; (T, H, 7) poses and stds (None without a band)."""
    views = list(policy.spec.views)
    camera = {view: camera_frames(trial, view) for view in views}
    policy.reset()
    poses, stds = [], []
    for t in range(len(trial.arm2_pose)):
        measured = Measurement(
            arm2_pose=trial.arm2_pose[t],
            arm2_joints=trial.arm2_joints[t],
            arm1_pose=trial.arm1_pose[t],
            arm1_joints=trial.arm1_joints[t],
            last_command=trial.arm2_next[t - 1] if t > 0 else None,
        )
        action = policy.step({view: camera[view][t] for view in views}, measured)
        poses.append(action.pose)
        stds.append(action.std)
    bands = [s for s in stds if s is not None]
    return np.stack(poses), (np.stack(bands) if bands else None)
