"""Latency of one streaming-policy step, PyTorch and onnxruntime side by side, against its graphs and the frame budget.

Runs a model over a real trial sample by sample, as the control loop would, through the torch
:class:`~dlfd_lightning.apps.deploy.policy.Policy` and through the
:class:`~dlfd_lightning.apps.deploy.onnx_policy.OnnxPolicy` of its export (written to a temporary folder first), on
the same trial and the same threads. It times (a) one ``step`` with frames already decoded and resized to the
model's size (uint8 arrays), (b) decoding the sample's frame of every view from its mp4 plus the ``step`` that
resizes it, (c) the step's graphs alone (onnxruntime: the encoder and head sessions; torch: the encoder and the
task's ``predict_step``) re-run on the very inputs the step handed them, and (d) the online rule's record within
the step. Passes of (a) and (c) alternate, so both meet the same load. Prints p50 and p99 of (a) and (b), p50 of
(c) and (d), the step's p50 over its graphs' (what the window, the checks, the state and the rule add), the rule's
share of the step, and the step's p99 against its goal (torch 5 ms, onnxruntime 1 ms; frames arrive every 40 ms),
with the online rule the model ships (``--online none`` times the raw model)::

    python benchmarks/policy_step.py --from zoo:dense_ensemble_dlfd_p1 --root ../shared/d-lfd --trial 46
    python benchmarks/policy_step.py --from zoo:gru_dlfd_p1 --root ../shared/d-lfd --trial 46
    python benchmarks/policy_step.py --from BEST.ckpt --encoder_ckpt FCNN.ckpt --backends onnxruntime

Time on a quiet machine (the script prints the load average): other processes on the cores make the tail long;
the ratios, measured in one run, move less.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from _common import DEFAULT_ROOT

from dlfd_lightning.apps.deploy.onnx_export import export_onnx
from dlfd_lightning.apps.deploy.onnx_policy import OnnxPolicy
from dlfd_lightning.apps.deploy.policy import Policy, load_model
from dlfd_lightning.apps.deploy.stream import Measurement, StreamingPolicy
from dlfd_lightning.data.dlfd.reader import Trial, read_trial
from dlfd_lightning.data.frames import FrameSpec, preprocess_frame
from dlfd_lightning.data.sources import open_source
from dlfd_lightning.evaluation.online import OnlineRule

CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
"""``--clock``: wall time, or the process's CPU time (all its threads), which time spent waiting for a core does not
inflate: on a machine whose cores other processes share, the step's Python and its graphs compared as work done."""
CLOCK = CLOCKS["wall"]
GOAL_MS = {"torch": 5.0, "onnxruntime": 1.0}
"""Step p99 goals (frames arrive every 40 ms), with the model's online rule on."""


def calibration_of(views: tuple[str, ...], root: Path) -> np.ndarray:
    """(V, C) the views' calibration from the data root."""
    return open_source(root).calibration(list(views))


def measurement(trial: Trial, t: int) -> Measurement:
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


def decoded_frames(trial: Trial, views: list[str], spec: FrameSpec) -> dict[str, list[np.ndarray]]:
    """Each sample's frame of every view, decoded and resized to the model's size ahead of time."""
    shape = (spec.channels, *spec.image_size)
    small: dict[str, list[np.ndarray]] = {view: [] for view in views}
    for view in views:
        capture = cv2.VideoCapture(str(trial.videos[view]))
        raw = []
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            raw.append(frame)
        capture.release()
        for index in trial.frame_index:
            out = np.empty(shape, dtype=np.uint8)
            preprocess_frame(raw[index], spec, out)
            small[view].append(out)
    return small


class Timed:
    """A callable of the policy (a graph, the rule's record) that times each call and keeps its arguments."""

    def __init__(self, call: Callable[..., Any]) -> None:
        self.call = call
        self.calls: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
        self.seconds: list[float] = []

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        start = CLOCK()
        out = self.call(*args, **kwargs)
        self.seconds.append(CLOCK() - start)
        self.calls.append((args, kwargs))
        return out

    def replay(self, index: int) -> float:
        """Seconds of kept call ``index`` run again on its own arguments, alone."""
        args, kwargs = self.calls[index]
        start = CLOCK()
        self.call(*args, **kwargs)
        return CLOCK() - start


def graphs_of(policy: StreamingPolicy) -> list[Timed]:
    """Wrap what runs the model's graphs in ``policy`` (in place), in the order a step calls them."""
    graphs = []
    if isinstance(policy, OnnxPolicy):
        for name in ("_encoder", "_head"):
            session = getattr(policy, name)
            if session is not None:
                timed = Timed(session.run)
                session_proxy = type("TimedSession", (), {"run": staticmethod(timed)})()
                setattr(policy, name, session_proxy)
                graphs.append(timed)
        return graphs
    assert isinstance(policy, Policy)
    if policy.encoder is not None:
        timed = Timed(policy.encoder.encode_views)
        policy.encoder.encode_views = timed  # type: ignore[method-assign]
        graphs.append(timed)
    elif policy._frame_encoder is not None:
        timed = Timed(policy._frame_encoder)
        policy._frame_encoder = timed  # type: ignore[assignment]
        graphs.append(timed)
    timed = Timed(policy.task.predict_step)
    policy.task.predict_step = timed  # type: ignore[method-assign]
    return [*graphs, timed]


def time_steps(
    policy: StreamingPolicy, trial: Trial, small: dict[str, list[np.ndarray]]
) -> tuple[list[float], list[float]]:
    """(a): seconds of each step on frames already decoded and resized, and (d) of its rule's record."""
    policy.reset()
    rule: Timed | None = None
    if policy._record is not None:
        rule = Timed(policy._record.step)
        policy._record.step = rule  # type: ignore[method-assign]
    seconds = []
    for t in range(len(trial.arm2_pose)):
        frames = {view: small[view][t] for view in small}
        start = CLOCK()
        policy.step(frames, measurement(trial, t))
        seconds.append(CLOCK() - start)
    return seconds, rule.seconds if rule is not None else []


def time_graphs(graphs: list[Timed], samples: int) -> list[float]:
    """(c): seconds of each sample's graphs re-run on the inputs its step gave them (the last pass's), in the
    step's order (the encoder, then the head, sample by sample: each evicts the other from the caches as there)."""
    seconds = [sum(g.replay(len(g.calls) - samples + t) for g in graphs) for t in range(samples)]
    for g in graphs:
        g.calls.clear()
    return seconds


def time_decode_and_steps(policy: StreamingPolicy, trial: Trial, views: list[str]) -> list[float]:
    """(b): seconds of decoding each sample's frames from the mp4s as they arrive, plus the step."""
    captures = {view: cv2.VideoCapture(str(trial.videos[view])) for view in views}
    position = {view: -1 for view in views}
    current: dict[str, np.ndarray] = {}
    policy.reset()
    seconds = []
    for t in range(len(trial.arm2_pose)):
        start = CLOCK()
        for view, capture in captures.items():
            while position[view] < trial.frame_index[t]:  # a sample may reuse the frame of the previous one
                ok, frame = capture.read()
                if not ok:
                    raise SystemExit(f"{trial.videos[view]} ended before frame {trial.frame_index[t]}")
                current[view], position[view] = frame, position[view] + 1
        policy.step(dict(current), measurement(trial, t))
        seconds.append(CLOCK() - start)
    for capture in captures.values():
        capture.release()
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--from", dest="source", required=True, help="zoo:NAME or a task checkpoint")
    parser.add_argument("--encoder_ckpt", type=Path, default=None, help="the encoder of a feature-reading checkpoint")
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    parser.add_argument("--trial", type=int, default=46)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch and onnxruntime threads")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the trial per measurement")
    parser.add_argument("--backends", nargs="+", default=["torch", "onnxruntime"], choices=sorted(GOAL_MS))
    parser.add_argument(
        "--online", choices=("shipped", "none"), default="shipped", help="the model's own online rule, or none"
    )
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall", help="what the timings count (see CLOCKS)")
    args = parser.parse_args()
    global CLOCK
    CLOCK = CLOCKS[args.clock]
    torch.set_num_threads(args.threads)

    task, encoder = load_model(args.source, args.encoder_ckpt)
    if args.online == "none":
        task.online_settings.store(OnlineRule())
    with tempfile.TemporaryDirectory() as tmp:
        policies: dict[str, StreamingPolicy] = {}
        if "torch" in args.backends:
            policies["torch"] = Policy(task, calibration_of(task.spec.views, args.root), encoder)
        if "onnxruntime" in args.backends:
            folder = export_onnx(task, Path(tmp) / "export", encoder, source=args.source)
            policies["onnxruntime"] = OnnxPolicy(
                folder, calibration_of(task.spec.views, args.root), threads=args.threads
            )
        spec = task.spec
        views = list(spec.views)
        trial = read_trial(args.root, args.trial, views)
        small = decoded_frames(trial, views, FrameSpec(spec.image_size, grayscale=spec.in_chans == 1))
        rows = []
        for backend, policy in policies.items():
            graphs = graphs_of(policy)
            time_steps(policy, trial, small)  # a pass to warm up: the first steps pay one-off allocations
            time_graphs(graphs, len(trial.arm2_pose))
            steps, bare, rule = [], [], []
            for _ in range(args.repeats):  # step and graph passes alternate: both meet the same load
                step_seconds, rule_seconds = time_steps(policy, trial, small)
                steps += step_seconds
                rule += rule_seconds
                bare += time_graphs(graphs, len(trial.arm2_pose))
            step = percentiles(steps)
            decode = percentiles([s for _ in range(args.repeats) for s in time_decode_and_steps(policy, trial, views)])
            graph50 = percentiles(bare)[0]
            rule50 = percentiles(rule)[0] if rule else 0.0
            rows.append((backend, *decode, *step, graph50, rule50))

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"{args.source} ({type(task).__name__}): views {views}, window {spec.window}, image {list(spec.image_size)}, "
        f"horizon {spec.horizon}; trial {args.trial}, {args.repeats} x {len(trial.arm2_pose)} steps; "
        f"{args.threads} threads; {args.clock} clock; load average {load:.2f}\n"
        f"online rule: {task.online_rule().describe()}"
    )
    print(
        f"{'backend':<13}{'decode+step p50':>17}{'p99':>11}{'step p50':>11}{'p99':>11}{'graphs p50':>13}"
        f"{'step/graphs':>13}{'rule p50':>11}{'rule/step':>11}   step p99 / goal"
    )
    for backend, d50, d99, s50, s99, g50, r50 in rows:  # widths hold a 999.99 ms tail on a loaded machine
        print(
            f"{backend:<13}{d50:>14.2f} ms{d99:>8.2f} ms{s50:>8.2f} ms{s99:>8.2f} ms{g50:>10.2f} ms{s50 / g50:>12.2f}x"
            f"{r50:>8.3f} ms{100 * r50 / s50:>10.1f}%   {s99 / GOAL_MS[backend]:.2f}x the {GOAL_MS[backend]:g} ms goal"
        )


if __name__ == "__main__":
    main()
