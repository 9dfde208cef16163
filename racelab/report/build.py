"""Builders of the HTML reports (jinja2, self-contained: plots inline, no network).

Every number in a report comes from runs in the run store; each table row names its runs with their
seed, device and commit. Every three-lap time stands beside its ratio to the point-mass bound of the track
its runs flew (`racelab.report.bounds`).
"""

from __future__ import annotations

import datetime as dt
import json
import os
from pathlib import Path
from typing import Any

import jinja2

from racelab import __version__
from racelab.provenance import git_commit
from racelab.report import plots, tables
from racelab.report.bootstrap import difference_ci, format_difference
from racelab.report.bounds import bounds_note, ratio, reference_rows, runs_bound
from racelab.run_layout import EVAL_TRAJECTORY
from racelab.runs import FINAL, Run, RunStore
from racelab.runs.progress import format_duration
from racelab.search.ablation_study import ablation_variants

_ENV = jinja2.Environment(
    loader=jinja2.FileSystemLoader(Path(__file__).parent / "templates"),
    autoescape=jinja2.select_autoescape(["html", "j2"]),
    undefined=jinja2.StrictUndefined,
)

def _fmt(v: float | None, spec: str = ".2f") -> str:
    v = tables.number(v)
    return "—" if v is None else format(v, spec)


def _run_link(run: Run, out_dir: Path) -> str:
    if not run.run_dir:
        return "#"
    return os.path.relpath(run.run_dir, out_dir.resolve())


def _run_refs(runs: list[Run], out_dir: Path) -> list[dict[str, Any]]:
    return [
        {
            "id": r.id,
            "seed": r.seed,
            "device": r.device,
            "git_commit": r.git_commit or "unknown",
            "link": _run_link(r, out_dir),
        }
        for r in runs
    ]


def _common(title: str, store: RunStore) -> dict[str, Any]:
    return {
        "title": title,
        "generated": dt.datetime.now().strftime("%Y-%m-%d %H:%M"),
        "version": __version__,
        "commit": git_commit(),
        "db": store.url,
    }


def run_state(run, *, stale_s: float = 120.0) -> str:
    """A run's status as a report shows it: "interrupted" for one cancelled by an interrupted command or left
    running by a killed one (no heartbeat for `stale_s`).
    """
    import datetime as dt

    from racelab.runs.store import INTERRUPTED

    if run.status == "cancelled" and (run.error or "").startswith(INTERRUPTED):
        return "interrupted"
    if run.status == "running":
        beat = run.heartbeat_at
        if beat is None or (dt.datetime.now(dt.timezone.utc) - beat).total_seconds() >= stale_s:
            return "interrupted"
    return run.status


def trial_state(trial, runs: list, *, stale_s: float = 120.0) -> str:
    """A trial's state as the report shows it: Optuna's, but a trial Optuna still has running whose runs are
    not queued or running any more (cancelled by an interrupted search, or left by a search that was
    killed: no heartbeat for `stale_s`) is "interrupted"; the same command resumes it.
    """
    import datetime as dt

    state = trial.state.name.lower()
    if state != "running":
        return state
    now = dt.datetime.now(dt.timezone.utc)

    def live(r) -> bool:
        if r.status in ("queued", "waiting"):
            return True
        return r.status == "running" and r.heartbeat_at is not None and (now - r.heartbeat_at).total_seconds() < stale_s

    return "running" if any(live(r) for r in runs) else "interrupted"


def build_study_report(store: RunStore, name: str, out: Path) -> Path:
    """`reports/study-<name>.html`: optimisation history, importances, best parameters, runs."""
    import optuna

    from racelab.search.runner import optuna_storage, scored_run_ids, short_keys
    from racelab.search.study import load_study, params_from_optuna

    spec, _ = load_study(name)
    try:
        study = optuna.load_study(study_name=name, storage=optuna_storage(store.url))
    except KeyError:
        raise FileNotFoundError(f"study {name!r} has no trials in {store.url}; run `platform search` first") from None
    runs, _ = store.list(study=name, limit=100000)
    # A trial of a recipe is scored by each seed's last stage: its other stages' evaluations are not its result.
    by_trial: dict[int, list[Run]] = {}
    for r in runs:
        by_trial.setdefault(r.trial, []).append(r)
    scored_ids = {i for mine in by_trial.values() for i in scored_run_ids(mine)}
    per_trial = tables.per_trial(tables.runs_frame([r for r in runs if r.id in scored_ids]))
    trials, values, tracks = [], [], {}
    for t in study.get_trials(deepcopy=False):
        mine = sorted(by_trial.get(t.number, []), key=lambda r: (r.seed, r.id))
        row = per_trial.loc[t.number] if t.number in per_trial.index else {}
        success = tables.number(row.get("success"))
        track, bound = runs_bound(mine)
        if track is not None:
            tracks[track] = bound
        trials.append(
            {
                "number": t.number,
                "state": trial_state(t, mine),
                "value_s": _fmt(t.value),
                "gates": _fmt(row.get("gates")),
                "time": _fmt(row.get("time_best")),
                "ratio": ratio(tables.number(row.get("time_best")), bound),
                "success": _fmt(None if success is None else 100 * success, ".0f") + (" %" if success is not None
                                                                                     else ""),
                "runs": _run_refs(mine, out.parent),
                "params": {
                    k: (f"{v:.4g}" if isinstance(v, float) else v)
                    for k, v in params_from_optuna(spec, t.params).items()
                },
            }
        )
        if t.value is not None:
            values.append((t.number, t.value))
    importance_png, note = None, "Needs at least two completed trials with different parameters."
    complete = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    if len(complete) >= 2:
        try:
            importance_png = plots.importances(optuna.importance.get_param_importances(study))
        except (RuntimeError, ValueError) as exc:
            note = f"Not computable yet: {exc}"
    best = None
    if complete:
        b = study.best_trial
        mine = sorted(by_trial.get(b.number, []), key=lambda r: (r.seed, r.id))
        scored = [r for r in mine if r.id in scored_ids]
        times = [r.three_lap_time_s for r in scored if r.three_lap_time_s is not None]
        track, _ = runs_bound(mine)
        best = {
            "number": b.number,
            "value": b.value,
            "params": params_from_optuna(spec, b.params),
            "run_ids": [r.id for r in mine],
            # each seed's runs in order, with their recipe stage: the lineage of the trial's policies
            "lineage": [" → ".join(f"run {r.id}" + (f" ({r.stage['name']})" if r.stage else "")
                                   for r in mine if r.seed == seed) + f" (seed {seed})"
                        for seed in sorted({r.seed for r in mine})],
            "references": reference_rows(
                track, min(times) if times else None,
                f"best trial {b.number} ({(scored[0].evaluation or {}).get('protocol', 'flying') if scored else '—'} "
                "evaluation)") if track else [],
        }
    html = _ENV.get_template("study.html.j2").render(
        **_common(f"Study {name}", store),
        description=spec.description,
        best=best,
        trials=trials,
        history_png=plots.history(values),
        importance_png=importance_png,
        importance_note=note,
        param_names=list(spec.space),
        param_labels=short_keys(list(spec.space)),
        evaluation=spec.evaluation.model_dump(),
        bounds_note=bounds_note(tracks),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(html)
    return out


def _compare(variant: dict[str, Any], base: dict[str, Any]) -> str | None:
    """One sentence per ablation: the paper's claim against what these runs measured."""
    if variant["claim"] is None:
        return None

    def score(v):  # completed laps first, then gates
        return (v["success_raw"] or 0.0, v["gates_raw"] or 0.0, -(v["time_raw"] or 1e9))

    worse = score(variant) < score(base)
    measured = (
        f"success {variant['success']} vs {base['success']} for the baseline, gates per episode "
        f"{variant['gates']} vs {base['gates']}, best three laps {variant['time_best']} vs {base['time_best']} s"
    )
    verdict = (
        "consistent with the claim (it did worse than the baseline)"
        if worse
        else "not borne out here (it did at least as well as the baseline)"
    )
    return f"{variant['name']}: the paper says {variant['claim']}. Measured: {measured} — {verdict}."


def _differences(succeeded: dict[str, list[Run]]) -> list[dict[str, Any]]:
    """Each variant against the first (the baseline): the difference of the means over seeds of the
    three-lap time, the success rate and the gates passed, each with its 95 % stratified bootstrap interval
    (`racelab.report.bootstrap`); a run without three laps has no time and counts in success and gates only.
    """
    names = list(succeeded)
    base = succeeded[names[0]]
    rows = []
    for name in names[1:]:
        mine = succeeded[name]
        time = difference_ci([r.three_lap_time_s for r in mine], [r.three_lap_time_s for r in base])
        success = difference_ci([r.success_rate for r in mine], [r.success_rate for r in base])
        gates = difference_ci([r.gates_passed for r in mine], [r.gates_passed for r in base])
        rows.append({
            "name": name,
            "baseline": names[0],
            "seeds": f"{len(mine)} vs {len(base)}",
            "time": format_difference(time),
            "time_seeds": f"{time.n_variant} vs {time.n_baseline}",
            "has_time": time.estimate is not None,
            "success": format_difference(success, "+.0f", scale=100.0),
            "gates": format_difference(gates),
        })
    return rows


def _training(runs: list[Run], metrics: dict[int, Any]) -> str:
    """How the report's runs were trained, in words: as a population or one by one, on which card, and the
    wall time by the store's times (`tables.wall_time_s`).
    """
    finished = [r for r in runs if r.finished_at is not None]
    if not finished:
        return "no run has finished."
    groups: dict[int, int] = {}
    for r in finished:
        if r.group_id is not None:
            groups[r.group_id] = groups.get(r.group_id, 0) + 1
    alone = sum(r.group_id is None for r in finished)
    how = []
    if groups:
        how.append(("as one population" if len(groups) == 1 else f"as {len(groups)} populations") + " ("
                   + ", ".join(f"group {g}: {n} member(s) in one process" for g, n in sorted(groups.items())) + ")")
    if alone:
        how.append(f"{alone} one by one, each in its own process" if groups else "one by one, each in its own process")
    named = {((r.results or {}).get("train") or {}).get("device_name") for r in finished} - {None}
    cards = sorted(named) or sorted({r.device for r in finished})  # a run that failed names no card
    wall, before = tables.wall_time_s(finished, metrics)
    resumed = (f"; {format_duration(before)} of it trained before a resume from checkpoints, by the runs' "
               "metrics.csv" if before > 0 else "")
    return (f"{len(finished)} run(s) trained {' and '.join(how)} on {', '.join(cards)}; wall time "
            f"{format_duration(wall)} (training and evaluation, from the runs' start and end in the run store"
            f"{resumed}).")


def build_ablation_report(
    store: RunStore, runs_by_variant: dict[str, list[Run]], *, budget: str, out: Path, evaluation: dict[str, Any]
) -> Path:
    """`reports/ablations.html` from finished runs of each variant (experiments/studies/ablations.yaml): the
    variants' numbers, each variant against the baseline with 95 % intervals over seeds, how the runs were
    trained and their wall time.
    """
    variants = ablation_variants()
    by_variant = {spec.name: runs_by_variant.get(spec.name, []) for spec in variants}
    every = [r for runs in by_variant.values() for r in runs]
    metrics = tables.run_metrics(r for r in every if r.status in FINAL)
    runs, table = tables.per_variant(by_variant, metrics)
    rows, curves_gates, tracks = [], {}, {}
    for spec in variants:
        succeeded = [r for r in by_variant[spec.name] if r.status == "succeeded"]
        curves_gates[spec.name] = [metrics[r.id] for r in succeeded]
        v = table.loc[spec.name]
        success = tables.number(v["success"])
        track, bound = runs_bound(succeeded)
        if track is not None:
            tracks[track] = bound
        rows.append(
            {
                "name": spec.name,
                "change": spec.change,
                "claim": spec.claim,
                "time_mean": _fmt(v["time_mean"]),
                "time_best": _fmt(v["time_best"]),
                "ratio_mean": ratio(tables.number(v["time_mean"]), bound),
                "ratio_best": ratio(tables.number(v["time_best"]), bound),
                "time_raw": tables.number(v["time_best"]),
                "success": (_fmt(100 * success, ".0f") + " %") if success is not None else "—",
                "success_raw": success,
                "gates": _fmt(v["gates"]),
                "gates_raw": tables.number(v["gates"]),
                "eval_gates": _fmt(v["eval_gates"]),
                "runs": _run_refs(succeeded, out.parent),
            }
        )
    base = rows[0]
    for row in rows:
        row["sentence"] = _compare(row, base)
    flight_png, caption = None, ""
    best_id = tables.best_run(runs)
    best_run = next((r for rs in by_variant.values() for r in rs if r.id == best_id), None)
    if best_run is not None and (Path(best_run.run_dir) / EVAL_TRAJECTORY).is_file():
        flight_png = plots.flight_views(Path(best_run.run_dir) / EVAL_TRAJECTORY)
        caption = (
            f"Run {best_run.id} ({best_run.name}, seed {best_run.seed}, {best_run.device}, commit "
            f"{best_run.git_commit or 'unknown'}): the first recorded race starts of its evaluation."
        )
    differences = _differences({spec.name: [r for r in by_variant[spec.name] if r.status == "succeeded"]
                                for spec in variants})
    html = _ENV.get_template("ablations.html.j2").render(
        **_common("Reward ablations of the seed paper", store),
        budget=budget,
        seeds=max((len(v) for v in runs_by_variant.values()), default=0),
        evaluation=evaluation,
        variants=rows,
        differences=differences,
        show_gates=any(not d["has_time"] for d in differences),
        training=_training(every, metrics),
        gates_png=plots.training_curves(curves_gates, "Episode/gates_passed", "gates per episode"),
        reward_png=plots.training_curves(curves_gates, "mean_reward", "mean episode reward"),
        flight_png=flight_png,
        flight_caption=caption,
        bounds_note=bounds_note(tracks),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(html)
    return out


def build_code_study_report(store: RunStore, name: str, out: Path) -> Path:
    """`reports/study-reward_code.html`: a reward-code search's rounds, each candidate's lap time and success,
    the best program's code and its per-term reflection plot.
    """
    from racelab.search.code_search import load_candidates, load_code_study, ranked

    spec, _ = load_code_study(name)
    candidates = load_candidates(store, spec.name)
    if not candidates:
        raise FileNotFoundError(f"study {name!r} has no candidates in {store.url}; run `platform search` first")
    ordered = [c for _, c in sorted(candidates.items())]
    best_first = ranked(ordered)
    best_id = best_first[0].run.id if best_first else None

    tracks = {}

    def row(c) -> dict[str, Any]:
        res = c.run.results or {}
        refl = (res.get("reflection") or {}).get("terms", {})
        succ = res.get("success_rate")
        error = (c.run.error or "").strip()
        track, bound = runs_bound([c.run])
        tracks[track] = bound
        return {
            "sample": c.sample,
            "round": c.round,
            "run": _run_refs([c.run], out.parent)[0],
            "status": run_state(c.run),
            "objective": _fmt(c.objective),
            "time": _fmt(res.get("three_lap_time_s")),
            "ratio": ratio(res.get("three_lap_time_s"), bound),
            "success": "—" if succ is None else f"{100 * succ:.0f} %",
            "gates": _fmt(res.get("gates_passed_mean")),
            "program": c.spec.summary() if c.spec else "(proposer code)",
            "how": c.run.origin.get("how", ""),
            "correlations": ", ".join(f"{k} {_fmt(v.get('correlation'), '+.2f')}" for k, v in refl.items()) or "—",
            "error": error.splitlines()[-1][:400] if error and c.run.status != "succeeded" else None,
        }

    rounds: dict[int, list[dict[str, Any]]] = {}
    for c in ordered:
        rounds.setdefault(c.round, []).append(row(c))
    best = None
    if best_first:
        b = best_first[0]
        reflection = (b.run.results or {}).get("reflection") or {}
        best = {**row(b), "code": b.code,
                "reflection_png": plots.reflection_terms(reflection) if reflection.get("terms") else None}
    points = [(c.run.trial if c.run.trial is not None else c.run.id, c.round, c.objective)
              for c in ordered if c.objective is not None]
    # The evaluation the runs were made with (a preset may change the study file's).
    used = sorted({json.dumps(c.run.evaluation, sort_keys=True) for c in ordered if c.run.evaluation})
    html = _ENV.get_template("code_study.html.j2").render(
        **_common(f"Study {spec.name}", store),
        description=spec.description,
        evaluation=", ".join(used) or json.dumps(spec.evaluation.model_dump()),
        candidates=len(ordered),
        rounds=[{"number": k, "candidates": v} for k, v in sorted(rounds.items())],
        best=best,
        best_id=best_id,
        history_png=plots.rounds_history(points),
        bounds_note=bounds_note(tracks),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(html)
    return out
