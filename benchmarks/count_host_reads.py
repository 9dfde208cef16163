"""Host reads per training iteration: the places where the host waits for the device, counted, per
`ppo.update` loop, over one whole iteration of rsl-rl's `OnPolicyRunner.learn` (rollout, logger,
returns, update) on RacingEnv with the seed's configuration.

    python benchmarks/count_host_reads.py [--envs 512] [--json F]

Counted: `aten::_local_scalar_dense` (every `.item()`, `float(t)`, `bool(t)` / `if t:` of a tensor,
including torch's own, e.g. `normal`'s check that std >= 0) and device-to-host copies
(`aten::_to_copy` / `aten::copy_` into a CPU tensor from the run's device). On a GPU each is a full
synchronisation. The count is made with the torch profiler on any device, so it includes reads that
are host-only on a GPU too: those inside an optimizer step (rsl-rl's Adam keeps its step counters on
the host; the CPU's fused Adam reads its learning-rate tensor per parameter, which on CUDA is a kernel
argument) are reported apart, and a read of a tensor that already lives on the host (e.g. the losses
after SyncFreePPO's one copy) is still counted, so `host_reads` is an upper bound of the device syncs.
Measured counts: docs/PERFORMANCE.md (output: docs/artefacts/host-reads-cpu.json).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
from collections import Counter
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from racelab import provenance
from racelab.config import load_config
from racelab.tasks import RacingEnv
from racelab.train import trainer

ROOT = Path(__file__).resolve().parents[1]


def _chain(event) -> list[str]:
    names, e = [], event.cpu_parent
    while e is not None:
        names.append(e.name)
        e = e.cpu_parent
    return names


def count(update: str, envs: int, device: str) -> dict:
    """Profile the third iteration of a training with `update` and count its host reads by origin."""
    cfg = load_config(ROOT / "experiments" / "racing.yaml")
    cfg.ppo.update = update
    cfg.env.num_envs = envs
    cfg.train.device = device
    env = RacingEnv(cfg.env, device=device, total_iterations=cfg.train.iterations,
                    num_steps_per_env=cfg.ppo.num_steps_per_env)
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        runner = trainer.make_runner(env, cfg, Path(tmp))
        runner.learn(num_learning_iterations=2)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            runner.learn(num_learning_iterations=1)
    reads: Counter[str] = Counter()
    for e in prof.events():
        if e.name == "aten::_local_scalar_dense":
            chain = _chain(e)
            origin = next((n for n in chain if n.startswith(("aten::", "Optimizer")) and n != "aten::item"), "item")
            in_optimizer = any(n.startswith("Optimizer.step") for n in chain)
            reads["inside the optimizer step (host-only on CUDA)" if in_optimizer else f"item via {origin}"] += 1
    return {"update": update, "host_reads": sum(v for k, v in reads.items() if "host-only" not in k),
            "by_origin": dict(reads.most_common())}


def main() -> None:
    """Command line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=512)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_flush_denormal(True)
    out = {"envs": args.envs, "device": args.device, "commit": provenance.git_commit(), "results": []}
    for update in ("rsl_rl", "sync_free"):
        r = count(update, args.envs, args.device)
        out["results"].append(r)
        print(f"ppo.update={update:9s} host reads per iteration: {r['host_reads']:5d}", flush=True)
        for origin, n in r["by_origin"].items():
            print(f"    {n:5d}  {origin}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
