"""Predict the action chunk of every frame of a LeRobotDataset with a trained LeRobot policy: run in LeRobot's venv.

Not part of the package (LeRobot pins another torch): :mod:`act` runs it with the venv's Python. Each frame's
chunk comes from that frame's observation alone (ACT's ``n_obs_steps`` is 1), through the policy's own saved
pre- and post-processors, with no temporal ensembling across later frames: what the package's windows get.
Writes an ``.npz`` (``episode``, ``frame``: (N,), ``chunk``: (N, chunk_size, action_dim) float64) atomically;
``--time_out`` instead times the policy step a controller would run, one frame already decoded (pre-processor,
``predict_action_chunk``, post-processor), and writes its p50 / p99 in ms::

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
    parser.add_argument("--policy", required=True, help="a pretrained_model folder that lerobot-train wrote")
    parser.add_argument("--dataset", required=True, help="the LeRobotDataset folder to predict every frame of")
    parser.add_argument("--out", help="the .npz to write")
    parser.add_argument("--time_out", help="time the one-frame policy step instead, into this .json")
    parser.add_argument("--time_steps", type=int, default=300)
    parser.add_argument("--batch_size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    policy = ACTPolicy.from_pretrained(args.policy).to("cpu").eval()
    preprocess, postprocess = make_pre_post_processors(policy.config, pretrained_path=args.policy)
    dataset = LeRobotDataset(f"local/{Path(args.dataset).name}", root=args.dataset, video_backend="pyav")
    if args.time_out:
        time_steps(policy, preprocess, postprocess, dataset, args.time_steps, Path(args.time_out))
        return
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, shuffle=False, num_workers=1)
    episodes, frames, chunks = [], [], []
    with torch.inference_mode():
        for batch in tqdm(loader, desc=f"ACT chunks {Path(args.dataset).name}", unit="batch"):
            episodes.append(batch["episode_index"].numpy())
            frames.append(batch["frame_index"].numpy())
            observed = preprocess({k: v for k, v in batch.items() if k != "action"})
            chunk = postprocess(policy.predict_action_chunk(observed))  # (B, chunk, action_dim)
            chunks.append(chunk.double().cpu().numpy())
    out = Path(args.out)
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
