"""Synthetic needle insertions written in exactly the d-lfd on-disk layout.

A tissue block sits on a table and is carried by Arm 2; Arm 1 turns a semicircular needle about a fixed axis,
so the needle enters the block's top face at a fixed world point and would leave it at a fixed exit point
``X_exit``. The desired exit is a mark on the tissue (the red cross in the videos) at a per-trial random place.
Arm 2's controller pulls the tissue so that the mark moves onto ``X_exit``, and its servo tracks the set-point
with a lag, as the real robot's does:

    f_t = d_t + k_t (X_exit - M_t) / a + r_t,        r_t = b r_{t-1} + e_t,        e_t ~ N(0, 0.009 mm),
    d_{t+1} = d_t + a (f_t - d_t) + w_t,              w_t ~ N(0, 0.005 mm)           (per axis),

where ``M_t`` is the mark's current world position, ``a = 0.5`` the servo's tracking per sample and ``r`` the
set-point's tremor, white (``b = 0``: it does not carry over from one sample to the next). The command so
leads the measured pose by a smooth offset plus the tremor: "the last command plus the last measured step" is
the strongest trivial predictor, and it errs by about two tremors (the next one, and the last one, which it
repeats). A predictor that knows the controller's output ``k_t (X_exit - M_t) / a`` can take the last tremor
out of the last command and err by one (about 30% less); the controller's output depends on where the
mark is, which only the images (and the derived fields g, h) show. Everything is drawn from
``numpy.random.default_rng`` streams keyed on (seed, trial), so the output is the same for any number of
worker processes. The motion (parameters, controller, servo) is simulated in
:mod:`~dlfd_lightning.data.synthetic.motion`, the scene drawn by :mod:`~dlfd_lightning.data.synthetic._scene`;
this module writes them in the d-lfd layout.

Example:
    >>> from dlfd_lightning.data.synthetic.dataset import write_synthetic_dataset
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
from dlfd_lightning.data.synthetic import _rig, _scene
from dlfd_lightning.data.synthetic._arguments import check_arguments, check_offset
from dlfd_lightning.data.synthetic._rig import ORIGINAL_SCALE, CameraOffset, FloatArray, Rig, build_rig
from dlfd_lightning.data.synthetic.motion import (
    Trajectory,
    TrialParams,
    joints_from_poses,
    sample_trial_params,
    simulate_trial,
)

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
# The motion model a written dataset follows, in its root's GENERATOR_FILE; raised whenever the same seed would
# give other kinematics. 2 (0.9): the set-point's tremor is white. Absent (0.8 and earlier): it drifted.
GENERATOR_VERSION: Final = 2
GENERATOR_FILE: Final = "synthetic_generator.txt"


def generator_version(root: str | Path) -> int | None:
    """The :data:`GENERATOR_VERSION` that wrote the synthetic dataset at ``root``.

    None where no version is recorded: data written by 0.8 or earlier, or a real dataset.
    """
    marker = Path(root) / GENERATOR_FILE
    if not marker.is_file():
        return None
    try:
        return int(marker.read_text().split()[0])
    except (IndexError, ValueError) as err:
        raise DatasetError(f"{marker}: expected the generator version, an integer; got {marker.read_text()!r}") from err


def _to_base(world: FloatArray, base_to_world: FloatArray) -> FloatArray:
    """World poses (T, 4, 4) in mm to base-frame poses in metres."""
    out = _rig.invert(base_to_world) @ world  # (T, 4, 4)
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
    f_all[:, :3, 3] = (_rig.apply(_rig.invert(base2), traj.command)) / 1000.0
    a_all, b_all = joints_from_poses(c_all), joints_from_poses(d_all)  # (N + 1, 6)
    g_all = pixel_tracks(traj, rig) * np.array(ORIGINAL_SCALE)  # (N, 6, 2) in ~640x480 px
    g_all = np.concatenate([g_all, np.repeat(g_all[:, -1:], G_ROWS - 6, axis=1)], axis=1)  # (N, 8, 2)
    h_all = _rig.apply(rig.cameras[2].world_to_camera, traj.mark[:-1])  # (N, 3) camera 3 = P2 left, mm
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
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), float(FPS), (_rig.WIDTH, _rig.HEIGHT))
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


def _jobs(
    tmp: Path, seed: int, trials: int, views: tuple[str, ...], samples: tuple[int, int], offset: CameraOffset
) -> list[_TrialJob]:
    """One job per trial, numbered from 1, writing under the staging folder ``tmp``."""
    span = (int(samples[0]), int(samples[1]))
    return [_TrialJob(tmp, int(seed), n, views, span, offset) for n in range(1, int(trials) + 1)]


def _write_staged(
    tmp: Path, jobs: list[_TrialJob], workers: int, progress: bool, offset: CameraOffset
) -> list[tuple[int, int]]:
    """Render and write every trial, the index files and :data:`GENERATOR_FILE` into the staging folder ``tmp``.

    Returns:
        Each trial's (samples, sync start ticks), in trial order.
    """
    (tmp / "Data").mkdir(parents=True)
    results = list(_run_jobs(jobs, workers, progress))
    _write_index_files(tmp, results, build_rig(offset))
    (tmp / GENERATOR_FILE).write_text(f"{GENERATOR_VERSION}\n")
    return results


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
    ``sync_start_s.csv``), with the same shapes and units, and :data:`GENERATOR_FILE` with the generator's version.
    Everything is first written to a hidden sibling folder and renamed into place at the end, so an interrupted run
    never leaves a partial dataset at ``out``.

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
    views = check_arguments(out, trials, seed, views, samples, workers)
    offset = check_offset(camera_offset)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:8]}"
    tic = time.perf_counter()
    try:
        results = _write_staged(tmp, _jobs(tmp, seed, trials, views, samples, offset), int(workers), progress, offset)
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
