"""Where a training iteration's time goes: torch profiler over one rollout and one PPO update of rsl-rl's
OnPolicyRunner on RacingEnv (the seed's configuration), after a few warm-up iterations.

    python benchmarks/profile_iteration.py --device cuda --envs 4096 [--update cuda_graph,sync_free,rsl_rl] [--json F]

The rollout here is the environment and the algorithm's own per-step work (`act`, `step`,
`process_env_step`); the runner's logger and NaN check are left out. One profile per `--update` loop.

Prints, per phase: wall time, GPU kernel time, number of CUDA kernel launches and of host syncs
(device-to-host copies and stream/device synchronisations), and the top operators by host time.
Measured counts: docs/PERFORMANCE.md (output on a CPU: docs/artefacts/profile-iteration-cpu.json).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from racelab.config import load_config
from racelab.tasks import RacingEnv
from racelab.train.trainer import runner_config

ROOT = Path(__file__).resolve().parents[1]
SYNC_NAMES = ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaMemcpy", "cudaEventSynchronize")


def summarise(prof, wall: float) -> dict:
    """Wall time, GPU time, launches, syncs and the top host-side operators of one profiled phase."""
    events = prof.key_averages()
    gpu_us = sum(e.device_time_total for e in events if e.device_type == torch.autograd.DeviceType.CUDA)
    launches = sum(e.count for e in events if e.key in ("cudaLaunchKernel", "cuLaunchKernel", "cudaGraphLaunch",
                                                          "cuLaunchKernelEx", "cudaLaunchKernelExC"))
    syncs = sum(e.count for e in events if any(e.key.startswith(s) for s in SYNC_NAMES))
    aten = [e for e in events if e.key.startswith("aten::")]
    ops = sorted(aten, key=lambda e: -e.self_cpu_time_total)[:12]
    # aten calls (nested ones included) are what the host dispatches; on a CPU, where nothing is launched,
    # their count is the device-independent part of the picture.
    return {"wall_ms": wall * 1e3, "gpu_kernel_ms": gpu_us / 1e3, "kernel_launches": launches, "host_syncs": syncs,
            "aten_calls": sum(e.count for e in aten),
            "top_host_ops": [{"op": e.key, "count": e.count, "self_cpu_ms": e.self_cpu_time_total / 1e3}
                             for e in ops]}


def main() -> None:
    """Command line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--envs", type=int, default=4096)
    ap.add_argument("--update", default="cuda_graph,sync_free,rsl_rl",
                    help="ppo.update loops to profile, comma-separated")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    out = {"device_name": torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else "cpu",
           "envs": args.envs}
    for update in args.update.split(","):
        print(f"ppo.update = {update}", flush=True)
        out[update] = profile_phases(args, update)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


def profile_phases(args, update: str) -> dict:
    """Warm up three iterations, then profile one rollout and one update."""
    from rsl_rl.runners import OnPolicyRunner

    cfg = load_config(ROOT / "experiments" / "racing.yaml")
    cfg.ppo.update = update
    cfg.env.num_envs = args.envs
    cfg.train.device = args.device
    env = RacingEnv(cfg.env, device=args.device, total_iterations=cfg.train.iterations,
                    num_steps_per_env=cfg.ppo.num_steps_per_env)
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
        runner = OnPolicyRunner(env, runner_config(cfg), log_dir=None, device=args.device)
        runner.learn(num_learning_iterations=3)  # warm-up: compilation, graph capture, allocator
        del tmp
    alg = runner.alg
    obs = env.get_observations().to(args.device)

    def rollout():
        nonlocal obs
        with torch.inference_mode():
            for _ in range(cfg.ppo.num_steps_per_env):
                actions = alg.act(obs)
                obs, rewards, dones, extras = env.step(actions)
                alg.process_env_step(obs, rewards, dones, extras)
            alg.compute_returns(obs)

    out = {}
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if args.device.startswith("cuda") else [])
    for phase, fn in (("rollout", rollout), ("update", alg.update)):
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        with profile(activities=activities) as prof:
            start = time.perf_counter()
            fn()
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            wall = time.perf_counter() - start
        out[phase] = summarise(prof, wall)
        s = out[phase]
        print(f"{phase:8s} wall {s['wall_ms']:7.1f} ms  GPU kernels {s['gpu_kernel_ms']:7.1f} ms  "
              f"launches {s['kernel_launches']:6d}  host syncs {s['host_syncs']:5d}  aten calls {s['aten_calls']:6d}",
              flush=True)
        for op in s["top_host_ops"][:6]:
            print(f"    {op['op']:32s} ×{op['count']:5d}  {op['self_cpu_ms']:7.1f} ms host")
    return out


if __name__ == "__main__":
    main()
