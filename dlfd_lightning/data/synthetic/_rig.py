"""World geometry and the fixed camera rig behind :mod:`dlfd_lightning.data.synthetic.dataset`.

Everything here works in one world frame in millimetres: the table is the plane z = 0, z points up, and the
tissue block rests on the table around the origin. Cameras follow the OpenCV convention (x right, y down,
z forward).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Final

import numpy as np
from numpy.typing import NDArray

from dlfd_lightning.core.constants import ALL_VIEWS, G_FRAME_SIZE

FloatArray = NDArray[np.float64]

WIDTH: Final = 310  # video width in px, as in d-lfd
HEIGHT: Final = 244  # video height in px
# g of Data.mat is in the cameras' original ~640x480 pixels; video pixel * scale = g
ORIGINAL_SCALE: Final = (G_FRAME_SIZE[0] / WIDTH, G_FRAME_SIZE[1] / HEIGHT)
TISSUE_SIZE: Final = (40.0, 30.0, 15.0)  # mm along tissue x, y, z
# tissue frame: origin at the centre of the top face, x along the 40 mm side, z up; at rest it sits here
TISSUE_REST_ORIGIN: Final = np.array([0.0, 0.0, TISSUE_SIZE[2]])
ARM2_GRASP_LOCAL: Final = np.array([-TISSUE_SIZE[0] / 2 - 1.5, 0.0, -6.0])  # jaws on the -x side face
NEEDLE_AXIS: Final = np.array([0.0, 1.0, 0.0])  # the needle turns in the world x-z plane
RCM_DISTANCE: Final = 200.0  # mm from the remote centre of motion to the tool tip, as dVRK insertion ~0.2 m


def rotation(axis: int, angle: float | FloatArray) -> FloatArray:
    """Rotation matrices about a coordinate axis.

    Args:
        axis: 0, 1 or 2 for x, y or z.
        angle: angle(s) in radians, any shape S.

    Returns:
        Rotation matrices of shape S + (3, 3).
    """
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((*a.shape, 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i], out[..., i, j], out[..., j, i], out[..., j, j] = c, -s, s, c
    return out


def homogeneous(rot: FloatArray, trans: FloatArray) -> FloatArray:
    """Stack rotations (..., 3, 3) and translations (..., 3) into homogeneous transforms (..., 4, 4)."""
    out = np.zeros((*rot.shape[:-2], 4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1.0
    return out


def invert(transform: FloatArray) -> FloatArray:
    """Invert rigid transforms (..., 4, 4) without a general matrix inverse."""
    rot_t = np.swapaxes(transform[..., :3, :3], -1, -2)  # (..., 3, 3)
    return homogeneous(rot_t, -np.einsum("...ij,...j->...i", rot_t, transform[..., :3, 3]))


def apply(transform: FloatArray, points: FloatArray) -> FloatArray:
    """Apply one transform (4, 4) to points (P, 3)."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def frame_with_z(z_axis: FloatArray, hint: FloatArray | None = None) -> FloatArray:
    """A rotation (3, 3) whose third column is ``z_axis``; the first column lies as close as possible to ``hint``."""
    z = z_axis / np.linalg.norm(z_axis)
    h = np.array([1.0, 0.0, 0.0]) if hint is None else hint
    if abs(float(h @ z)) > 0.95 * float(np.linalg.norm(h)):  # hint nearly parallel: any other axis will do
        h = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = h - (h @ z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def unit(v: FloatArray) -> FloatArray:
    """Normalise vectors along the last axis."""
    out: FloatArray = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return out


@dataclass(frozen=True)
class Camera:
    """A pinhole camera without distortion.

    Attributes:
        name: view name, e.g. ``"p2_left"``.
        intrinsics: (3, 3) matrix K in px for the 310 x 244 video.
        world_to_camera: (4, 4) transform from world to camera coordinates, mm.
    """

    name: str
    intrinsics: FloatArray
    world_to_camera: FloatArray

    @cached_property
    def position(self) -> FloatArray:
        """Optical centre in world coordinates, (3,) mm."""
        return invert(self.world_to_camera)[:3, 3]

    def project(self, points: FloatArray) -> FloatArray:
        """Project world points (P, 3) to pixels (P, 2); points must lie in front of the camera."""
        cam = apply(self.world_to_camera, points)  # (P, 3)
        uvw = cam @ self.intrinsics.T  # (P, 3)
        return uvw[:, :2] / uvw[:, 2:3]


@dataclass(frozen=True)
class Rig:
    """The fixed set-up shared by every trial of a dataset, like the real calibration.

    Attributes:
        cameras: the six cameras in :data:`~dlfd_lightning.core.constants.ALL_VIEWS` order (cameras 1..6).
        base_to_world: per arm (Arm 1, Arm 2), the (4, 4) pose of its base frame in the world, mm; the base
            origin is the arm's remote centre of motion (RCM), as on the dVRK.
        needle_centre: (3,) nominal centre of the needle's circle, mm (trials jitter around it).
    """

    cameras: tuple[Camera, ...]
    base_to_world: tuple[FloatArray, FloatArray]
    needle_centre: FloatArray

    def camera(self, view: str) -> Camera:
        """The camera of a view name."""
        return self.cameras[ALL_VIEWS.index(view)]


# (azimuth deg, elevation deg, distance mm, focal px): P1 and P2 watch from the front (-y), P3 from the +x side,
# out of Arm 1's line of approach so that its shaft does not hide the needle.
_PAIRS: Final = {"p1": (232.0, 47.0, 115.0, 360.0), "p2": (297.0, 38.0, 125.0, 340.0), "p3": (20.0, 52.0, 112.0, 380.0)}
_BASELINE: Final = 5.0  # mm between the left and right camera of a pair
_LOOK_AT: Final = np.array([2.0, 0.0, 13.0])  # near the needle's exit, so the cross sits mid-image


def _look_at(eye: FloatArray, target: FloatArray) -> FloatArray:
    """World-to-camera rotation (3, 3) of a camera at ``eye`` looking at ``target`` with the world z up."""
    z = unit(target - eye)
    x = unit(np.cross(z, np.array([0.0, 0.0, 1.0])))
    return np.stack([x, np.cross(z, x), z])  # rows: camera axes in world coordinates


def _base_frame(rcm: FloatArray, tool_dir: FloatArray, yaw: float, pitch: float) -> FloatArray:
    """Base pose (4, 4) at ``rcm`` oriented so that a tool along ``tool_dir`` reads joint angles (yaw, pitch).

    The real arms are not mounted square to the table, so their yaw and pitch sit far from zero; choosing the
    base orientation from target angles gives joint values in the same range as the real data.
    """
    # direction of the tool in the base frame for (yaw, pitch), see synthetic.joints_from_poses
    u_base = np.array([-np.sin(yaw) * np.cos(pitch), np.sin(pitch), -np.cos(yaw) * np.cos(pitch)])
    rot = frame_with_z(unit(tool_dir)) @ frame_with_z(u_base).T  # maps u_base onto tool_dir
    return homogeneous(rot, rcm)


CameraOffset = tuple[float, float, float]
"""(azimuth deg, elevation deg, distance mm) added to every camera pair's placement."""


def build_rig(camera_offset: CameraOffset = (0.0, 0.0, 0.0)) -> Rig:
    """Build the camera rig and arm bases (identical for every seed, as one real set-up would be).

    Args:
        camera_offset: (azimuth deg, elevation deg, distance mm) added to every pair's placement around the
            point the cameras look at: camera poses that a dataset of the default rig never shows (the test
            of transfer to new views). The arms and the scene stay where they are.
    """
    d_az, d_el, d_dist = (float(v) for v in camera_offset)
    cameras = []
    for pair, (az, el, dist, focal) in _PAIRS.items():
        a, e, dist = np.radians(az + d_az), np.radians(el + d_el), dist + d_dist
        eye = _LOOK_AT + dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        rot = _look_at(eye, _LOOK_AT)  # (3, 3)
        k = np.array([[focal, 0.0, WIDTH / 2 + 1.5], [0.0, focal, HEIGHT / 2 - 1.0], [0.0, 0.0, 1.0]])
        for side, offset in (("left", 0.0), ("right", _BASELINE)):
            centre = eye + offset * rot[0]  # the right camera sits along the left camera's x axis
            cameras.append(Camera(f"{pair}_{side}", k, homogeneous(rot, -rot @ centre)))
    centre = TISSUE_REST_ORIGIN + np.array([0.0, 0.0, 3.5])
    # Arm 1 comes in roughly along the needle axis so that turning the needle is mostly a roll of the tool
    dir1 = unit(np.array([-0.25, 0.75, 0.6]))
    grasp2 = TISSUE_REST_ORIGIN + ARM2_GRASP_LOCAL
    dir2 = unit(np.array([-0.85, -0.25, 0.5]))
    base1 = _base_frame(centre + RCM_DISTANCE * dir1, -dir1, 0.87, 0.47)
    base2 = _base_frame(grasp2 + RCM_DISTANCE * dir2, -dir2, -0.13, -0.44)
    return Rig(tuple(cameras), (base1, base2), centre)
