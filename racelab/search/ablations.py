"""Run (or reuse) the ablation variants, K seeds each, through the run store: the trainings behind
`platform report ablations` (racelab.report.build renders them from the store).

The runs are owned by "report:ablations" (the embedded worker performs only them). Interrupted (Ctrl-C),
the runs that had not finished are cancelled; the next `platform report ablations` queues them again.
"""

from __future__ import annotations

from pathlib import Path

from racelab.config import resolve
from racelab.runs import FINAL, Run, RunStore
from racelab.runs.progress import RunProgress, batch_eta_s, format_duration
from racelab.runs.store import INTERRUPTED
from racelab.search.ablation_study import ablation_variants
from racelab.search.driver import RunDriver
from racelab.search.study import apply_preset, base_config, check_device, load_study
from racelab.tasks.tracks import check_track

#: Ablations share the budgets of the reward_weights study (quick: 2 CPU cores; full: the seed's, on a GPU).
BUDGET_STUDY = "reward_weights"
#: The owner of the ablation runs in the run store.
OWNER = "report:ablations"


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
) -> tuple[dict[str, list[Run]], dict]:
    """Queue the runs of every variant × seed that have not succeeded yet, perform them with an embedded
    worker, and return the finished runs by variant (with the evaluation used). The variants are those of
    experiments/studies/ablations.yaml (`ablation_variants`).
    """
    spec, preset_overrides = apply_preset(load_study(BUDGET_STUDY)[0], preset)
    preset_overrides.update(overrides or {})
    if device is not None:
        preset_overrides["train.device"] = device
    base = base_config(spec)
    existing, _ = store.list(study="ablations", limit=100000)
    wanted: dict[str, list[int]] = {}
    for variant in ablation_variants():
        cfg = resolve({**variant.overrides, **preset_overrides}, base)
        check_track(cfg)
        check_device(cfg.train.device, "train.device")
        slug = variant.name.replace(" ", "_")
        ids = []
        for seed in range(seeds):
            name = f"ablation-{slug}-{preset or 'default'}-s{seed}"
            config = {**cfg.model_dump(mode="json")}
            config["name"] = name
            config["train"]["seed"] = seed
            same = [r for r in existing if r.name == name and r.config == config]
            done = [r for r in same if r.status == "succeeded"]
            if done:
                ids.append(done[0].id)
                continue
            stopped = [r for r in same if r.status == "cancelled" and (r.error or "").startswith(INTERRUPTED)]
            if stopped and store.requeue_interrupted([stopped[-1].id], OWNER):
                ids.append(stopped[-1].id)  # goes on from its last checkpoint
                continue
            run = store.create_run(
                name=name,
                config=config,
                seed=seed,
                experiment=spec.base,
                study="ablations",
                device=cfg.train.device,
                evaluation=spec.evaluation.model_dump(),
                owner=OWNER,
            )
            ids.append(run.id)
        wanted[variant.name] = ids
    all_ids = [i for ids in wanted.values() for i in ids]
    labels = {i: f"{variant} s{k}" for variant, ids in wanted.items() for k, i in enumerate(ids)}
    driver = RunDriver(store, owner=OWNER, name="report:ablations", title="ablations", slots=slots,
                       workspace=workspace, poll_s=poll_s)
    runs: list[Run] = []

    def settle() -> bool:
        runs[:] = [store.get(i) for i in all_ids]
        return all(r.status in FINAL for r in runs)

    def show(progress: RunProgress) -> None:
        progress.update(runs, labels, header=ablation_header(runs, slots))

    with driver.running(what="ablation run(s)", stopped="the report was stopped", again="go on", run_ids=all_ids):
        driver.wait(settle, show=show)
    return {k: [store.get(i) for i in ids] for k, ids in wanted.items()}, spec.evaluation.model_dump()


def ablation_header(runs: list[Run], slots: int = 1) -> str:
    """The batch's place: run k of n (k: the first run not finished), with the ETA of the whole batch."""
    finished = sum(r.status in FINAL for r in runs)
    eta = batch_eta_s(runs, slots)
    return (f"run {min(finished + 1, len(runs))} of {len(runs)}"
            + (f", ETA {format_duration(eta)}" if eta is not None else ""))
