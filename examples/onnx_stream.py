"""Step an exported model through a recorded trial without torch: numpy, OpenCV and onnxruntime only.

The control loop of a deployment, on a recorded trial instead of the robot: each sample's camera frame is
decoded from the trial's videos, the measurement read from its Data.mat, and the policy's first forecast
compared with the command the demonstrator sent, beside the ``last_command`` baseline::

    python -m dlfd_lightning export onnx --from zoo:gru_dlfd_p1 --out export/gru_dlfd_p1
    python examples/onnx_stream.py --export export/gru_dlfd_p1 --root ../shared/d-lfd --trial 46
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from dlfd_lightning.apps.deploy.onnx_policy import OnnxPolicy
from dlfd_lightning.apps.deploy.stream import Measurement, last_command_baseline
from dlfd_lightning.data.dlfd.reader import read_trial


def main() -> None:
    """Step the export through the trial; print the errors of the first forecast and the step's latency."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--export", type=Path, required=True, help="an export folder (export onnx --out)")
    parser.add_argument("--root", type=Path, required=True, help="the d-lfd folder that holds the trial")
    parser.add_argument("--trial", type=int, required=True)
    parser.add_argument("--samples", type=int, default=None, help="stop after this many samples (default: all)")
    parser.add_argument("--threads", type=int, default=None, help="onnxruntime threads per graph")
    args = parser.parse_args()

    policy = OnnxPolicy.from_export(args.export, root=args.root, threads=args.threads)
    views = list(policy.spec.views)
    trial = read_trial(args.root, args.trial, views)
    count = len(trial.arm2_pose) if args.samples is None else min(args.samples, len(trial.arm2_pose))
    captures = {view: cv2.VideoCapture(str(trial.videos[view])) for view in views}
    shown = {view: (-1, None) for view in views}  # each video's last decoded frame and its index

    def frame(view: str, index: int) -> np.ndarray:
        at, image = shown[view]
        while at < index:  # the sync rule may repeat or skip frames: decode forward to the sample's frame
            ok, image = captures[view].read()
            if not ok:
                raise SystemExit(f"{trial.videos[view]} ends before frame {index}")
            at += 1
        shown[view] = (at, image)
        return image

    model_err: list[np.ndarray] = []
    base_err: list[np.ndarray] = []
    seconds: list[float] = []
    for t in range(count):
        measured = Measurement(
            trial.arm2_pose[t],
            trial.arm2_joints[t],
            trial.arm1_pose[t],
            trial.arm1_joints[t],
            trial.arm2_next[t - 1] if t > 0 else None,
        )
        frames = {view: frame(view, int(trial.frame_index[t])) for view in views}
        start = time.perf_counter()
        action = policy.step(frames, measured)
        seconds.append(time.perf_counter() - start)
        sent = trial.arm2_next[t]  # the command the demonstrator sent at t: the first forecast's label
        model_err.append(np.abs(action.pose[0, 4:] - sent[4:]))
        if t > 0:  # f[t-1] plus the last measured step: the baseline the models correct
            base_err.append(np.abs(last_command_baseline(policy.window(), 1)[0, 4:] - sent[4:]))
    for capture in captures.values():
        capture.release()

    model = np.stack(model_err)  # (T, 3) mm
    base = np.stack(base_err)  # (T - 1, 3): last_command needs a command sent before
    ms = np.array(seconds) * 1000.0
    print(f"trial {args.trial}, {count} samples, views {views}, export {args.export}")
    print(f"{'predictor':<14}{'AE mm':>10}{'MAE mm':>10}")
    print(f"{'model':<14}{model[1:].mean():>10.4f}{model[1:].max():>10.4f}")
    print(f"{'last_command':<14}{base.mean():>10.4f}{base.max():>10.4f}")
    print(f"step: p50 {np.percentile(ms, 50):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms (decode not counted)")


if __name__ == "__main__":
    main()
