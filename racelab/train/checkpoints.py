"""rsl-rl checkpoints of a run directory (model_<k>.pt): the latest, the newest readable one, the actor's shape."""

from __future__ import annotations

import re
from pathlib import Path

import torch

from racelab.run_layout import CHECKPOINT_GLOB, checkpoint_iteration


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint with the highest iteration in `run_dir`, if any."""
    found = checkpoints(run_dir)
    return found[-1] if found else None


def checkpoints(run_dir: Path) -> list[Path]:
    """The checkpoints in `run_dir`, by iteration (oldest first)."""
    found = [(k, p) for p in run_dir.glob(CHECKPOINT_GLOB) if (k := checkpoint_iteration(p.name)) is not None]
    return [p for _, p in sorted(found)]


def load_latest_readable(run_dir: Path, *, option: str = "--resume") -> tuple[Path, dict]:
    """The newest checkpoint that loads. A process killed while rsl-rl was writing one leaves a truncated
    file; on a resume that one is renamed to `*.pt.corrupt` (kept for inspection) and the one before it is
    used. A fork (`option` "--fork") only reads its source: it skips such a file and leaves it in place.
    """
    for path in reversed(checkpoints(run_dir)):
        try:
            return path, torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # noqa: BLE001 - any unreadable file: fall back to the previous one
            if option == "--fork":
                print(f"warning: {path.name} of {run_dir} is unreadable ({type(exc).__name__}: {exc}); "
                      "forking from the checkpoint before it", flush=True)
                continue
            bad = path.with_name(path.name + ".corrupt")
            path.replace(bad)
            print(f"warning: {path.name} is unreadable ({type(exc).__name__}: {exc}); moved to {bad.name}, "
                  "resuming from the checkpoint before it", flush=True)
    raise FileNotFoundError(f"{option}: no readable model_<k>.pt checkpoint in {run_dir}")


def mlp_output_dim(state: dict[str, torch.Tensor]) -> int | None:
    """The output size of the rsl-rl MLPModel whose state dict is `state` (the rows of its last
    mlp.<k>.weight), or None when it holds no such layer.
    """
    layers = sorted((int(m.group(1)), k) for k in state if (m := re.fullmatch(r"mlp\.(\d+)\.weight", k)))
    return int(state[layers[-1][1]].shape[0]) if layers else None
