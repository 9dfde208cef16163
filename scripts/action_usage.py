"""How a policy uses its actions over three flying laps: the share of steps at each command's limit.

Usage: python scripts/action_usage.py EVAL.npz [--env K] [--json]
(EVAL.npz is the trajectory file `platform eval` writes, eval-<protocol>.npz in its output folder, by
default runs/eval/<policy>-<protocol>/; files written before the actions were recorded lack them: run
`platform eval` again.)

The window is the flying protocol's: from the first pass of gate 0 to the pass that completes lap 3.
Actions are as applied (clamped to [-1, 1]): collective thrust (T/W = (a0 + 1) / 2 * 3.15), roll and
pitch rate (a * 100 deg/s), yaw rate (a * 200 deg/s), REFERENCE §2. A command within 5 % of its limit
counts as saturated.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from racelab.sim.params import VehicleParams

NAMES = ("thrust", "roll_rate", "pitch_rate", "yaw_rate")
THRUST_TO_WEIGHT = VehicleParams().thrust_to_weight  # the collective-thrust command scale, REFERENCE §2


def usage(npz_path: str, env: int = 0) -> dict:
    """Per-action statistics over the flying window of environment `env`."""
    d = np.load(npz_path)
    if "actions" not in d.files:
        raise SystemExit(f"{npz_path}: no 'actions' array (written before actions were recorded); "
                         "run `platform eval` again to rewrite it")
    passes = d["pass_steps"][env]
    laps_passes = 3 * len(d["gate_positions"])
    if passes[laps_passes] < 0:
        raise SystemExit(f"{npz_path}: environment {env} did not complete three flying laps")
    start, end = int(passes[0]), int(passes[laps_passes])  # 1-based steps: actions[t] leads to step t + 1
    a = d["actions"][start:end, env]
    speed = np.linalg.norm(d["velocities"][start:end, env], axis=1)
    out = {"file": npz_path, "env": env, "steps": end - start, "seconds": (end - start) * float(d["dt"]),
           "speed_mean_m_s": float(speed.mean()), "speed_max_m_s": float(speed.max()), "actions": {}}
    for i, name in enumerate(NAMES):
        x = a[:, i]
        out["actions"][name] = {"mean": float(x.mean()), "at_max_pct": float((x > 0.95).mean() * 100),
                                "at_min_pct": float((x < -0.95).mean() * 100)}
    tw = (a[:, 0] + 1.0) / 2.0 * THRUST_TO_WEIGHT
    out["thrust_to_weight_mean"] = float(tw.mean())
    out["roll_or_pitch_saturated_pct"] = float(((np.abs(a[:, 1]) > 0.95) | (np.abs(a[:, 2]) > 0.95)).mean() * 100)
    return out


def main() -> None:
    """Command line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("npz")
    ap.add_argument("--env", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    r = usage(args.npz, args.env)
    if args.json:
        json.dump(r, sys.stdout, indent=2)
        print()
        return
    print(f"{r['file']} env {r['env']}: three flying laps in {r['seconds']:.2f} s, speed mean "
          f"{r['speed_mean_m_s']:.2f} m/s, max {r['speed_max_m_s']:.2f} m/s")
    print(f"{'action':12s} {'mean':>6s} {'at +limit':>10s} {'at -limit':>10s}")
    for name, s in r["actions"].items():
        print(f"{name:12s} {s['mean']:+6.2f} {s['at_max_pct']:9.1f}% {s['at_min_pct']:9.1f}%")
    print(f"mean thrust-to-weight {r['thrust_to_weight_mean']:.2f} (max {THRUST_TO_WEIGHT}); roll or pitch rate "
          f"at its limit on {r['roll_or_pitch_saturated_pct']:.1f} % of the steps")


if __name__ == "__main__":
    main()
