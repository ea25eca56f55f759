"""A run killed with SIGKILL mid-epoch and resumed from its last checkpoint ends where an unbroken run ends.

Real processes and a real kill: the fit runs in a subprocess that sends itself SIGKILL at a training step
inside its second epoch (``probes.KillAt``), so nothing after the last checkpoint is flushed or saved. It
then resumes with ``--ckpt_path`` on that mid-epoch checkpoint. With the seeded epoch order, the skipped
batches and the random state in the checkpoint (:mod:`dlfd_lightning.data.sampling`), the final weights equal
those of an uninterrupted run bit for bit: for an Adam-trained CNN with random shifts and jitter (which draw
from the random state), and for KF-RMLP, whose covariance P, update count and noise schedules are compared
too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from helpers import QUICKSTART, REPO, cli_args, only, run_cli

# every test fits, kills and resumes the command line in subprocesses: CI's second tier
pytestmark = pytest.mark.slow
KF_RMLP = str(REPO / "configs" / "synthetic" / "kf_rmlp.yaml")
# every 2nd sample: 41 training windows in batches of 8, 6 steps an epoch; a checkpoint every 2 steps (step 10
# is the 4th batch of epoch 1) and a kill at the end of step 11, before its own checkpoint could be written
EPOCHS = ("--trainer.max_epochs", "3", "--data.windows.sample_stride", "2")
STEP_CHECKPOINTS = (
    "--trainer.callbacks+=lightning.pytorch.callbacks.ModelCheckpoint",
    "--trainer.callbacks.every_n_train_steps", "2",
    "--trainer.callbacks.save_top_k", "-1",
    "--trainer.callbacks.filename", "{step}",
)  # fmt: skip
KILL = ("--trainer.callbacks+=probes.KillAt", "--trainer.callbacks.step", "11")
AUGMENTED = ("--model.init_args.augment.shift", "2", "--model.init_args.augment.jitter", "0.3")


def _final_state(folder: Path) -> dict[str, Any]:
    """Weights and optimizer state of the fit's final ``last.ckpt`` under ``folder``."""
    checkpoint = torch.load(only(folder, "last.ckpt"), weights_only=False)
    return {"state_dict": checkpoint["state_dict"], "optimizer": checkpoint["optimizer_states"][0]["state"]}


def _assert_identical(a: Any, b: Any, where: str = "") -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            _assert_identical(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    else:
        assert a == b, where


def _kill_and_resume(config: str, tiny_root: Path, work: Path, *extra: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(final state of an unbroken run, final state of a run killed at step 11 and resumed)."""
    run_cli(cli_args("fit", config, tiny_root, work, "unbroken", *EPOCHS, *STEP_CHECKPOINTS, *extra))
    run_cli(cli_args("fit", config, tiny_root, work, "killed", *EPOCHS, *STEP_CHECKPOINTS, *KILL, *extra), -9)
    killed = work / "killed"
    assert not list(killed.rglob("step=11*.ckpt")) and not list(killed.rglob("step=12.ckpt"))  # died mid-epoch
    resume_from = only(killed, "step=10.ckpt")
    assert torch.load(resume_from, weights_only=False)["epoch"] == 1
    resumed = ("--ckpt_path", str(resume_from))
    run_cli(cli_args("fit", config, tiny_root, work, "resumed", *EPOCHS, *STEP_CHECKPOINTS, *resumed, *extra))
    return _final_state(work / "unbroken"), _final_state(work / "resumed")


def test_an_adam_cnn_resumed_mid_epoch_after_sigkill_ends_with_the_unbroken_runs_weights(
    tiny_root: Path, tmp_path: Path
) -> None:
    # a DataLoader worker process: it reads the sampler as soon as the resumed epoch's iterator exists
    extra = (*AUGMENTED, "--data.loader.num_workers", "1", "--test_after_fit", "false")
    unbroken, resumed = _kill_and_resume(QUICKSTART, tiny_root, tmp_path, *extra)
    _assert_identical(unbroken, resumed)
    assert unbroken["optimizer"]  # Adam's moments are compared too


def test_kf_rmlp_resumed_mid_epoch_after_sigkill_ends_with_the_unbroken_runs_filter(
    tiny_root: Path, tmp_path: Path
) -> None:
    run_cli(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "encoder", "--trainer.max_epochs", "1"))
    encoder = ("--data.frames.encoder_ckpt", str(only(tmp_path / "encoder", "last.ckpt")), "--test_after_fit", "false")
    unbroken, resumed = _kill_and_resume(KF_RMLP, tiny_root, tmp_path / "kf", *encoder)
    _assert_identical(unbroken, resumed)
    filter_state = unbroken["optimizer"][0]
    assert filter_state["step"] == 18  # 3 epochs of 6 updates: the resumed run did not redo or skip any
    assert {"q", "r", "skipped"} <= filter_state.keys()
    assert any("covariance" in state for state in unbroken["optimizer"].values())


def test_a_resume_without_the_loader_state_would_differ(tiny_root: Path, tmp_path: Path) -> None:
    """The check above can fail: restarting the epoch's order from its start (what a plain loader does) differs."""
    extra = (*AUGMENTED, "--test_after_fit", "false")
    run_cli(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "unbroken", *EPOCHS, *STEP_CHECKPOINTS, *extra))
    checkpoint_path = only(tmp_path / "unbroken", "step=10.ckpt")
    checkpoint = torch.load(checkpoint_path, weights_only=False)
    loops = checkpoint["loops"]["fit_loop"]
    assert loops["state_dict"]["combined_loader"][0]["batches"] == 4  # the loader's state: 4 batches of epoch 1
    del loops["state_dict"]["combined_loader"]  # as if the loader could not say where it was
    stripped = tmp_path / "stripped.ckpt"
    torch.save(checkpoint, stripped)
    resumed = ("--ckpt_path", str(stripped))
    run_cli(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "resumed", *EPOCHS, *STEP_CHECKPOINTS, *resumed, *extra))
    unbroken = _final_state(tmp_path / "unbroken")["state_dict"]
    other = _final_state(tmp_path / "resumed")["state_dict"]
    assert any(not torch.equal(unbroken[k], other[k]) for k in unbroken)
