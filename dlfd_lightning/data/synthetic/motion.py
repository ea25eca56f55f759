"""The motion of a synthetic trial: its drawn parameters, the controller and servo simulation, the joints."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from dlfd_lightning.data.synthetic import _rig, _scene
from dlfd_lightning.data.synthetic._rig import FloatArray, build_rig
from dlfd_lightning.data.synthetic._scene import SceneState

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
SETPOINT_MEMORY: Final = 0.0  # per sample, how much of its jitter r the set-point keeps: a tremor, not a drift
START_S: Final = (2.9, 7.1)  # s, range of the logging start, drawn on a 0.05 s grid
ARM2_ROLL: Final = 0.4  # rad, half-range of Arm 2's random roll about its tool axis
ARM2_TILT: Final = 0.15  # rad, half-range of Arm 2's random wrist tilt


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
        return float(self.centre[2] - _rig.TISSUE_REST_ORIGIN[2])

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
    centre = _rig.TISSUE_REST_ORIGIN + np.array([*rng.uniform(-NEEDLE_JITTER, NEEDLE_JITTER, 2), height])
    tissue_origin = _rig.TISSUE_REST_ORIGIN + np.array([*rng.uniform(-TISSUE_JITTER, TISSUE_JITTER, 2), 0.0])
    yaw = rng.uniform(-TISSUE_YAW, TISSUE_YAW)
    # the nominal exit in the coordinates of a block at rest, then the per-trial offset of the mark
    nominal_exit = centre - _rig.TISSUE_REST_ORIGIN + np.array([math.sqrt(radius**2 - height**2), 0.0, -height])
    half = np.array(MARK_REGION)
    mark = nominal_exit + np.append(rng.uniform(-half, half), 0.0)
    speed = np.array(
        [rng.uniform(0.0, 0.3), rng.uniform(0, 2 * np.pi), rng.uniform(0.0, 0.2), rng.uniform(0, 2 * np.pi)]
    )
    # Arm 2's tool points from its RCM towards the grasp; roll and tilt vary per trial
    grasp = tissue_origin + _rig.rotation(2, yaw) @ _rig.ARM2_GRASP_LOCAL
    rcm2 = build_rig().base_to_world[1][:3, 3]
    rot2 = (
        _rig.frame_with_z(grasp - rcm2, np.array([0.0, 0.0, 1.0]))
        @ _rig.rotation(2, rng.uniform(-ARM2_ROLL, ARM2_ROLL))
        @ _rig.rotation(0, rng.uniform(-ARM2_TILT, ARM2_TILT))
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
        rot = _rig.rotation(2, self.params.tissue_yaw)
        return _rig.homogeneous(rot, self.arm2[t, :3, 3] - rot @ _rig.ARM2_GRASP_LOCAL)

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
    z0 = -_rig.NEEDLE_AXIS
    x0 = radial0 / np.linalg.norm(radial0)
    rot1_0 = np.stack([x0, np.cross(z0, x0), z0], axis=1)  # (3, 3)
    rot1 = _rig.rotation(1, -(tip - tip[0])) @ rot1_0  # (N + 1, 3, 3); +angle in x-z is -angle about y
    arm1 = _rig.homogeneous(rot1, params.needle_point(grasp))  # (N + 1, 4, 4)

    exit_point = params.needle_point(np.array(params.exit_angle))  # (3,)
    rot_t = _rig.rotation(2, params.tissue_yaw)
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.minimum(np.arange(n) / params.ramp, 1.0))  # (N,)
    gain = params.gain * ramp  # (N,)
    pos = np.empty((n + 1, 3))  # realised Arm 2 positions d
    command = np.empty((n, 3))  # commanded positions f
    setpoint_jitter = np.empty((n, 3))  # r, built from the increments e of params.jitter
    mark = np.empty((n + 1, 3))
    pos[0] = params.tissue_origin + rot_t @ _rig.ARM2_GRASP_LOCAL
    for t in range(n + 1):
        origin = pos[t] - rot_t @ _rig.ARM2_GRASP_LOCAL  # tissue frame origin (top-face centre)
        rigid = origin + rot_t @ params.mark_local
        mark[t] = rigid + _bump(params, params.needle_point(tip[t]), float(origin[2]), rigid)
        if t < n:
            setpoint_jitter[t] = (SETPOINT_MEMORY * setpoint_jitter[t - 1] if t else 0.0) + params.jitter[t]
            command[t] = pos[t] + gain[t] * (exit_point - mark[t]) / TRACKING + setpoint_jitter[t]
            pos[t + 1] = pos[t] + TRACKING * (command[t] - pos[t]) + params.noise[t]
    arm2 = _rig.homogeneous(np.broadcast_to(params.arm2_rotation, (n + 1, 3, 3)), pos)
    return Trajectory(params, tip, arm1, arm2, command, setpoint_jitter, mark, gain, exit_point)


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
    shaft = _rig.rotation(1, yaw) @ _rig.rotation(0, pitch)  # (T, 3, 3)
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
