"""Latency of one streaming-policy step against the camera's frame budget.

Runs :class:`dlfd_lightning.apps.policy.Policy` over a real trial sample by sample, as the control loop would, and
times (a) one ``step`` with frames already decoded and resized to the model's size (uint8 arrays), and
(b) decoding the sample's frame of every view from its mp4 plus the ``step`` that resizes it. Prints p50 and
p99 of each and their ratio to the goal (p99 of one step under 10 ms; frames arrive every 40 ms).

    python benchmarks/policy_step.py --ckpt BEST.ckpt --root ../shared/d-lfd --trial 46
    python benchmarks/policy_step.py --ckpt GRU.ckpt --encoder_ckpt FCNN.ckpt --root ../shared/d-lfd --trial 46

Time on a quiet machine (the script prints the load average): other processes on the cores make the tail long.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from _common import DEFAULT_ROOT

from dlfd_lightning.apps.policy import Measurement, Policy
from dlfd_lightning.data.frames import FrameSpec, preprocess_frame
from dlfd_lightning.data.reader import read_trial

GOAL_MS = 10.0


def measurement(trial, t: int) -> Measurement:  # type: ignore[no-untyped-def]
    """The controller's measurement at sample t of a recorded trial."""
    return Measurement(
        trial.arm2_pose[t],
        trial.arm2_joints[t],
        trial.arm1_pose[t],
        trial.arm1_joints[t],
        trial.arm2_next[t - 1] if t > 0 else None,
    )


def percentiles(seconds: list[float]) -> tuple[float, float]:
    """(p50, p99) in ms."""
    ms = np.array(seconds) * 1000.0
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ckpt", type=Path, required=True, help="a task checkpoint")
    parser.add_argument("--encoder_ckpt", type=Path, default=None, help="the encoder of a feature-reading model")
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    parser.add_argument("--trial", type=int, default=46)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    policy = Policy.from_checkpoint(args.ckpt, root=args.root, encoder_ckpt=args.encoder_ckpt)
    views = list(policy.spec.views)
    trial = read_trial(args.root, args.trial, views)
    spec = FrameSpec(policy.spec.image_size, grayscale=policy.spec.in_chans == 1)
    captures = {view: cv2.VideoCapture(str(trial.videos[view])) for view in views}
    raw: dict[str, list[np.ndarray]] = {view: [] for view in views}
    for view, capture in captures.items():  # decode once for (a): the whole video, then the synced frames
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            raw[view].append(frame)
        capture.release()
    shape = (spec.channels, *spec.image_size)
    small = {view: [] for view in views}  # type: dict[str, list[np.ndarray]]
    for view in views:
        for index in trial.frame_index:
            out = np.empty(shape, dtype=np.uint8)
            preprocess_frame(raw[view][index], spec, out)
            small[view].append(out)

    steps = len(trial.arm2_pose)
    step_s: list[float] = []
    policy.reset()
    for t in range(steps):
        frames = {view: small[view][t] for view in views}
        start = time.perf_counter()
        policy.step(frames, measurement(trial, t))
        step_s.append(time.perf_counter() - start)

    # (b): decode each sample's frame from the mp4 as it arrives (sequential reads, the sync rule's index)
    decode_s: list[float] = []
    captures = {view: cv2.VideoCapture(str(trial.videos[view])) for view in views}
    position = {view: -1 for view in views}
    current: dict[str, np.ndarray] = {}
    policy.reset()
    for t in range(steps):
        start = time.perf_counter()
        for view, capture in captures.items():
            while position[view] < trial.frame_index[t]:  # a sample may reuse the frame of the previous one
                ok, frame = capture.read()
                if not ok:
                    raise SystemExit(f"{trial.videos[view]} ended before frame {trial.frame_index[t]}")
                current[view], position[view] = frame, position[view] + 1
        policy.step(dict(current), measurement(trial, t))
        decode_s.append(time.perf_counter() - start)
    for capture in captures.values():
        capture.release()

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    task = type(policy.task).__name__
    print(
        f"{task}: views {views}, window {policy.spec.window}, image {list(policy.spec.image_size)}, horizon "
        f"{policy.spec.horizon}, {'features' if policy.spec.serves_features else 'frames'}; trial {args.trial}, "
        f"{steps} steps; {args.threads} torch threads; load average {load:.2f}"
    )
    for name, seconds in (("step (decoded frames)", step_s), ("decode from mp4 + step", decode_s)):
        p50, p99 = percentiles(seconds[1:])  # the first step pays one-off allocations
        print(f"{name:<24} p50 {p50:7.2f} ms   p99 {p99:7.2f} ms   p99 / {GOAL_MS:.0f} ms goal = {p99 / GOAL_MS:.2f}")


if __name__ == "__main__":
    main()
