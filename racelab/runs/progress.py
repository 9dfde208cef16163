"""Live progress of the runs a command waits for (a search's trials, the ablation report's runs).

The worker's heartbeat writes the last metrics.csv row of each running run into the store (`progress`:
iteration, wall_s, env_steps, Episode/gates_passed …); `RunProgress` reads it from there, so it shows the
same whether the command's embedded worker or separate `platform worker`s perform the runs. On a terminal it
is a rich live table below the command's own lines; elsewhere (a log file, a pipe) one line per run at most
every `interval_s` seconds.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable

from racelab.runs.store import FINAL, Run


def format_duration(seconds: float | None) -> str:
    """1h02m, 3m05s, 42s; — for None."""
    if seconds is None or seconds != seconds or seconds < 0:
        return "—"
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


def run_iterations(run: Run) -> int | None:
    """The training length of a run (its stage's end for a recipe stage)."""
    end = (run.stage or {}).get("end_iteration")
    if end is not None:
        return int(end)
    its = (run.config or {}).get("train", {}).get("iterations")
    return None if its is None else int(its)


def run_eta_s(run: Run) -> float | None:
    """Seconds left of a running run's training, from its progress (wall time per iteration so far)."""
    p = run.progress or {}
    total, it, wall = run_iterations(run), p.get("iteration"), p.get("wall_s")
    if total is None or it is None or not wall:
        return None
    done = int(it) + 1  # metrics.csv counts iterations from 0
    return max(0.0, wall / done * (total - done)) if done > 0 else None


def run_duration_s(run: Run) -> float | None:
    """How long a finished run took (started → finished)."""
    if run.started_at is None or run.finished_at is None:
        return None
    return (run.finished_at - run.started_at).total_seconds()


def batch_eta_s(runs: Iterable[Run], slots: int = 1) -> float | None:
    """Seconds until every run of `runs` is final: the running ones' ETA and, for the ones not started, the
    mean duration of the finished (else the running ones' expected length), spread over `slots`.
    """
    runs = list(runs)
    durations = [d for r in runs if r.status == "succeeded" and (d := run_duration_s(r))]
    running = [r for r in runs if r.status == "running"]
    etas = [run_eta_s(r) for r in running]
    if not durations:
        lengths = [(r.progress or {}).get("wall_s", 0) + e for r, e in zip(running, etas, strict=True)
                   if e is not None]
        durations = lengths
    waiting = sum(1 for r in runs if r.status not in FINAL and r.status != "running")
    if not durations and waiting:
        return None
    known = [e for e in etas if e is not None]
    if len(known) < len(running):
        return None
    per_run = sum(durations) / len(durations) if durations else 0.0
    return (sum(known) + waiting * per_run) / max(1, slots)


def _gates(run: Run) -> float | None:
    g = (run.progress or {}).get("Episode/gates_passed")
    return None if g is None else float(g)


def progress_cells(run: Run, gates: float | None = None) -> tuple[str, str, str]:
    """(iteration k/N, gates per episode, ETA) of a run (`gates`: the last value seen, for an iteration in
    which no episode ended).
    """
    p = run.progress or {}
    total = run_iterations(run)
    it = p.get("iteration")
    iteration = "—" if it is None else f"{int(it) + 1}/{total if total is not None else '?'}"
    gates = _gates(run) if _gates(run) is not None else gates
    return iteration, "—" if gates is None else f"{gates:.2f}", format_duration(run_eta_s(run))


def progress_line(label: str, run: Run, gates: float | None = None) -> str:
    """One plain line of a running run's progress."""
    iteration, gates, eta = progress_cells(run, gates)
    return f"  {label}: run {run.id} iteration {iteration}, gates/episode {gates}, ETA {eta}"


class RunProgress:
    """Shows the running runs of a batch while a command waits for them.

    Args:
        title: What the batch is ("study reward_weights").
        labels: Optional run id → label ("trial 3", "baseline s0").
        interval_s: Seconds between plain lines of one run when the output is not a terminal.
        live: Force the rich live table on (True) or off (False); default: when stdout is a terminal.
    """

    def __init__(self, title: str, *, interval_s: float = 30.0, live: bool | None = None) -> None:
        self.title = title
        self.interval_s = interval_s
        self.live_wanted = sys.stdout.isatty() if live is None else live
        self._live = None
        self._last_line: dict[int, float] = {}
        self._last_it: dict[int, object] = {}
        self._gates: dict[int, float] = {}

    def __enter__(self) -> RunProgress:
        if self.live_wanted:
            from rich.console import Console
            from rich.live import Live

            self._live = Live(console=Console(), refresh_per_second=2, transient=True, redirect_stdout=True,
                              redirect_stderr=True)
            self._live.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Remove the live table (the command's lines stay)."""
        if self._live is not None:
            self._live.stop()
            self._live = None

    def update(self, runs: list[Run], labels: dict[int, str] | None = None, header: str | None = None) -> None:
        """Show the running runs of `runs` (`labels`: run id → label; `header`: e.g. "run 3 of 12, ETA 4m")."""
        labels = labels or {}
        running = [r for r in runs if r.status == "running"]
        for r in running:  # an iteration in which no episode ended has no gates: show the last value seen
            if (g := _gates(r)) is not None:
                self._gates[r.id] = g
        if self._live is not None:
            self._live.update(self._table(running, labels, header))
            return
        now = time.monotonic()
        for r in running:
            it = (r.progress or {}).get("iteration")
            if it is None or it == self._last_it.get(r.id) or now - self._last_line.get(r.id, -1e9) < self.interval_s:
                continue
            self._last_line[r.id], self._last_it[r.id] = now, it
            line = progress_line(labels.get(r.id, r.name), r, self._gates.get(r.id)).strip()
            print(line + (f" ({header})" if header else ""), flush=True)

    def _table(self, running: list[Run], labels: dict[int, str], header: str | None):
        from rich.table import Table

        table = Table(title=f"{self.title}" + (f" — {header}" if header else ""), title_justify="left",
                      box=None, pad_edge=False)
        for name, justify in (("", "left"), ("run", "right"), ("iteration", "right"), ("gates/episode", "right"),
                              ("ETA", "right")):
            table.add_column(name, justify=justify)
        for r in running:
            table.add_row(labels.get(r.id, r.name), str(r.id), *progress_cells(r, self._gates.get(r.id)))
        if not running:
            table.add_row("waiting for a worker…", "", "", "", "")
        return table
