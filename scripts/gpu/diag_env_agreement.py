"""Where the CUDA task kernels and the CPU's part, step by step (tests/train/test_cuda.py's first test).

For each step: the environments whose observations differ beyond the test's tolerance, with their height,
ground contact, steps since reset and reset kind on the CPU, and the largest difference per observation
block (velocity 0-2, attitude 3-11, current gate 12-23, next gate 24-35). `--no-randomization` turns the
table-IV draws off (before sample_env_params drew on the CPU, they were the whole difference).
    python3 scripts/gpu/diag_env_agreement.py [--no-randomization]
"""

from __future__ import annotations

import sys

import torch

from racelab.config import RaceConfig
from racelab.tasks import RacingEnv

cfg = RaceConfig().env
cfg.num_envs = 512
cfg.termination.episode_length_s = 0.2
cfg.randomization.enabled = "--no-randomization" not in sys.argv
envs = {d: RacingEnv(cfg, device=d, seed=3, total_iterations=100, start_iteration=60) for d in ("cpu", "cuda")}
g = torch.Generator().manual_seed(0)
blocks = {"vel": slice(0, 3), "att": slice(3, 12), "gate": slice(12, 24), "next": slice(24, 36)}
for step in range(20):
    a = torch.rand(cfg.num_envs, 4, generator=g) * 0.4 - 0.2
    cpu_state = {"z": envs["cpu"].sim.pos[:, 2].clone(), "contact": envs["cpu"].sim.contact.clone(),
                 "since": envs["cpu"].steps_since_reset.clone(), "kind": envs["cpu"].reset_kind.clone()}
    out = {d: e.step(a.to(d)) for d, e in envs.items()}
    same = out["cpu"][2] == out["cuda"][2].cpu()
    diff = (out["cuda"][0]["policy"].cpu() - out["cpu"][0]["policy"]).abs()
    tol = 2e-3 + 1e-3 * out["cpu"][0]["policy"].abs()
    bad = ((diff > tol).any(dim=1) & same).nonzero().flatten()
    after = {"z": envs["cpu"].sim.pos[:, 2], "contact": envs["cpu"].sim.contact,
             "done": out["cpu"][2], "kind": envs["cpu"].reset_kind}
    print(f"step {step:2d}: {int((~same).sum())} done flips, {len(bad)} envs beyond tolerance; "
          + ", ".join(f"{k} {float(diff[:, s].max()):.2e}" for k, s in blocks.items()))
    for i in bad[:6].tolist():
        print(f"   env {i}: before z {float(cpu_state['z'][i]):.3f} contact {int(cpu_state['contact'][i])} "
              f"since {int(cpu_state['since'][i])} kind {int(cpu_state['kind'][i])} | after z "
              f"{float(after['z'][i]):.3f} contact {int(after['contact'][i])} done {bool(after['done'][i])} "
              f"kind {int(after['kind'][i])} | max diff "
              + " ".join(f"{k} {float(diff[i, s].max()):.1e}" for k, s in blocks.items()))
