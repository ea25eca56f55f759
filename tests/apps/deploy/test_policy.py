"""The streaming policy gives, sample by sample from raw camera frames, what batch predict gives on the trial."""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
import torch
from helpers import ONE_SHORT_EPOCH, cli_args, make_datamodule
from policy_helpers import stream_trial

from dlfd_lightning.apps.deploy.policy import Measurement, Policy
from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError, DatasetError
from dlfd_lightning.data.dlfd.reader import Trial, read_calibration, read_trial
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.evaluation.baselines import last_command as baseline_last_command
from dlfd_lightning.evaluation.online import OnlineRule
from dlfd_lightning.evaluation.online_adapt import OnlineAdaptation
from dlfd_lightning.evaluation.online_gate import OnlineGate
from dlfd_lightning.evaluation.out_of_fold import Predictions
from dlfd_lightning.io.checkpoints import load_task, write_task_checkpoint
from dlfd_lightning.main import main
from dlfd_lightning.tasks.base import PoseTask

REPO = Path(__file__).resolve().parents[3]
KF_RMLP = str(REPO / "configs" / "synthetic" / "kf_rmlp.yaml")


@pytest.fixture(scope="module")
def cnn(windowed_cnn_ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The session's fit with a window of 3, a horizon of 2 and a full state (conftest's ``windowed_cnn_ckpt``).
    Returns (its last.ckpt, a work dir for this file's caches)."""
    return windowed_cnn_ckpt, tmp_path_factory.mktemp("policy")


def _trial_windows(dm: DLfDDataModule, number: int) -> dict[str, torch.Tensor]:
    """Every window of one test trial, in sample order, as one batch."""
    dm.setup("predict")
    windows = dm.datasets["test"]
    return windows.__getitems__(
        [i for i, (pos, _) in enumerate(windows.index) if windows.sequences[pos].number == number]
    )


def _batch_predict(task: PoseTask, dm: DLfDDataModule, number: int) -> dict[str, torch.Tensor]:
    """``predict_step`` over every window of one test trial, in sample order."""
    with torch.no_grad():
        return task.eval().predict_step(_trial_windows(dm, number), 0)


def _datamodule(root: Path, work: Path, **kwargs: object) -> DLfDDataModule:
    return make_datamodule(
        root=str(root),
        cache_dir=str(work / "cache"),
        cache_workers=0,
        image_size=(24, 32),
        views=["p1_left", "p2_left"],
        **kwargs,
    )


def test_a_cnn_policy_streams_the_batch_predictions(cnn: tuple[Path, Path], tiny_root: Path) -> None:
    ckpt, work = cnn
    policy = Policy.from_checkpoint(ckpt, root=tiny_root)
    dm = _datamodule(
        tiny_root, work, window=3, horizon=2, command_history=2, include_velocity=True, include_progress=True,
        include_arm1=True,
    )  # fmt: skip
    dm.prepare_data()
    number = 4  # a test trial of the default split
    batch = _batch_predict(policy.task, dm, number)
    encoded: list[tuple[int, ...]] = []  # each frame is encoded once, when it arrives, not once per window
    encoder = cast(torch.nn.Module, policy.task.encoder)
    hook = encoder.register_forward_hook(lambda m, i, o: encoded.append(tuple(i[0].shape[:2])))
    poses, stds = stream_trial(policy, read_trial(tiny_root, number, ["p1_left", "p2_left"]))
    hook.remove()
    assert encoded == [(1, 1)] * len(poses)
    assert stds is None and poses.shape == (len(batch[K.PRED_POSE]), 2, 7)
    np.testing.assert_allclose(poses, batch[K.PRED_POSE].numpy(), rtol=0, atol=1e-9)
    # the trained model is not its baseline at every window: the equality above compares learnt outputs
    baseline = policy.task.reference(_trial_windows(dm, number)).numpy()  # (T, 2, 7)
    assert np.abs(poses - baseline).max() > 1e-6
    # a new trial starts afresh: the same stream gives the same answers
    again, _ = stream_trial(policy, read_trial(tiny_root, number, ["p1_left", "p2_left"]))
    np.testing.assert_array_equal(again, poses)


def test_a_step_builds_the_state_of_its_own_sample_alone(
    cnn: tuple[Path, Path], tiny_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The step's cost does not grow with the trial: robot_state builds the new sample's row, whatever t is (the
    window's other rows were built when their samples came; the equality with batch predict holds them)."""
    import dlfd_lightning.apps.deploy.history as stream_module

    calls: list[int] = []  # the rows of each call; -1 for the whole trial
    real = stream_module.robot_state

    def counting(trial: Trial, fields: Any, rows: np.ndarray | None = None) -> np.ndarray:
        calls.append(-1 if rows is None else len(rows))
        return real(trial, fields, rows=rows)

    monkeypatch.setattr(stream_module, "robot_state", counting)
    policy = Policy.from_checkpoint(cnn[0], root=tiny_root)
    poses, _ = stream_trial(policy, read_trial(tiny_root, 4, ["p1_left", "p2_left"]))
    assert calls == [1] * len(poses)


RULES = {
    # step 1 soft (shares between 0 and 1), step 2 a switch after 2 known windows
    "gate": OnlineRule("gate", OnlineGate((5.0, 0.0), (0, 2))),
    "adapt": OnlineRule("adapt", None, OnlineAdaptation((0.9, 1.0), (2.0, 5.0))),
    "adapt_offset_gate": OnlineRule(
        "adapt_offset_gate", OnlineGate((5.0, 0.0), (0, 2)), OnlineAdaptation((0.9, 1.0), (2.0, 5.0), True)
    ),
}


@pytest.mark.parametrize("kind", list(RULES))
def test_the_policy_streams_what_the_online_rule_gives_offline(
    cnn: tuple[Path, Path], tiny_root: Path, tmp_path: Path, kind: str
) -> None:
    """The controller's rule equals OnlineRule.apply on the trial's batch predictions, where every label is known
    afterwards: so the streaming record reads each command exactly when it is sent. The rule a checkpoint holds
    is the policy's with no argument."""
    ckpt, work = cnn
    dm = _datamodule(
        tiny_root, work, window=3, horizon=2, command_history=2, include_velocity=True, include_progress=True,
        include_arm1=True,
    )  # fmt: skip
    dm.prepare_data()
    number, rule = 4, RULES[kind]
    task = cast(PoseTask, load_task(ckpt))
    assert task.online_rule().kind == "none"  # a fit without --online ships none
    task.online_settings.store(rule)
    shipped = write_task_checkpoint(task, tmp_path / "shipped.ckpt")
    policy = Policy.from_checkpoint(shipped, root=tiny_root)
    assert policy.online == rule
    windows = _trial_windows(dm, number)
    model = _batch_predict(policy.task, dm, number)[K.PRED_POSE].numpy()  # (T, 2, 7)
    base = baseline_last_command(windows[K.CURRENT_POSE], windows[K.PREVIOUS_POSE], windows[K.LAST_COMMAND], 2)
    offline = Predictions(
        windows[K.TRIAL].numpy(), windows[K.TIME].numpy(), windows[K.NEXT_POSE].numpy(),
        windows[K.TARGET_MASK].numpy(), {"model": model, "last_command": base.numpy()},
    )  # fmt: skip
    expected = rule.apply(offline)
    assert np.abs(expected - model).max() > 1e-6  # the rule acts on this trial
    poses, _ = stream_trial(policy, read_trial(tiny_root, number, ["p1_left", "p2_left"]))
    np.testing.assert_allclose(poses, expected, rtol=0, atol=1e-9)
    # the rule is the policy's own: OnlineRule() switches it off
    off = Policy.from_checkpoint(shipped, root=tiny_root, online=OnlineRule())
    raw, _ = stream_trial(off, read_trial(tiny_root, number, ["p1_left", "p2_left"]))
    np.testing.assert_allclose(raw, model, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="the online rule has 1 steps; the model predicts 2"):
        Policy.from_checkpoint(ckpt, root=tiny_root, online=OnlineRule("gate", OnlineGate((0.0,), (0,))))


def test_a_kf_rmlp_policy_streams_poses_and_bands_from_its_encoder(
    tiny_root: Path, tmp_path: Path, quickstart_state_ckpt: Path
) -> None:
    # the encoder of this test: the quickstart, on its own state (KF-RMLP copies its fusion, so the state must be
    # the quickstart's: its last step and last 3 commands, which the policy builds from what it was sent)
    encoder_ckpt = quickstart_state_ckpt
    args = ("--data.frames.encoder_ckpt", str(encoder_ckpt), "--data.windows.window", "3", *ONE_SHORT_EPOCH)
    main(cli_args("fit", KF_RMLP, tiny_root, tmp_path, "kf", *args))
    head = next((tmp_path / "kf").rglob("*-calibrated.ckpt"))  # test_after_fit calibrated the band
    with pytest.raises(CheckpointError, match="reads cached features"):
        Policy.from_checkpoint(head, root=tiny_root)
    policy = Policy.from_checkpoint(head, root=tiny_root, encoder_ckpt=encoder_ckpt)
    dm = _datamodule(
        tiny_root, tmp_path, window=3, encoder_ckpt=str(encoder_ckpt), include_velocity=True, command_history=3
    )
    dm.prepare_data()
    batch = _batch_predict(policy.task, dm, 4)
    poses, stds = stream_trial(policy, read_trial(tiny_root, 4, ["p1_left", "p2_left"]))
    np.testing.assert_allclose(poses, batch[K.PRED_POSE].numpy(), rtol=0, atol=1e-7)
    assert stds is not None
    np.testing.assert_allclose(stds, batch[K.PRED_STD].numpy(), rtol=1e-6, atol=1e-9)
    assert stds[..., 4:].min() > 0


def test_bad_frames_and_measurements_are_named(cnn: tuple[Path, Path], tiny_root: Path) -> None:
    ckpt, _ = cnn
    policy = Policy.from_checkpoint(ckpt, root=tiny_root)
    trial = read_trial(tiny_root, 4, ["p1_left", "p2_left"])
    measured = Measurement(trial.arm2_pose[0], trial.arm2_joints[0], trial.arm1_pose[0], trial.arm1_joints[0])
    frame = np.zeros((48, 64, 3), dtype=np.uint8)
    with pytest.raises(DatasetError, match=r"frames lack the views \['p2_left'\]"):
        policy.step({"p1_left": frame}, measured)
    with pytest.raises(DatasetError, match="must be uint8, got float32"):
        policy.step({"p1_left": frame.astype(np.float32), "p2_left": frame}, measured)
    with pytest.raises(
        DatasetError, match=r"must be a \(H0, W0, 3\) BGR image or a \(3, 24, 32\) frame, got \(48, 64\)"
    ):
        policy.step({"p1_left": frame[..., 0], "p2_left": frame}, measured)
    first = policy.step({"p1_left": frame, "p2_left": frame}, measured)  # the failed steps left nothing behind
    assert policy.window().time == 0
    with pytest.raises(DatasetError, match="last_command is None after a trial's first sample"):
        policy.step({"p1_left": frame, "p2_left": frame}, measured)
    policy.reset()
    np.testing.assert_array_equal(policy.step({"p1_left": frame, "p2_left": frame}, measured).pose, first.pose)
    with pytest.raises(DatasetError, match="needs the views' calibration"):
        Policy.from_checkpoint(ckpt)
    with pytest.raises(DatasetError, match=r"calibration must be \(2, 24\)"):
        Policy(policy.task, read_calibration(tiny_root, ["p1_left"]))
