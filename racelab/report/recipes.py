"""The recipes table: one row per recipe in the run store (its last stage's policy), with the lap times of
its evaluations, the card, the commit and the wall time of all its stages, as docs/RESULTS.md shows it.

Lap times come from the runs' results: the evaluation a stage run made after training (`flying` unless the
run asked for another) and the evaluations `platform export` made of the exported policy
(`results["evaluations"]`, keyed by protocol). Each three-lap time stands beside its ratio to the point-mass
bound of the recipe's track (`racelab.report.bounds`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from racelab.report.bounds import bounds_note, ratio, run_track, track_bound_s
from racelab.runs import Run, RunStore


@dataclass(frozen=True)
class RecipeRow:
    """One recipe: its stages' runs and what its last stage's policy flies."""

    name: str
    experiment: str
    runs: list[Run]
    iterations: int | None
    wall_s: float
    device_name: str
    commit: str
    flying_s: float | None
    race_s: float | None
    robust_success: float | None
    robust_mean_s: float | None

    @property
    def last(self) -> Run:
        """The recipe's last stage."""
        return self.runs[-1]

    @property
    def track(self) -> str:
        """The track its last stage flew."""
        return run_track(self.last)

    @property
    def bound_s(self) -> float | None:
        """The point-mass bound of three flying laps of that track [s]; None where none is known."""
        return track_bound_s(self.track)


def _evaluation(run: Run, protocol: str) -> dict[str, Any] | None:
    results = run.results or {}
    found = (results.get("evaluations") or {}).get(protocol)
    if found is None and results.get("protocol") == protocol:
        found = results
    return found


def recipe_rows(store: RunStore, *, root_ids: list[int] | None = None) -> list[RecipeRow]:
    """The recipes of the store whose every stage succeeded (or those of `root_ids`), oldest first."""
    roots: list[int] = []
    offset = 0
    while True:  # every run, a page at a time
        page, total = store.list(limit=500, offset=offset)
        roots += [r.id for r in page if r.root_id == r.id]
        offset += len(page)
        if offset >= total or not page:
            break
    rows = []
    for root in sorted(root_ids or roots):
        runs = store.stages_of(root)
        if not runs or any(r.status != "succeeded" for r in runs) and root_ids is None:
            continue
        last = runs[-1]
        trained = [(r.results or {}).get("train") or {} for r in runs]
        flying, race, robust = (_evaluation(last, p) for p in ("flying", "race", "robust"))
        rows.append(RecipeRow(
            name=last.name.removesuffix(f"-{last.stage_name}") if last.stage_name else last.name,
            experiment=last.experiment, runs=runs, iterations=trained[-1].get("iterations"),
            wall_s=sum(t.get("wall_s", 0.0) for t in trained),
            device_name=", ".join(sorted({t.get("device_name", "?") for t in trained})),
            commit=", ".join(sorted({r.git_commit for r in runs})),
            flying_s=None if flying is None else flying.get("three_lap_time_s"),
            race_s=None if race is None else race.get("race_time_s"),
            robust_success=None if robust is None else robust.get("success_rate"),
            robust_mean_s=None if robust is None else robust.get("three_lap_time_s"),
        ))
    return rows


def _experiment(path: str) -> str:
    """A recipe's file as the repository names it (runs made elsewhere record the path they had there)."""
    return path[path.rindex("experiments/"):] if "experiments/" in path else path


def _s(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f} s"


def _with_ratio(time_s: float | None, bound_s: float | None) -> str:
    """The time and its ratio to the bound, as "14.90 s (1.22)"; the time alone without a bound."""
    return _s(time_s) + ("" if time_s is None or bound_s is None else f" ({ratio(time_s, bound_s)})")


def markdown_table(rows: list[RecipeRow]) -> str:
    """The rows as a Markdown table, each three-lap time beside its ratio to the point-mass bound of the
    recipe's track, and a line under it naming the bounds.
    """
    lines = ["| recipe | runs (stages) | iterations | three flying laps (÷ bound) | race | "
             "robust success, mean (÷ bound) | card | commit | wall time |",
             "| --- | --- | ---: | ---: | ---: | ---: | --- | --- | ---: |"]
    for r in rows:
        stages = ", ".join(f"{run.id} {run.stage_name}" for run in r.runs)
        robust = ("—" if r.robust_success is None
                  else f"{100 * r.robust_success:.1f} %, {_with_ratio(r.robust_mean_s, r.bound_s)}")
        lines.append(f"| `{_experiment(r.experiment)}` | {stages} | {r.iterations} | "
                     f"{_with_ratio(r.flying_s, r.bound_s)} | {_s(r.race_s)} | {robust} | {r.device_name} | "
                     f"{r.commit} | {r.wall_s / 60:.1f} min |")
    note = bounds_note({r.track: r.bound_s for r in rows})
    return "\n".join(lines) + "\n" + (f"\n{note}\n" if note else "")
