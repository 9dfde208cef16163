"""End-to-end training throughput: rsl-rl's PPO on RacingEnv (collect + update), Warp task kernels vs the
torch task layer of commit b4040c5, in one process on one device.

    python benchmarks/train_throughput.py --device cuda --envs 4096 --iterations 30 [--baseline] [--json F]

Each variant trains the seed's configuration (experiments/racing.yaml) for `--iterations` iterations with
the real trainer (racelab.train.trainer.train) and reads its metrics.csv; the first 3 iterations (warm-up,
kernel compilation, CUDA graph capture) are left out of the medians.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from racelab import provenance  # noqa: E402
from racelab.config import load_config  # noqa: E402
from racelab.train import trainer  # noqa: E402


def measure(env_class, device: str, envs: int, iterations: int) -> dict:
    """Train with `env_class` in place of RacingEnv; median seconds per iteration of collection and update."""
    cfg = load_config(ROOT / "experiments" / "racing.yaml")
    cfg.env.num_envs = envs
    cfg.train.iterations = iterations
    cfg.train.device = device
    original = trainer.RacingEnv
    trainer.RacingEnv = env_class
    try:
        with tempfile.TemporaryDirectory() as tmp:
            trainer.train(cfg, tmp)
            rows = list(csv.DictReader((Path(tmp) / "metrics.csv").open()))
    finally:
        trainer.RacingEnv = original
    rows = rows[3:]
    collect = statistics.median(float(r["collect_s"]) for r in rows)
    learn = statistics.median(float(r["learn_s"]) for r in rows)
    steps = envs * cfg.ppo.num_steps_per_env
    return {"collect_s": collect, "learn_s": learn, "steps_per_s": steps / (collect + learn),
            "projected_1500_it_s": 1500 * (collect + learn), "iterations_timed": len(rows)}


def main() -> None:
    """Command line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--envs", type=int, default=4096)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--baseline", action="store_true", help="also time the torch task layer (b4040c5)")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    from racelab.tasks import RacingEnv
    variants = {"warp_task_kernels": RacingEnv}
    if args.baseline:
        from torch_task_baseline import RacingEnv as TorchTaskEnv
        variants["torch_task_layer_b4040c5"] = TorchTaskEnv
    out = {"device": args.device, "device_name": torch.cuda.get_device_name(args.device)
           if args.device.startswith("cuda") else "cpu", "envs": args.envs, "commit": provenance.git_commit(),
           "results": {}}
    for name, cls in variants.items():
        r = measure(cls, args.device, args.envs, args.iterations)
        out["results"][name] = r
        print(f"{name:28s} collect {r['collect_s'] * 1e3:7.1f} ms  learn {r['learn_s'] * 1e3:7.1f} ms  "
              f"{r['steps_per_s']:10,.0f} steps/s  1500 it ≈ {r['projected_1500_it_s'] / 60:5.1f} min", flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
