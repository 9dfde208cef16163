"""`platform export RUN --to DIR`: a policy folder, small enough to commit or send, from a run of the store
or a training folder (a recipe: its last stage, with the whole recipe's lineage and curve).

The folder holds:
    policy.pt               the TorchScript actor with its observation normaliser, as the run directory has it
    policy.onnx             the same actor as ONNX; its actions match policy.pt's to 1e-5 (relative beyond
                            ±1) on 1000 observations, checked before the folder is written (none otherwise)
    config.yaml             the run's resolved configuration
    train.json              the last stage's training summary (its action std lets `platform train --fork`
                            go on from the folder)
    lineage.json            the stages in order: ids, uids, parents, iterations, transitions, device, commit,
                            wall time, env steps, status, times, each stage's own three-lap time
    eval.json               the exported policy flown on the CPU, keyed by protocol (flying, race; robust
                            and payload on request), paths relative to the folder
    eval-<protocol>.npz     the flown trajectories of the one-environment protocols
    metrics-summary.csv.gz  the whole recipe's training curve (`racelab.report.metrics_summary`)
    training-curve.png      that curve plotted, the recipe's stage boundaries marked
No checkpoints: a folder is a policy and its record, not a training to resume.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from racelab.run_layout import (
    CONFIG,
    EVALUATIONS,
    LINEAGE,
    METRICS_SUMMARY,
    POLICY,
    POLICY_ONNX,
    RESULT,
    REWARD_PROGRAM,
    RUN_SPEC,
    TRAIN_SUMMARY,
    TRAINING_CURVE,
    by_iteration,
    evaluation_trajectory,
)
from racelab.runs.store import DEFAULT_DB_ENV, Run, RunRow, RunStore, default_workspace

DEFAULT_PROTOCOLS = ("flying", "race")
#: Trajectory files above this size are left out of the folder (a folder stays small).
MAX_NPZ_BYTES = 100 * 1024


@dataclass
class Stage:
    """One run of the lineage: its store row (None when the store is not at hand) and its directory."""

    run: Run | None
    run_dir: Path


def _sqlite_file(url: str) -> Path | None:
    if url.startswith("sqlite:///") and url != "sqlite://":
        return Path(url[len("sqlite:///"):])
    return None


def open_store(url: str | None, *, required: bool) -> RunStore | None:
    """The store at `url` (default: $RACELAB_DB_URL, else the workspace's racelab.db). Without `required`, a
    SQLite file that does not exist (a training folder made on another machine) gives None instead of a new
    empty database.
    """
    if url is None:
        url = os.environ.get(DEFAULT_DB_ENV) or f"sqlite:///{default_workspace() / 'racelab.db'}"
    path = _sqlite_file(url)
    if path is not None and not path.is_file():
        if required:
            raise FileNotFoundError(f"no run store at {url}")
        return None
    return RunStore(url)


def run_by_dir(store: RunStore, run_dir: Path) -> Run | None:
    """The run whose recorded run directory is `run_dir`, if the store has one."""
    from sqlalchemy import select

    with store.session() as s:
        row = s.scalars(select(RunRow).where(RunRow.run_dir == str(run_dir.resolve())).order_by(RunRow.id.desc())
                        .limit(1)).first()
        return Run.of(row) if row else None


def ancestors(store: RunStore, run: Run) -> list[Run]:
    """`run` and the runs it goes on from (parent_id), first stage first."""
    chain = [run]
    seen = {run.id}
    while chain[0].parent_id is not None and chain[0].parent_id not in seen:
        parent = store.get(chain[0].parent_id)
        if parent is None:
            break
        seen.add(parent.id)
        chain.insert(0, parent)
    return chain


def resolve_source(source: str | Path, db: str | None = None) -> tuple[list[Stage], RunStore | None]:
    """The lineage (stages in order, the exported run last) of `source`: a run id of the store `db`, a
    training folder with recipe.json (its last stage), or a run directory (found in the store by its path
    where the store has it).
    """
    path = Path(source)
    if path.is_dir():
        from racelab.runs.foreground import read_recipe_file

        record = read_recipe_file(path)
        if record is not None:
            store = open_store(db or record.get("db"), required=db is not None)
            dirs = {int(k): Path(v) for k, v in (record.get("dirs") or {}).items()}
            ids = [int(i) for i in record["runs"]]
            if store is not None and (last := store.get(ids[-1])) is not None:
                return [Stage(r, Path(r.run_dir) if r.run_dir else dirs.get(r.id, path))
                        for r in ancestors(store, last)], store
            # The store is not here (the folder came from another machine): the folder's own files.
            return [Stage(None, _local_stage_dir(path, dirs.get(i))) for i in ids], None
        # A stage's directory in a training folder: the folder's recipe.json names the store.
        parent = read_recipe_file(path.resolve().parent)
        store = open_store(db or (parent or {}).get("db"), required=db is not None)
        run = run_by_dir(store, path) if store is not None else None
        if run is not None:
            return [Stage(r, Path(r.run_dir)) for r in ancestors(store, run)], store
        return [Stage(None, path)], store
    try:
        run_id = int(str(source))
    except ValueError:
        raise FileNotFoundError(f"{source}: neither a run directory, a training folder nor a run id") from None
    store = open_store(db, required=True)
    run = store.get(run_id)
    if run is None:
        raise FileNotFoundError(f"no run {run_id} in {store.url}")
    if not run.run_dir:
        raise FileNotFoundError(f"run {run_id} has no run directory yet (status {run.status})")
    return [Stage(r, Path(r.run_dir)) for r in ancestors(store, run)], store


def _local_stage_dir(folder: Path, recorded: Path | None) -> Path:
    """Where a training folder's stage is: the folder of its recorded name in `folder` (the training folder
    may have been moved or copied from another machine), else as recorded; a single run's is the folder.
    """
    if recorded is None:
        return folder
    if (folder / recorded.name).is_dir():
        return folder / recorded.name
    return recorded if recorded.is_dir() else folder


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except json.JSONDecodeError:
        return None


def _iso(value: dt.datetime | None) -> str | None:
    return value.isoformat() if value is not None else None


def stage_record(stage: Stage) -> dict[str, Any]:
    """lineage.json's entry of one stage (store row first, the run directory's files where it has none)."""
    run, folder = stage.run, stage.run_dir
    spec = _read_json(folder / RUN_SPEC) or {}
    trained = ((run.results or {}).get("train") if run is not None else None) or _read_json(folder / TRAIN_SUMMARY) \
        or {}
    result = (run.results if run is not None else None) or _read_json(folder / RESULT) or {}
    st = (run.stage if run is not None else spec.get("stage")) or {}
    config = (run.config if run is not None else spec.get("config")) or {}
    iterations = (config.get("train") or {}).get("iterations") or trained.get("iterations")
    record: dict[str, Any] = {
        "run_id": run.id if run is not None else spec.get("id"),
        "uid": run.uid if run is not None else None,
        "name": run.name if run is not None else (config.get("name") or trained.get("name")),
        "stage": st.get("name"),
        "index": st.get("index", 0),
        "parent_id": run.parent_id if run is not None else None,
        "root_id": run.root_id if run is not None else None,
        "start_iteration": st.get("start_iteration", trained.get("start_iteration", 0)),
        "end_iteration": st.get("end_iteration", iterations),
        "transition": st.get("transition", {}),
        "status": run.status if run is not None else ("succeeded" if (folder / RESULT).is_file() else None),
        "device": trained.get("device") or (run.device if run is not None else None),
        "device_name": trained.get("device_name"),
        "git_commit": run.git_commit if run is not None else None,
        "host": run.host if run is not None else None,
        "seed": run.seed if run is not None else spec.get("seed", trained.get("seed")),
        "wall_s": trained.get("wall_s"),
        "env_steps": trained.get("env_steps"),
        "num_envs": trained.get("num_envs") or (config.get("env") or {}).get("num_envs"),
        "created_at": _iso(run.created_at) if run is not None else None,
        "started_at": _iso(run.started_at) if run is not None else None,
        "finished_at": _iso(run.finished_at) if run is not None else None,
        "evaluation": {"protocol": result.get("protocol"), "num_envs": result.get("num_envs")} if result else None,
        "three_lap_time_s": run.three_lap_time_s if run is not None else result.get("three_lap_time_s"),
        "success_rate": run.success_rate if run is not None else result.get("success_rate"),
    }
    return record


def _curve_stages(records: Sequence[dict]) -> list[tuple[str, int]]:
    return [(r.get("stage") or r.get("name") or str(r.get("run_id")), int(r.get("start_iteration") or 0))
            for r in records] if len(records) > 1 else []


def _relative_eval(result: dict, protocol: str, npz: Path | None) -> dict:
    out = dict(result)
    out["policy"] = POLICY
    out["trajectories"] = npz.name if npz is not None else None
    return out


def export_policy_folder(source: str | Path, out: str | Path, *, db: str | None = None,
                         protocols: Sequence[str] = DEFAULT_PROTOCOLS, robust_envs: int | None = None,
                         log: Callable[[str], None] = print) -> dict[str, Any]:
    """Write the policy folder of `source` (see the module's docstring) to `out`, which must not exist or be
    empty; returns {"out", "run_id", "stages", "onnx", "eval", "files"}.

    The folder is made in a sibling temporary directory and moved into place at the end, so a failed export
    (an ONNX model that does not match policy.pt, an evaluation that fails) leaves no folder behind.
    """
    from racelab.config import load_config
    from racelab.provenance import git_commit
    from racelab.report.metrics_summary import chain_metrics, write_summary
    from racelab.report.training_curve import plot_curves
    from racelab.train.evaluate import PROTOCOLS, RANDOMIZED_PROTOCOLS, evaluate
    from racelab.train.onnx_policy import check_parity, export_onnx

    for protocol in protocols:
        if protocol not in PROTOCOLS:
            raise ValueError(f"unknown protocol {protocol!r}; choose from {', '.join(PROTOCOLS)}")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not empty: a policy folder is written whole into a new one")
    stages, store = resolve_source(source, db)
    last = stages[-1].run_dir
    for name in (POLICY, CONFIG):
        if not (last / name).is_file():
            status = stages[-1].run.status if stages[-1].run is not None else "unknown"
            raise FileNotFoundError(f"{last} holds no {name} (run status {status}): only a finished run exports")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.export-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        for name in (POLICY, CONFIG, TRAIN_SUMMARY, REWARD_PROGRAM):
            if (last / name).is_file():
                shutil.copy2(last / name, tmp / name)
        export_onnx(tmp / POLICY, tmp / POLICY_ONNX)
        parity = check_parity(tmp / POLICY, tmp / POLICY_ONNX)
        log(f"policy.onnx: actions within {parity['max_scaled_diff']:.2g}·max(1, |action|) of policy.pt's on "
            f"{parity['observations']} observations")
        records = [stage_record(s) for s in stages]
        cfg = load_config(tmp / CONFIG)
        metrics = chain_metrics([(r.get("stage") or str(r.get("run_id")), s.run_dir)
                                 for r, s in zip(records, stages, strict=True)], warn=log)
        if len(metrics):
            write_summary(metrics, tmp / METRICS_SUMMARY)
            plot_curves([(cfg.name, by_iteration(metrics))], tmp / TRAINING_CURVE, recipe_stages=_curve_stages(records),
                        title=f"{cfg.name}: {cfg.env.track}, {cfg.env.num_envs} envs"
                        + (f", {len(records)} stages" if len(records) > 1 else ""))
        evaluations: dict[str, dict] = {}
        for protocol in protocols:
            npz = tmp / evaluation_trajectory(protocol) if protocol not in RANDOMIZED_PROTOCOLS else None
            n = robust_envs if protocol in RANDOMIZED_PROTOCOLS else None
            log(f"evaluating {POLICY} on the CPU: {protocol}" + (f" ({n} envs)" if n else ""))
            result = evaluate(tmp / POLICY, protocol=protocol, num_envs=n, device="cpu",
                              trajectory_path=npz).to_dict()
            if npz is not None and npz.stat().st_size > MAX_NPZ_BYTES:
                log(f"{npz.name}: {npz.stat().st_size / 1024:.0f} KiB, left out (over {MAX_NPZ_BYTES // 1024} KiB)")
                npz.unlink()
                npz = None
            evaluations[protocol] = _relative_eval(result, protocol, npz)
        (tmp / EVALUATIONS).write_text(json.dumps(evaluations, indent=2) + "\n")
        lineage = {
            "format": 1,
            "run_id": records[-1]["run_id"],
            "uid": records[-1]["uid"],
            "root_id": records[-1]["root_id"],
            "stages": records,
            "export": {"exported_at": dt.datetime.now(dt.timezone.utc).isoformat(), "git_commit": git_commit(),
                       "onnx_parity": parity, "protocols": list(protocols)},
        }
        (tmp / LINEAGE).write_text(json.dumps(lineage, indent=2) + "\n")
        if out.exists():
            out.rmdir()
        tmp.replace(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if store is not None and stages[-1].run is not None:
        # The exported policy's evaluations join its run's results, so tables over the store show them.
        store.add_results(stages[-1].run.id, {"evaluations": evaluations})
    files = sorted(p.name for p in out.iterdir())
    size = sum(p.stat().st_size for p in out.iterdir())
    log(f"{out}: {len(files)} files, {size / 1024:.0f} KiB, run {records[-1]['run_id']} "
        f"({len(records)} stage{'s' if len(records) > 1 else ''})")
    return {"out": str(out), "run_id": records[-1]["run_id"], "stages": len(records), "onnx": parity,
            "eval": {p: evaluations[p].get("three_lap_time_s") for p in evaluations}, "files": files}
