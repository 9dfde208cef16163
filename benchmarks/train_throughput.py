"""End-to-end training throughput: PPO on RacingEnv (collect + update), in one process on one device.

    python benchmarks/train_throughput.py --device cuda --envs 4096 --iterations 30 [--baseline] [--json F]
    python benchmarks/train_throughput.py --device cpu --envs 4096 --iterations 8 --bf16-critic --only sync_free

Variants: the Warp task kernels with the mini-batch step replayed from a CUDA graph (`ppo.update:
cuda_graph`), with the sync-free PPO update (`ppo.update: sync_free`) and with rsl-rl's own update loop
(`ppo.update: rsl_rl`, the baseline); `--baseline` adds the torch task layer
of commit b4040c5 (`benchmarks/torch_task_baseline.py`) with rsl-rl's update (neither the task kernels nor
racelab's update loops); `--bf16-critic` adds the
sync-free update with `ppo.critic_precision: bfloat16` (the CPU's case: the critic's products are most of
its iteration); `--only NAME` keeps the variants whose name contains NAME. Measured numbers, with card and
commit: docs/PERFORMANCE.md.

Each variant trains the seed's configuration (experiments/racing.yaml) for `--iterations` iterations with
the real trainer (racelab.train.trainer.train) and reads its metrics.csv; the first 3 iterations (warm-up,
kernel compilation, CUDA graph capture) are left out of the medians. `iteration_s` is the median wall time
between consecutive iterations (everything included); `collect_s` and `learn_s` are rsl-rl's own split,
which without host syncs in the rollout moves GPU work still queued at the end of collection into
`learn_s`, so only their sum and `iteration_s` compare across update loops.
"""

from __future__ import annotations

import argparse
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
from racelab.run_layout import read_metrics  # noqa: E402
from racelab.train import trainer  # noqa: E402


def measure(env_class, update: str, device: str, envs: int, iterations: int,
            critic_precision: str = "float32") -> dict:
    """Train with `env_class` in place of RacingEnv and `update` as ppo.update; median seconds per iteration."""
    cfg = load_config(ROOT / "experiments" / "racing.yaml")
    cfg.ppo.update = update
    cfg.ppo.critic_precision = critic_precision
    cfg.env.num_envs = envs
    cfg.train.iterations = iterations
    cfg.train.device = device
    original = trainer.RacingEnv
    trainer.RacingEnv = env_class
    try:
        with tempfile.TemporaryDirectory() as tmp:
            trainer.train(cfg, tmp)
            metrics = read_metrics(tmp)
    finally:
        trainer.RacingEnv = original
    walls = metrics["wall_s"].tolist()
    iteration = statistics.median(b - a for a, b in zip(walls[3:], walls[4:], strict=False))
    rows = metrics.iloc[3:]
    collect = float(rows["collect_s"].median())
    learn = float(rows["learn_s"].median())
    steps = envs * cfg.ppo.num_steps_per_env
    return {"update": update, "critic_precision": critic_precision, "collect_s": collect, "learn_s": learn,
            "iteration_s": iteration,
            "steps_per_s": steps / iteration, "projected_1500_it_s": 1500 * iteration,
            "iterations_timed": len(rows)}


def main() -> None:
    """Command line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--envs", type=int, default=4096)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--baseline", action="store_true", help="also time the torch task layer (b4040c5)")
    ap.add_argument("--bf16-critic", action="store_true", help="also time the sync-free update with a bfloat16 critic")
    ap.add_argument("--only", help="time only the variants whose name contains this")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args()
    from racelab.tasks import RacingEnv
    variants = {"warp_task_kernels+cuda_graph_update": (RacingEnv, "cuda_graph", "float32"),
                "warp_task_kernels+sync_free_update": (RacingEnv, "sync_free", "float32"),
                "warp_task_kernels+rsl_rl_update": (RacingEnv, "rsl_rl", "float32")}
    if args.bf16_critic:
        variants["warp_task_kernels+sync_free_update+bf16_critic"] = (RacingEnv, "sync_free", "bfloat16")
    if args.baseline:
        from torch_task_baseline import RacingEnv as TorchTaskEnv
        variants["torch_task_layer_b4040c5+rsl_rl_update"] = (TorchTaskEnv, "rsl_rl", "float32")
    if args.only:
        variants = {k: v for k, v in variants.items() if args.only in k}
        if not variants:
            ap.error(f"--only {args.only!r} matches no variant")
    out = {"device": args.device, "device_name": torch.cuda.get_device_name(args.device)
           if args.device.startswith("cuda") else "cpu", "envs": args.envs, "commit": provenance.git_commit(),
           "cpu_threads": torch.get_num_threads(),
           "results": {}}
    for name, (cls, update, precision) in variants.items():
        r = measure(cls, update, args.device, args.envs, args.iterations, precision)
        out["results"][name] = r
        print(f"{name:40s} iteration {r['iteration_s'] * 1e3:7.1f} ms (collect {r['collect_s'] * 1e3:6.1f} + "
              f"learn {r['learn_s'] * 1e3:6.1f})  {r['steps_per_s']:10,.0f} steps/s  "
              f"1500 it ≈ {r['projected_1500_it_s'] / 60:5.1f} min", flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
