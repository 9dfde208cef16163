"""The process that performs one run: train, evaluate, write `result.json` (or `error.txt`).

Started by the executor as `python -m racelab.runs.child RUN_DIR`; `RUN_DIR/run.json` holds the resolved
configuration, the seed and the evaluation to make. The child never touches the run store: a crash or an
out-of-memory kill here leaves the parent (the worker) to record the failure.
"""

from __future__ import annotations

import ctypes
import fcntl
import json
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

from racelab.config import RaceConfig
from racelab.run_layout import ERROR, EVAL_TRAJECTORY, LOCK, RUN_SPEC
from racelab.runs.executor import WORKER_PID_ENV, write_result
from racelab.train.evaluate import evaluate
from racelab.train.recipe import start_stage
from racelab.train.trainer import latest_checkpoint, train

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def perform(run_dir: Path) -> dict:
    """Train (resuming a checkpoint left by an earlier attempt) and evaluate; returns the results.

    A recipe's stage (`stage` and `parent_run_dir` in run.json) first takes over its parent's last
    checkpoint (`racelab.train.recipe.start_stage`, once), then trains on from it.
    """
    spec = json.loads((run_dir / RUN_SPEC).read_text())
    cfg = RaceConfig.model_validate(spec["config"])
    cfg.train.seed = int(spec["seed"])
    stage = spec.get("stage")
    if spec.get("parent_run_dir"):
        start_stage(Path(spec["parent_run_dir"]), run_dir, cfg, (stage or {}).get("transition", {}))
    resume = latest_checkpoint(run_dir) is not None
    summary = train(cfg, run_dir, resume=resume, label=(stage or {}).get("name") if stage else None)
    ev = spec.get("evaluation", {"protocol": "flying", "num_envs": 1})
    result = evaluate(
        run_dir,
        protocol=ev.get("protocol", "flying"),
        num_envs=ev.get("num_envs"),
        device=cfg.train.device,
        trajectory_path=run_dir / EVAL_TRAJECTORY,
    )
    out = result.to_dict()
    out.pop("per_env_three_lap_s", None)
    out["train"] = summary
    return out


def _exit_with_parent() -> None:
    """The child runs in its own session (so that a cancel can kill its process group); if its worker
    dies, nobody would record its result and a requeued attempt would share its directory: stop too.

    The worker's pid comes from the environment (WORKER_PID_ENV), not from `os.getppid()` here: this
    runs after torch and warp are imported, seconds after the start on a loaded machine, and a worker
    killed meanwhile had left its child with init as the parent it then watched (the orphan trained on
    and the requeued attempt gave up waiting for the run directory's lock). On Linux the kernel also
    kills the child the moment its worker is gone; the polling thread covers other systems.
    """
    parent = int(os.environ.get(WORKER_PID_ENV, os.getppid()))
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:
        os._exit(3)  # the worker died before this point

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def _lock_run_dir(run_dir: Path, timeout_s: float = 120.0):
    """Hold an exclusive lock on the run directory for this process's lifetime. A requeued attempt can
    start while the previous attempt's process is still winding down (it notices its dead worker within
    a second or so, longer on a loaded machine); waiting here keeps two processes from writing the same
    checkpoints and metrics.csv.
    """
    fd = os.open(run_dir / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return fd
        except BlockingIOError:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{run_dir} is still locked by an earlier attempt after {timeout_s:.0f} s") from None
            time.sleep(0.2)


def main(argv: list[str]) -> int:
    """Entry point; exit code 0 on success."""
    run_dir = Path(argv[0])
    _exit_with_parent()
    _lock_run_dir(run_dir)
    try:
        results = perform(run_dir)
    except Exception:  # the parent reads error.txt into the run's error field
        (run_dir / ERROR).write_text(traceback.format_exc())
        traceback.print_exc()
        return 1
    write_result(run_dir, results)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
