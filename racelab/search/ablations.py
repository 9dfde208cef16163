"""Run (or reuse) the ablation variants, K seeds each, through the run store: the trainings behind
`platform report ablations` (racelab.report.build renders them from the store).

The runs are owned by "report:ablations". A run that succeeded before (same name, same configuration) is
reused. The others train one of two ways:

- one by one: an embedded worker performs them (`--slots` at a time), each in its own process.
  Interrupted (Ctrl-C), the runs that had not finished are cancelled; the next `platform report
  ablations` queues them again and each goes on from its last checkpoint.
- as one population (`population`, the default on CUDA with the `full` preset): all of them in this
  process on one device (`racelab.runs.population`), one run per member of one group of the store, in a
  training folder `<workspace>/populations/ablations-<id>` that each member's origin names. Interrupted
  (Ctrl-C, or the process killed), the next `platform report ablations` finds the population of these
  runs and goes on from its members' checkpoints (`resume_population`) instead of queueing new runs.

Both ways give the same runs in the store (names, configurations, seeds, results), so a report reuses the
runs of either.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from racelab.config import RaceConfig, resolve
from racelab.run_layout import MEMBER_FAILURE
from racelab.runs import FINAL, Run, RunStore, default_workspace
from racelab.runs.foreground import Cancelled
from racelab.runs.population import (
    FOLDER_KEY,
    member_dir,
    perform_population_here,
    population_folder,
    queue_population,
    read_population_file,
    resume_population,
)
from racelab.runs.progress import RunProgress, batch_eta_s, format_duration
from racelab.runs.store import INTERRUPTED
from racelab.search.ablation_study import ablation_variants
from racelab.search.driver import RunDriver
from racelab.search.study import apply_preset, base_config, check_device, load_study, populations_by_default
from racelab.tasks.tracks import check_track
from racelab.train.population.members import check_members

#: Ablations share the budgets of the reward_weights study (quick: 2 CPU cores; full: the seed's, on a GPU).
BUDGET_STUDY = "reward_weights"
#: The owner of the ablation runs in the run store.
OWNER = "report:ablations"
#: Seconds between two progress lines of a population's training.
PROGRESS_S = 30.0


@dataclass(frozen=True)
class Planned:
    """One run the report needs: variant × seed."""

    variant: str
    seed: int
    name: str
    config: dict
    """The resolved configuration as the store holds it (`RaceConfig.model_dump(mode="json")`)."""

    def same(self, run: Run) -> bool:
        """Whether `run` is this run (same name and configuration)."""
        return run.name == self.name and run.config == self.config


def plan_runs(*, preset: str | None, seeds: int, device: str | None = None,
              overrides: dict | None = None) -> tuple[list[Planned], dict, str]:
    """The runs of every variant × seed (variant by variant), the evaluation and the base experiment."""
    spec, preset_overrides = apply_preset(load_study(BUDGET_STUDY)[0], preset)
    preset_overrides.update(overrides or {})
    if device is not None:
        preset_overrides["train.device"] = device
    base = base_config(spec)
    planned = []
    for variant in ablation_variants():
        cfg = resolve({**variant.overrides, **preset_overrides}, base)
        check_track(cfg)
        check_device(cfg.train.device, "train.device")
        slug = variant.name.replace(" ", "_")
        for seed in range(seeds):
            config = {**cfg.model_dump(mode="json")}
            config["name"] = f"ablation-{slug}-{preset or 'default'}-s{seed}"
            config["train"]["seed"] = seed
            planned.append(Planned(variant.name, seed, config["name"], config))
    return planned, spec.evaluation.model_dump(), spec.base




def ablation_runs(
    store: RunStore,
    *,
    preset: str | None,
    seeds: int,
    device: str | None = None,
    slots: int = 1,
    workspace: Path | None = None,
    poll_s: float = 2.0,
    overrides: dict | None = None,
    population: bool | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[dict[str, list[Run]], dict]:
    """Reuse the runs of every variant × seed that succeeded, train the others, and return the runs by
    variant (in seed order) with the evaluation used. The variants are those of
    experiments/studies/ablations.yaml (`ablation_variants`).

    `population`: train them as one population in this process (None: `populations_by_default`); otherwise
    one by one with an embedded worker, `slots` at a time. `log` prints a population's progress (default:
    stdout, a line every `PROGRESS_S` s).
    """
    planned, evaluation, experiment = plan_runs(preset=preset, seeds=seeds, device=device, overrides=overrides)
    if population is None:  # the default only where the runs would otherwise train one at a time
        population = slots == 1 and populations_by_default(preset, RaceConfig.model_validate(planned[0].config))
    if population and slots != 1:
        raise ValueError("--slots: a population trains all its runs in one process; pass --no-population to "
                         "train them --slots at a time")
    existing = sorted(store.list(study="ablations", limit=100000)[0], key=lambda r: r.id)
    ids: dict[int, int] = {}  # planned index → run id
    for k, p in enumerate(planned):
        done = [r for r in existing if p.same(r) and r.status == "succeeded"]
        if done:
            ids[k] = done[0].id
    todo = [k for k in range(len(planned)) if k not in ids]
    if todo and population:
        ids.update(_train_population(store, planned, todo, existing, experiment=experiment, evaluation=evaluation,
                                     workspace=workspace, log=log or _every(PROGRESS_S)))
    elif todo:
        ids.update(_train_one_by_one(store, planned, todo, existing, experiment=experiment, evaluation=evaluation,
                                     slots=slots, workspace=workspace, poll_s=poll_s))
    by_variant: dict[str, list[Run]] = {}
    for k, p in enumerate(planned):
        by_variant.setdefault(p.variant, []).append(store.get(ids[k]))
    return by_variant, evaluation


def _train_one_by_one(store: RunStore, planned: list[Planned], todo: list[int], existing: list[Run], *,
                      experiment: str, evaluation: dict, slots: int, workspace: Path | None,
                      poll_s: float) -> dict[int, int]:
    """Queue the runs of `todo` (or again the ones an interrupted report had cancelled) and perform them with
    an embedded worker; returns their ids by planned index.
    """
    ids: dict[int, int] = {}
    for k in todo:
        p = planned[k]
        # A population's member goes on in its population only (its checkpoints are in its training folder).
        stopped = [r for r in existing if p.same(r) and r.group_id is None and r.status == "cancelled"
                   and (r.error or "").startswith(INTERRUPTED)]
        if stopped and store.requeue_interrupted([stopped[-1].id], OWNER):
            ids[k] = stopped[-1].id  # goes on from its last checkpoint
            continue
        run = store.create_run(name=p.name, config=p.config, seed=p.seed, experiment=experiment, study="ablations",
                               device=p.config["train"]["device"], evaluation=evaluation, owner=OWNER)
        ids[k] = run.id
    run_ids = [ids[k] for k in todo]
    labels = {ids[k]: f"{planned[k].variant} s{planned[k].seed}" for k in todo}
    driver = RunDriver(store, owner=OWNER, name="report:ablations", title="ablations", slots=slots,
                       workspace=workspace, poll_s=poll_s)
    runs: list[Run] = []

    def settle() -> bool:
        runs[:] = [store.get(i) for i in run_ids]
        return all(r.status in FINAL for r in runs)

    def show(progress: RunProgress) -> None:
        progress.update(runs, labels, header=ablation_header(runs, slots))

    with driver.running(what="ablation run(s)", stopped="the report was stopped", again="go on", run_ids=run_ids):
        driver.wait(settle, show=show)
    return ids


def _resumable(run: Run, record: dict) -> bool:
    """Whether `resume_population` queues this member again: it stopped without finishing (not succeeded,
    not failed by its own NaN and not cancelled on request, which stay so).
    """
    if run.status == "succeeded":
        return False
    if run.status == "cancelled":
        return (run.error or "").startswith(INTERRUPTED)
    return run.status != "failed" or not (Path(record["dirs"][str(run.id)]) / MEMBER_FAILURE).is_file()


def _earlier_populations(store: RunStore, planned: list[Planned], todo: list[int],
                         existing: list[Run]) -> dict[Path, dict[int, int]]:
    """The training folders of populations of these runs that did not finish, newest first, each with the
    planned runs it goes on with (planned index → run id).
    """
    found: dict[Path, dict[int, int]] = {}
    for k in todo:
        for run in reversed(existing):
            if (run.group_id is None or run.owner != OWNER or FOLDER_KEY not in (run.origin or {})
                    or not planned[k].same(run)):
                continue
            # Its record is written again from the store if the report stopped before writing it.
            folder = population_folder(store, store.group_of(run.group_id))
            record = read_population_file(folder)
            if record is None or record.get("group_id") != run.group_id or not _resumable(run, record):
                continue
            found.setdefault(folder, {})[k] = run.id
            break
    return dict(sorted(found.items(), key=lambda item: -max(item[1].values())))


def _train_population(store: RunStore, planned: list[Planned], todo: list[int], existing: list[Run], *,
                      experiment: str, evaluation: dict, workspace: Path | None,
                      log: Callable[[str], None]) -> dict[int, int]:
    """Go on with the populations of these runs that were interrupted, then train the runs of `todo` that no
    population holds as one new population; returns their ids by planned index.

    An earlier population goes on whole: members not planned now (a report of more seeds before) train too.
    """
    root = Path(workspace or default_workspace()) / "populations"
    earlier = _earlier_populations(store, planned, todo, existing)
    ids = {k: i for held in earlier.values() for k, i in held.items()}
    fresh = [k for k in todo if k not in ids]
    if fresh:
        # The members differ only where a population allows it (reward scales, the progress measure); the
        # check says which key does not when an override breaks that, before anything is queued.
        check_members([RaceConfig.model_validate(planned[k].config) for k in fresh])
    for folder in earlier:
        resume_population(store, folder)
        _perform(store, folder, log=log, resumed=True)
    if fresh:
        folder, runs = queue_population(
            store, root, "ablations",
            [{"name": planned[k].name, "config": planned[k].config, "seed": planned[k].seed} for k in fresh],
            experiment=experiment, study="ablations", device=planned[fresh[0]].config["train"]["device"],
            evaluation=evaluation, owner=OWNER)
        ids.update({k: r.id for k, r in zip(fresh, runs, strict=True)})
        _perform(store, folder, log=log, resumed=False)
    return ids


def _perform(store: RunStore, folder: Path, *, log: Callable[[str], None], resumed: bool) -> list[Run]:
    """Train and evaluate the queued members of the population in `folder`. Interrupted (Ctrl-C, a cancel
    request), the members that had not finished are cancelled as interrupted, so that no other worker of
    the store trains them alone; the next report goes on with them from their checkpoints.
    """
    record = read_population_file(folder)
    runs = [store.get(i) for i in record["runs"]]
    queued = [r for r in runs if r.status == "queued"]
    print(f"population {folder.name}: {'going on with' if resumed else 'training'} {len(queued)} of {len(runs)} "
          f"runs ({runs[0].id}–{runs[-1].id}) in {folder}", flush=True)
    for k, r in enumerate(runs):
        if r.status == "queued":
            log(f"  {r.name}: run {r.id}, {member_dir(folder, k, r).name}")
    try:
        return perform_population_here(store, folder, log=log)
    except (KeyboardInterrupt, Cancelled) as exc:
        cancelled = store.cancel_pending(owner=OWNER, run_ids=record["runs"],
                                         reason=f"{INTERRUPTED} the report was stopped")
        print(f"\ninterrupted: population {folder.name} stopped, {len(cancelled)} run(s) not finished; run the "
              "same command again to go on from the members' last checkpoints", file=sys.stderr, flush=True)
        if isinstance(exc, Cancelled):
            raise Cancelled(f"{exc}; or run the same `platform report ablations` again") from None
        raise


def _every(seconds: float) -> Callable[[str], None]:
    """Print a population's lines, its per-iteration lines ("it …") at most one every `seconds` (and the
    last iteration's).
    """
    last = [0.0]

    def log(line: str) -> None:
        parts = line.split("|", 1)[0].split()
        if parts[:1] == ["it"] and len(parts) == 2 and "/" in parts[1]:
            done, total = parts[1].split("/", 1)
            now = time.monotonic()
            if now - last[0] < seconds and done != total:
                return
            last[0] = now
        print(line, flush=True)

    return log


def ablation_header(runs: list[Run], slots: int = 1) -> str:
    """The batch's place: run k of n (k: the first run not finished), with the ETA of the whole batch."""
    finished = sum(r.status in FINAL for r in runs)
    eta = batch_eta_s(runs, slots)
    return (f"run {min(finished + 1, len(runs))} of {len(runs)}"
            + (f", ETA {format_duration(eta)}" if eta is not None else ""))
