"""Poses of the robot data: homogeneous matrices to unit quaternion and millimetres, with continuous signs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.optional import require

ORTHONORMAL_TOLERANCE = 1e-3  # the release stores rotations to about 8 digits; 1e-3 catches real corruption


def pose_from_matrices(matrices: np.ndarray, path: Path | str = "", name: str = "") -> np.ndarray:
    """Convert (N, 4, 4) homogeneous poses (translation in m) to (N, 7) quaternion xyzw + position mm.

    The quaternion sign is made continuous along the sequence (q and -q are the same rotation; a jump
    between them would be a fake step of size 2).
    """
    rot = matrices[:, :3, :3]  # (N, 3, 3)
    err = np.abs(rot @ rot.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))  # (N,)
    det = np.linalg.det(rot)
    bad = np.flatnonzero((err > ORTHONORMAL_TOLERANCE) | (det < 0))
    if bad.size:
        k = int(bad[0])
        raise DatasetError(
            f"{path}: field {name} of sample {k + 1} is not a rotation (|R R^T - I| = {err[k]:.2g}, "
            f"det = {det[k]:.3g}); a pose needs an orthonormal 3x3 block with determinant +1"
        )
    # scipy only here: the streaming policies align quaternions with the rest of this module, without scipy
    rotation = require("scipy.spatial.transform", "reading poses from rotation matrices").Rotation
    quat = rotation.from_matrix(rot).as_quat()  # (N, 4) x, y, z, w
    quat = continuous_quaternions(quat)
    return np.concatenate([quat, matrices[:, :3, 3] * 1000.0], axis=1)


def continuous_quaternions(quat: np.ndarray) -> np.ndarray:
    """Flip signs so that consecutive quaternions of (N, 4) lie in the same hemisphere."""
    quat = quat.copy()
    for k in range(1, len(quat)):
        if np.dot(quat[k], quat[k - 1]) < 0:
            quat[k] = -quat[k]
    return quat


def align_quaternions(pose: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Flip the quaternion of each row of (N, 7) ``pose`` into the hemisphere of ``reference``'s row."""
    pose = pose.copy()
    flip = np.einsum("nk,nk->n", pose[:, :4], reference[:, :4]) < 0  # (N,)
    pose[flip, :4] *= -1
    return pose
