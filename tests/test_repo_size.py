"""The working tree travels with every device call, beside one of the two wheel groups of the GPU staging
(scripts/gpu/download_wheels.sh), and one call carries at most 64 MiB in all. Results committed under
docs/ and experiments/ must leave room for the larger group, or the next GPU session cannot stage.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CALL_LIMIT = 64 * 2**20
# The larger carry group as download_wheels.sh makes it (ninth session): .gpu-wheels/small (3 922 636 B)
# + warp.part00 (split -b 52M: 54 525 952 B) + warp.sha256. Update if the wheels or the split change.
# Where .gpu-wheels/ exists (a machine that stages GPU calls), the groups are measured instead.
LARGEST_WHEEL_GROUP = 3_922_636 + 52 * 2**20 + 4096
WHEEL_GROUPS = (("small", "warp.part00", "warp.sha256"), ("small01", "warp.part01", "warp.sha256"))
HEADROOM = 256 * 2**10  # untracked, non-ignored files of a working checkout travel too


def largest_wheel_group() -> int:
    wheels = ROOT / ".gpu-wheels"
    if not all((wheels / name).exists() for group in WHEEL_GROUPS for name in group):
        return LARGEST_WHEEL_GROUP
    def size(path: Path) -> int:
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.is_dir() else path.stat().st_size
    return max(sum(size(wheels / name) for name in group) for group in WHEEL_GROUPS)


def tracked_bytes() -> int:
    # safe.directory: a clean clone owned by another user than the one running the tests is still ours
    cmd = ["git", "-c", f"safe.directory={ROOT}", "ls-files", "-z"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, check=True).stdout
    return sum((ROOT / name).stat().st_size for name in out.decode().split("\0") if name and (ROOT / name).is_file())


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs a git checkout")
def test_the_tracked_tree_leaves_room_for_the_device_wheels():
    wheels = largest_wheel_group()
    budget = CALL_LIMIT - wheels - HEADROOM
    size = tracked_bytes()
    assert size <= budget, (
        f"the tracked files take {size / 2**20:.2f} MiB; with the GPU wheel group of "
        f"{wheels / 2**20:.2f} MiB a device call would exceed 64 MiB (budget for the tree "
        f"{budget / 2**20:.2f} MiB): compress or drop committed run files (metrics as .csv.gz, no checkpoints)"
    )
