"""A policy a control loop can trust, on both backends: a bad sample is refused by name and leaves the trial as it
was, skip() goes on with finite answers, and once the carried sample has left the window the trial is the
uninterrupted one; random fault sequences never reach the answer as a value that is not finite."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from policy_helpers import camera_frames

from dlfd_lightning.apps.deploy.onnx_export import export_onnx
from dlfd_lightning.apps.deploy.onnx_policy import OnnxPolicy
from dlfd_lightning.apps.deploy.policy import Policy
from dlfd_lightning.apps.deploy.stream import Measurement, NonFiniteOutput, RefusedSample, StepError, StreamingPolicy
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.dlfd.reader import Trial, read_calibration, read_trial
from dlfd_lightning.evaluation.online import OnlineRule
from dlfd_lightning.evaluation.online_adapt import OnlineAdaptation
from dlfd_lightning.evaluation.online_gate import OnlineGate
from dlfd_lightning.io.checkpoints import load_task, write_task_checkpoint

VIEWS = ["p1_left", "p2_left"]
RULE = OnlineRule("adapt_offset_gate", OnlineGate((0.2, 0.4), (0, 2)), OnlineAdaptation((0.9, 0.95), (5.0, 25.0), True))
T0 = 6  # the faulty sample


@pytest.fixture(scope="module")
def shipped(windowed_cnn_ckpt: Path, tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The session's windowed CNN (window 3, horizon 2, every state field) shipping RULE, as a checkpoint and an
    export; a test trial with its camera frames. Read-only."""
    work = tmp_path_factory.mktemp("faults")
    task = load_task(windowed_cnn_ckpt)
    task.online_settings.store(RULE)
    trial = read_trial(tiny_root, 4, VIEWS)
    return {
        "ckpt": write_task_checkpoint(task, work / "shipped.ckpt"),
        "export": export_onnx(task, work / "export"),
        "calibration": read_calibration(tiny_root, VIEWS),
        "trial": trial,
        "frames": {view: camera_frames(trial, view) for view in VIEWS},
    }


def make_policy(shipped: dict[str, Any], backend: str, online: OnlineRule | None = None) -> StreamingPolicy:
    if backend == "torch":
        return Policy(load_task(shipped["ckpt"]), shipped["calibration"], online=online)
    return OnnxPolicy(shipped["export"], shipped["calibration"], online=online)


def good(shipped: dict[str, Any], t: int) -> tuple[dict[str, np.ndarray], Measurement]:
    """Sample t of the trial as the controller hands it over."""
    trial: Trial = shipped["trial"]
    measured = Measurement(
        trial.arm2_pose[t], trial.arm2_joints[t], trial.arm1_pose[t], trial.arm1_joints[t],
        trial.arm2_next[t - 1] if t > 0 else None,
    )  # fmt: skip
    return {view: frames[t] for view, frames in shipped["frames"].items()}, measured


def _set(measured: Measurement, field: str, index: Any, value: float) -> Measurement:
    array = np.array(getattr(measured, field), dtype=np.float64)
    array[index] = value
    return dataclasses.replace(measured, **{field: array})


Fault = Callable[[dict[str, Any], Measurement, str], tuple[dict[str, Any], Measurement]]
FAULTS: dict[str, tuple[Fault, str]] = {
    # what the controller may be handed at one sample (v: the model's last view), and what the refusal says
    "nan in Arm 2's position": (
        lambda f, m, v: (f, _set(m, "arm2_pose", 5, np.nan)),
        r"Measurement\.arm2_pose\[5\] \(y \(mm\)\) is nan",
    ),
    "inf in Arm 2's position": (
        lambda f, m, v: (f, _set(m, "arm2_pose", 4, np.inf)),
        r"arm2_pose\[4\] \(x \(mm\)\) is inf",
    ),
    "nan in the last command": (
        lambda f, m, v: (f, _set(m, "last_command", 6, np.nan)),
        r"last_command\[6\] .* is nan",
    ),
    "nan in a joint of Arm 1": (lambda f, m, v: (f, _set(m, "arm1_joints", 2, np.nan)), r"arm1_joints\[2\] is nan"),
    "-inf in a quaternion": (lambda f, m, v: (f, _set(m, "arm1_pose", 0, -np.inf)), r"arm1_pose\[0\] .* is -inf"),
    "a zero quaternion": (
        lambda f, m, v: (f, _set(m, "arm2_pose", slice(0, 4), 0.0)),
        r"arm2_pose\[:4\] is no unit quaternion \(norm 0\)",
    ),
    "a pose that jumps": (
        lambda f, m, v: (f, _set(m, "arm2_pose", 4, m.arm2_pose[4] + 50.0)),
        r"arm2_pose\[4:\] lies 50 mm since the last",
    ),
    "a command that jumps": (
        lambda f, m, v: (f, _set(m, "last_command", 6, m.last_command[6] - 40.0)),  # type: ignore[index]
        r"last_command\[4:\] lies 40 mm from Arm 2's measured position",
    ),
    "a command missing": (
        lambda f, m, v: (f, dataclasses.replace(m, last_command=None)),
        r"last_command is None after",
    ),
    "a joint past float32": (  # refused where the model reads the joints (a model that does not is unmoved)
        lambda f, m, v: (f, _set(m, "arm2_joints", 1, 1e300)),
        r"the robot state's arm2_joints\[1\] overflows float32",
    ),
    "a dropped frame": (lambda f, m, v: ({**f, v: None}, m), r"frame of view '{view}' is missing \(None\)"),
    "an empty frame": (
        lambda f, m, v: ({**f, v: np.zeros((0, 0, 3), np.uint8)}, m),
        r"view '{view}' is empty \(shape \(0, 0, 3\)\)",
    ),
    "a frame of floats": (lambda f, m, v: ({**f, v: f[v].astype(np.float32)}, m), "must be uint8, got float32"),
    "a grey frame": (lambda f, m, v: ({**f, v: f[v][..., 0]}, m), r"BGR image or a \(3, \d+, \d+\) frame"),
    "a view absent": (
        lambda f, m, v: ({k: x for k, x in f.items() if k != v}, m),
        r"frames lack the views \['{view}'\]",
    ),
}


def stream(
    policy: StreamingPolicy, shipped: dict[str, Any], fault: str | None = None, go_on: str = "skip", samples: int = 0
) -> np.ndarray:
    """(T, H, 7) the answers over the trial's first ``samples`` (0: all) with ``fault`` at sample T0, then
    ``skip()`` (or the good sample again)."""
    policy.reset()
    poses = []
    for t in range(samples or len(shipped["trial"].arm2_pose)):
        frames, measured = good(shipped, t)
        if t == T0 and fault is not None:
            change, message = FAULTS[fault]
            view = policy.spec.views[-1]
            with pytest.raises(RefusedSample, match=rf"^sample {T0}: .*{message.format(view=view)}") as refused:
                policy.step(*change(frames, measured, view))
            assert refused.value.sample == T0 and policy.sample == T0  # named, and nothing of it kept
            if go_on == "skip":
                action = policy.skip()
                assert action.stale == 1 and np.isfinite(action.pose).all()
                poses.append(action.pose)
                continue
        poses.append(policy.step(frames, measured).pose)
    return np.stack(poses)


@pytest.mark.parametrize("backend", ["torch", "onnxruntime"])
def test_a_refused_sample_leaves_the_trial_as_it_was(shipped: dict[str, Any], backend: str) -> None:
    """Every fault is refused naming the field or view and the sample; the good sample stepped after it gives
    the uninterrupted trial's answers exactly, at every later sample (past the window and the rule's record of H
    windows): its history and rule's record are untouched. So skip() after any fault is skip() after this one."""
    policy = make_policy(shipped, backend)
    assert policy.online == RULE
    want = stream(policy, shipped, samples=T0 + 6)
    for fault in FAULTS:
        got = stream(policy, shipped, fault, go_on="retry", samples=T0 + 6)
        np.testing.assert_array_equal(got, want, err_msg=fault)


@pytest.mark.parametrize("backend", ["torch", "onnxruntime"])
def test_skip_goes_on_and_the_trial_rejoins_the_uninterrupted_one(shipped: dict[str, Any], backend: str) -> None:
    """After skip() every answer is finite; once the carried sample and the command it lacked have left the
    window (3 samples, 2 commands), the raw model's answers are the uninterrupted ones, and the rule's within
    0.1 mm (its record lacks the skipped window and label)."""
    policy, raw = make_policy(shipped, backend), make_policy(shipped, backend, online=OnlineRule())
    want, want_raw = stream(policy, shipped), stream(raw, shipped)
    got, got_raw = stream(policy, shipped, "a dropped frame"), stream(raw, shipped, "nan in Arm 2's position")
    rejoined = T0 + 3 + 2
    assert np.isfinite(got).all() and np.isfinite(got_raw).all()
    np.testing.assert_allclose(got_raw[rejoined:], want_raw[rejoined:], rtol=0, atol=1e-9)
    assert np.abs(got_raw[T0 + 1 : rejoined] - want_raw[T0 + 1 : rejoined]).max() > 0  # it was carried
    assert np.abs(got[rejoined:, :, 4:] - want[rejoined:, :, 4:]).max() < 0.1
    assert np.abs(got[rejoined:] - want[rejoined:]).max() > 0  # the record lacks the skipped window and label


@pytest.mark.parametrize("backend", ["torch", "onnxruntime"])
def test_a_graph_that_answers_non_finite_values_is_named(shipped: dict[str, Any], backend: str) -> None:
    """A joint far past anything trained on (finite in float32) overflows the model inside its graph: the step
    is refused naming that graph, and the trial goes on from the sample before."""
    policy = make_policy(shipped, backend)
    for t in range(T0):
        policy.step(*good(shipped, t))
    frames, measured = good(shipped, T0)
    source = "the head graph head.onnx" if backend == "onnxruntime" else "CNNRegressionTask.predict_step"
    with pytest.raises(NonFiniteOutput, match=rf"^sample {T0}: {source} answered (nan|inf|-inf) in 'pose'"):
        policy.step(frames, _set(measured, "arm2_joints", 1, 3e38))
    assert policy.sample == T0 and np.isfinite(policy.skip().pose).all()
    assert np.isfinite(policy.step(*good(shipped, T0 + 1)).pose).all()


def test_skip_shifts_the_last_answer_and_marks_the_carried_sample(shipped: dict[str, Any]) -> None:
    policy = make_policy(shipped, "onnxruntime")
    with pytest.raises(DatasetError, match="skip\\(\\) at a trial's first sample has no answer to carry forward"):
        policy.skip()
    first = policy.step(*good(shipped, 0))
    skipped = policy.skip()
    # step 1 of the answer at 1 is step 2 of the answer at 0; the last step moves on by its own last step
    np.testing.assert_array_equal(skipped.pose[0], first.pose[1])
    np.testing.assert_allclose(skipped.pose[1, 4:], 2 * first.pose[1, 4:] - first.pose[0, 4:], rtol=0, atol=1e-12)
    assert policy.skip().stale == 2 and policy.window().carried.tolist() == [False, True, True]
    np.testing.assert_array_equal(policy.window().inputs[2], policy.window().inputs[0])  # the sample carried
    after = policy.step(*good(shipped, 3))
    assert after.stale == 0 and policy.window().carried.tolist() == [True, True, False]


def test_a_recorded_streams_faults_are_errors_or_documented(shipped: dict[str, Any]) -> None:
    """A command that repeats is taken as sent (a pause); a trial begun without reset() is refused at its first
    sample, naming reset(); one sent with a command anyway is refused where its pose jumps."""
    policy = make_policy(shipped, "onnxruntime")
    for t in range(T0):
        policy.step(*good(shipped, t))
    frames, measured = good(shipped, T0)
    repeated = policy.step(frames, dataclasses.replace(measured, last_command=good(shipped, T0 - 1)[1].last_command))
    assert np.isfinite(repeated.pose).all()
    trial: Trial = shipped["trial"]
    start = Measurement(trial.arm2_pose[0], trial.arm2_joints[0], trial.arm1_pose[0], trial.arm1_joints[0])
    with pytest.raises(RefusedSample, match=r"last_command is None after a trial's first sample.*call reset\(\) first"):
        policy.step(frames, start)
    policy.max_step_mm = 0.01  # the tiny trials move a few mm: a bound they cross shows the jump's refusal
    with pytest.raises(RefusedSample, match=r"arm2_pose\[4:\] lies .* mm since the last kept sample"):
        policy.step(frames, dataclasses.replace(start, last_command=trial.arm2_pose[0]))


EVENTS = st.lists(st.sampled_from(["good", "good", "good", "skip", *FAULTS]), min_size=12, max_size=20)  # trial 4: 22


@pytest.fixture(scope="module")
def onnx_policy(shipped: dict[str, Any]) -> StreamingPolicy:
    """One onnxruntime policy of the export, for the property test's examples (each starts with reset())."""
    return make_policy(shipped, "onnxruntime")


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(events=EVENTS)
def test_random_fault_sequences_never_reach_the_answer(
    shipped: dict[str, Any], onnx_policy: StreamingPolicy, events: list[str]
) -> None:
    """Whatever the sequence of faults and skipped samples, the control loop (step, else skip) never receives a
    value that is not finite, and every refusal is a StepError that names its sample."""
    policy = onnx_policy
    policy.reset()
    for t, event in enumerate(events):
        frames, measured = good(shipped, t)
        if event in FAULTS and (t > 0 or "command" not in event):  # at t = 0 no command was sent yet
            frames, measured = FAULTS[event][0](frames, measured, VIEWS[-1])
        try:
            if event == "skip":  # the controller had no sample at all
                action = policy.skip()
            else:
                try:
                    action = policy.step(frames, measured)
                except StepError as err:
                    assert err.sample == policy.sample
                    action = policy.skip()
        except DatasetError as err:  # skip() at a trial's first sample: nothing to carry forward
            assert policy.sample == 0 and "first sample" in str(err)
            continue
        assert np.isfinite(action.pose).all()


# The recommended entry on a real trial ------------------------------------------------------------------------
RECOMMENDED, REAL_TRIAL, REAL_T0, REAL_SAMPLES = "dense_ensemble_dlfd_p1", 46, 40, 80


@pytest.fixture(scope="module")
def recommended(real_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The recommended entry (window 25, horizon 25, its band and shipped rule adapt_offset_gate) as the torch
    and the onnxruntime policy, and trial 46's first samples with their camera frames."""
    from dlfd_lightning.apps.deploy.policy import load_model

    task, encoder = load_model(f"zoo:{RECOMMENDED}")
    out = export_onnx(task, tmp_path_factory.mktemp("recommended") / "export", encoder)
    trial = read_trial(real_root, REAL_TRIAL, ["p1_left"])
    frames = camera_frames(trial, "p1_left")[:REAL_SAMPLES]
    return {
        "torch": Policy.from_pretrained(RECOMMENDED, root=real_root),
        "onnxruntime": OnnxPolicy.from_export(out, root=real_root),
        "trial": trial,
        "frames": {"p1_left": frames},
    }


@pytest.mark.slow  # an export and 17 passes over 80 real samples per backend
@pytest.mark.parametrize("backend", ["torch", "onnxruntime"])
def test_the_recommended_entry_goes_on_after_every_fault_of_a_real_trial(
    recommended: dict[str, Any], backend: str
) -> None:
    """Every fault at sample 40 of trial 46: the step is refused by name (or, a joint the model does not read,
    answered finite), skip() answers finite, every later step is finite, and 30 samples on the shipped answers
    are within 0.1 mm of the uninterrupted trial's."""
    policy: StreamingPolicy = recommended[backend]
    assert policy.online is not None and policy.online.kind == "adapt_offset_gate"
    shipped = {"trial": recommended["trial"], "frames": recommended["frames"]}

    def run(fault: str | None) -> np.ndarray:
        policy.reset()
        poses = []
        for t in range(REAL_SAMPLES):
            frames, measured = good(shipped, t)
            if t == REAL_T0 and fault is not None:
                frames, measured = FAULTS[fault][0](frames, measured, "p1_left")
                try:
                    action = policy.step(frames, measured)
                except StepError as err:
                    assert err.sample == REAL_T0, fault
                    action = policy.skip()
            else:
                action = policy.step(frames, measured)
            assert np.isfinite(action.pose).all() and action.std is not None and np.isfinite(action.std).all()
            poses.append(action.pose)
        return np.stack(poses)

    want = run(None)
    for fault in FAULTS:
        got = run(fault)
        later = np.abs(got[REAL_T0 + 30 :, :, 4:] - want[REAL_T0 + 30 :, :, 4:]).max()
        assert later < 0.1, f"{fault}: {later:.3g} mm from the uninterrupted trial 30 samples on"
