"""LeRobot's ACT against the package, on every forward fold's held-out trials, each side with what it can use.

What a robot-learning researcher would train instead: ``lerobot-train --policy.type=act`` on the trials exported
as a LeRobotDataset. For each forward fold of a finished ``cv --scheme forward`` folder, this script

1. makes LeRobot's own venv (``--venv``; lerobot 0.4.4 pins torch 2.10, so it stays out of the package's
   environment) unless it is there;
2. exports the fold's training, validation and test trials (the package's own split: the latest training trials
   validate) with ``export lerobot``, in each variant's input and action form (:data:`VARIANTS`); every variant
   sees the package's state over the last 25 samples (1 s) in ``observation.environment_state``, since ACT's
   ``n_obs_steps`` is 1 and the package's windows are that second;
3. trains ACT with LeRobot's own entry point for ``--epochs`` epochs (50), a checkpoint every ``--save_every``
   epochs (5); a killed run resumes from its last checkpoint when the command is run again;
4. predicts every validation frame's chunk with every checkpoint, and keeps the checkpoint of the lowest mean
   position error on the validation windows (the package early-stops on the same trials); writes the training
   loss and the validation error by epoch (``fold-K/VARIANT-curve.csv`` and ``.png``);
5. scores, on the package's own test windows and labels: ACT's chunks (a chunk of changes summed onto the last
   command sent ``f[t-1]``: :mod:`dlfd_lightning.apps.lerobot.actions`), LeRobot's temporal ensembling over the
   chunks of the frames already seen (``+ensemble``), and ACT with the package's shipped online rule chosen on
   ACT's own validation windows (``+rule``), beside the raw package model (``package_raw``), the shipped
   predictor (``package``) and the trivial baselines: per step, the change against ``last_command`` with its
   paired bootstrap interval over trials, the worst trial, the trials won; like against like (raw against raw,
   ruled against ruled); training wall time and the policy step's p50 / p99 on 2 threads.

The budget (2 CPU cores, no GPU): batch 64, ``dim_model`` 128, ``dim_feedforward`` 512 (LeRobot's layers and
VAE otherwise: 2.0 M parameters, about the package's five dense members together), learning rate 1e-4,
``chunk_size`` = ``n_action_steps`` = 25 (the package's horizon), one thread a run (torch's two threads spin
against a concurrent run on 2 cores). Every stage's output is written atomically and skipped when present::

    python benchmarks/peers/act.py --root ../shared/d-lfd

``--cv`` (default ``outputs/cv/best_history_ensemble-forward``) is the package's forward cv of ``--recipe``; when it
holds none, the script runs it first (its folds alone). Writes ``OUT/report.md``, ``OUT/report.json``,
``OUT/act_error_by_step.png`` (the folds pooled) and the same per fold under ``OUT/fold-K/``.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from act_report import plot_curve, plot_steps, report_lines
from act_runs import checkpoints, ensure_venv, predict, step_latency, steps_for, train, training_curve, wall_seconds
from act_score import act_poses, kinematics, mean_error, score, versus

from dlfd_lightning.apps.cv.collect import collect, shipped_rule
from dlfd_lightning.apps.cv.config import CrossValidation, predictions_path
from dlfd_lightning.apps.lerobot.export import export_dlfd
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.evaluation.online import choose_online_rule
from dlfd_lightning.evaluation.out_of_fold import Predictions, concatenate

VARIANTS: Mapping[str, Mapping[str, Any]] = {
    # the package's recipe state, the command's change since the last one: the package's own residual form
    "act_history": {"state": "commands", "action": "command_change", "history": 25, "views": ()},
    # the same state with Arm 2's displacement since the trial's start, the command relative to the start pose
    "act_history_start": {"state": "commands_start", "action": "command_from_start", "history": 25, "views": ()},
    # act_history with the recipe's camera, the frames at the package's size (62 x 78: 61 rounded up for h264)
    "act_history_images": {"state": "commands", "action": "command_change", "history": 25, "views": ("p1_left",)},
}  # fmt: skip
SETTINGS: Mapping[str, Any] = {
    "batch_size": 64, "policy.dim_model": 128, "policy.dim_feedforward": 512, "policy.optimizer_lr": 1e-4,
    "policy.optimizer_lr_backbone": 1e-4, "policy.chunk_size": 25, "policy.n_action_steps": 25,
}  # fmt: skip
IMAGE_SIZE = (62, 78)
PACKAGE_RAW, PACKAGE = "package_raw", "package"
CV_COMMAND = "python -m dlfd_lightning cv --config {recipe} --data.source.root {root} --scheme forward --out {cv}"


def ensure_cv(folder: Path, recipe: Path, root: Path, folds: Sequence[int]) -> None:
    """Run the package's forward cv of ``recipe`` into ``folder`` for ``folds`` unless it holds one (it resumes)."""
    if (folder / "cv.json").is_file():
        return
    print(f"no forward cv at {folder}: running the package's, folds {list(folds)} (about 15 min a fold on 2 cores)",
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


def package_predictions(cv: CrossValidation, fold: int, command: str) -> tuple[Predictions, Predictions, str]:
    """The fold's test windows with ``package_raw`` and ``package`` (shipped), its validation windows, the rule.

    Raises:
        SystemExit: In one line naming the missing file and the command that makes it.
    """
    val_path = predictions_path(cv.out, fold, "model", "val")
    try:
        test = collect(cv).pred
        val = Predictions.load(val_path)
    except (DatasetError, FileNotFoundError) as err:
        raise SystemExit(f"fold {fold}: the package's cv is not finished ({err}): {command}") from None
    rule = shipped_rule(cv, fold)
    shipped = test.poses["shipped"] if "shipped" in test.poses else test.poses["model"]
    test = test.with_pose(PACKAGE_RAW, test.poses["model"]).with_pose(PACKAGE, shipped)
    return test, val, rule.kind if rule is not None else "none"


def export(root: Path, trials: Sequence[int], out: Path, variant: str) -> Path:
    """The trials as a LeRobotDataset of ``variant``'s inputs and action (kept when already written)."""
    if not (out / "meta" / "info.json").is_file():
        v = VARIANTS[variant]
        size = IMAGE_SIZE if v["views"] else None
        export_dlfd(root, out, views=list(v["views"]), trials=trials, image_size=size, state=v["state"],
                    action=v["action"], history=v["history"], progress=False)  # fmt: skip
    return out


def frames_of(dataset: Path) -> int:
    """The number of frames of an exported LeRobotDataset."""
    return int(json.loads((dataset / "meta" / "info.json").read_text())["total_frames"])


def choose_checkpoint(
    python: Path, run: Path, val_data: Path, val: Predictions, variant: str, kin: Any, val_trials: Sequence[int]
) -> tuple[int, list[dict[str, float]], np.ndarray]:
    """The step of the checkpoint with the lowest validation error, every checkpoint's (its curve), its poses."""
    found = checkpoints(run)
    if not found:
        raise SystemExit(f"{run}: no checkpoint: rerun this command to train it")
    outs = [run.parent / f"{variant}-val" / f"{step}.npz" for step in found]
    predict(python, list(found.values()), val_data, outs)
    curve, poses = [], {}
    for step, out in zip(found, outs, strict=True):
        poses[step] = act_poses(out, val, val_trials, VARIANTS[variant]["action"], kin)  # (N, H, 7)
        curve.append({"step": step, "val_error_mm": mean_error(val.with_pose(variant, poses[step]), variant)})
    best = int(min(curve, key=lambda r: r["val_error_mm"])["step"])
    return best, curve, poses[best]


def write_curve(folder: Path, variant: str, curve: list[dict[str, float]], per_epoch: float, best: int) -> None:
    """``VARIANT-curve.csv`` (training loss and validation error by epoch) and its PNG."""
    train_curve = training_curve(folder / f"{variant}-run")
    rows = [("train_loss", epoch, loss) for epoch, loss in train_curve]
    rows += [("val_error_mm", r["step"] / per_epoch, r["val_error_mm"]) for r in curve]
    part = folder / f"{variant}-curve.csv.part"
    with part.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["series", "epoch", "value"])
        writer.writerows((name, f"{epoch:.3f}", f"{value:.6g}") for name, epoch, value in rows)
    part.replace(folder / f"{variant}-curve.csv")
    val_points = [(r["step"] / per_epoch, r["val_error_mm"]) for r in curve]
    plot_curve(train_curve, val_points, best / per_epoch, folder / f"{variant}-curve.png", f"{folder.name}: {variant}")


def run_variant(
    args: argparse.Namespace, python: Path, fold: int, split: Mapping[str, list[int]], pred: Predictions,
    val: Predictions, rule_kind: str, variant: str, kin: Any,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:  # fmt: skip
    """One ACT variant on one fold: trained, its checkpoint chosen, its test poses (raw, +ensemble, +rule)."""
    folder = args.out / f"fold-{fold}"
    data = {stage: export(args.root, split[f"{stage}_trials"], folder / f"{variant}-{stage}", variant)
            for stage in ("train", "val", "test")}  # fmt: skip
    per_epoch = frames_of(data["train"]) / SETTINGS["batch_size"]
    steps = steps_for(frames_of(data["train"]), args.epochs, SETTINGS["batch_size"])
    save_every = steps_for(frames_of(data["train"]), args.save_every, SETTINGS["batch_size"])
    run = folder / f"{variant}-run"
    if not args.score_only:
        train(python, data["train"], run, SETTINGS, steps, save_every)
    best, curve, on_val = choose_checkpoint(python, run, data["val"], val, variant, kin, split["val_trials"])
    write_curve(folder, variant, curve, per_epoch, best)
    found = checkpoints(run)
    test_chunks = folder / f"{variant}-test" / f"chunks-{best}.npz"
    predict(python, [found[best]], data["test"], [test_chunks])
    action = VARIANTS[variant]["action"]
    raw = act_poses(test_chunks, pred, split["test_trials"], action, kin)
    poses = {variant: raw, f"{variant}+ensemble": act_poses(test_chunks, pred, split["test_trials"], action, kin, True)}
    if rule_kind != "none":  # the package's rule, chosen on ACT's own validation windows (no band: ACT has none)
        ruled = Predictions(val.trial, val.t, val.true, val.mask, {**val.poses, variant: on_val})
        rule = choose_online_rule(ruled, rule_kind, model=variant)
        poses[f"{variant}+rule"] = rule.apply(pred.with_pose(variant, raw), variant)
    latency = step_latency(python, found[best], data["test"], folder / f"{variant}-latency.json")
    last = curve[-1]["val_error_mm"]
    back = curve[max(len(curve) - 3, 0)]["val_error_mm"]  # two checkpoints (10 epochs) before the last
    cost = {"train_s": wall_seconds(run), "epochs": max(found) / per_epoch,
            "best_epoch": best / per_epoch, "val_error_mm": min(r["val_error_mm"] for r in curve),
            "last_change": last / back - 1.0, **latency}  # fmt: skip
    return poses, cost


def package_training_seconds(cv: CrossValidation, fold: int) -> float:
    """The fold's package fit, stage 1 to its calibrated ensemble, from the cv folder's file times."""
    folder = cv.out / f"fold-{fold}"
    start = min(p.stat().st_mtime for p in folder.glob("*/config.yaml"))
    end = max(p.stat().st_mtime for p in (folder / "model").rglob("*-calibrated.ckpt"))
    return end - start


def write_report(folder: Path, title: str, pred: Predictions, names: Sequence[str], costs: Mapping[str, Any]) -> None:
    """``report.md``, ``report.json`` and ``act_error_by_step.png`` of some windows into ``folder``."""
    records = score(pred, names)
    raw_peers = [n for n in names if n.startswith("act") and "+" not in n]
    ruled_peers = [n for n in names if n.endswith("+rule")] or raw_peers
    against = [*versus(pred, PACKAGE_RAW, raw_peers), *versus(pred, PACKAGE, ruled_peers)]
    lines = [f"# {title}", "", *report_lines(records, against, costs)]
    (folder / "report.md").write_text("\n".join(lines) + "\n")
    (folder / "report.json").write_text(json.dumps({"records": records, "versus": against, "costs": costs}, indent=2))
    plot_steps(records, folder / "act_error_by_step.png", title)
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cv", type=Path, default=Path("outputs/cv/best_history_ensemble-forward"),
                        help="the package's `cv --scheme forward` folder (run into it first when absent)")  # fmt: skip
    parser.add_argument("--recipe", type=Path, default=Path("configs/dlfd/best_history_ensemble.yaml"))
    parser.add_argument("--root", type=Path, required=True, help="the d-lfd root the cv ran on")
    parser.add_argument("--folds", type=int, nargs="+", default=[0, 1, 2], help="forward folds (0-based)")
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=["act_history"])
    parser.add_argument("--epochs", type=int, default=50, help="epochs of ACT's training (default 50)")
    parser.add_argument("--save_every", type=int, default=5, help="epochs between checkpoints (default 5)")
    parser.add_argument("--score_only", action="store_true", help="score the checkpoints there, train no further")
    parser.add_argument("--venv", type=Path, default=Path("outputs/peers/venv"))
    parser.add_argument("--out", type=Path, default=Path("outputs/peers/act"))
    args = parser.parse_args()
    python = ensure_venv(args.venv)
    ensure_cv(args.cv, args.recipe, args.root, args.folds)
    command = CV_COMMAND.format(recipe=args.recipe, root=args.root, cv=args.cv)
    parts, all_costs = [], {}
    for fold in args.folds:
        cv = read_cv(args.cv, fold)
        split = cv.split(fold)
        pred, val, rule_kind = package_predictions(cv, fold, command)
        kin = kinematics(args.root, sorted({*split["train_trials"], *split["val_trials"], *split["test_trials"]}))
        costs: dict[str, Any] = {PACKAGE: {"train_s": package_training_seconds(cv, fold)}}
        poses: dict[str, np.ndarray] = {}
        for variant in args.variants:
            print(f"fold {fold}: {variant}, trained on {split['train_trials'][0]}-{split['train_trials'][-1]}",
                  file=sys.stderr)  # fmt: skip
            found, costs[variant] = run_variant(args, python, fold, split, pred, val, rule_kind, variant, kin)
            poses.update(found)
        scored = Predictions(pred.trial, pred.t, pred.true, pred.mask, {**pred.poses, **poses})
        names = [PACKAGE_RAW, PACKAGE, *poses]
        test = split["test_trials"]
        title = f"ACT against the package: forward fold {fold}, trials {test[0]}-{test[-1]}"
        write_report(args.out / f"fold-{fold}", title, scored, names, costs)
        keep = {n: scored.poses[n] for n in [*names, "last_command", "constant_velocity", "persistence"]}
        parts.append(Predictions(pred.trial, pred.t, pred.true, pred.mask, keep))
        all_costs[f"fold {fold}"] = costs
    pooled = concatenate(parts)
    held = sorted(int(t) for t in np.unique(pooled.trial))
    title = f"ACT against the package: forward folds {args.folds} pooled, trials {held[0]}-{held[-1]}"
    write_report(args.out, title, pooled, [n for n in parts[0].poses if n not in ("last_command", "constant_velocity",
                 "persistence")], all_costs)  # fmt: skip
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
