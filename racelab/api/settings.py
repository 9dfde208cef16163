"""One settings object for the API, read from the environment."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from racelab.runs.store import default_db_url, default_workspace

_REPO = Path(__file__).resolve().parents[2]

#: Interfaces that count as loopback: a server bound to one of them is reachable from this machine only.
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})


def _env_int(name: str, default: int) -> int:
    """An integer from the environment ("1e9" and "1_000_000" are accepted); the default when unset."""
    raw = os.environ.get(name, "").strip()
    if not raw:
        return default
    try:
        value = int(raw.replace("_", ""))
    except ValueError:
        try:
            number = float(raw)
        except ValueError:
            raise ValueError(f"{name}={raw!r}: not an integer") from None
        if not number.is_integer():
            raise ValueError(f"{name}={raw!r}: not an integer") from None
        value = int(number)
    if value < 0:
        raise ValueError(f"{name}={raw!r}: must not be negative")
    return value


def _env_float(name: str, default: float) -> float:
    raw = os.environ.get(name, "").strip()
    if not raw:
        return default
    try:
        return float(raw)
    except ValueError:
        raise ValueError(f"{name}={raw!r}: not a number") from None


def _limit(env: str, default: int):
    return field(default_factory=lambda: _env_int(env, default), metadata={"env": env})


@dataclass
class Settings:
    """API settings.

    Attributes:
        db_url: Run store and Optuna database ($RACELAB_DB_URL, default runs/racelab.db).
        token: Bearer token required by every state-changing request ($RACELAB_API_TOKEN).
        read_token: Bearer token that allows reads only ($RACELAB_API_READ_TOKEN). Reads need a token (this
            one or `token`) when the server binds beyond loopback or when this is set.
        host: The interface the server binds (loopback: reads are open and the Host header must name
            localhost, 127.0.0.1 or [::1], against DNS rebinding).
        workspace: Folder of run directories ($RACELAB_WORKSPACE, default ./runs).
        reports_dir: Folder of generated HTML reports ($RACELAB_REPORTS, default ./reports).
        experiments_dir: Folder of experiment YAMLs that POST /runs may name.
        max_body_bytes: Largest request body ($RACELAB_API_MAX_BODY_BYTES); larger ones are a 413.
        max_queued_runs / max_queued_env_steps: The queue quota: runs not started (queued, and recipe stages
            waiting for theirs), and their env steps (num_envs × iterations × num_steps_per_env summed, a
            stage's over its own iterations), beyond which queueing is a 429.
        max_run_env_steps: Budget of one run (num_envs × iterations × num_steps_per_env); of a recipe, summed
            over its stages (each over its own iterations).
        max_envs / max_iterations / max_steps_per_env / max_learning_epochs / max_mini_batches /
            max_hidden_size / max_hidden_layers / max_episode_length_s / max_eval_envs / max_checkpoints /
            max_evaluations: Bounds on each cost multiplier of a run queued through the API (the CLI is not
            bound by them). Each is read from $RACELAB_API_<NAME> (e.g. RACELAB_API_MAX_ENVS).
        stale_s / reap_interval_s: Running runs without a heartbeat for `stale_s` are requeued (or failed
            after their attempts) by the server every `reap_interval_s`, whether or not a worker runs.
    """

    db_url: str = field(default_factory=default_db_url)
    token: str | None = field(default_factory=lambda: os.environ.get("RACELAB_API_TOKEN") or None)
    read_token: str | None = field(default_factory=lambda: os.environ.get("RACELAB_API_READ_TOKEN") or None)
    host: str = "127.0.0.1"
    workspace: Path = field(default_factory=default_workspace)
    reports_dir: Path = field(default_factory=lambda: Path(os.environ.get("RACELAB_REPORTS", "reports")).resolve())
    experiments_dir: Path = field(default_factory=lambda: _experiments_dir())
    max_body_bytes: int = _limit("RACELAB_API_MAX_BODY_BYTES", 64 * 1024)
    max_queued_runs: int = _limit("RACELAB_API_MAX_QUEUED_RUNS", 32)
    max_queued_env_steps: int = _limit("RACELAB_API_MAX_QUEUED_ENV_STEPS", 4_000_000_000)
    max_run_env_steps: int = _limit("RACELAB_API_MAX_RUN_ENV_STEPS", 1_000_000_000)
    max_envs: int = _limit("RACELAB_API_MAX_ENVS", 65536)
    max_iterations: int = _limit("RACELAB_API_MAX_ITERATIONS", 20000)
    max_steps_per_env: int = _limit("RACELAB_API_MAX_STEPS_PER_ENV", 256)
    max_learning_epochs: int = _limit("RACELAB_API_MAX_LEARNING_EPOCHS", 20)
    max_mini_batches: int = _limit("RACELAB_API_MAX_MINI_BATCHES", 256)
    max_hidden_size: int = _limit("RACELAB_API_MAX_HIDDEN_SIZE", 2048)
    max_hidden_layers: int = _limit("RACELAB_API_MAX_HIDDEN_LAYERS", 8)
    max_episode_length_s: int = _limit("RACELAB_API_MAX_EPISODE_LENGTH_S", 300)
    max_eval_envs: int = _limit("RACELAB_API_MAX_EVAL_ENVS", 1024)
    max_checkpoints: int = _limit("RACELAB_API_MAX_CHECKPOINTS", 200)
    max_evaluations: int = _limit("RACELAB_API_MAX_EVALUATIONS", 200)
    stale_s: float = field(default_factory=lambda: _env_float("RACELAB_API_STALE_S", 60.0))
    reap_interval_s: float = field(default_factory=lambda: _env_float("RACELAB_API_REAP_INTERVAL_S", 10.0))

    @property
    def loopback(self) -> bool:
        """Whether the server binds to loopback only."""
        return self.host in LOOPBACK_HOSTS

    @property
    def reads_need_token(self) -> bool:
        """Reads are open on loopback unless a read token is configured."""
        return not self.loopback or bool(self.read_token)

    @staticmethod
    def env_var(name: str) -> str:
        """The environment variable of a limit (max_envs: RACELAB_API_MAX_ENVS)."""
        return Settings.__dataclass_fields__[name].metadata["env"]


def _experiments_dir() -> Path:
    local = Path.cwd() / "experiments"
    return local if local.is_dir() else _REPO / "experiments"


def write_secret(path: Path, text: str) -> None:
    """Write `text` to `path` readable by its owner only, never visible with other modes or half-written:
    a fresh file created 0600 (O_CREAT | O_EXCL) under a temporary name, then renamed over `path`.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{os.urandom(4).hex()}.tmp")
    fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
