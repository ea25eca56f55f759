"""Predict the action chunk of every frame of a LeRobotDataset with trained LeRobot policies: run in LeRobot's venv.

Not part of the package (LeRobot pins another torch): :mod:`act` runs it with the venv's Python. Each frame's
chunk comes from that frame's observation alone (ACT's ``n_obs_steps`` is 1; a history travels in its
``observation.environment_state``), through the policy's own saved pre- and post-processors; temporal ensembling
over the chunks already seen is done afterwards, on the package's side. For each ``--policy`` (several
checkpoints of one run: the dataset is read once) writes its ``--out`` ``.npz`` (``episode``, ``frame``: (N,),
``chunk``: (N, chunk_size, action_dim) float64) atomically; ``--time_out`` instead times the policy step a
controller would run, one frame already decoded (pre-processor, ``predict_action_chunk``, post-processor), and
writes its p50 / p99 in ms::

    venv/bin/python benchmarks/peers/act_predict.py --policy RUN/checkpoints/last/pretrained_model \
        --dataset EXPORT --out chunks.npz
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors
from tqdm import tqdm


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", nargs="+", required=True, help="pretrained_model folders that lerobot-train wrote")
    parser.add_argument("--dataset", required=True, help="the LeRobotDataset folder to predict every frame of")
    parser.add_argument("--out", nargs="+", help="the .npz to write, one per --policy")
    parser.add_argument("--time_out", help="time the one-frame policy step instead, into this .json")
    parser.add_argument("--time_steps", type=int, default=300)
    parser.add_argument("--batch_size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    dataset = LeRobotDataset(f"local/{Path(args.dataset).name}", root=args.dataset, video_backend="pyav")
    if args.time_out:
        policy, preprocess, postprocess = load(args.policy[0])
        time_steps(policy, preprocess, postprocess, dataset, args.time_steps, Path(args.time_out))
        return
    if args.out is None or len(args.out) != len(args.policy):
        parser.error("--out needs one .npz per --policy")
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=False, num_workers=0)
    batches = [{k: v for k, v in batch.items() if k != "action"} for batch in loader]  # read once, kept
    for folder, out in zip(args.policy, args.out, strict=True):
        predict(folder, batches, Path(out), Path(args.dataset).name)


def load(folder: str):  # type: ignore[no-untyped-def]
    """The policy saved in ``folder`` on the CPU in eval mode, with its own pre- and post-processors."""
    policy = ACTPolicy.from_pretrained(folder).to("cpu").eval()
    preprocess, postprocess = make_pre_post_processors(policy.config, pretrained_path=folder)
    return policy, preprocess, postprocess


def predict(folder: str, batches: list[dict[str, torch.Tensor]], out: Path, name: str) -> None:
    """Every frame's chunk from the policy in ``folder``, written to ``out`` atomically."""
    policy, preprocess, postprocess = load(folder)
    episodes, frames, chunks = [], [], []
    with torch.inference_mode():
        for batch in tqdm(batches, desc=f"ACT chunks {name} ({Path(folder).parent.name})", unit="batch"):
            episodes.append(batch["episode_index"].numpy())
            frames.append(batch["frame_index"].numpy())
            chunk = postprocess(policy.predict_action_chunk(preprocess(dict(batch))))  # (B, chunk, action_dim)
            chunks.append(chunk.double().cpu().numpy())
    part = out.with_name(out.name + ".part")
    with part.open("wb") as file:
        np.savez_compressed(
            file, episode=np.concatenate(episodes), frame=np.concatenate(frames), chunk=np.concatenate(chunks)
        )
    part.replace(out)
    print(f"wrote {out}")


def time_steps(policy: ACTPolicy, preprocess, postprocess, dataset: LeRobotDataset, steps: int, out: Path) -> None:  # type: ignore[no-untyped-def]
    """Time ``steps`` one-frame policy steps on frames decoded beforehand; write p50 / p99 (ms) to ``out``."""
    items = [dataset[i] for i in range(min(steps, len(dataset)))]
    seconds = []
    with torch.inference_mode():
        for k in range(steps):
            item = {key: value for key, value in items[k % len(items)].items() if key != "action"}
            start = time.perf_counter()
            postprocess(policy.predict_action_chunk(preprocess(item)))
            seconds.append(time.perf_counter() - start)
    p50, p99 = np.percentile(np.array(seconds[10:]) * 1e3, [50, 99])
    out.write_text(json.dumps({"p50_ms": float(p50), "p99_ms": float(p99), "threads": torch.get_num_threads()}) + "\n")
    print(f"ACT step p50 {p50:.2f} ms, p99 {p99:.2f} ms on {torch.get_num_threads()} threads")


if __name__ == "__main__":
    main()
