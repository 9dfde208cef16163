"""Run (or reuse) the ablation variants, K seeds each, through the run store."""

from __future__ import annotations

import time
from pathlib import Path

from racelab.config import resolve
from racelab.report.build import ABLATIONS
from racelab.runs import FINAL, Run, RunStore, Worker
from racelab.search.study import apply_preset, base_config, load_study

#: Ablations share the budgets of the reward_weights study (quick: 2 CPU cores; full: the seed's, on a GPU).
BUDGET_STUDY = "reward_weights"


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
    worker, and return the finished runs by variant (with the evaluation used).
    """
    spec, preset_overrides = apply_preset(load_study(BUDGET_STUDY)[0], preset)
    preset_overrides.update(overrides or {})
    if device is not None:
        preset_overrides["train.device"] = device
    base = base_config(spec)
    existing, _ = store.list(study="ablations", limit=100000)
    wanted: dict[str, list[int]] = {}
    for variant in ABLATIONS:
        cfg = resolve({**variant["overrides"], **preset_overrides}, base)
        slug = variant["name"].replace(" ", "_")
        ids = []
        for seed in range(seeds):
            name = f"ablation-{slug}-{preset or 'default'}-s{seed}"
            config = {**cfg.model_dump(mode="json")}
            config["name"] = name
            config["train"]["seed"] = seed
            done = [r for r in existing if r.name == name and r.status == "succeeded" and r.config == config]
            if done:
                ids.append(done[0].id)
                continue
            run = store.create_run(
                name=name,
                config=config,
                seed=seed,
                experiment=spec.base,
                study="ablations",
                device=cfg.train.device,
                evaluation=spec.evaluation.model_dump(),
            )
            ids.append(run.id)
        wanted[variant["name"]] = ids
    all_ids = [i for ids in wanted.values() for i in ids]
    worker = Worker(store, slots=slots, workspace=workspace, name="report:ablations")
    try:
        while not all(store.get(i).status in FINAL for i in all_ids):
            worker.poll()
            time.sleep(poll_s)
    finally:
        worker.stop()
        worker.serve()
    return {k: [store.get(i) for i in ids] for k, ids in wanted.items()}, spec.evaluation.model_dump()
