"""Where a number came from: the code's commit."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path


def git_commit() -> str:
    """Short commit of the working tree (with '+dirty' when it has changes), or 'unknown'.

    $RACELAB_GIT_COMMIT overrides it, for copies of the tree without their git history (a GPU machine).
    """
    if forced := os.environ.get("RACELAB_GIT_COMMIT"):
        return forced
    root = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
