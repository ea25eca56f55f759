"""The OpenCV renderer behind :mod:`dlfd_lightning.data.synthetic.dataset`: per-trial appearance, scene drawing, noise.

It draws in the world frame and through the cameras of :mod:`dlfd_lightning.data.synthetic._rig`. Nothing in this module
draws random numbers itself: callers pass a ``numpy.random.Generator`` so that the generator stays
deterministic per trial.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from dlfd_lightning.data.synthetic._rig import HEIGHT, TISSUE_SIZE, WIDTH, Camera, FloatArray, Rig, apply, invert, unit

ImageArray = NDArray[np.uint8]

_SUBPIXEL: Final = 4  # cv2 drawing shift: coordinates carry 4 fractional bits
_NEAR: Final = 5.0  # mm: geometry closer to a camera than this is clipped away
_NOISE_BANK: Final = 8  # sensor-noise images per trial, picked at random per frame
_CROSS_HALF: Final = 5.0  # px: the red cross spans about 10 px like the real overlay


@dataclass(frozen=True)
class Appearance:
    """What one trial looks like: lit texture and colours, static backgrounds, sensor noise.

    Attributes:
        texture: (120, 160, 3) uint8 BGR texture of the tissue's top face, lighting baked in.
        side_colours: (4, 3) BGR colours of the side faces +x, -x, +y, -y, shaded and lit.
        needle_colour: BGR of the needle's bright core.
        needle_edge: BGR of the needle's dark rim, which keeps it visible on the light tissue.
        shaft_colour: BGR of the tool shafts.
        wrist_colour: BGR of the tool wrists and jaws.
        backgrounds: per camera (ALL_VIEWS order), (H, W, 3) uint8 table and wall.
        noise_up: (K, H, W, 3) uint8 positive part of the sensor noise bank.
        noise_down: (K, H, W, 3) uint8 negative part of the sensor noise bank.
    """

    texture: ImageArray
    side_colours: FloatArray
    needle_colour: tuple[float, float, float]
    needle_edge: tuple[float, float, float]
    shaft_colour: tuple[float, float, float]
    wrist_colour: tuple[float, float, float]
    backgrounds: tuple[ImageArray, ...]
    noise_up: ImageArray
    noise_down: ImageArray


def _lit(image: FloatArray, gain: float, contrast: float, tint: FloatArray) -> FloatArray:
    """Apply brightness, contrast about mid-grey and a per-channel tint to BGR values (..., 3)."""
    return np.clip(((image * tint - 128.0) * contrast + 128.0) * gain, 0.0, 255.0)


def _colour(bgr: FloatArray) -> tuple[float, float, float]:
    return (float(bgr[0]), float(bgr[1]), float(bgr[2]))


def _sponge_texture(rng: np.random.Generator, base: FloatArray) -> FloatArray:
    """A procedural sponge texture (120, 160, 3) float: blotches at two scales and dark pores."""
    h, w = 120, 160  # 4 px per mm over the 40 x 30 mm top face
    coarse = cv2.resize(rng.normal(size=(4, 5)), (w, h), interpolation=cv2.INTER_CUBIC)  # (h, w)
    fine = cv2.GaussianBlur(rng.normal(size=(h, w)), (0, 0), 1.0)  # (h, w)
    shade = 1.0 + 0.10 * coarse + 0.12 * fine  # (h, w)
    tex = np.ascontiguousarray(base[None, None, :] * shade[:, :, None])  # (h, w, 3)
    for _ in range(int(rng.integers(120, 220))):  # pores
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(tex, centre, int(rng.integers(1, 3)), _colour(0.7 * base), -1, cv2.LINE_AA)
    return tex


def _table_background(camera: Camera, table: FloatArray, wall: FloatArray, marks: FloatArray) -> FloatArray:
    """Wall gradient, the table plane and marks (M, 2, 3) on it, seen from one camera: (H, W, 3) float."""
    ramp = np.linspace(0.85, 1.1, HEIGHT)[:, None, None]  # (H, 1, 1): light falls off towards the top
    img = np.ascontiguousarray(np.broadcast_to(wall * ramp, (HEIGHT, WIDTH, 3)))  # (H, W, 3)
    corners = np.array([[-150.0, -150.0, 0.0], [150.0, -150.0, 0.0], [150.0, 150.0, 0.0], [-150.0, 150.0, 0.0]])
    _fill_polygon(img, camera, corners, _colour(table))
    for start, end in marks:
        _draw_segment(img, camera, start, end, _colour(0.75 * table), 0.8)
    return np.asarray(cv2.GaussianBlur(img, (0, 0), 0.7), dtype=np.float64)


def make_appearance(rng: np.random.Generator, rig: Rig) -> Appearance:
    """Draw one trial's lighting, texture, colours and noise level, for all six cameras.

    All six backgrounds are drawn whatever views are written, so a view's video does not depend on which
    other views were requested.
    """
    gain, contrast = rng.uniform(0.78, 1.18), rng.uniform(0.8, 1.15)
    tint = rng.uniform(0.9, 1.1, 3)  # (3,) BGR
    light = unit(np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.8, -0.2), 1.0]))  # (3,) towards the light
    # orange-to-peach sponge; green stays well above zero so that the red cross remains the only red
    base = np.array([rng.uniform(70.0, 150.0), rng.uniform(135.0, 185.0), rng.uniform(205.0, 238.0)])
    tex = _sponge_texture(rng, base) * (0.55 + 0.45 * light[2])
    normals = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])  # (4, 3) side faces
    shade = 0.35 + 0.5 * np.clip(normals @ light, 0.0, None)  # (4,)
    table = rng.uniform(110.0, 170.0) * rng.uniform(0.94, 1.06, 3)  # (3,) greyish metal
    wall = rng.uniform(60.0, 180.0, 3)  # (3,) anything behind the table
    # a few scratches on the table give the background static structure, the same in every camera
    starts = np.c_[rng.uniform(-70.0, 70.0, (4, 2)), np.zeros(4)]  # (4, 3) world mm
    marks = np.stack([starts, starts + np.c_[rng.uniform(-40.0, 40.0, (4, 2)), np.zeros(4)]], axis=1)  # (4, 2, 3)
    backgrounds = tuple(
        _lit(_table_background(cam, table, wall, marks), gain, contrast, tint).astype(np.uint8) for cam in rig.cameras
    )
    sigma = rng.uniform(1.0, 3.0)
    noise = rng.normal(0.0, sigma, size=(_NOISE_BANK, HEIGHT, WIDTH, 3))  # (K, H, W, 3)
    return Appearance(
        texture=_lit(tex, gain, contrast, tint).astype(np.uint8),
        side_colours=_lit(shade[:, None] * base[None, :], gain, contrast, tint),
        needle_colour=_colour(_lit(np.array([215.0, 215.0, 222.0]), gain, contrast, tint)),
        needle_edge=_colour(_lit(np.array([75.0, 75.0, 80.0]), gain, contrast, tint)),
        shaft_colour=_colour(_lit(np.array([40.0, 40.0, 42.0]), gain, contrast, tint)),
        wrist_colour=_colour(_lit(np.array([150.0, 150.0, 155.0]), gain, contrast, tint)),
        backgrounds=backgrounds,
        noise_up=np.clip(noise, 0, 255).astype(np.uint8),
        noise_down=np.clip(-noise, 0, 255).astype(np.uint8),
    )


@dataclass(frozen=True)
class SceneState:
    """What the cameras see at one instant, in world mm.

    Attributes:
        tissue_to_world: (4, 4) pose of the tissue frame.
        needle: (P, 3) points along the needle from its tail to its tip.
        needle_outside: (P,) which needle points lie outside the tissue (the entered part is hidden).
        arm1_tip: (3,) needle holder tip (Arm 1 end effector).
        arm2_tip: (3,) grasper tip (Arm 2 end effector).
        mark: (3,) the desired exit mark, drawn as the red cross when logging has started.
    """

    tissue_to_world: FloatArray
    needle: FloatArray
    needle_outside: NDArray[np.bool_]
    arm1_tip: FloatArray
    arm2_tip: FloatArray
    mark: FloatArray


def _fixed(uv: FloatArray) -> NDArray[np.int32]:
    """Pixels (P, 2) to cv2's fixed-point drawing coordinates (sub-pixel accurate, shift = _SUBPIXEL)."""
    return np.round(uv * (1 << _SUBPIXEL)).astype(np.int32)


def _clip_near(camera: Camera, points: FloatArray, closed: bool) -> FloatArray:
    """Clip a polygon or polyline (P, 3) in world mm against the camera's near plane; returns (Q, 3) world."""
    depth = apply(camera.world_to_camera, points)[:, 2] - _NEAR  # (P,)
    count = len(points) if closed else len(points) - 1
    out: list[FloatArray] = []
    for i in range(count):
        j = (i + 1) % len(points)
        if depth[i] >= 0:
            out.append(points[i])
        if (depth[i] >= 0) != (depth[j] >= 0):  # the edge crosses the plane: keep the crossing point
            w = depth[i] / (depth[i] - depth[j])
            out.append(points[i] + w * (points[j] - points[i]))
    if not closed and depth[-1] >= 0:
        out.append(points[-1])
    return np.array(out).reshape(-1, 3)


def _fill_polygon(img: FloatArray | ImageArray, camera: Camera, corners: FloatArray, colour: Sequence[float]) -> None:
    visible = _clip_near(camera, corners, closed=True)
    if len(visible) >= 3:
        pts = _fixed(camera.project(visible))
        cv2.fillPoly(img, [pts], colour, cv2.LINE_AA, _SUBPIXEL)


def _draw_segment(
    img: FloatArray | ImageArray, camera: Camera, a: FloatArray, b: FloatArray, colour: Sequence[float], diameter: float
) -> None:
    """Draw a 3-D segment as a line whose width is the projected ``diameter`` (mm) at its nearer end."""
    seg = _clip_near(camera, np.stack([a, b]), closed=False)  # (2, 3) or empty
    if len(seg) < 2:
        return
    depth = float(apply(camera.world_to_camera, seg)[:, 2].min())
    width = int(np.clip(round(camera.intrinsics[0, 0] * diameter / depth), 1, 30))
    p, q = _fixed(camera.project(seg))
    cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), colour, width, cv2.LINE_AA, _SUBPIXEL)


def _draw_tool(img: ImageArray, camera: Camera, look: Appearance, rcm: FloatArray, tip: FloatArray) -> None:
    """A tool: dark 5.5 mm shaft from the RCM to the wrist, then a thin light wrist and jaws to the tip."""
    wrist = tip - 9.0 * unit(tip - rcm)
    _draw_segment(img, camera, rcm, wrist, look.shaft_colour, 5.5)
    _draw_segment(img, camera, wrist, tip, look.wrist_colour, 2.0)


_TISSUE_CORNERS: Final = np.array(
    [
        [sx * TISSUE_SIZE[0] / 2, sy * TISSUE_SIZE[1] / 2, z]
        for z in (0.0, -TISSUE_SIZE[2])
        for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
    ]
)  # (8, 3) tissue frame: top face first (counter-clockwise from above), then the bottom face


_SIDE_FACES: Final = ((1, 2, 6, 5), (3, 0, 4, 7), (2, 3, 7, 6), (0, 1, 5, 4))  # +x, -x, +y, -y
_SIDE_NORMALS: Final = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])  # (4, 3) tissue frame


def _draw_tissue(img: ImageArray, camera: Camera, look: Appearance, tissue_to_world: FloatArray) -> None:
    """Draw the block's visible faces; a convex box's front faces never overlap, so their order is free."""
    corners = apply(tissue_to_world, _TISSUE_CORNERS)  # (8, 3) world
    eye = camera.position
    normals = _SIDE_NORMALS @ tissue_to_world[:3, :3].T  # (4, 3) world
    for face, normal, colour in zip(_SIDE_FACES, normals, look.side_colours, strict=True):
        quad = corners[list(face)]  # (4, 3)
        if float(normal @ (eye - quad.mean(axis=0))) > 0:
            _fill_polygon(img, camera, quad, _colour(colour))
    th, tw = look.texture.shape[:2]
    src = np.array([[0, 0], [tw, 0], [tw, th], [0, th]], dtype=np.float32)  # texture corners, top-face order
    dst = camera.project(corners[:4]).astype(np.float32)  # (4, 2)
    homography = cv2.getPerspectiveTransform(src, dst)
    # BORDER_TRANSPARENT writes only the pixels that the face covers, which saves a mask
    cv2.warpPerspective(look.texture, homography, (WIDTH, HEIGHT), img, cv2.INTER_LINEAR, cv2.BORDER_TRANSPARENT)


def inside_tissue(points: FloatArray, tissue_to_world: FloatArray) -> NDArray[np.bool_]:
    """Which points (P, 3) lie inside the tissue block (the entered part of the needle is hidden)."""
    local = apply(invert(tissue_to_world), points)  # (P, 3)
    half = np.array([TISSUE_SIZE[0] / 2, TISSUE_SIZE[1] / 2])
    inside: NDArray[np.bool_] = np.all(np.abs(local[:, :2]) <= half, axis=1)
    return inside & (local[:, 2] <= 0.0) & (local[:, 2] >= -TISSUE_SIZE[2])


def draw_scene(rig: Rig, look: Appearance, camera_index: int, state: SceneState) -> ImageArray:
    """Render one camera's clean view of a state, without the red cross and sensor noise.

    Args:
        rig: the camera rig and arm bases.
        look: the trial's appearance.
        camera_index: 0..5, the camera's position in ALL_VIEWS.
        state: what to draw.

    Returns:
        (H, W, 3) uint8 BGR image.
    """
    camera = rig.cameras[camera_index]
    img = look.backgrounds[camera_index].copy()
    rcm1, rcm2 = rig.base_to_world[0][:3, 3], rig.base_to_world[1][:3, 3]
    # Arm 2 holds the block's side: its tool is hidden behind the block when that side faces away
    centre = state.tissue_to_world[:3, 3]
    arm2_behind = float((state.arm2_tip - centre) @ (camera.position - centre)) < 0
    if arm2_behind:
        _draw_tool(img, camera, look, rcm2, state.arm2_tip)
    _draw_tissue(img, camera, look, state.tissue_to_world)
    if not arm2_behind:
        _draw_tool(img, camera, look, rcm2, state.arm2_tip)
    outside = state.needle_outside  # (P,)
    uv = _fixed(camera.project(state.needle))  # (P, 2)
    # split the needle into its visible runs: before the entry point and after the exit point
    edges = np.flatnonzero(np.diff(np.concatenate([[0], outside.astype(np.int8), [0]])))
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        if stop - start >= 2:
            run = [uv[start:stop]]
            cv2.polylines(img, run, False, look.needle_edge, 3, cv2.LINE_AA, _SUBPIXEL)
            cv2.polylines(img, run, False, look.needle_colour, 1, cv2.LINE_AA, _SUBPIXEL)
    _draw_tool(img, camera, look, rcm1, state.arm1_tip)
    return img


def add_sensor_noise(img: ImageArray, look: Appearance, rng: np.random.Generator) -> ImageArray:
    """Return a copy of ``img`` with one of the trial's sensor-noise images added (saturating uint8)."""
    k = int(rng.integers(_NOISE_BANK))
    return np.asarray(cv2.subtract(cv2.add(img, look.noise_up[k]), look.noise_down[k]), dtype=np.uint8)


def draw_cross(img: ImageArray, uv: FloatArray) -> None:
    """Overlay the red cross (BGR 0, 0, 255), about 10 px wide and 2 px thick, centred on pixel ``uv`` (2,)."""
    for d in (np.array([_CROSS_HALF, 0.0]), np.array([0.0, _CROSS_HALF])):
        p, q = _fixed(np.stack([uv - d, uv + d]))
        cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), (0, 0, 255), 2, cv2.LINE_AA, _SUBPIXEL)
