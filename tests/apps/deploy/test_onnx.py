"""ONNX export: the graphs reproduce the task, the onnxruntime policy steps as the torch policy and batch predict
(also with quaternions sent as -q), it needs no torch, and bad export folders, frames and views are named."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Collection
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dlfd_lightning.apps.deploy.onnx_export import export_onnx
from dlfd_lightning.apps.deploy.onnx_policy import HEAD_FILE, META_FILE, OPSET, OnnxPolicy
from dlfd_lightning.apps.deploy.policy import Policy, load_model
from dlfd_lightning.apps.deploy.stream import Measurement, StreamingPolicy
from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError, DatasetError
from dlfd_lightning.data.dlfd.reader import Trial, read_calibration, read_trial
from dlfd_lightning.evaluation.online import OnlineRule
from dlfd_lightning.evaluation.online_adapt import OnlineAdaptation
from dlfd_lightning.evaluation.online_gate import OnlineGate
from dlfd_lightning.io.checkpoints import load_task
from dlfd_lightning.io.zoo import list_pretrained
from dlfd_lightning.main import main

REPO = Path(__file__).resolve().parents[3]
TINY_VIEWS = ["p1_left", "p2_left"]
# every import of these fails in a process that runs a deployment's code: what runs there needs none of them
TORCH_BLOCKER = """
import runpy, sys
class _NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("torch", "torchvision", "lightning", "pytorch_lightning", "torchmetrics", "timm"):
            raise ImportError(f"{name} is not installed in this deployment")
sys.meta_path.insert(0, _NoTorch())
script, *sys.argv[1:] = sys.argv[1:]
sys.argv[0] = script
runpy.run_path(script, run_name="__main__")
"""


def _frames(trial: Trial, views: list[str], count: int) -> dict[str, list[np.ndarray]]:
    """The raw BGR frame shown at each of the trial's first ``count`` samples, decoded only as far as needed."""
    last = int(trial.frame_index[:count].max())
    out: dict[str, list[np.ndarray]] = {}
    for view in views:
        capture = cv2.VideoCapture(str(trial.videos[view]))
        decoded = [capture.read()[1] for _ in range(last + 1)]
        capture.release()
        out[view] = [decoded[i] for i in trial.frame_index[:count]]
    return out


def _negated(pose: np.ndarray) -> np.ndarray:
    return np.concatenate([-pose[:4], pose[4:]])


def _stream(
    policy: StreamingPolicy, trial: Trial, frames: dict[str, list[np.ndarray]], flips: Collection[int] = ()
) -> tuple[np.ndarray, np.ndarray | None, list[dict[str, torch.Tensor]]]:
    """Run the policy over the first samples of the trial, sending -q for both arms' poses and the last command
    at the samples ``flips``. Returns (T, H, 7) poses, stds (None without a band), and the torch batch of each
    window (a torch policy's, else empty)."""
    policy.reset()
    poses, stds, batches = [], [], []
    for t in range(len(next(iter(frames.values())))):
        arm2, arm1 = trial.arm2_pose[t], trial.arm1_pose[t]
        sent = trial.arm2_next[t - 1] if t > 0 else None
        if t in flips:
            arm2, arm1 = _negated(arm2), _negated(arm1)
            sent = _negated(sent) if sent is not None else None
        measured = Measurement(arm2, trial.arm2_joints[t], arm1, trial.arm1_joints[t], sent)
        action = policy.step({view: frames[view][t] for view in frames}, measured)
        poses.append(action.pose)
        stds.append(action.std)
        if isinstance(policy, Policy):
            batches.append(policy.batch(policy.window()))
    bands = [s for s in stds if s is not None]
    return np.stack(poses), (np.stack(bands) if bands else None), batches


def _batch_predict(policy: Policy, batches: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """``predict_step`` on the stream's windows as one batch."""
    batch = {key: torch.cat([b[key] for b in batches]) for key in batches[0]}
    with torch.no_grad():
        return policy.task.predict_step(batch, 0)


@pytest.fixture(scope="module")
def exported(quickstart_ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quickstart F-CNN (its own encoder, two views, 24x32 frames) exported once (read-only)."""
    return export_onnx(load_task(quickstart_ckpt), tmp_path_factory.mktemp("onnx") / "fcnn", source="quickstart")


def test_an_export_steps_as_the_torch_policy_and_batch_predict(
    exported: Path, quickstart_ckpt: Path, tiny_root: Path
) -> None:
    trial = read_trial(tiny_root, 4, TINY_VIEWS)
    frames = _frames(trial, TINY_VIEWS, len(trial.arm2_pose))
    torch_policy = Policy.from_checkpoint(quickstart_ckpt, root=tiny_root)
    onnx_policy = OnnxPolicy.from_export(exported, root=tiny_root)
    want, _, batches = _stream(torch_policy, trial, frames)
    got, std, _ = _stream(onnx_policy, trial, frames)
    assert std is None and got.shape == want.shape == (len(trial.arm2_pose), 1, 7)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    np.testing.assert_allclose(_batch_predict(torch_policy, batches)[K.PRED_POSE].numpy(), want, rtol=0, atol=1e-9)
    # the trained model is not its baseline: the equalities compare learnt outputs
    reference = torch_policy.task.reference({k: torch.cat([b[k] for b in batches]) for k in batches[0]})
    assert np.abs(want - reference.numpy()).max() > 1e-6
    flipped, _, _ = _stream(onnx_policy, trial, frames, flips=range(1, len(trial.arm2_pose), 3))
    np.testing.assert_allclose(flipped, got, rtol=0, atol=1e-9)


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_a_banded_model_that_defers_exports_its_band_and_deferral(tiny_root: Path, tmp_path: Path) -> None:
    """KF-RMLP's band (its Jacobian against P) in the graph, its deferral in policy.json: the onnxruntime
    policy's poses and stds are the torch policy's (the camera images are resized to the entry's 61x78)."""
    task, encoder = load_model("zoo:kf_rmlp_dlfd_p1")
    bands = task.bands
    assert bands is not None and bool(bands.calibrated)
    bands.enable_deferral()
    bands.trust.fill_(0.8)  # type: ignore[operator]
    bands.kappa.fill_(1.0)  # type: ignore[operator]
    out = export_onnx(task, tmp_path / "kf", encoder)
    assert json.loads((out / META_FILE).read_text())["band"]["deferral"] == {"trust": [0.8], "kappa": [1.0]}
    trial = read_trial(tiny_root, 4, ["p1_left"])
    frames = _frames(trial, ["p1_left"], 12)
    calibration = read_calibration(tiny_root, ["p1_left"])
    want, want_std, _ = _stream(Policy(task, calibration, encoder), trial, frames)
    got, got_std, _ = _stream(OnnxPolicy(out, calibration), trial, frames)
    assert want_std is not None and got_std is not None and want_std[..., 4:].min() > 0
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got_std, want_std, rtol=0, atol=1e-5)
    bands.trust.fill_(1.0)  # type: ignore[operator]
    bands.kappa.fill_(0.0)  # type: ignore[operator]
    undeferred, _, _ = _stream(Policy(task, calibration, encoder), trial, frames)
    assert np.abs(undeferred - want).max() > 1e-6  # the deferral acted, so the equality above tested it


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_an_export_carries_the_models_online_rule(quickstart_ckpt: Path, tiny_root: Path, tmp_path: Path) -> None:
    """The rule a checkpoint ships is in policy.json, and the onnxruntime policy runs it as the torch one does."""
    task = load_task(quickstart_ckpt)
    adaptation = OnlineAdaptation((0.9,), (2.0,), offset=True)
    rule = OnlineRule("adapt_offset_gate", OnlineGate((0.2,), (3,)), adaptation)
    task.online_settings.store(rule)
    out = export_onnx(task, tmp_path / "shipped", source="quickstart")
    assert json.loads((out / META_FILE).read_text())["online"] == rule.as_dict()
    trial = read_trial(tiny_root, 4, TINY_VIEWS)
    frames = _frames(trial, TINY_VIEWS, len(trial.arm2_pose))
    calibration = read_calibration(tiny_root, TINY_VIEWS)
    onnx_policy = OnnxPolicy(out, calibration)
    assert onnx_policy.online == rule
    want, _, _ = _stream(Policy(task, calibration), trial, frames)
    got, _, _ = _stream(onnx_policy, trial, frames)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    raw, _, _ = _stream(OnnxPolicy(out, calibration, online=OnlineRule()), trial, frames)
    assert np.abs(raw - got).max() > 1e-6  # the rule acted, so the equality above tested it


def test_the_sidecar_holds_what_the_graphs_do_not(exported: Path, quickstart_ckpt: Path) -> None:
    task = load_task(quickstart_ckpt)
    meta = json.loads((exported / META_FILE).read_text())
    assert meta["opset"] == OPSET and meta["views"] == TINY_VIEWS and meta["residual_to"] == "last_command"
    assert meta["spec"] == json.loads(json.dumps(task.spec.to_dict()))
    assert meta["graphs"] == {"encoder": "encoder.onnx", "head": HEAD_FILE} and meta["band"] is None
    np.testing.assert_allclose(meta["normalizer"]["state_mean"], task.normalizer.state_mean.numpy())
    assert set(meta["parity_checked"]) == {"encoder", "head"}  # both graphs were run against the model
    assert meta["outputs"] == ["pose", "reference"] and meta["feature_dim"] == task.encoder.features_per_view


def test_bad_export_folders_are_named(exported: Path, tmp_path: Path, tiny_root: Path) -> None:
    def copy(name: str) -> Path:
        return Path(shutil.copytree(exported, tmp_path / name))

    no_json = copy("no_json")
    (no_json / META_FILE).unlink()
    with pytest.raises(CheckpointError, match=r"is no ONNX export: it has no policy\.json"):
        OnnxPolicy.from_export(no_json, root=tiny_root)
    other_opset = copy("other_opset")
    meta = json.loads((other_opset / META_FILE).read_text())
    (other_opset / META_FILE).write_text(json.dumps({**meta, "opset": 17}))
    with pytest.raises(CheckpointError, match=f"its graphs are ONNX opset 17; this package reads opset {OPSET}"):
        OnnxPolicy.from_export(other_opset, root=tiny_root)
    altered = copy("altered")
    data = bytearray((altered / HEAD_FILE).read_bytes())
    data[-100] ^= 0xFF
    (altered / HEAD_FILE).write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"head\.onnx is not the graph policy\.json was written with"):
        OnnxPolicy.from_export(altered, root=tiny_root)
    no_encoder = copy("no_encoder")
    (no_encoder / "encoder.onnx").unlink()
    with pytest.raises(CheckpointError, match=r"the encoder graph encoder\.onnx that policy\.json names is missing"):
        OnnxPolicy.from_export(no_encoder, root=tiny_root)
    with pytest.raises(DatasetError, match="needs the views' calibration"):
        OnnxPolicy.from_export(exported)
    with pytest.raises(DatasetError, match=r"calibration must be \(2, 24\)"):
        OnnxPolicy(exported, np.zeros((1, 24)))


def test_bad_frames_and_views_are_named_and_leave_nothing(exported: Path, tiny_root: Path) -> None:
    policy = OnnxPolicy.from_export(exported, root=tiny_root)
    trial = read_trial(tiny_root, 4, TINY_VIEWS)
    measured = Measurement(trial.arm2_pose[0], trial.arm2_joints[0], trial.arm1_pose[0], trial.arm1_joints[0])
    camera = np.zeros((48, 64, 3), dtype=np.uint8)
    with pytest.raises(DatasetError, match=r"frames lack the views \['p2_left'\]; the model reads"):
        policy.step({"p1_left": camera}, measured)
    with pytest.raises(
        DatasetError, match=r"must be a \(H0, W0, 3\) BGR image or a \(3, 24, 32\) frame, got \(3, 20, 30\)"
    ):
        policy.step({"p1_left": np.zeros((3, 20, 30), dtype=np.uint8), "p2_left": camera}, measured)
    policy.step({"p1_left": camera, "p2_left": camera}, measured)
    assert policy.window().time == 0  # the failed steps left nothing behind


def test_an_export_is_refused_where_it_would_replace_or_lack_something(
    exported: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    task, _ = load_model("zoo:gru_dlfd_p1")
    with pytest.raises(CheckpointError, match="reads cached features: export it with its encoder"):
        export_onnx(task, exported.parent / "gru")
    assert not (exported.parent / "gru").exists()
    before = {p.name: p.read_bytes() for p in exported.iterdir()}
    with pytest.raises(SystemExit) as exit_info:
        main(["export", "onnx", "--from", "zoo:gru_dlfd_p1", "--out", str(exported)])
    assert exit_info.value.code == 2
    assert "exists; give export onnx a new --out folder" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in exported.iterdir()} == before  # nothing there was replaced
    with pytest.raises(SystemExit):
        main(["export", "onnx", "--from", "zoo:nope", "--out", str(exported.parent / "nope")])
    assert "the zoo has no entry 'nope'" in capsys.readouterr().err


@pytest.mark.slow
def test_the_example_steps_an_export_in_a_process_without_torch(
    exported: Path, quickstart_ckpt: Path, tiny_root: Path, tmp_path: Path
) -> None:
    """The deployment's side (examples/onnx_stream.py) runs where no import of torch or Lightning can succeed."""
    main(["export", "onnx", "--from", str(quickstart_ckpt), "--out", str(tmp_path / "cli")])
    assert json.loads((tmp_path / "cli" / META_FILE).read_text())["source"] == str(quickstart_ckpt)
    example = str(REPO / "examples" / "onnx_stream.py")
    args = [sys.executable, "-c", TORCH_BLOCKER, example, "--export", str(tmp_path / "cli"), "--root", str(tiny_root)]
    done = subprocess.run([*args, "--trial", "4"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = {line.split()[0]: line.split()[1:] for line in done.stdout.splitlines() if line.strip()}
    assert float(rows["model"][0]) > 0 and float(rows["last_command"][0]) > 0, done.stdout
    # the blocker works: the torch policy's module cannot be imported there
    probe = tmp_path / "probe.py"
    probe.write_text("import dlfd_lightning.apps.deploy.policy\n")
    blocked = subprocess.run(
        [sys.executable, "-c", TORCH_BLOCKER, str(probe)], capture_output=True, text=True, timeout=60
    )
    assert blocked.returncode != 0 and "torch is not installed in this deployment" in blocked.stderr


# Every zoo entry on a real trial ------------------------------------------------------------------------------
REAL_TRIAL, REAL_SAMPLES = 46, 40


@pytest.fixture(scope="module")
def real_frames(real_root: Path) -> tuple[Trial, dict[str, list[np.ndarray]]]:
    """Trial 46 with the camera frames of its first samples, every view the zoo reads (read-only)."""
    views = ["p1_left", "p1_right", "p2_left", "p2_right"]
    trial = read_trial(real_root, REAL_TRIAL, views)
    return trial, _frames(trial, views, REAL_SAMPLES)


@pytest.mark.slow
@pytest.mark.parametrize("name", list_pretrained())
def test_every_zoo_entry_exports_and_steps_as_the_torch_policy_on_a_real_trial(
    name: str,
    real_root: Path,
    real_frames: tuple[Trial, dict[str, list[np.ndarray]]],
    tmp_path: Path,
) -> None:
    trial, all_frames = real_frames
    out = tmp_path / name
    main(["export", "onnx", "--from", f"zoo:{name}", "--out", str(out)])
    torch_policy = Policy.from_pretrained(name, root=real_root)
    onnx_policy = OnnxPolicy.from_export(out, root=real_root)
    frames = {view: all_frames[view] for view in torch_policy.spec.views}
    flips = range(1, REAL_SAMPLES, 4)  # the robot sends -q for both arms and the last command at these samples
    # batch predict is the raw model's: the stream without the entry's online rule gives it
    raw_policy = Policy.from_pretrained(name, root=real_root, online=OnlineRule())
    raw, raw_std, batches = _stream(raw_policy, trial, frames)
    batch = _batch_predict(raw_policy, batches)
    np.testing.assert_allclose(batch[K.PRED_POSE].numpy(), raw, rtol=0, atol=1e-5)
    if raw_std is not None:
        np.testing.assert_allclose(batch[K.PRED_STD].numpy(), raw_std, rtol=0, atol=1e-5)
    want, want_std, _ = _stream(torch_policy, trial, frames)  # with the entry's own rule, as shipped
    for flip in ((), flips):
        got, got_std, _ = _stream(onnx_policy, trial, frames, flip)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5, err_msg=f"{name}, flips {list(flip)}")
        flipped, flipped_std, _ = _stream(torch_policy, trial, frames, flip)
        np.testing.assert_allclose(flipped, want, rtol=0, atol=1e-9)
        assert (got_std is None) == (want_std is None) == (torch_policy.task.bands is None)
        if want_std is not None and got_std is not None and flipped_std is not None:
            np.testing.assert_allclose(got_std, want_std, rtol=0, atol=1e-5)
            assert want_std[..., 4:].min() > 0
