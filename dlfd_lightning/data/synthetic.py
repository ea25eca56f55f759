"""Synthetic needle insertions written in exactly the d-lfd on-disk layout.

A tissue block sits on a table and is carried by Arm 2; Arm 1 turns a semicircular needle about a fixed axis,
so the needle enters the block's top face at a fixed world point and would leave it at a fixed exit point
``X_exit``. The desired exit is a mark on the tissue (the red cross in the videos) at a per-trial random place.
Arm 2's controller pulls the tissue so that the mark moves onto ``X_exit``, and its servo tracks the set-point
with a lag, as the real robot's does:

    f_t = d_t + k_t (X_exit - M_t) / a + r_t,        r_t = b r_{t-1} + e_t,        e_t ~ N(0, 0.009 mm),
    d_{t+1} = d_t + a (f_t - d_t) + w_t,              w_t ~ N(0, 0.005 mm)           (per axis),

where ``M_t`` is the mark's current world position, ``a = 0.5`` the servo's tracking per sample and ``r`` a
slowly forgotten (``b = 0.9``) jitter of the set-point. The command so leads the measured pose by a smooth
offset whose increments are nearly white, the relation the real recordings show (their offsets f - d have
increments of about 0.014 mm, their steps are smooth): "the last command plus the last measured step" is
then the strongest trivial predictor, short of the jitter ``e``. Where the tissue must go depends on where the
mark is, which only the images (and the derived fields g, h) show. Everything is drawn from
``numpy.random.default_rng`` streams keyed on (seed, trial), so the output is the same for any number of
worker processes.

Example:
    >>> from dlfd_lightning.data.synthetic import write_synthetic_dataset
    >>> root = write_synthetic_dataset("/tmp/dlfd_synth", trials=3, samples=(20, 30))  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import shutil
import time
import uuid
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Final

import cv2
import numpy as np
import scipy.io
from numpy.typing import NDArray
from tqdm.auto import tqdm

from dlfd_lightning.core.constants import ALL_VIEWS
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data import _scene
from dlfd_lightning.data._scene import ORIGINAL_SCALE, CameraOffset, FloatArray, Rig, SceneState, build_rig

__all__ = [
    "FPS",
    "Trajectory",
    "TrialParams",
    "build_rig",
    "data_cells",
    "frame_of_sample",
    "joints_from_poses",
    "pixel_tracks",
    "render_trial_videos",
    "sample_trial_params",
    "simulate_trial",
    "video_length",
    "write_synthetic_dataset",
]

logger = logging.getLogger(__name__)

FPS: Final = 25  # video frame rate, as in d-lfd
G_ROWS: Final = 8  # rows of g: cameras 1..6, then the last row repeated, like the real trial 1

# Physics constants (mm, rad, samples) --------------------------------------------------------------------
# Arm 1 drives the needle along one fixed path in every trial (as in d-lfd), so the exit point is the same
# up to the arm's repeatability; what varies, and only the images show, is where the exit mark sits.
NEEDLE_RADIUS: Final = (10.0, 10.0)  # mm; at most 11 so that every exit mark stays on the 40 mm top face
CENTRE_HEIGHT: Final = (0.38, 0.38)  # needle-circle centre above the top face, as a fraction of the radius
NEEDLE_JITTER: Final = 0.3  # mm, uniform half-range of the circle centre in x and y (repeatability)
APPROACH: Final = 0.3  # rad of needle turn before the tip touches the tissue
GRASP_FROM_TAIL: Final = 0.25  # rad along the needle from its tail to the holder's jaws
TISSUE_JITTER: Final = 4.0  # mm, uniform half-range of the block's initial x, y placement
TISSUE_YAW: Final = math.radians(4.0)  # uniform half-range of the block's initial yaw
MARK_REGION: Final = (8.0, 6.0)  # mm, uniform half-ranges of the mark around the nominal exit (tissue x, y)
BUMP_AMPLITUDE: Final = (0.5, 1.5)  # mm, surface displacement near the needle at full insertion depth
BUMP_SIGMA: Final = 5.0  # mm, width of the Gaussian bump around the needle tip
GAIN: Final = (0.010, 0.012)  # controller gain k per sample (one controller): the mark nears the exit over a trial
RAMP: Final = (15, 35)  # samples over which the gain ramps up smoothly from zero
SERVO_NOISE: Final = 0.005  # mm, std of the white realisation noise w per axis (real steps are smooth)
TRACKING: Final = 0.5  # the servo closes this share of the set-point's offset per sample (real: 0.5-0.7)
SETPOINT_JITTER: Final = 0.009  # mm, std of the set-point jitter's white increments e per axis
SETPOINT_MEMORY: Final = 0.9  # per sample, how much of its jitter r the set-point keeps
START_S: Final = (2.9, 7.1)  # s, range of the logging start, drawn on a 0.05 s grid
ARM2_ROLL: Final = 0.4  # rad, half-range of Arm 2's random roll about its tool axis
ARM2_TILT: Final = 0.15  # rad, half-range of Arm 2's random wrist tilt


# Parameters and trajectories -----------------------------------------------------------------------------


@dataclass(frozen=True)
class TrialParams:
    """Everything random about one trial's robot motion (its appearance has its own stream).

    Attributes:
        trial: trial number, from 1.
        n_samples: number of robot samples N.
        start_ticks: logging start in 0.05 s units (start_s = start_ticks / 20).
        radius: needle radius, mm.
        centre: (3,) world centre of the needle's circle, mm.
        tissue_origin: (3,) initial world position of the tissue frame (top-face centre), mm.
        tissue_yaw: the block's yaw about the world z axis, rad (constant within the trial).
        mark_local: (3,) the desired exit mark in tissue coordinates, mm (on the top face).
        bump: surface displacement amplitude at full depth, mm.
        gain: controller gain k per sample once ramped up.
        ramp: samples of the gain's ramp-up.
        speed: (4,) amplitudes and phases (a1, p1, a2, p2) of the needle's speed profile.
        arm2_rotation: (3, 3) Arm 2's end-effector orientation in the world (constant within the trial).
        noise: (N, 3) realisation noise w_t of Arm 2, mm.
        jitter: (N, 3) increments e_t of the set-point jitter, mm.
    """

    trial: int
    n_samples: int
    start_ticks: int
    radius: float
    centre: FloatArray
    tissue_origin: FloatArray
    tissue_yaw: float
    mark_local: FloatArray
    bump: float
    gain: float
    ramp: int
    speed: FloatArray
    arm2_rotation: FloatArray
    noise: FloatArray
    jitter: FloatArray

    @property
    def start_s(self) -> float:
        """Second of the video at which logging starts."""
        return self.start_ticks / 20

    @property
    def entry_angle(self) -> float:
        """Needle angle (rad, about the centre in the x-z plane) at which the tip meets the top face going in."""
        return math.pi + math.asin(self.centre_height / self.radius)

    @property
    def exit_angle(self) -> float:
        """Needle angle at which the tip comes back out of the top face."""
        return 2 * math.pi - math.asin(self.centre_height / self.radius)

    @property
    def centre_height(self) -> float:
        """Height of the needle circle's centre above the top face of a block at rest, mm."""
        return float(self.centre[2] - _scene.TISSUE_REST_ORIGIN[2])

    def needle_point(self, angle: FloatArray) -> FloatArray:
        """World points (..., 3) of the needle's circle at angles (...) rad."""
        a = np.asarray(angle)
        circle = np.stack([np.cos(a), np.zeros_like(a), np.sin(a)], axis=-1)  # (..., 3)
        return self.centre + self.radius * circle


def sample_trial_params(seed: int, trial: int, samples: tuple[int, int] = (129, 220)) -> TrialParams:
    """Draw one trial's motion parameters from the stream keyed on (seed, trial).

    Args:
        seed: dataset seed, >= 0.
        trial: trial number, >= 1.
        samples: inclusive range of the sample count.

    Returns:
        The trial's parameters; the same for the same arguments in any process.
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(trial, 0)))
    n = int(rng.integers(samples[0], samples[1] + 1))
    lo, hi = round(START_S[0] * 20), round(START_S[1] * 20)
    start_ticks = int(rng.integers(lo, hi + 1))
    radius = rng.uniform(*NEEDLE_RADIUS)
    height = radius * rng.uniform(*CENTRE_HEIGHT)
    centre = _scene.TISSUE_REST_ORIGIN + np.array([*rng.uniform(-NEEDLE_JITTER, NEEDLE_JITTER, 2), height])
    tissue_origin = _scene.TISSUE_REST_ORIGIN + np.array([*rng.uniform(-TISSUE_JITTER, TISSUE_JITTER, 2), 0.0])
    yaw = rng.uniform(-TISSUE_YAW, TISSUE_YAW)
    # the nominal exit in the coordinates of a block at rest, then the per-trial offset of the mark
    nominal_exit = centre - _scene.TISSUE_REST_ORIGIN + np.array([math.sqrt(radius**2 - height**2), 0.0, -height])
    half = np.array(MARK_REGION)
    mark = nominal_exit + np.append(rng.uniform(-half, half), 0.0)
    speed = np.array(
        [rng.uniform(0.0, 0.3), rng.uniform(0, 2 * np.pi), rng.uniform(0.0, 0.2), rng.uniform(0, 2 * np.pi)]
    )
    # Arm 2's tool points from its RCM towards the grasp; roll and tilt vary per trial
    grasp = tissue_origin + _scene.rotation(2, yaw) @ _scene.ARM2_GRASP_LOCAL
    rcm2 = build_rig().base_to_world[1][:3, 3]
    rot2 = (
        _scene.frame_with_z(grasp - rcm2, np.array([0.0, 0.0, 1.0]))
        @ _scene.rotation(2, rng.uniform(-ARM2_ROLL, ARM2_ROLL))
        @ _scene.rotation(0, rng.uniform(-ARM2_TILT, ARM2_TILT))
    )
    return TrialParams(
        trial=trial,
        n_samples=n,
        start_ticks=start_ticks,
        radius=radius,
        centre=centre,
        tissue_origin=tissue_origin,
        tissue_yaw=yaw,
        mark_local=mark,
        bump=rng.uniform(*BUMP_AMPLITUDE),
        gain=rng.uniform(*GAIN),
        ramp=int(rng.integers(RAMP[0], RAMP[1] + 1)),
        speed=speed,
        arm2_rotation=rot2,
        noise=rng.normal(0.0, SERVO_NOISE, size=(n, 3)),
        jitter=rng.normal(0.0, SETPOINT_JITTER, size=(n, 3)),
    )


@dataclass(frozen=True)
class Trajectory:
    """A simulated trial in world mm, sampled at t = 0..N (one more state than logged samples).

    Attributes:
        params: the trial's parameters.
        tip_angle: (N + 1,) needle tip angle, rad.
        arm1: (N + 1, 4, 4) needle holder pose (Arm 1 end effector).
        arm2: (N + 1, 4, 4) realised grasper pose (Arm 2 end effector), d.
        command: (N, 3) Arm 2's commanded position f_t.
        setpoint_jitter: (N, 3) the jitter r_t of the set-point, mm.
        mark: (N + 1, 3) the mark's world position M_t, deformation included.
        gain: (N,) controller gain k_t after the ramp-up.
        exit_point: (3,) where the needle leaves the top face of a block at rest, X_exit.
    """

    params: TrialParams
    tip_angle: FloatArray
    arm1: FloatArray
    arm2: FloatArray
    command: FloatArray
    setpoint_jitter: FloatArray
    mark: FloatArray
    gain: FloatArray
    exit_point: FloatArray

    def tissue_pose(self, t: int) -> FloatArray:
        """Pose (4, 4) of the tissue frame at t: the grasper carries the block rigidly."""
        rot = _scene.rotation(2, self.params.tissue_yaw)
        return _scene.homogeneous(rot, self.arm2[t, :3, 3] - rot @ _scene.ARM2_GRASP_LOCAL)

    def scene_state(self, t: int) -> SceneState:
        """What the cameras see at state t."""
        tail = self.tip_angle[t] - math.pi
        tissue = self.tissue_pose(t)
        needle = self.params.needle_point(np.linspace(tail, self.tip_angle[t], 48))  # (48, 3)
        return SceneState(
            tissue_to_world=tissue,
            needle=needle,
            needle_outside=~_scene.inside_tissue(needle, tissue),
            arm1_tip=self.arm1[t, :3, 3],
            arm2_tip=self.arm2[t, :3, 3],
            mark=self.mark[t],
        )


def _progress(n: int, speed: FloatArray) -> FloatArray:
    """Needle progress s (N + 1,) from 0 to 1: a smooth speed that is slow at both ends, per-trial harmonics."""
    u = np.linspace(0.0, 1.0, 2 * n + 1)  # (2N + 1,) fine grid for the integral
    a1, p1, a2, p2 = speed
    v = (0.3 + np.sin(np.pi * u)) * (1 + a1 * np.sin(2 * np.pi * u + p1) + a2 * np.sin(4 * np.pi * u + p2))
    s = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2)])  # trapezoid rule, (2N + 1,)
    out: FloatArray = (s / s[-1])[::2]
    return out


def _bump(params: TrialParams, tip: FloatArray, top_z: float, mark: FloatArray) -> FloatArray:
    """Displacement (3,) of the surface at ``mark`` caused by the needle tip at ``tip``.

    It grows with the tip's depth below the top face and falls off as a Gaussian of the horizontal distance;
    the surface bulges up and is dragged towards the needle.
    """
    depth = min(max((top_z - float(tip[2])) / (params.radius - params.centre_height), 0.0), 1.0)
    towards = tip[:2] - mark[:2]
    dist = float(np.linalg.norm(towards))
    weight = params.bump * depth * math.exp(-(dist**2) / (2 * BUMP_SIGMA**2))
    lateral = towards / dist if dist > 1e-9 else np.zeros(2)
    return weight * np.array([0.6 * lateral[0], 0.6 * lateral[1], 0.8])


def simulate_trial(params: TrialParams) -> Trajectory:
    """Run the needle's arc and Arm 2's mark-following controller for one trial."""
    n = params.n_samples
    s = _progress(n, params.speed)  # (N + 1,)
    # the tip starts APPROACH before the entry and stops level with the centre (angle 2 pi): the tail is then
    # level with the centre on the other side, so the holder never has to enter the tissue
    start, end = params.entry_angle - APPROACH, 2 * math.pi
    tip = start + s * (end - start)  # (N + 1,)
    grasp = tip - math.pi + GRASP_FROM_TAIL  # (N + 1,)
    # holder: x radial at the grasp, z along -needle axis; it turns rigidly with the needle about the axis
    radial0 = params.needle_point(grasp[0]) - params.centre
    z0 = -_scene.NEEDLE_AXIS
    x0 = radial0 / np.linalg.norm(radial0)
    rot1_0 = np.stack([x0, np.cross(z0, x0), z0], axis=1)  # (3, 3)
    rot1 = _scene.rotation(1, -(tip - tip[0])) @ rot1_0  # (N + 1, 3, 3); +angle in x-z is -angle about y
    arm1 = _scene.homogeneous(rot1, params.needle_point(grasp))  # (N + 1, 4, 4)

    exit_point = params.needle_point(np.array(params.exit_angle))  # (3,)
    rot_t = _scene.rotation(2, params.tissue_yaw)
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.minimum(np.arange(n) / params.ramp, 1.0))  # (N,)
    gain = params.gain * ramp  # (N,)
    pos = np.empty((n + 1, 3))  # realised Arm 2 positions d
    command = np.empty((n, 3))  # commanded positions f
    setpoint_jitter = np.empty((n, 3))  # r, built from the increments e of params.jitter
    mark = np.empty((n + 1, 3))
    pos[0] = params.tissue_origin + rot_t @ _scene.ARM2_GRASP_LOCAL
    for t in range(n + 1):
        origin = pos[t] - rot_t @ _scene.ARM2_GRASP_LOCAL  # tissue frame origin (top-face centre)
        rigid = origin + rot_t @ params.mark_local
        mark[t] = rigid + _bump(params, params.needle_point(tip[t]), float(origin[2]), rigid)
        if t < n:
            setpoint_jitter[t] = (SETPOINT_MEMORY * setpoint_jitter[t - 1] if t else 0.0) + params.jitter[t]
            command[t] = pos[t] + gain[t] * (exit_point - mark[t]) / TRACKING + setpoint_jitter[t]
            pos[t + 1] = pos[t] + TRACKING * (command[t] - pos[t]) + params.noise[t]
    arm2 = _scene.homogeneous(np.broadcast_to(params.arm2_rotation, (n + 1, 3, 3)), pos)
    return Trajectory(params, tip, arm1, arm2, command, setpoint_jitter, mark, gain, exit_point)


# Robot fields of Data.mat --------------------------------------------------------------------------------


def joints_from_poses(poses: FloatArray) -> FloatArray:
    """Joint positions (T, 6) of a remote-centre-of-motion arm from end-effector poses (T, 4, 4) in its base.

    The base origin is the RCM. Outer yaw q1 and pitch q2 point the shaft through the RCM at the tip, the
    insertion q3 is the RCM-to-tip distance (same unit as the poses), and the wrist (q4 roll about the shaft,
    q5 pitch, q6 yaw) makes up the rest of the orientation: R = Ry(q1) Rx(q2) Rz(q4) Rx(q5) Ry(q6). Angles are
    unwrapped over time so that they run continuously like joint encoders.
    """
    p = poses[:, :3, 3]  # (T, 3)
    insertion = np.linalg.norm(p, axis=1)  # (T,)
    u = p / insertion[:, None]  # (T, 3) shaft direction, = Ry(q1) Rx(q2) (0, 0, -1)
    yaw = np.arctan2(-u[:, 0], -u[:, 2])
    pitch = np.arcsin(np.clip(u[:, 1], -1.0, 1.0))
    shaft = _scene.rotation(1, yaw) @ _scene.rotation(0, pitch)  # (T, 3, 3)
    w = np.swapaxes(shaft, 1, 2) @ poses[:, :3, :3]  # (T, 3, 3) wrist rotation Rz(q4) Rx(q5) Ry(q6)
    roll = np.arctan2(-w[:, 0, 1], w[:, 1, 1])
    wrist_pitch = np.arcsin(np.clip(w[:, 2, 1], -1.0, 1.0))
    wrist_yaw = np.arctan2(-w[:, 2, 0], w[:, 2, 2])
    joints = np.stack([yaw, pitch, insertion, roll, wrist_pitch, wrist_yaw], axis=1)  # (T, 6)
    angles = np.unwrap(joints[:, [0, 1, 3, 4, 5]], axis=0)  # (T, 5)
    # Like absolute joint encoders, every trial must report the same branch: this rig's wrist angles sit near
    # +-pi, where arctan2 would give -pi in one trial and +pi in the next. Shift each trajectory by whole
    # turns so that it starts in [-pi/2, 3pi/2), a range whose edge is far from every joint of the rig.
    turns = np.floor((angles[:1] + np.pi / 2) / (2 * np.pi))  # (1, 5)
    joints[:, [0, 1, 3, 4, 5]] = angles - 2 * np.pi * turns
    return joints


def _to_base(world: FloatArray, base_to_world: FloatArray) -> FloatArray:
    """World poses (T, 4, 4) in mm to base-frame poses in metres."""
    out = _scene.invert(base_to_world) @ world  # (T, 4, 4)
    out[:, :3, 3] /= 1000.0
    return out


def pixel_tracks(traj: Trajectory, rig: Rig) -> FloatArray:
    """Video pixel positions (N, 6, 2) of the mark at each logged sample in cameras 1..6."""
    marks = traj.mark[:-1]  # (N, 3)
    return np.stack([cam.project(marks) for cam in rig.cameras], axis=1)


def data_cells(traj: Trajectory, rig: Rig) -> NDArray[np.object_]:
    """The Data.mat cell array: (1, N) object array of (1, 8) cells {a, b, c, d, e, f, g, h}."""
    n = traj.params.n_samples
    base1, base2 = rig.base_to_world
    c_all = _to_base(traj.arm1, base1)  # (N + 1, 4, 4) m
    d_all = _to_base(traj.arm2, base2)  # (N + 1, 4, 4) m
    # f shares d's rotation exactly, as in the real data: copy it instead of recomputing it
    f_all = d_all[:n].copy()
    f_all[:, :3, 3] = (_scene.apply(_scene.invert(base2), traj.command)) / 1000.0
    a_all, b_all = joints_from_poses(c_all), joints_from_poses(d_all)  # (N + 1, 6)
    g_all = pixel_tracks(traj, rig) * np.array(ORIGINAL_SCALE)  # (N, 6, 2) in ~640x480 px
    g_all = np.concatenate([g_all, np.repeat(g_all[:, -1:], G_ROWS - 6, axis=1)], axis=1)  # (N, 8, 2)
    h_all = _scene.apply(rig.cameras[2].world_to_camera, traj.mark[:-1])  # (N, 3) camera 3 = P2 left, mm
    cells = np.empty((1, n), dtype=object)
    for t in range(n):
        cell = np.empty((1, 8), dtype=object)
        fields = (
            a_all[t].reshape(6, 1),
            b_all[t].reshape(6, 1),
            c_all[t],
            d_all[t],
            c_all[t + 1],
            f_all[t],
            g_all[t],
            h_all[t].reshape(1, 3),
        )
        for i, value in enumerate(fields):
            cell[0, i] = np.ascontiguousarray(value)
        cells[0, t] = cell
    return cells


# Videos --------------------------------------------------------------------------------------------------


def frame_of_sample(start_s: float, n_frames: int, n_samples: int) -> NDArray[np.int64]:
    """The video frame of each robot sample by the d-lfd sync rule, in exact arithmetic.

    Sample k goes with the frame at time start_s + k * (n_frames / 25 - start_s) / n_samples, i.e. frame
    floor(that * 25). Exact fractions avoid float results like 99.999999 where the time falls on a frame edge.

    Args:
        start_s: logging start in seconds (a multiple of 0.01 is represented exactly).
        n_frames: frames in each video of the trial.
        n_samples: robot samples N.

    Returns:
        (N,) int64 frame indices.
    """
    start = Fraction(start_s).limit_denominator(1000)
    span = (Fraction(n_frames, FPS) - start) / n_samples
    return np.array([math.floor((start + k * span) * FPS) for k in range(n_samples)], dtype=np.int64)


def video_length(params: TrialParams) -> int:
    """Frames per video: round(start_s * 25) (halves rounded up) + N."""
    return (5 * params.start_ticks + 2) // 4 + params.n_samples  # 25 * ticks / 20 = 5 * ticks / 4


def _open_writer(path: Path) -> cv2.VideoWriter:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), float(FPS), (_scene.WIDTH, _scene.HEIGHT))
    if not writer.isOpened():
        raise OSError(f"cannot open {path} for writing with OpenCV's 'mp4v' encoder; is FFmpeg support built in?")
    return writer


def render_trial_videos(trial_dir: Path, traj: Trajectory, rig: Rig, seed: int, views: Sequence[str]) -> None:
    """Write one mp4 per view: a still scene without cross before logging, then one frame per sample.

    Frames before the first sample's frame show the initial state; a trailing frame that no sample maps to
    (when start_s * 25 rounds up) holds the last sample.
    """
    params = traj.params
    look = _scene.make_appearance(np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(params.trial, 1))), rig)
    n_frames = video_length(params)
    frames = frame_of_sample(params.start_s, n_frames, params.n_samples)  # (N,)
    sample_at = np.full(n_frames, -1)  # (F,) sample shown by each frame, -1 before logging
    sample_at[frames] = np.arange(params.n_samples)
    sample_at[frames[-1] + 1 :] = params.n_samples - 1
    states = [traj.scene_state(t) for t in range(params.n_samples)]
    pixels = pixel_tracks(traj, rig)  # (N, 6, 2) video px, the same projection that g records
    for view in views:
        index = ALL_VIEWS.index(view)
        noise_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(params.trial, 2, index)))
        still = _scene.draw_scene(rig, look, index, states[0])
        writer = _open_writer(trial_dir / f"{view}.mp4")
        try:
            for k in sample_at:
                if k < 0:
                    writer.write(_scene.add_sensor_noise(still, look, noise_rng))
                    continue
                img = _scene.add_sensor_noise(_scene.draw_scene(rig, look, index, states[k]), look, noise_rng)
                _scene.draw_cross(img, pixels[k, index])
                writer.write(img)
        finally:
            writer.release()


# Writing -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _TrialJob:
    root: Path
    seed: int
    trial: int
    views: tuple[str, ...]
    samples: tuple[int, int]
    camera_offset: CameraOffset


def _write_trial(job: _TrialJob) -> tuple[int, int]:
    """Write Data/<n>/ of one trial; returns (N, start_ticks)."""
    rig = build_rig(job.camera_offset)
    params = sample_trial_params(job.seed, job.trial, job.samples)
    traj = simulate_trial(params)
    trial_dir = job.root / "Data" / str(job.trial)
    trial_dir.mkdir(parents=True)
    scipy.io.savemat(trial_dir / "Data.mat", {"Data": data_cells(traj, rig)}, do_compression=True)
    render_trial_videos(trial_dir, traj, rig, job.seed, job.views)
    return params.n_samples, params.start_ticks


def _init_worker() -> None:
    cv2.setNumThreads(1)  # one process per core already; OpenCV's own threads would only compete


def _run_jobs(jobs: list[_TrialJob], workers: int, progress: bool) -> Iterator[tuple[int, int]]:
    bar = tqdm(total=len(jobs), desc="synthetic trials", unit="trial", disable=not progress)
    try:
        if workers == 1:
            for job in jobs:
                yield _write_trial(job)
                bar.update()
            return
        # spawn, not fork: the parent may hold threads (torch, OpenCV) that a fork would copy mid-state
        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker)
        try:
            for result in pool.map(_write_trial, jobs):
                yield result
                bar.update()
        finally:
            # after a failure, drop the trials not yet started instead of rendering them for nothing
            pool.shutdown(wait=True, cancel_futures=True)
    finally:
        bar.close()


def _calibration_rows(rig: Rig) -> tuple[list[list[float]], dict[str, FloatArray]]:
    """Rows of calibrationData.csv and the Eye2Hand transforms, both arm base -> camera in mm."""
    rows: list[list[float]] = []
    eye2hand: dict[str, FloatArray] = {}
    for arm in (1, 2):
        for pair in (1, 2, 3):
            left, right = (
                cam.world_to_camera @ rig.base_to_world[arm - 1] for cam in rig.cameras[2 * pair - 2 : 2 * pair]
            )
            eye2hand[f"R{arm}_P{pair}"] = left
            rows.append([*left[:3, :3].ravel(), *left[:3, 3]])  # rotation row-major, then t (as the real file)
            rows.append([*right[:3, :].ravel()])  # 3x4 [R|t] row-major (as the real file's even rows)
    return rows, eye2hand


def _start_text(ticks: int) -> str:
    """start_s as the real sync_start_s.csv writes it: '3.7', '6', '4.05'."""
    return f"{ticks / 20:.2f}".rstrip("0").rstrip(".")


def _write_index_files(root: Path, results: list[tuple[int, int]], rig: Rig) -> None:
    data = root / "Data"
    sizes = ",".join(f"{float(n):.1f}" for n, _ in results)
    (data / "DatasetSize.csv").write_text(sizes + "\n")
    rows, eye2hand = _calibration_rows(rig)
    (data / "calibrationData.csv").write_text("".join(",".join(f"{v:.10g}" for v in row) + "\n" for row in rows))
    for name, transform in eye2hand.items():
        scipy.io.savemat(data / f"Eye2HandResult_{name}.mat", {"Y_": transform})
    lines = [f"{i},{_start_text(ticks)}" for i, (_, ticks) in enumerate(results, start=1)]
    (root / "sync_start_s.csv").write_text("trial,start_s\n" + "\n".join(lines) + "\n")


def _is_whole(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _check_whole(name: str, value: object, minimum: int, hint: str) -> None:
    if not (isinstance(value, int | np.integer) and not isinstance(value, bool) and int(value) >= minimum):
        raise DatasetError(f"{name}={value!r}: need a whole number >= {minimum} {hint}".rstrip())


def _check_offset(camera_offset: Sequence[float]) -> CameraOffset:
    """The camera offset as three floats, or a DatasetError naming what is wrong with it."""
    values = tuple(camera_offset)
    if len(values) != 3 or not all(isinstance(v, int | float) and np.isfinite(v) for v in values):
        raise DatasetError(
            f"camera_offset={list(values)!r}: need three finite numbers (azimuth deg, elevation deg, distance mm)"
        )
    if not -40.0 <= float(values[1]) <= 40.0 or float(values[2]) <= -80.0:
        # beyond these a pair looks from under the table or sits inside the scene
        raise DatasetError(
            f"camera_offset={list(values)!r}: elevation offset must lie in [-40, 40] deg and distance offset above "
            "-80 mm"
        )
    return float(values[0]), float(values[1]), float(values[2])


def _check_arguments(
    out: Path, trials: int, seed: int, views: Sequence[str], samples: tuple[int, int], workers: int
) -> tuple[str, ...]:
    """Validate the arguments of write_synthetic_dataset; returns the views without duplicates."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"out={str(out)!r} already exists and is not an empty folder; pick a new path or remove it")
    _check_whole("trials", trials, 1, "(the real dataset has 60)")
    _check_whole("seed", seed, 0, "")
    _check_whole("workers", workers, 1, "")
    if len(samples) != 2 or not all(_is_whole(v) for v in samples) or not 2 <= samples[0] <= samples[1]:
        raise DatasetError(f"samples={samples!r}: need an inclusive range (lo, hi) with 2 <= lo <= hi, e.g. (129, 220)")
    unknown = [v for v in views if v not in ALL_VIEWS]
    if unknown:
        raise DatasetError(f"views: unknown view(s) {unknown}; choose from {list(ALL_VIEWS)}")
    return tuple(dict.fromkeys(views))


def write_synthetic_dataset(
    out: str | Path,
    trials: int = 60,
    seed: int = 0,
    views: Sequence[str] = ALL_VIEWS,
    samples: tuple[int, int] = (129, 220),
    workers: int = 1,
    progress: bool = False,
    camera_offset: CameraOffset = (0.0, 0.0, 0.0),
) -> Path:
    """Write ``trials`` synthetic trials in the d-lfd layout under ``out``; returns ``out``.

    The files are those of the real dataset (``Data/<n>/Data.mat``, ``Data/<n>/<view>.mp4``,
    ``Data/DatasetSize.csv``, ``Data/calibrationData.csv``, ``Data/Eye2HandResult_R*_P*.mat`` and
    ``sync_start_s.csv``), with the same shapes and units. Everything is first written to a hidden sibling
    folder and renamed into place at the end, so an interrupted run never leaves a partial dataset at ``out``.

    Args:
        out: the dataset root to create; it must not exist or be an empty folder.
        trials: number of trials, numbered from 1.
        seed: dataset seed. The output is deterministic for a seed and independent of ``workers``.
        views: camera views to render, a subset of ALL_VIEWS (Data.mat always covers all six cameras).
        samples: inclusive range of the per-trial sample count.
        workers: processes rendering trials in parallel; 1 renders in this process.
        progress: show a tqdm progress bar over trials.
        camera_offset: (azimuth deg, elevation deg, distance mm) added to every camera pair's placement:
            views from camera poses that the default rig never shows (for transfer to new views). The
            trials themselves (motion, appearance, Data.mat's kinematics) are those of the same seed; the
            calibration, the cross track g and h follow the moved cameras.

    Returns:
        ``out`` as a Path.

    Raises:
        DatasetError: if ``out`` is not empty or an argument is out of range.
    """
    out = Path(out)
    views = _check_arguments(out, trials, seed, views, samples, workers)
    offset = _check_offset(camera_offset)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:8]}"
    tic = time.perf_counter()
    try:
        (tmp / "Data").mkdir(parents=True)
        lo, hi = int(samples[0]), int(samples[1])
        jobs = [_TrialJob(tmp, int(seed), n, views, (lo, hi), offset) for n in range(1, int(trials) + 1)]
        results = list(_run_jobs(jobs, int(workers), progress))
        _write_index_files(tmp, results, build_rig(offset))
        if out.exists():
            out.rmdir()  # empty (checked above); fails loudly if someone wrote into it meanwhile
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    logger.info(
        "wrote %d synthetic trials (%d samples, %d views) to %s in %.1f s",
        trials,
        sum(n for n, _ in results),
        len(views),
        out,
        time.perf_counter() - tic,
    )
    return out
