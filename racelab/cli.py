"""The `platform` command."""

from __future__ import annotations

import json
from pathlib import Path

import typer
import yaml

app = typer.Typer(
    name="platform",
    help="racelab: batched drone-racing simulation, training, search and reports.",
    no_args_is_help=True,
    add_completion=False,
)
bench_app = typer.Typer(help="Benchmarks (numbers for docs/PERFORMANCE.md).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


@bench_app.command("sim")
def bench_sim(
    device: str = typer.Option("cpu", help="cpu or cuda (cuda:N for a given GPU)."),
    envs: int = typer.Option(4096, min=1, help="Number of environments."),
    steps: int = typer.Option(200, min=1, help="Policy steps to time (10 physics substeps each)."),
    baseline_steps: int = typer.Option(
        None, min=0, help="Policy steps of the eager-torch baseline (default min(steps, 20); 0 skips it)."
    ),
    track: str = typer.Option("powerloop", help="Track name or YAML path."),
    threads: int = typer.Option(1, min=1, help="torch CPU threads (the baseline; Warp's CPU kernel uses one)."),
    cuda_graph: bool = typer.Option(True, help="Replay the step as a captured CUDA graph."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Time the fused Warp step against a plain eager-torch step of the same model."""
    import torch

    from racelab.sim.bench import run_sim_benchmark

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise typer.BadParameter("no CUDA device is visible to torch", param_hint="--device")
    if not (device == "cpu" or device.startswith("cuda")):
        raise typer.BadParameter(f"{device!r}: expected cpu, cuda or cuda:N", param_hint="--device")
    torch.set_num_threads(threads)
    result = run_sim_benchmark(
        device=device, num_envs=envs, steps=steps, baseline_steps=baseline_steps, track=track, cuda_graph=cuda_graph
    )
    if as_json:
        typer.echo(json.dumps(result.to_dict()))
        return
    r = result
    typer.echo(f"device          {r.device} ({r.device_name}), {r.num_envs} envs, commit {r.commit}")
    typer.echo(f"warp            {r.policy_steps_per_s:14.4g} policy steps/s {r.substeps_per_s:14.4g} substeps/s")
    if r.baseline_substeps_per_s is not None:
        typer.echo(
            f"eager torch     {r.baseline_policy_steps_per_s:14.4g} policy steps/s "
            f"{r.baseline_substeps_per_s:14.4g} substeps/s"
        )
        typer.echo(f"speed-up        {r.speedup:.1f}×")


def _overrides(device: str | None, envs: int | None, iterations: int | None, seed: int | None) -> dict:
    out: dict = {}
    if device is not None:
        out["train.device"] = device
    if envs is not None:
        out["env.num_envs"] = envs
    if iterations is not None:
        out["train.iterations"] = iterations
    if seed is not None:
        out["train.seed"] = seed
    return out


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


@app.command()
def train(
    config: Path = typer.Option(Path("experiments/racing.yaml"), help="Experiment YAML."),
    device: str = typer.Option(None, help="cpu or cuda[:N] (default: the config's train.device)."),
    envs: int = typer.Option(None, min=1, help="Number of environments (env.num_envs)."),
    iterations: int = typer.Option(None, min=1, help="PPO iterations (train.iterations)."),
    seed: int = typer.Option(None, help="Seed (train.seed)."),
    run_dir: Path = typer.Option(None, help="Run directory (default runs/<name>-s<seed>)."),
    resume: Path = typer.Option(None, help="Resume the run in this directory from its last checkpoint."),
    fork: Path = typer.Option(
        None, help="Start a new run (--run-dir) from this run's last checkpoint, with its config.yaml changed "
        "by --set/--iterations/... (e.g. settling: --set ppo.desired_kl=0.01 --iterations 1650; the "
        "curriculum's progress ratio then counts against the new iteration total). A policy folder without "
        "checkpoints (experiments/policies/NAME: policy.pt alone) is forked with a new critic, trained alone "
        "for --critic-warmup iterations first."
    ),
    critic_warmup: int = typer.Option(
        None, min=0, help="With --fork: iterations that train the critic alone before the actor learns again. "
        "A policy folder's new critic gets 50 by default (on the powerloop track the restarted episodes take "
        "~65 iterations to reach their steady length: docs/RESULTS.md); a checkpoint's critic none unless "
        "given (e.g. after a change of reward weights)."
    ),
    critic_warmup_lr: float = typer.Option(
        None, help="With --fork: the learning rate of the --critic-warmup iterations (default: the rate the fork "
        "starts with; ppo.learning_rate for a policy folder's new critic), e.g. the --fork-lr the actor resumes "
        "with (docs/RESULTS.md, eighteenth session: it lowers a new critic's value loss, not to a trained one's)."
    ),
    fork_lr: float = typer.Option(
        None, help="With --fork: the learning rate the fork goes on with instead of the source's last (with "
        "--set ppo.schedule=fixed it stays there; e.g. 5e-5 to polish a settled run)."
    ),
    fork_std_scale: float = typer.Option(
        None, help="With --fork: multiply the action std the fork starts from (each action's) by this, e.g. 0.5 "
        "to train on with less exploration noise."
    ),
    eval_interval: int = typer.Option(
        None, min=0, help="Evaluate every N iterations and keep the best as policy_best.pt (train.eval_interval)."
    ),
    set_: list[str] = typer.Option(
        None, "--set", help="Override one config key, KEY=VALUE with a dotted key and a YAML value, e.g. "
        "--set env.reward.w_time=-0.2 (repeatable; not with --resume)."
    ),
) -> None:
    """Train a racing policy with rsl-rl-lib's PPO; checkpoints, metrics and TensorBoard logs in the run dir."""
    from racelab.config import ConfigError, load_config
    from racelab.train.trainer import fork_run
    from racelab.train.trainer import train as run_training

    overrides = _overrides(device, envs, iterations, seed)
    if eval_interval is not None:
        overrides["train.eval_interval"] = eval_interval
    if set_ and resume is not None:
        _fail("--set cannot change a run being resumed (its config.yaml is the run's record); "
              "--fork it into a new --run-dir instead")
    for name, value in (("--fork-lr", fork_lr), ("--critic-warmup", critic_warmup),
                        ("--critic-warmup-lr", critic_warmup_lr), ("--fork-std-scale", fork_std_scale)):
        if value is not None and fork is None:
            _fail(f"{name} applies to --fork only")
    if fork is not None and (resume is not None or run_dir is None):
        _fail("--fork needs a new --run-dir for the forked run (and no --resume)")
    for item in set_ or []:
        key, eq, value = item.partition("=")
        if not eq or not key:
            _fail(f"--set {item!r}: expected KEY=VALUE, e.g. env.reward.w_time=-0.2")
        try:
            overrides[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            _fail(f"--set {item!r}: the value is not valid YAML: {exc}")
    try:
        if resume is not None:
            cfg = load_config(resume / "config.yaml", overrides)
            target = resume
        elif fork is not None:
            cfg = load_config(fork / "config.yaml", overrides)
            record = fork_run(fork, run_dir, cfg, critic_warmup=critic_warmup, learning_rate=fork_lr,
                              critic_warmup_lr=critic_warmup_lr, std_scale=fork_std_scale)
            std = " ".join(f"{v:.3g}" for v in record.get("action_std", []))
            typer.echo(f"forked {fork} ({record['checkpoint']}) into {run_dir}: "
                       f"training goes on from iteration {record['iteration'] + 1}"
                       + (f" with a new critic (action std {std}, from {record['action_std_from']})"
                          if record.get("actor_only") else f" with action std {std}" if std else ""))
            target = run_dir
        else:
            cfg = load_config(config, overrides)
            target = run_dir or Path("runs") / f"{cfg.name}-s{cfg.train.seed}"
        summary = run_training(cfg, target, resume=resume is not None or fork is not None)
    except (ConfigError, FileNotFoundError, FileExistsError, RuntimeError) as exc:
        _fail(str(exc))
    typer.echo(
        f"done: {summary['iterations']} iterations in {summary['wall_s']:.1f} s "
        f"({summary['steps_per_s']:.0f} env steps/s on {summary['device_name']}); run in {target}"
    )


@app.command("eval")
def eval_policy(
    path: Path = typer.Argument(..., help="Run directory, policy folder, policy .pt file or a run's training "
                                "checkpoint (model_<k>.pt: its actor, built as the run's config.yaml says)."),
    protocol: str = typer.Option("flying", help="flying | race | robust (REFERENCE §6)."),
    envs: int = typer.Option(None, min=1, help="Environments (default 1; robust 1000)."),
    seed: int = typer.Option(42, help="Seed of the race starts (and of the dynamics under robust)."),
    device: str = typer.Option("cpu", help="cpu or cuda[:N]."),
    trajectories: Path = typer.Option(
        None, help="Write flown positions per step (.npz); default PATH/eval-<protocol>.npz."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Fly a policy by a named lap-time protocol and print its times."""
    from racelab.config import ConfigError
    from racelab.train.evaluate import PROTOCOLS, evaluate, format_table

    if protocol not in PROTOCOLS:
        raise typer.BadParameter(f"{protocol!r}: choose one of {', '.join(PROTOCOLS)}", param_hint="--protocol")
    if trajectories is None:
        folder = path if path.is_dir() else path.parent
        trajectories = folder / f"eval-{protocol}.npz"
    try:
        result = evaluate(path, protocol=protocol, num_envs=envs, seed=seed, device=device,
                          trajectory_path=trajectories)
    except (ConfigError, FileNotFoundError, RuntimeError) as exc:
        _fail(str(exc))
    typer.echo(json.dumps(result.to_dict()) if as_json else format_table(result))


runs_app = typer.Typer(help="Runs in the run store.", no_args_is_help=True)
app.add_typer(runs_app, name="runs")


def _store(db: str | None):
    from racelab.runs import RunStore

    return RunStore(db)


@runs_app.command("list")
def runs_list(
    db: str = typer.Option(None, help="Database URL (default $RACELAB_DB_URL or runs/racelab.db)."),
    status: str = typer.Option(None, help="queued | running | succeeded | failed | cancelled."),
    study: str = typer.Option(None, help="Only runs of this study."),
    limit: int = typer.Option(50, min=1, max=1000),
) -> None:
    """List runs, newest first."""
    from racelab.runs import STATUSES

    if status is not None and status not in STATUSES:
        raise typer.BadParameter(f"{status!r}: choose one of {', '.join(STATUSES)}", param_hint="--status")
    runs, total = _store(db).list(status=status, study=study, limit=limit)
    typer.echo(f"{'id':>5}  {'status':9}  {'name':32}  {'study/trial':18}  {'3 laps':>8}  {'success':>7}  {'gates':>6}")
    for r in runs:
        st = f"{r.study}/{r.trial}" if r.study else "—"
        t = f"{r.three_lap_time_s:.2f}" if r.three_lap_time_s is not None else "—"
        sr = f"{100 * r.success_rate:.0f} %" if r.success_rate is not None else "—"
        g = f"{r.gates_passed:.2f}" if r.gates_passed is not None else "—"
        typer.echo(f"{r.id:5d}  {r.status:9}  {r.name[:32]:32}  {st[:18]:18}  {t:>8}  {sr:>7}  {g:>6}")
    typer.echo(f"{len(runs)} of {total} runs")


@runs_app.command("show")
def runs_show(run_id: int = typer.Argument(...), db: str = typer.Option(None, help="Database URL.")) -> None:
    """One run in full (JSON)."""
    store = _store(db)
    run = store.get(run_id)
    if run is None:
        _fail(f"no run {run_id} in {store.url}")
    typer.echo(store.dumps(run))


_EXECUTOR_HELP = "local (child processes of this one) or ray (Ray tasks on a Ray cluster: pip install 'racelab[ray]')."
_ADDRESS_HELP = ("With --executor ray: the Ray cluster's head, HOST:PORT (default $RAY_ADDRESS, else a cluster started "
                 "on this machine by `ray start`, else a new local one).")
_CPUS_HELP = "With --executor ray: CPUs each run's Ray task declares (default 1)."
_GPUS_HELP = ("With --executor ray: GPUs each run on a CUDA device declares (default 1; a fraction such as 0.25 puts "
              "several runs on one card).")


def _executor_options(executor: str, address: str | None, cpus_per_run: float | None,
                      gpus_per_run: float | None) -> dict:
    from racelab.runs.executor import EXECUTORS

    if executor not in EXECUTORS:
        raise typer.BadParameter(f"{executor!r}: choose one of {', '.join(EXECUTORS)}", param_hint="--executor")
    for name, value in (("--address", address), ("--cpus-per-run", cpus_per_run), ("--gpus-per-run", gpus_per_run)):
        if value is not None and executor != "ray":
            raise typer.BadParameter("only the Ray executor takes it (--executor ray)", param_hint=name)
    if executor == "local":
        return {}
    return {"executor": executor, "address": address, "cpus_per_run": cpus_per_run, "gpus_per_run": gpus_per_run}


@app.command()
def worker(
    db: str = typer.Option(None, help="Database URL (default $RACELAB_DB_URL or runs/racelab.db)."),
    slots: int = typer.Option(
        None, min=1, help="Runs at a time (default 1; with --executor ray as many as the cluster's resources hold)."
    ),
    device: str = typer.Option(None, help="Only claim runs for this device (cpu, cuda)."),
    until_idle: bool = typer.Option(False, help="Exit once no run is queued or running."),
    heartbeat_s: float = typer.Option(2.0, min=0.1, help="Seconds between heartbeats."),
    stale_s: float = typer.Option(60.0, min=1.0, help="Requeue runs whose worker sent no heartbeat for this long."),
    executor: str = typer.Option("local", help=_EXECUTOR_HELP),
    address: str = typer.Option(None, help=_ADDRESS_HELP),
    cpus_per_run: float = typer.Option(None, min=0, help=_CPUS_HELP),
    gpus_per_run: float = typer.Option(None, min=0.0001, help=_GPUS_HELP),
) -> None:
    """Perform queued runs, each in its own process (or Ray task); heartbeats, cancellation, stale-run recovery."""
    from racelab.runs.executor import ExecutorError, make_executor

    options = _executor_options(executor, address, cpus_per_run, gpus_per_run)
    if slots is None and executor == "local":
        slots = 1
    try:
        w = make_executor(_store(db), slots=slots, device=device, heartbeat_s=heartbeat_s, stale_s=stale_s, **options)
    except ExecutorError as exc:
        _fail(str(exc))
    typer.echo(f"worker {w.name}: {w.describe()}, database {w.store.url}, runs in {w.workspace}")
    try:
        w.serve(until_idle=until_idle)
    except KeyboardInterrupt:
        w.stop()
        w.serve()
    finally:
        w.close()


@app.command()
def search(
    study: str = typer.Option(..., help="Study name (experiments/studies) or YAML path."),
    trials: int = typer.Option(None, min=1, help="Optuna studies: finished trials to reach (default: the study's)."),
    rounds: int = typer.Option(None, min=1, help="Reward-code studies: rounds (default: the study's or preset's)."),
    samples: int = typer.Option(None, min=1, help="Reward-code studies: candidates per round."),
    proposer: str = typer.Option(
        None, help="Reward-code studies: a command that reads the reward reflection as JSON on stdin and writes a "
        "reward module on stdout (instead of the templates)."
    ),
    proposer_timeout: float = typer.Option(
        None, min=1, help="Reward-code studies: seconds the proposer may take (default: the study's)."
    ),
    preset: str = typer.Option(None, help="Budget preset of the study (quick, full)."),
    db: str = typer.Option(None, help="Database URL for runs and the Optuna study."),
    device: str = typer.Option(None, help="Override train.device of every run."),
    slots: int = typer.Option(1, min=1, help="Trials (candidates) at a time (embedded worker slots)."),
    no_worker: bool = typer.Option(False, help="Only queue runs; separate `platform worker`s perform them."),
    output: Path = typer.Option(None, help="Where to write the best configuration (default experiments/generated)."),
    executor: str = typer.Option("local", help="The embedded worker's executor: " + _EXECUTOR_HELP),
    address: str = typer.Option(None, help=_ADDRESS_HELP),
    cpus_per_run: float = typer.Option(None, min=0, help=_CPUS_HELP),
    gpus_per_run: float = typer.Option(None, min=0.0001, help=_GPUS_HELP),
) -> None:
    """Run (or resume) a study: an Optuna study over reward weights or curricula, or a reward-code search
    (Eureka-style, `--study reward_code`); writes the best configuration as YAML.
    """
    from racelab.config import ConfigError
    from racelab.runs.executor import ExecutorError
    from racelab.search.study import find_study, load_study, study_kind

    options = _executor_options(executor, address, cpus_per_run, gpus_per_run)
    if no_worker and options:
        raise typer.BadParameter("--no-worker runs no executor here", param_hint="--executor")
    try:
        kind = study_kind(find_study(study))
        if kind == "reward_code":
            from racelab.search.code_search import load_code_study, run_code_search

            if trials is not None:
                raise typer.BadParameter("a reward-code study counts rounds and samples", param_hint="--trials")
            spec, _ = load_code_study(study)
            run_code_search(spec, store=_store(db), preset=preset, rounds=rounds, samples=samples, proposer=proposer,
                            proposer_timeout_s=proposer_timeout, device=device, slots=slots,
                            embedded_worker=not no_worker, output=output, executor=options)
            return
        for name, value in (("--rounds", rounds), ("--samples", samples), ("--proposer", proposer),
                            ("--proposer-timeout", proposer_timeout)):
            if value is not None:
                raise typer.BadParameter("only reward-code studies take it", param_hint=name)
        from racelab.search.runner import run_search

        spec, _ = load_study(study)
        run_search(spec, store=_store(db), preset=preset, trials=trials, device=device, slots=slots,
                   embedded_worker=not no_worker, output=output, executor=options)
    except (ConfigError, ExecutorError) as exc:
        _fail(str(exc))


report_app = typer.Typer(help="HTML reports (reports/).", no_args_is_help=True)
app.add_typer(report_app, name="report")


@report_app.command("ablations")
def report_ablations(
    preset: str = typer.Option("quick", help="Budget: quick (2 CPU cores) or full (the seed's, on a GPU)."),
    seeds: int = typer.Option(1, min=1, help="Seeds per variant."),
    db: str = typer.Option(None, help="Database URL."),
    device: str = typer.Option(None, help="Override train.device."),
    slots: int = typer.Option(1, min=1, help="Runs at a time."),
    out: Path = typer.Option(Path("reports/ablations.html"), help="Output file."),
) -> None:
    """Run (or reuse) the baseline and the paper's ablations, then render reports/ablations.html."""
    from racelab.config import ConfigError
    from racelab.report.ablations import ablation_runs
    from racelab.report.build import build_ablation_report

    store = _store(db)
    try:
        runs, evaluation = ablation_runs(store, preset=preset, seeds=seeds, device=device, slots=slots)
    except ConfigError as exc:
        _fail(str(exc))
    first = next(iter(runs.values()))[0].config
    budget = (f"preset {preset}: {first['train']['iterations']} iterations × {first['env']['num_envs']} envs "
              f"({first['train']['iterations'] * first['env']['num_envs'] * first['ppo']['num_steps_per_env']:,} "
              f"env steps) per run")
    path = build_ablation_report(store, runs, budget=budget, out=out, evaluation=evaluation)
    typer.echo(f"report written to {path}")


@report_app.command("study")
def report_study(
    name: str = typer.Argument(..., help="Study name."),
    db: str = typer.Option(None, help="Database URL."),
    out: Path = typer.Option(None, help="Output file (default reports/study-<name>.html)."),
) -> None:
    """Render a study: optimisation history, parameter importances, best parameters, links to the runs; for a
    reward-code study its rounds, candidates, the best program and per-term reflection plots.
    """
    from racelab.config import ConfigError
    from racelab.report.build import build_code_study_report, build_study_report
    from racelab.search.study import find_study, study_kind

    try:
        build = build_code_study_report if study_kind(find_study(name)) == "reward_code" else build_study_report
        path = build(_store(db), name, out or Path("reports") / f"study-{name}.html")
    except (ConfigError, FileNotFoundError) as exc:
        _fail(str(exc))
    typer.echo(f"report written to {path}")


_LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1"}


@app.command()
def serve(
    host: str = typer.Option("127.0.0.1", help="Interface to bind."),
    port: int = typer.Option(8000, min=1, max=65535),
    workers_embedded: int = typer.Option(1, min=0, help="Slots of the worker inside the server (0: none)."),
    db: str = typer.Option(None, help="Database URL (default $RACELAB_DB_URL or runs/racelab.db)."),
    executor: str = typer.Option("local", help="The embedded worker's executor: " + _EXECUTOR_HELP),
    address: str = typer.Option(None, help=_ADDRESS_HELP),
    cpus_per_run: float = typer.Option(None, min=0, help=_CPUS_HELP),
    gpus_per_run: float = typer.Option(None, min=0.0001, help=_GPUS_HELP),
) -> None:
    """Serve the REST API (OpenAPI at /openapi.json, docs at /docs) with an embedded worker."""
    import os
    import secrets

    import uvicorn

    from racelab.api import Settings, create_app
    from racelab.runs.executor import ExecutorError

    options = _executor_options(executor, address, cpus_per_run, gpus_per_run)
    if options and workers_embedded == 0:
        raise typer.BadParameter("--workers-embedded 0 runs no executor here", param_hint="--executor")
    settings = Settings() if db is None else Settings(db_url=db)
    if not settings.token:
        if host not in _LOCAL_HOSTS:
            _fail(f"refusing to bind {host}: set RACELAB_API_TOKEN to serve beyond localhost")
        # Local use without a configured token: a fresh one per start, printed and kept in the workspace.
        settings.token = secrets.token_urlsafe(24)
        settings.workspace.mkdir(parents=True, exist_ok=True)
        token_file = settings.workspace / "api-token"
        token_file.write_text(settings.token + "\n")
        os.chmod(token_file, 0o600)
        typer.echo(f"no RACELAB_API_TOKEN set: this server's token is in {token_file}")
    try:
        api = create_app(settings, embedded_workers=workers_embedded, executor=options)
    except ExecutorError as exc:
        _fail(str(exc))
    typer.echo(f"racelab API on http://{host}:{port} (docs /docs), database {settings.db_url}, "
               f"{workers_embedded} embedded worker slot(s)" + (f" on {executor}" if options else ""))
    uvicorn.run(api, host=host, port=port, log_level="warning")


def main() -> None:
    """Entry point for `python -m racelab.cli`."""
    app()


if __name__ == "__main__":
    main()
