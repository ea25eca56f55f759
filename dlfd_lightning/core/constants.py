"""Names shared across the package: batch keys, camera views and pose layout.

Every dict batch produced by :class:`~dlfd_lightning.data.windows.WindowDataset` uses these keys, so models,
losses and callbacks never spell a key twice.
"""

from typing import Final

# Batch keys ------------------------------------------------------------------------------------------------
IMAGES: Final = "images"  # (N, V, 3, H, W) uint8 frames, or (N, V, F) float features from a feature cache
# (N, V * F) float: the task's own encoder's features of IMAGES, when already computed (the streaming policy
# keeps each frame's); a task with an encoder then skips encoding the frames again
FRAME_FEATURES: Final = "frame_features"
STATE: Final = "state"  # (N, D) float robot state, raw units (the model standardises it)
CALIBRATION: Final = "calibration"  # (V, C) float camera calibration of each view, raw units
PAD_MASK: Final = "pad_mask"  # (N,) bool, True where the window reaches before the trial's first sample
CURRENT_POSE: Final = "current_pose"  # (7,) float64 pose of Arm 2 at t (quaternion xyzw, position mm)
PREVIOUS_POSE: Final = "previous_pose"  # (7,) float64 pose of Arm 2 at t-1 (at t for the first sample)
LAST_COMMAND: Final = "last_command"  # (7,) float64 commanded pose of Arm 2 at t-1 (f; at t = 0 the pose at 0)
NEXT_POSE: Final = "next_pose"  # (H, 7) float64 commanded poses of Arm 2 at t .. t+H-1 (field f): the label
TARGET_MASK: Final = "target_mask"  # (H,) bool, True where t+h lies inside the trial (the label exists)
CROSS: Final = "cross"  # (V, 2) float red-cross position at t in each view, x and y in [-1, 1] (from g)
TRIAL: Final = "trial"  # () int trial number
TIME: Final = "t"  # () int sample index within the trial

# Prediction keys (what predict_step returns beside TRIAL and TIME) ---------------------------------------
PRED_POSE: Final = "pose"  # (B, H, 7) float64 predicted commanded poses of Arm 2 at t .. t+H-1
PRED_STD: Final = "std"  # (B, H, 7) float64 their predictive standard deviation, pose units (tasks with bands)

# Cameras ---------------------------------------------------------------------------------------------------
CAMERA_PAIRS: Final = ("p1", "p2", "p3")
ALL_VIEWS: Final = ("p1_left", "p1_right", "p2_left", "p2_right", "p3_left", "p3_right")

# Pose layout -----------------------------------------------------------------------------------------------
G_FRAME_SIZE: Final = (640.0, 480.0)  # (width, height) px of the original recording that g's positions refer to
COMMAND_OFFSETS_FIELD: Final = "arm2_command_offsets"  # the state field of the last commands' offsets
POSE_DIM: Final = 7  # quaternion (x, y, z, w) then position (x, y, z) in mm
QUAT_SLICE: Final = slice(0, 4)
POS_SLICE: Final = slice(4, 7)
POSE_NAMES: Final = ("qx", "qy", "qz", "qw", "x", "y", "z")

# Statistics ------------------------------------------------------------------------------------------------
Z95: Final = 1.959963984540054
"""The two-sided 95% quantile of the standard normal: a band is ``mean +- Z95 * std``."""
MIN_STD: Final = 1e-9
"""A spread below this is none: the element is constant in training (the orientation part of the target is:
the commanded rotation equals the current one). Its standardised value is 0, and a residual there is 0."""
