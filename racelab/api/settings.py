"""One settings object for the API, read from the environment."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from racelab.runs.store import default_db_url, default_workspace

_REPO = Path(__file__).resolve().parents[2]


@dataclass
class Settings:
    """API settings.

    Attributes:
        db_url: Run store and Optuna database ($RACELAB_DB_URL, default runs/racelab.db).
        token: Bearer token required by every state-changing request ($RACELAB_API_TOKEN).
        workspace: Folder of run directories ($RACELAB_WORKSPACE, default ./runs).
        reports_dir: Folder of generated HTML reports ($RACELAB_REPORTS, default ./reports).
        experiments_dir: Folder of experiment YAMLs that POST /runs may name.
        max_envs / max_iterations: Upper bounds the API puts on a queued run's budget.
    """

    db_url: str = field(default_factory=default_db_url)
    token: str | None = field(default_factory=lambda: os.environ.get("RACELAB_API_TOKEN") or None)
    workspace: Path = field(default_factory=default_workspace)
    reports_dir: Path = field(default_factory=lambda: Path(os.environ.get("RACELAB_REPORTS", "reports")).resolve())
    experiments_dir: Path = field(default_factory=lambda: _experiments_dir())
    max_envs: int = 65536
    max_iterations: int = 20000


def _experiments_dir() -> Path:
    local = Path.cwd() / "experiments"
    return local if local.is_dir() else _REPO / "experiments"
