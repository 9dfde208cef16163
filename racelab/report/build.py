"""Builders of the HTML reports (jinja2, self-contained: plots inline, no network).

Every number in a report comes from runs in the run store; each table row names its runs with their
seed, device and commit.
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
from racelab.run_layout import EVAL_TRAJECTORY
from racelab.runs import Run, RunStore

_ENV = jinja2.Environment(
    loader=jinja2.FileSystemLoader(Path(__file__).parent / "templates"),
    autoescape=jinja2.select_autoescape(["html", "j2"]),
    undefined=jinja2.StrictUndefined,
)

#: The ablations of the seed paper (section II) and what it says of each (sections II and V).
ABLATIONS: list[dict[str, Any]] = [
    {"name": "baseline", "change": "the paper's final reward (table I)", "overrides": {}, "claim": None},
    {
        "name": "speed bonus",
        "change": "w_speed = 1.0 (tanh(|v|/3))",
        "overrides": {"env.reward.w_speed": 1.0},
        "claim": "the speed bonus encouraged unproductive fast flight",
    },
    {
        "name": "smoothness",
        "change": "w_smooth = −0.1 (‖a_t − a_{t−1}‖²)",
        "overrides": {"env.reward.w_smooth": -0.1},
        "claim": "the smoothness penalty reduced the aggressive motions needed for the powerloop",
    },
    {
        "name": "crash penalty",
        "change": "w_crash = −1.0 per contact after 100 steps",
        "overrides": {"env.reward.w_crash": -1.0},
        "claim": "the crash penalty made the policy too conservative near gate edges",
    },
    {
        "name": "entry half-plane",
        "change": "w_entry = 20 (one-time, x_g > 0.15 m before gate 3)",
        "overrides": {"env.reward.w_entry": 20.0},
        "claim": "mid-loop resets were more effective than the entry bonus",
    },
    {
        "name": "projection progress",
        "change": "progress along the gate-to-gate segment (Song et al.)",
        "overrides": {"env.reward.progress": "projection"},
        "claim": "projection-based progress did not produce successful powerloop traversals",
    },
]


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

    from racelab.search.runner import optuna_storage
    from racelab.search.study import load_study, params_from_optuna

    spec, _ = load_study(name)
    try:
        study = optuna.load_study(study_name=name, storage=optuna_storage(store.url))
    except KeyError:
        raise FileNotFoundError(f"study {name!r} has no trials in {store.url}; run `platform search` first") from None
    runs, _ = store.list(study=name, limit=100000)
    per_trial = tables.per_trial(tables.runs_frame(runs))
    trials, values = [], []
    for t in study.get_trials(deepcopy=False):
        mine = sorted((r for r in runs if r.trial == t.number), key=lambda r: r.seed)
        row = per_trial.loc[t.number] if t.number in per_trial.index else {}
        success = tables.number(row.get("success"))
        trials.append(
            {
                "number": t.number,
                "state": trial_state(t, mine),
                "value_s": _fmt(t.value),
                "gates": _fmt(row.get("gates")),
                "time": _fmt(row.get("time_best")),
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
        best = {
            "number": b.number,
            "value": b.value,
            "params": params_from_optuna(spec, b.params),
            "run_ids": sorted(r.id for r in runs if r.trial == b.number),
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
        evaluation=spec.evaluation.model_dump(),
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


def build_ablation_report(
    store: RunStore, runs_by_variant: dict[str, list[Run]], *, budget: str, out: Path, evaluation: dict[str, Any]
) -> Path:
    """`reports/ablations.html` from finished runs of each variant."""
    by_variant = {spec["name"]: runs_by_variant.get(spec["name"], []) for spec in ABLATIONS}
    metrics = tables.run_metrics(r for runs in by_variant.values() for r in runs if r.status == "succeeded")
    runs, table = tables.per_variant(by_variant, metrics)
    rows, curves_gates = [], {}
    for spec in ABLATIONS:
        succeeded = [r for r in by_variant[spec["name"]] if r.status == "succeeded"]
        curves_gates[spec["name"]] = [metrics[r.id] for r in succeeded]
        v = table.loc[spec["name"]]
        success = tables.number(v["success"])
        rows.append(
            {
                "name": spec["name"],
                "change": spec["change"],
                "claim": spec["claim"],
                "time_mean": _fmt(v["time_mean"]),
                "time_best": _fmt(v["time_best"]),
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
    html = _ENV.get_template("ablations.html.j2").render(
        **_common("Reward ablations of the seed paper", store),
        budget=budget,
        seeds=max((len(v) for v in runs_by_variant.values()), default=0),
        evaluation=evaluation,
        variants=rows,
        gates_png=plots.training_curves(curves_gates, "Episode/gates_passed", "gates per episode"),
        reward_png=plots.training_curves(curves_gates, "mean_reward", "mean episode reward"),
        flight_png=flight_png,
        flight_caption=caption,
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

    def row(c) -> dict[str, Any]:
        res = c.run.results or {}
        refl = (res.get("reflection") or {}).get("terms", {})
        succ = res.get("success_rate")
        error = (c.run.error or "").strip()
        return {
            "sample": c.sample,
            "round": c.round,
            "run": _run_refs([c.run], out.parent)[0],
            "status": run_state(c.run),
            "objective": _fmt(c.objective),
            "time": _fmt(res.get("three_lap_time_s")),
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
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(html)
    return out
