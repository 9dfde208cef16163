"""The repository holds source, configuration, docs and small artefacts: no tracked file is bigger than a
source repository should hold, and each committed policy folder stays small (no checkpoints, compressed
metrics). Large run outputs belong in the run store and `platform runs export` files, not in git.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_FILE = 512 * 2**10
MAX_POLICY_FOLDER = 1 * 2**20


def tracked_files() -> list[Path]:
    # safe.directory: a clean clone owned by another user than the one running the tests is still ours
    out = subprocess.run(["git", "-c", f"safe.directory={ROOT}", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                         check=True).stdout
    return [ROOT / name for name in out.decode().split("\0") if name and (ROOT / name).is_file()]


needs_git = pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(),
                               reason="needs a git checkout")


@needs_git
def test_no_tracked_file_is_bigger_than_a_source_repository_should_hold():
    big = {str(p.relative_to(ROOT)): p.stat().st_size for p in tracked_files() if p.stat().st_size > MAX_FILE}
    assert not big, f"tracked files over {MAX_FILE // 1024} KiB: {big}"


@needs_git
def test_committed_policy_folders_stay_small():
    folders: dict[str, int] = {}
    for path in tracked_files():
        rel = path.relative_to(ROOT)
        if rel.parts[:2] == ("experiments", "policies") and len(rel.parts) > 3:
            folders[rel.parts[2]] = folders.get(rel.parts[2], 0) + path.stat().st_size
            assert not path.name.startswith("model_"), f"{rel}: a training checkpoint in a policy folder"
    over = {name: size for name, size in folders.items() if size > MAX_POLICY_FOLDER}
    assert not over, f"policy folders over {MAX_POLICY_FOLDER // 2**20} MiB: {over}"
