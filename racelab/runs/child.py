"""The process that performs one run: train, evaluate, write `result.json` (or `error.txt`).

Started by the executor as `python -m racelab.runs.child RUN_DIR`; `RUN_DIR/run.json` holds the resolved
configuration, the seed and the evaluation to make. The child never touches the run store: a crash or an
out-of-memory kill here leaves the parent (the worker) to record the failure.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
import traceback
from pathlib import Path

from racelab.config import RaceConfig
from racelab.train.evaluate import evaluate
from racelab.train.trainer import latest_checkpoint, train


def perform(run_dir: Path) -> dict:
    """Train (resuming a checkpoint left by an earlier attempt) and evaluate; returns the results."""
    spec = json.loads((run_dir / "run.json").read_text())
    cfg = RaceConfig.model_validate(spec["config"])
    cfg.train.seed = int(spec["seed"])
    summary = train(cfg, run_dir, resume=latest_checkpoint(run_dir) is not None)
    ev = spec.get("evaluation", {"protocol": "flying", "num_envs": 1})
    result = evaluate(
        run_dir,
        protocol=ev.get("protocol", "flying"),
        num_envs=ev.get("num_envs"),
        device=cfg.train.device,
        trajectory_path=run_dir / "eval.npz",
    )
    out = result.to_dict()
    out.pop("per_env_three_lap_s", None)
    out["train"] = summary
    return out


def _exit_with_parent() -> None:
    """The child runs in its own session (so that a cancel can kill its process group); if its worker
    dies, nobody would record its result and a requeued attempt would share its directory: stop too.
    """
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def main(argv: list[str]) -> int:
    """Entry point; exit code 0 on success."""
    run_dir = Path(argv[0])
    _exit_with_parent()
    try:
        results = perform(run_dir)
    except Exception:  # the parent reads error.txt into the run's error field
        (run_dir / "error.txt").write_text(traceback.format_exc())
        traceback.print_exc()
        return 1
    tmp = run_dir / "result.json.tmp"
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(run_dir / "result.json")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
