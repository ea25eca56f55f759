"""LeRobot's ACT against the package's shipped predictor, on the forward folds' held-out trials, scored the same way.

What a robot-learning researcher would train instead: ``lerobot-train --policy.type=act`` on the trials
exported as a LeRobotDataset. For each forward fold of a finished ``cv --scheme forward`` folder, this script

1. makes LeRobot's own venv (``--venv``; lerobot 0.4.4 pins torch 2.10, so it stays out of the package's
   environment) unless it is there;
2. exports the fold's training trials (every trial before its block: the package's training and validation
   trials, since ACT has no early stopping to feed) and its test block with ``export lerobot``, frames at the
   package's own input size (62 x 78: 61 rounded up to even for h264), one view (the recipe's ``p1_left``);
3. trains ACT with LeRobot's own entry point, two inputs:
   ``act``: LeRobot's defaults, the images plus ``observation.state`` (both arms' poses and joints), absolute
   commanded poses as the action; ``act_commands``: the strongest fair ACT, the images plus the package's
   own state (Arm 2's velocity and its last 3 commands' offsets from its pose) with the command's change
   since the last one as the action, its chunk summed onto the last command sent (the package's own
   residual form);
4. predicts the chunk of every test frame from that frame's observation alone (no temporal ensembling over
   later frames: :mod:`act_predict`, run in the venv);
5. scores ACT beside the package's shipped predictor and the trivial baselines on the package's own test
   windows and labels (the cv folder's predictions): per step, the change against ``last_command`` with its
   paired bootstrap interval over trials, the worst trial, the trials won; training wall time and the
   policy step's p50 / p99 on 2 threads.

CPU budget (the default): 2000 steps of batch 8, ``dim_model`` 256, ``dim_feedforward`` 1024, learning rate
1e-4 for the transformer and the backbone (LeRobot's 1e-5 assumes an ImageNet backbone, which would download),
``chunk_size`` = ``n_action_steps`` = 25 (the package's horizon). ``--budget lerobot`` keeps LeRobot's defaults
(100k steps, dim 512) but the chunk, for a GPU (``--device cuda``). Every stage's output is written atomically
and skipped when present, and a killed ``lerobot-train`` resumes from its last checkpoint: rerun the same
command to go on::

    python benchmarks/peers/act.py --root ../shared/d-lfd --folds 2

``--cv`` (default ``outputs/cv/best_history_ensemble-forward``) is the package's forward cv of ``--recipe``, whose
fold predictions and shipped rule are scored; when it holds none, the script runs it first (its folds alone),
so a clean clone needs this one command.

Writes ``OUT/report.md`` (the table), ``OUT/report.json`` and ``OUT/act_error_by_step.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dlfd_lightning.apps.cv.collect import REFERENCE, WORST_LIMIT, collect
from dlfd_lightning.apps.cv.config import CrossValidation
from dlfd_lightning.apps.lerobot.export import export_dlfd
from dlfd_lightning.apps.runs import markdown_table
from dlfd_lightning.evaluation.out_of_fold import Predictions, bootstrap_ratio, trial_sums

HERE = Path(__file__).resolve().parent
LEROBOT = "lerobot==0.4.4"
VARIANTS: Mapping[str, Mapping[str, str]] = {
    "act": {"state": "robot", "action": "command"},
    "act_commands": {"state": "commands", "action": "command_change"},
}
BUDGETS: Mapping[str, Mapping[str, Any]] = {
    "cpu": {"steps": 2000, "batch_size": 8, "policy.dim_model": 256, "policy.dim_feedforward": 1024,
            "policy.optimizer_lr": 1e-4, "policy.optimizer_lr_backbone": 1e-4},
    "lerobot": {"steps": 100_000, "batch_size": 8},
}  # fmt: skip
IMAGE_SIZE = (62, 78)
STEPS = (1, 5, 10, 25)
BASELINES = ("last_command", "constant_velocity", "persistence")
OFFLINE = {"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled"}


def ensure_venv(venv: Path) -> Path:
    """The Python of LeRobot's venv at ``venv``, made with ``pip install lerobot==0.4.4`` unless it is there."""
    python = venv / "bin" / "python"
    done = venv / "lerobot-installed"
    if not done.is_file():
        print(f"making LeRobot's venv at {venv} ({LEROBOT}: several GB, minutes)", file=sys.stderr)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "-q", LEROBOT], check=True)
        done.write_text(LEROBOT + "\n")
    return python


def ensure_cv(folder: Path, recipe: Path, root: Path, folds: Sequence[int]) -> None:
    """Run the package's forward cv of ``recipe`` into ``folder`` for ``folds`` unless it holds one (it resumes)."""
    if (folder / "cv.json").is_file():
        return
    print(f"no forward cv at {folder}: running the package's, folds {list(folds)} (about 40 min a fold on 2 cores)",
          file=sys.stderr)  # fmt: skip
    only = ",".join(map(str, folds))
    command = [sys.executable, "-m", "dlfd_lightning", "cv", "--config", str(recipe), "--data.source.root",
               str(root), "--scheme", "forward", "--only_folds", only, "--out", str(folder)]  # fmt: skip
    subprocess.run(command, check=True)


def read_cv(folder: Path, fold: int) -> CrossValidation:
    """The forward cross-validation that ``cv`` ran into ``folder``, restricted to ``fold``."""
    claim = folder / "cv.json"
    if not claim.is_file():
        raise SystemExit(f"--cv {folder}: no cross-validation there (no cv.json): run `cv --scheme forward` first")
    s = json.loads(claim.read_text())
    if s.get("scheme") != "forward":
        raise SystemExit(f"--cv {folder}: a {s.get('scheme')!r} cross-validation; this comparison is on forward folds")
    return CrossValidation(
        config=s["config"], encoder=s["encoder"], trials=tuple(s["trials"]), folds=s["folds"], seed=s["seed"],
        val_trials=s["val_trials"], blank=False, out=folder, source=str(folder), only=(fold,), scheme="forward",
        block=s["block"], first=s["first"],
    )  # fmt: skip


def export(root: Path, trials: Sequence[int], out: Path, variant: str, views: Sequence[str]) -> Path:
    """The trials as a LeRobotDataset of ``variant``'s state and action (kept when already written)."""
    if not (out / "meta" / "info.json").is_file():
        export_dlfd(root, out, views=views, trials=trials, image_size=IMAGE_SIZE, **VARIANTS[variant])
    return out


def train(python: Path, dataset: Path, run: Path, budget: Mapping[str, Any], device: str) -> dict[str, Any]:
    """Train ACT on ``dataset`` into ``run`` with ``lerobot-train``, resuming a killed run; its wall time.

    Returns ``{"seconds", "steps", "seconds_per_step"}``: the time of the run that finished, scaled to every
    step when it resumed (a killed attempt's time is not known).
    """
    record = run.with_suffix(".json")
    if record.is_file():
        return dict(json.loads(record.read_text()))
    last = run / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    steps = int(budget["steps"])
    if last.is_file():
        done = int(json.loads((last.parent.parent / "training_state" / "training_step.json").read_text())["step"])
        args = ["--resume=true", f"--config_path={last}"]
        print(f"resuming {run} from step {done}", file=sys.stderr)
    else:
        done = 0
        if run.exists():  # started but killed before its first checkpoint: lerobot-train wants a new folder
            shutil.rmtree(run)
        args = [
            f"--dataset.repo_id=local/{dataset.name}", f"--dataset.root={dataset}", "--dataset.video_backend=pyav",
            "--policy.type=act", f"--policy.device={device}", "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null", "--policy.chunk_size=25", "--policy.n_action_steps=25",
            *(f"--{key}={value}" for key, value in budget.items()), f"--save_freq={max(steps // 4, 1)}",
            "--log_freq=100", "--eval_freq=0", "--num_workers=1", "--wandb.enable=false", f"--output_dir={run}",
        ]  # fmt: skip
    start = time.perf_counter()
    subprocess.run([str(python.parent / "lerobot-train"), *args], check=True, env={**os.environ, **OFFLINE})
    seconds = time.perf_counter() - start
    per_step = seconds / max(steps - done, 1)
    result = {"seconds": per_step * steps, "steps": steps, "seconds_per_step": per_step}
    record.write_text(json.dumps(result, indent=2) + "\n")
    return result


def predict(python: Path, run: Path, dataset: Path, out: Path) -> Path:
    """Every frame's chunk of ``dataset`` from the trained policy (kept when already written)."""
    if not out.is_file():
        policy = run / "checkpoints" / "last" / "pretrained_model"
        script = HERE / "act_predict.py"
        command = [str(python), str(script), f"--policy={policy}", f"--dataset={dataset}", f"--out={out}"]
        subprocess.run(command, check=True, env={**os.environ, **OFFLINE})
    return out


def step_latency(python: Path, run: Path, dataset: Path, out: Path) -> dict[str, float]:
    """ACT's policy step on one frame, p50 / p99 ms on 2 threads (kept when already measured)."""
    if not out.is_file():
        policy = run / "checkpoints" / "last" / "pretrained_model"
        command = [str(python), str(HERE / "act_predict.py"), f"--policy={policy}", f"--dataset={dataset}",
                   f"--time_out={out}", "--threads=2"]  # fmt: skip
        subprocess.run(command, check=True, env={**os.environ, **OFFLINE})
    return dict(json.loads(out.read_text()))


def act_poses(chunks: Path, pred: Predictions, test_trials: Sequence[int], action: str) -> np.ndarray:
    """(N, H, 7) ACT's poses for the package's windows: window (trial, t) takes frame t's chunk.

    A ``command_change`` chunk is summed onto the window's last command ``f[t-1]``.
    """
    with np.load(chunks) as z:
        episode, frame, chunk = z["episode"], z["frame"], z["chunk"]  # (M,), (M,), (M, H, 7)
    row = {(int(test_trials[e]), int(f)): i for i, (e, f) in enumerate(zip(episode, frame, strict=True))}
    missing = [(int(a), int(b)) for a, b in zip(pred.trial, pred.t, strict=True) if (int(a), int(b)) not in row]
    if missing:
        raise SystemExit(f"{chunks}: no chunk for {len(missing)} windows, e.g. trial {missing[0][0]} t {missing[0][1]}")
    picked = chunk[[row[int(a), int(b)] for a, b in zip(pred.trial, pred.t, strict=True)]]
    horizon = pred.true.shape[1]
    if picked.shape[1] < horizon:
        raise SystemExit(f"{chunks}: chunks of {picked.shape[1]} steps; the windows' horizon is {horizon}")
    picked = picked[:, :horizon]
    if action == "command_change":
        return pred.poses[REFERENCE][:, :1] + np.cumsum(picked, axis=1)
    return picked


def score(pred: Predictions, names: Sequence[str]) -> list[dict[str, Any]]:
    """Per predictor and step: mean error, change against ``last_command``, its interval, worst trial, won."""
    sums = {}
    for name in [*names, *BASELINES]:
        trials, sums[name], counts = trial_sums(pred, name)
    ref = sums[REFERENCE]
    records = []
    for name, total in sums.items():
        low, high = bootstrap_ratio(total, ref)
        per_trial = total / ref - 1.0  # (T, H)
        for step in STEPS:
            h = step - 1
            worst = int(np.argmax(per_trial[:, h]))
            records.append({
                "predictor": name, "step": step, "error_mm": float(total[:, h].sum() / counts[:, h].sum()),
                "change": float(total[:, h].sum() / ref[:, h].sum() - 1.0), "ci_low": float(low[h] - 1.0),
                "ci_high": float(high[h] - 1.0), "worst_change": float(per_trial[worst, h]),
                "worst_trial": int(trials[worst]), "won": float(np.mean(per_trial[:, h] < 0)),
            })  # fmt: skip
    return records


def versus(pred: Predictions, package: str, peers: Sequence[str]) -> list[dict[str, Any]]:
    """Per step: the package's pooled error over the best peer's (its paired interval), and the trials it loses."""
    trials, ours, _ = trial_sums(pred, package)
    theirs = {name: trial_sums(pred, name)[1] for name in peers}
    records = []
    for step in STEPS:
        h = step - 1
        best = min(theirs, key=lambda name: theirs[name][:, h].sum())
        low, high = bootstrap_ratio(ours, theirs[best])
        records.append({
            "step": step, "best_peer": best, "change": float(ours[:, h].sum() / theirs[best][:, h].sum() - 1.0),
            "ci_low": float(low[h] - 1.0), "ci_high": float(high[h] - 1.0),
            "peer_wins": [int(t) for t in trials[theirs[best][:, h] < ours[:, h]]],
        })  # fmt: skip
    return records


def _pct(value: float) -> str:
    return f"{100 * value:+.1f}%"


def report_lines(
    records: Sequence[Mapping[str, Any]], costs: Mapping[str, Mapping[str, Any]], against: Sequence[Mapping[str, Any]]
) -> list[str]:
    """The markdown tables: one line per step and predictor, the package against the best peer, the costs."""
    rows = []
    for step in STEPS:
        for r in (r for r in records if r["step"] == step):
            worst = f"{_pct(r['worst_change'])} ({r['worst_trial']})"
            rows.append([
                str(step), r["predictor"], f"{r['error_mm']:.4g}", _pct(r["change"]),
                f"{_pct(r['ci_low'])} .. {_pct(r['ci_high'])}", f"**{worst}**" if r["worst_change"] > WORST_LIMIT
                else worst, f"{100 * r['won']:.0f}%",
            ])  # fmt: skip
    header = ["step", "predictor", "error (mm)", "vs last_command", "95% CI (trials)", "worst trial", "trials won"]
    lines = markdown_table(header, rows)
    cost_rows = [
        [name, f"{c['train_s'] / 60:.1f} min" if "train_s" in c else "", c.get("budget", ""),
         f"{c['p50_ms']:.2f} / {c['p99_ms']:.2f} ms" if "p50_ms" in c else ""]
        for name, c in costs.items()
    ]  # fmt: skip
    versus_rows = [
        [str(r["step"]), r["best_peer"], _pct(r["change"]), f"{_pct(r['ci_low'])} .. {_pct(r['ci_high'])}",
         ", ".join(map(str, r["peer_wins"])) or "none"]
        for r in against
    ]  # fmt: skip
    versus_header = ["step", "best peer", "package vs it", "95% CI (trials)", "trials the peer wins"]
    costs_header = ["predictor", "training wall time", "budget", "step p50 / p99"]
    return [*lines, "", *markdown_table(versus_header, versus_rows), "", *markdown_table(costs_header, cost_rows)]


def plot(records: Sequence[Mapping[str, Any]], path: Path, title: str) -> None:
    """Mean position error by step of every predictor (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for name in dict.fromkeys(r["predictor"] for r in records):
        mine = [r for r in records if r["predictor"] == name]
        ax.plot([r["step"] for r in mine], [r["error_mm"] for r in mine], marker="o", label=name)
    ax.set_xlabel("step ahead (40 ms each)")
    ax.set_ylabel("mean position error (mm)")
    ax.set_yscale("log")  # ACT on absolute poses is 100x the others at step 1
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def package_training_seconds(cv: CrossValidation, fold: int) -> float:
    """The fold's package fit, stage 1 to its calibrated ensemble, from the cv folder's file times."""
    folder = cv.out / f"fold-{fold}"
    start = min(p.stat().st_mtime for p in folder.glob("*/config.yaml"))
    end = max(p.stat().st_mtime for p in (folder / "model").rglob("*-calibrated.ckpt"))
    return end - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--cv", type=Path, default=Path("outputs/cv/best_history_ensemble-forward"),
        help="the package's `cv --scheme forward` folder; run into it first (--recipe) when it holds none",
    )  # fmt: skip
    parser.add_argument("--recipe", type=Path, default=Path("configs/dlfd/best_history_ensemble.yaml"))
    parser.add_argument("--root", type=Path, required=True, help="the d-lfd root the cv ran on")
    parser.add_argument("--folds", type=int, nargs="+", default=[2], help="forward folds (0-based; default: 41-50)")
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--budget", choices=list(BUDGETS), default="cpu")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--views", nargs="+", default=["p1_left"])
    parser.add_argument("--venv", type=Path, default=Path("outputs/peers/venv"))
    parser.add_argument("--out", type=Path, default=Path("outputs/peers/act"))
    args = parser.parse_args()
    python = ensure_venv(args.venv)
    ensure_cv(args.cv, args.recipe, args.root, args.folds)
    args.out.mkdir(parents=True, exist_ok=True)
    budget = BUDGETS[args.budget]
    for fold in args.folds:
        cv = read_cv(args.cv, fold)
        split = cv.split(fold)
        train_trials, test_trials = sorted(split["train_trials"] + split["val_trials"]), split["test_trials"]
        folder = args.out / f"fold-{fold}"
        folder.mkdir(exist_ok=True)
        pred = collect(cv).pred
        package = "shipped" if "shipped" in pred.poses else "adapted_offset_gated"
        poses = {"package": pred.poses[package]}
        costs: dict[str, dict[str, Any]] = {
            "package": {"train_s": package_training_seconds(cv, fold), "budget": f"the recipe ({package})"}
        }
        for variant in args.variants:
            print(f"fold {fold}: {variant} on trials {train_trials[0]}-{train_trials[-1]}", file=sys.stderr)
            data = export(args.root, train_trials, folder / f"{variant}-train", variant, args.views)
            test = export(args.root, test_trials, folder / f"{variant}-test", variant, args.views)
            run = folder / f"{variant}-run"
            timing = train(python, data, run, budget, args.device)
            chunks = predict(python, run, test, folder / f"{variant}-chunks.npz")
            poses[variant] = act_poses(chunks, pred, test_trials, VARIANTS[variant]["action"])
            latency = step_latency(python, run, test, folder / f"{variant}-latency.json")
            costs[variant] = {"train_s": timing["seconds"], "budget": f"{args.budget}: {budget['steps']} steps",
                              **latency}  # fmt: skip
        scored = Predictions(pred.trial, pred.t, pred.true, pred.mask, {**pred.poses, **poses})
        records = score(scored, list(poses))
        against = versus(scored, "package", [v for v in poses if v != "package"])
        title = f"trials {test_trials[0]}-{test_trials[-1]}, trained on {train_trials[0]}-{train_trials[-1]}"
        lines = [f"# ACT against the package: forward fold {fold}, {title}", "", *report_lines(records, costs, against)]
        (folder / "report.md").write_text("\n".join(lines) + "\n")
        (folder / "report.json").write_text(
            json.dumps({"records": records, "versus": against, "costs": costs}, indent=2) + "\n"
        )
        plot(records, folder / "act_error_by_step.png", title)
        print("\n".join(lines))
        print(f"wrote {folder}", file=sys.stderr)


if __name__ == "__main__":
    main()
