"""LeRobot's side of the ACT comparison: its venv, ``lerobot-train`` runs that resume, their checkpoints and curves.

Everything here drives LeRobot through its own entry points (``lerobot-train``, and :mod:`act_predict` run with the
venv's Python), since LeRobot pins another torch than the package's. Every output is written atomically or kept
only when complete, so a killed run is resumed by running the same command again.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
LEROBOT = "lerobot==0.4.4"
OFFLINE = {"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled"}
# one thread per run: on 2 shared cores, torch's two threads spin against other work and a step costs 2-10 times
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
_LOG_TIME = re.compile(r"^INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) ")
_LOG_LOSS = re.compile(r"epch:([\d.]+) loss:([\d.eE+-]+)")


def ensure_venv(venv: Path) -> Path:
    """The Python of LeRobot's venv at ``venv``, made with ``pip install lerobot==0.4.4`` unless it is there.

    Raises:
        SystemExit: In one line, when ``venv`` holds another LeRobot than this benchmark measures.
    """
    python = venv / "bin" / "python"
    done = venv / "lerobot-installed"
    if done.is_file():
        found = done.read_text().strip()
        if found != LEROBOT:
            raise SystemExit(f"--venv {venv} holds {found}; this benchmark measures {LEROBOT}: pass a new --venv")
        return python
    # made in place (a venv's scripts name its path); the marker, written last, says the install finished, and an
    # interrupted one is completed by pip on the next run
    print(f"making LeRobot's venv at {venv} ({LEROBOT}: several GB, minutes)", file=sys.stderr)
    if not python.is_file():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(python), "-m", "pip", "install", "-q", LEROBOT], check=True)
    done.write_text(LEROBOT + "\n")
    return python


def steps_for(frames: int, epochs: int, batch_size: int) -> int:
    """Optimiser steps that show every training frame ``epochs`` times at ``batch_size``."""
    return math.ceil(epochs * frames / batch_size)


def checkpoints(run: Path) -> dict[int, Path]:
    """Step -> ``pretrained_model`` folder of every finished checkpoint of ``run``."""
    found = {}
    for folder in (run / "checkpoints").glob("[0-9]*"):
        model = folder / "pretrained_model"
        if (model / "model.safetensors").is_file() and (folder / "training_state" / "training_step.json").is_file():
            found[int(folder.name)] = model
    return dict(sorted(found.items()))


def train(python: Path, dataset: Path, run: Path, settings: Mapping[str, Any], steps: int, save_every: int) -> None:
    """Train ACT on ``dataset`` into ``run`` with ``lerobot-train`` to ``steps``, resuming a killed run.

    Its output is appended to ``run``'s ``.log`` (the training curve and wall time are read from it).
    """
    done = max(checkpoints(run), default=0)
    if done >= steps:
        return
    last = run / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if done and last.is_file():
        args = ["--resume=true", f"--config_path={last}"]
        print(f"resuming {run} from step {done}", file=sys.stderr)
    else:
        if run.exists():  # started but killed before its first checkpoint: lerobot-train wants a new folder
            shutil.rmtree(run)
        args = [
            f"--dataset.repo_id=local/{dataset.name}", f"--dataset.root={dataset}", "--dataset.video_backend=pyav",
            "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null", *(f"--{key}={value}" for key, value in settings.items()),
            f"--steps={steps}", f"--save_freq={save_every}", f"--log_freq={max(save_every // 10, 1)}", "--eval_freq=0",
            "--num_workers=1", "--wandb.enable=false", f"--output_dir={run}",
        ]  # fmt: skip
    with run.with_suffix(".log").open("a") as log:
        subprocess.run(
            [str(python.parent / "lerobot-train"), *args], check=True, stdout=log, stderr=subprocess.STDOUT,
            env={**os.environ, **OFFLINE, **ONE_THREAD}, cwd=run.parent,
        )  # fmt: skip


def training_curve(run: Path) -> list[tuple[float, float]]:
    """``(epoch, loss)`` of every line ``lerobot-train`` logged (its L1 + KL loss, averaged since the last line)."""
    text = run.with_suffix(".log").read_text(errors="replace")
    return [(float(e), float(v)) for e, v in _LOG_LOSS.findall(text)]


def wall_seconds(run: Path) -> float:
    """The training's wall time: each ``lerobot-train`` invocation's first to last logged time, summed."""
    spans: list[list[datetime]] = []
    for line in run.with_suffix(".log").read_text(errors="replace").splitlines():
        if "Logs will be saved locally" in line or not spans:
            spans.append([])
        found = _LOG_TIME.match(line)
        if found:
            spans[-1].append(datetime.strptime(found.group(1), "%Y-%m-%d %H:%M:%S"))
    return sum(((s[-1] - s[0]).total_seconds() for s in spans if s), 0.0)


def predict(python: Path, policies: Sequence[Path], dataset: Path, outs: Sequence[Path]) -> None:
    """Every frame's chunk of ``dataset`` from each policy into its ``.npz`` (those already written are kept)."""
    todo = [(p, o) for p, o in zip(policies, outs, strict=True) if not o.is_file()]
    if not todo:
        return
    for out in outs:
        out.parent.mkdir(parents=True, exist_ok=True)
    command = [str(python), str(HERE / "act_predict.py"), f"--dataset={dataset}", "--threads=1",
               "--policy", *(str(p) for p, _ in todo), "--out", *(str(o) for _, o in todo)]  # fmt: skip
    subprocess.run(command, check=True, env={**os.environ, **OFFLINE, **ONE_THREAD})


def step_latency(python: Path, policy: Path, dataset: Path, out: Path) -> dict[str, float]:
    """ACT's policy step on one frame, p50 / p99 ms on 2 threads (kept when already measured)."""
    if not out.is_file():
        command = [str(python), str(HERE / "act_predict.py"), f"--policy={policy}", f"--dataset={dataset}",
                   f"--time_out={out}", "--threads=2"]  # fmt: skip
        subprocess.run(command, check=True, env={**os.environ, **OFFLINE})
    return dict(json.loads(out.read_text()))
