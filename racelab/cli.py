"""The `platform` command."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import typer
import yaml


class _Typer(typer.Typer):
    """typer.Typer whose commands' help is their docstring with each paragraph's lines joined: typer keeps
    the line breaks of the paragraphs after the first, which then break at odd places in a terminal.
    """

    def command(self, *args, **kwargs):
        decorate = super().command(*args, **kwargs)

        def register(f):
            if kwargs.get("help") is None and f.__doc__:
                decorate_with = super(_Typer, self).command(*args, **{**kwargs, "help": _reflow(f.__doc__)})
                return decorate_with(f)
            return decorate(f)

        return register

    def __call__(self, *args, **kwargs):
        """Run the command; a deprecated config key's warning is one `warning: ...` line on stderr."""
        with warnings.catch_warnings():
            shown = warnings.showwarning

            def show(message, category, filename, lineno, file=None, line=None):
                if category.__name__ == "DeprecatedKeyWarning":  # racelab.config's, without importing it here
                    print(f"warning: {message}", file=sys.stderr, flush=True)
                else:
                    shown(message, category, filename, lineno, file, line)

            warnings.showwarning = show
            return super().__call__(*args, **kwargs)


def _reflow(doc: str) -> str:
    """A docstring's paragraphs, each on one line (a paragraph starting with a backspace keeps its lines)."""
    import inspect

    paragraphs = inspect.cleandoc(doc).split("\n\n")
    return "\n\n".join(p if p.startswith("\b") else " ".join(p.split()) for p in paragraphs)


app = _Typer(
    name="platform",
    help="racelab: batched drone-racing simulation, training, search and reports.",
    no_args_is_help=True,
    add_completion=False,
)
bench_app = _Typer(help="Benchmarks (numbers for docs/PERFORMANCE.md).", no_args_is_help=True)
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
    """Time the Warp step against an eager-torch step.

    The fused Warp step against a plain eager-torch step of the same model.
    """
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


@bench_app.command("train")
def bench_train(
    population: int = typer.Option(4, min=1, help="Members K of the population (and single runs to compare)."),
    envs: int = typer.Option(4096, min=1, help="Environments per member (and per single run)."),
    iterations: int = typer.Option(3, min=1, help="Iterations timed per training, after the warm-up."),
    warmup: int = typer.Option(1, min=0, help="Iterations left out first (compilation, graph capture)."),
    budget: int = typer.Option(None, min=1, help="Full-budget iterations of a trial (default train.iterations)."),
    device: str = typer.Option("cpu", help="cpu or cuda (cuda:N for a given GPU)."),
    threads: int = typer.Option(None, min=1, help="torch CPU threads (default: torch's)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Time K members as one population against K single runs.

    Full-budget trials per hour of a population of K members against K single runs trained one after
    another, both measured in this process for a few iterations and extrapolated to the budget.
    """
    import torch

    from racelab.train.population.bench import bench_population

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise typer.BadParameter("no CUDA device is visible to torch", param_hint="--device")
    if not (device == "cpu" or device.startswith("cuda")):
        raise typer.BadParameter(f"{device!r}: expected cpu, cuda or cuda:N", param_hint="--device")
    if threads is not None:
        torch.set_num_threads(threads)
    r = bench_population(population=population, envs=envs, iterations=iterations, device=device, warmup=warmup,
                         budget=budget)
    if as_json:
        typer.echo(json.dumps(r))
        return
    pop, single = r["phase_s"]["population"], r["phase_s"]["single"]
    typer.echo(f"device          {r['device']} ({r['device_name']}), commit {r['commit']}, {r['population']} × "
               f"{r['envs']} envs, {r['iterations']} iterations timed, budget {r['budget_iterations']}")
    typer.echo(f"population      {r['trials_per_hour']:10.2f} trials/h {r['steps_per_s']:12.0f} env steps/s   "
               f"collect {pop['collect_s']:.3f} s  learn {pop['learn_s']:.3f} s per iteration")
    typer.echo(f"single runs     {r['baseline_trials_per_hour']:10.2f} trials/h {r['baseline_steps_per_s']:12.0f} "
               f"env steps/s   collect {single['collect_s']:.3f} s  learn {single['learn_s']:.3f} s per iteration")
    typer.echo(f"speed-up        {r['speedup']:.2f}×")
    if "gpu_memory_per_member_mb" in r:
        typer.echo(f"GPU memory      {r['gpu_memory_per_member_mb']:.0f} MB per member")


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


def _study_presets(study: str | None = None) -> list[str]:
    """Preset names of the study files found (of one study, by name), for the help of --preset."""
    folders = [Path.cwd() / "experiments" / "studies", Path(__file__).resolve().parents[1] / "experiments" / "studies"]
    names: dict[str, None] = {}
    for folder in folders:
        for path in sorted(folder.glob("*.yaml")) if folder.is_dir() else []:
            if study is not None and path.stem != study:
                continue
            try:
                raw = yaml.safe_load(path.read_text())
            except (OSError, yaml.YAMLError):
                continue
            if isinstance(raw, dict) and isinstance(raw.get("presets"), dict):
                names.update(dict.fromkeys(raw["presets"]))
        if study is not None and names:
            break
    return list(names)


def _check_device(device: str | None) -> None:
    """--device cuda on a machine without CUDA (or a name that is no device): one line, exit 2."""
    if device is None:
        return
    from racelab.config import ConfigError
    from racelab.search.study import check_device

    try:
        check_device(device)
    except ConfigError as exc:
        _fail(str(exc))


def _parse_sets(items: list[str] | None) -> dict:
    overrides: dict = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not key:
            _fail(f"--set {item!r}: expected KEY=VALUE, e.g. env.reward.scales.time=-0.2")
        try:
            overrides[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            _fail(f"--set {item!r}: the value is not valid YAML: {exc}")
    return overrides


def _load_with_sets(path: Path, options: dict, sets: dict):
    """The config file with the command's options and --set applied; an error in a --set names the option."""
    from racelab.config import ConfigError, load_config, resolve

    cfg = load_config(path, options)
    if not sets:
        return cfg
    try:
        return resolve(sets, cfg, source="--set")
    except ConfigError as exc:
        raise ConfigError(f"--set: {exc}") from None


@app.command()
def train(
    config: Path = typer.Option(Path("experiments/racing.yaml"), help="Experiment or recipe YAML."),
    device: str = typer.Option(None, help="cpu or cuda[:N] (default: the config's train.device)."),
    envs: int = typer.Option(None, min=1, help="Number of environments (env.num_envs)."),
    iterations: int = typer.Option(None, min=1, help="PPO iterations (train.iterations; not for a recipe)."),
    seed: int = typer.Option(None, help="Seed (train.seed)."),
    run_dir: Path = typer.Option(None, help="Training folder (default runs/<name>-s<seed>)."),
    resume: Path = typer.Option(None, help="Go on with the training in this folder where it stopped."),
    db: str = typer.Option(None, help="Run store URL (default $RACELAB_DB_URL or runs/racelab.db)."),
    fork: Path = typer.Option(
        None, help="Start a new run (--run-dir) from this run's or policy folder's last checkpoint, its "
        "config.yaml changed by --set/--iterations (a policy folder's actor gets a new critic)."
    ),
    critic_warmup: int = typer.Option(
        None, min=0, help="With --fork: iterations that train the critic alone first (a policy folder: 50)."
    ),
    critic_warmup_lr: float = typer.Option(None, help="With --fork: the learning rate of those iterations."),
    fork_lr: float = typer.Option(None, help="With --fork: the learning rate to go on with."),
    fork_std_scale: float = typer.Option(None, help="With --fork: scale the action std to go on with."),
    eval_interval: int = typer.Option(
        None, min=0, help="Evaluate every N iterations and keep the best as policy_best.pt (train.eval_interval)."
    ),
    set_: list[str] = typer.Option(
        None, "--set", help="Override a config key: KEY=VALUE, dotted key, YAML value (repeatable)."
    ),
    population_config: Path = typer.Option(
        None, "--population-config", help="Train the members of this population file together in one process "
        "(one run each, one group; --set and the options apply to every member)."
    ),
) -> None:
    """Train a policy, a recipe's stages or a population with PPO.

    Trains with rsl-rl-lib's PPO; a recipe's stages run one after another, a population's members side by
    side in one process. Every stage or member is a run in the run store; the folder keeps its
    checkpoints and metrics.
    """
    from racelab.config import ConfigError
    from racelab.run_layout import CONFIG
    from racelab.runs.foreground import Cancelled

    options = _overrides(device, envs, iterations, seed)
    if eval_interval is not None:
        options["train.eval_interval"] = eval_interval
    sets = _parse_sets(set_)
    if (sets or options) and resume is not None:
        _fail("--set and the config options cannot change a training being resumed (its config.yaml is the "
              "run's record); --fork it into a new --run-dir instead")
    if population_config is not None and (fork is not None or resume is not None):
        _fail("--population-config starts a new population: --resume FOLDER goes on with one, without it")
    if population_config is not None or (resume is not None and (resume / "population.json").is_file()):
        _train_population(population_config, resume, {**options, **sets}, run_dir, db)
        return
    for name, value in (("--fork-lr", fork_lr), ("--critic-warmup", critic_warmup),
                        ("--critic-warmup-lr", critic_warmup_lr), ("--fork-std-scale", fork_std_scale)):
        if value is not None and fork is None:
            _fail(f"{name} applies to --fork only")
    if fork is not None and (resume is not None or run_dir is None):
        _fail("--fork needs a new --run-dir for the forked run (and no --resume)")
    try:
        if resume is not None:
            folder, runs, store = _resume_training(resume, db)
        elif fork is not None:
            transition = {"critic_warmup": critic_warmup, "critic_warmup_lr": critic_warmup_lr,
                          "learning_rate": fork_lr, "action_std_scale": fork_std_scale}
            folder, runs, store = _queue_training(fork / CONFIG, options, sets, run_dir, db,
                                                  fork_of=fork, transition=transition)
        else:
            folder, runs, store = _queue_training(config, options, sets, run_dir, db)
        last = _train_in_foreground(store, folder, runs)
    except Cancelled as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        typer.echo(f"\ninterrupted: run `platform train --resume {folder}` to go on from the last checkpoint",
                   err=True)
        raise typer.Exit(130) from None
    except (ConfigError, FileNotFoundError, FileExistsError, RuntimeError, ValueError) as exc:
        _fail(str(exc))
    trained = [((store.get(r.id).results or {}).get("train") or {}) for r in runs]
    wall = sum(t.get("wall_s", 0.0) for t in trained)
    steps = sum(t.get("env_steps", 0) for t in trained)
    lap = last.three_lap_time_s
    typer.echo(
        f"done: {trained[-1].get('iterations')} iterations in {wall:.1f} s ({steps / max(wall, 1e-9):.0f} env "
        f"steps/s on {trained[-1].get('device_name')}); three laps {'—' if lap is None else f'{lap:.2f} s'}; "
        f"runs {', '.join(str(r.id) for r in runs)} in {store.url}; last in {last.run_dir}"
    )


def _train_population(file: Path | None, resume: Path | None, overrides: dict, run_dir: Path | None,
                      db: str | None) -> None:
    """`platform train --population-config FILE` (or `--resume FOLDER` of one): queue the members as one
    group, train them together in the foreground, evaluate each; one line per member at the end.
    """
    from racelab.config import ConfigError
    from racelab.runs.foreground import Cancelled, read_recipe_file
    from racelab.runs.population import (
        perform_population_here,
        read_population_file,
        resume_population,
        write_population_file,
    )
    from racelab.runs.store import FOREGROUND
    from racelab.tasks.tracks import check_track
    from racelab.train.population.config import load_population

    try:
        if resume is not None:
            folder = resume
            store = _store(db or read_population_file(folder)["db"])
            resume_population(store, folder)
        else:
            name, members = load_population(file, overrides)
            check_track(members[0])
            folder = run_dir or Path("runs") / name
            if read_population_file(folder) is not None or read_recipe_file(folder) is not None:
                raise FileExistsError(f"{folder} already holds a training; use --resume {folder} or another "
                                      "--run-dir")
            store = _store(db)
            runs = store.create_population(
                members=[{"name": m.name, "config": m.model_dump(mode="json"), "seed": m.train.seed} for m in members],
                experiment=str(file), device=members[0].train.device.split(":")[0],
                owner=f"{FOREGROUND}{folder.resolve()}"[:200])
            write_population_file(folder, store, name, runs)
        runs = perform_population_here(store, folder, log=typer.echo)
    except Cancelled as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        typer.echo(f"\ninterrupted: run `platform train --resume {folder}` to go on from every member's last "
                   "checkpoint", err=True)
        raise typer.Exit(130) from None
    except (ConfigError, FileNotFoundError, FileExistsError, RuntimeError, ValueError) as exc:
        _fail(str(exc))
    for run in runs:
        lap = run.three_lap_time_s
        reason = ((run.error or "").strip().splitlines() or [""])[-1]
        outcome = (f"three laps {'—' if lap is None else f'{lap:.2f} s'}, success {100 * (run.success_rate or 0):.0f} %"
                   if run.status == "succeeded" else f"{run.status}: {reason}")
        typer.echo(f"{run.name}: run {run.id}, {outcome}; {run.run_dir}")
    typer.echo(f"done: population of {len(runs)} (group {runs[0].group_id}) in {store.url}; {folder}")


def _queue_training(config: Path, options: dict, sets: dict, run_dir: Path | None, db: str | None, *,
                    fork_of: Path | None = None, transition: dict | None = None):
    """Validate the configuration (every stage of a recipe), queue its runs and write the folder's
    recipe.json; returns (folder, runs, store).
    """
    from racelab.config import ConfigError
    from racelab.runs.foreground import read_recipe_file, write_recipe_file
    from racelab.runs.store import FOREGROUND
    from racelab.train.recipe import is_recipe, plan_recipe, store_stages
    from racelab.train.trainer import latest_checkpoint

    if fork_of is not None and not fork_of.is_dir():
        raise FileNotFoundError(f"--fork: {fork_of} is not a run directory")
    cfg = _load_with_sets(config, options, sets)
    if is_recipe(cfg) and "train.iterations" in options:
        raise ConfigError(f"--iterations: {config} is a recipe; its length is its stages' iterations "
                          "(--set train.stages.N.iterations=...)")
    if is_recipe(cfg) and fork_of is not None:
        raise ConfigError("--fork: the configuration to fork into cannot be a recipe")
    plans = plan_recipe(cfg, origin=str(config))
    from racelab.tasks.tracks import check_track

    for plan in plans:  # a bad track is one line now, not a traceback in a run directory later
        check_track(plan.config)
    folder = run_dir or Path("runs") / f"{cfg.name}-s{cfg.train.seed}"
    if read_recipe_file(folder) is not None or latest_checkpoint(folder) is not None:
        raise FileExistsError(f"{folder} already holds a training; use --resume {folder} or another --run-dir")
    if fork_of is not None and folder.exists() and any(folder.iterdir()):
        raise FileExistsError(f"--fork: {folder} is not an empty directory; a fork starts in a new one")
    if fork_of is not None and folder.resolve() == fork_of.resolve():
        raise FileExistsError("--fork: the new run needs its own --run-dir (not the source run)")
    store = _store(db)
    device = cfg.train.device.split(":")[0]
    experiment = str(config)
    owner = f"{FOREGROUND}{folder.resolve()}"[:200]
    if is_recipe(cfg):
        runs = store.create_recipe(name=cfg.name, seed=cfg.train.seed, experiment=experiment, device=device,
                                   stages=store_stages(plans), owner=owner)
    else:
        origin = None
        if fork_of is not None:
            origin = {"fork_of": str(fork_of.resolve()),
                      "transition": {k: v for k, v in (transition or {}).items() if v is not None}}
        run = store.create_run(name=cfg.name, config=cfg.model_dump(mode="json"), seed=cfg.train.seed,
                               experiment=experiment, device=device, owner=owner, origin=origin,
                               stage=None if fork_of is None else
                               {"name": "fork", "index": 0, "count": 1, "transition": origin["transition"]})
        runs = [run]
    write_recipe_file(folder, store, runs)
    return folder, runs, store


def _resume_training(folder: Path, db: str | None):
    """The runs of a training folder, the ones that did not finish queued again; (folder, runs, store)."""
    from racelab.runs.foreground import read_recipe_file

    record = read_recipe_file(folder)
    if record is None:
        raise FileNotFoundError(f"--resume: {folder} holds no recipe.json (not a training folder of "
                                "`platform train`)")
    store = _store(db or record["db"])
    runs = []
    for run_id in record["runs"]:
        run = store.get(run_id)
        if run is None:
            raise FileNotFoundError(f"--resume: run {run_id} of {folder} is not in {store.url}")
        runs.append(run)
    for run in runs:
        if run.status in ("failed", "cancelled", "running"):
            if run.status != "running":
                typer.echo(f"run {run.id} {run.stage_name or run.name} was {run.status}; trying it again")
            store.retry(run.id)
            break
        if run.status != "succeeded":
            break
    return folder, [store.get(r.id) for r in runs], store


def _train_in_foreground(store, folder: Path, runs):
    """Perform the folder's runs in order in this process; returns the last one."""
    from racelab.runs.foreground import perform_here, stage_dir

    last = None
    for run in runs:
        run = store.get(run.id)
        label = run.stage_name or run.name
        if run.status == "succeeded":
            typer.echo(f"{label}: run {run.id} already done")
            last = run
            continue
        if run.status != "queued":
            raise RuntimeError(f"run {run.id} ({label}) is {run.status}: {run.error or 'not queued'}")
        stage = run.stage or {}
        if len(runs) > 1:
            typer.echo(f"stage {stage.get('index', 0) + 1}/{len(runs)} {label}: run {run.id}, iterations "
                       f"{stage.get('start_iteration')}–{stage.get('end_iteration')}", err=False)
        last = perform_here(store, run, stage_dir(folder, run, len(runs)))
    return last


@app.command("eval")
def eval_policy(
    path: Path = typer.Argument(..., help="Run directory, policy folder, policy .pt file, a policy .onnx (of "
                                "`platform export`, run by onnxruntime) or a run's training checkpoint "
                                "(model_<k>.pt: its actor, built as the run's config.yaml says)."),
    protocol: str = typer.Option("flying", help="flying | race | robust | payload (docs/MODEL.md)."),
    envs: int = typer.Option(None, min=1, help="Environments (default 1; robust and payload 1000)."),
    seed: int = typer.Option(42, help="Seed of the race starts (and of the dynamics under robust and payload)."),
    device: str = typer.Option("cpu", help="cpu or cuda[:N]."),
    out: Path = typer.Option(
        None, help="Output folder (default runs/eval/<policy>-<protocol>; never the policy's folder)."
    ),
    trajectories: Path = typer.Option(
        None, help="Write the flown positions per step to this .npz (default OUT/eval-<protocol>.npz)."
    ),
    plot: bool = typer.Option(False, "--plot", help="Also draw the flown path (OUT/flight-<protocol>.png)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Fly a policy by a lap-time protocol and print its times.

    The outputs (trajectories, the result as JSON, with --plot the path's picture) go to --out, never into
    the policy's folder; the command prints where.
    """
    from racelab.config import ConfigError
    from racelab.run_layout import evaluation_trajectory
    from racelab.tasks.tracks import TrackError
    from racelab.train.evaluate import PROTOCOLS, evaluate, format_table, write_result

    if protocol not in PROTOCOLS:
        raise typer.BadParameter(f"{protocol!r}: choose one of {', '.join(PROTOCOLS)}", param_hint="--protocol")
    if not path.exists():
        _fail(f"{path} does not exist (expected a run directory, a policy folder or a .pt file)")
    if out is None:
        out = trajectories.parent if trajectories is not None else _eval_folder(path, protocol)
    if trajectories is None:
        trajectories = out / evaluation_trajectory(protocol)
    try:
        out.mkdir(parents=True, exist_ok=True)
        trajectories.parent.mkdir(parents=True, exist_ok=True)
        result = evaluate(path, protocol=protocol, num_envs=envs, seed=seed, device=device,
                          trajectory_path=trajectories)
        write_result(result, out / f"eval-{protocol}.json")
        picture = None
        if plot:
            from racelab.report.flight_plot import plot_flight

            picture = plot_flight(trajectories, out / f"flight-{protocol}.png",
                                  title=f"{path.name}: {protocol}, three laps "
                                  + ("—" if result.three_lap_time_s is None else f"{result.three_lap_time_s:.2f} s"))
    except (ConfigError, TrackError, FileNotFoundError, RuntimeError, OSError) as exc:
        _fail(str(exc))
    typer.echo(json.dumps(result.to_dict()) if as_json else format_table(result))
    typer.echo(f"written to {out}: {trajectories.name}, eval-{protocol}.json"
               + (f", {picture.name}" if picture else ""), err=as_json)


@app.command("export")
def export_policy(
    run: str = typer.Argument(..., help="A run id of the store (--db), a training folder with recipe.json (its "
                              "last stage) or a run directory."),
    to: Path = typer.Option(..., "--to", help="The policy folder to write (new or empty)."),
    db: str = typer.Option(None, help="Run store URL (default: a training folder's own, else $RACELAB_DB_URL or "
                           "runs/racelab.db)."),
    protocols: str = typer.Option("flying,race,robust", help="Protocols eval.json flies the policy by, on the "
                                  "CPU (robust, payload: 1000 envs, about a minute each)."),
    robust_envs: int = typer.Option(None, min=1, help="Environments of the robust and payload protocols "
                                    "(default 1000)."),
) -> None:
    """Write a policy folder (TorchScript, ONNX, evaluations).

    The folder holds policy.pt, policy.onnx (checked against it), config.yaml, lineage.json, eval.json, the
    metrics summary and the training curve.
    """
    from racelab.config import ConfigError
    from racelab.report.policy_folder import export_policy_folder
    from racelab.train.onnx_policy import OnnxMismatch

    chosen = tuple(p.strip() for p in protocols.split(",") if p.strip())
    try:
        export_policy_folder(run, to, db=db, protocols=chosen, robust_envs=robust_envs, log=typer.echo)
    except OnnxMismatch as exc:
        _fail(f"{exc}; no folder written")
    except (ConfigError, FileNotFoundError, FileExistsError, RuntimeError, ValueError) as exc:
        _fail(str(exc))


def _eval_folder(path: Path, protocol: str) -> Path:
    """Where `platform eval` writes by default: <workspace>/eval/<policy>-<protocol>."""
    from racelab.runs.store import default_workspace

    resolved = path.resolve()
    name = resolved.name if resolved.is_dir() else f"{resolved.parent.name}-{resolved.stem}"
    return default_workspace() / "eval" / f"{name}-{protocol}"


runs_app = _Typer(help="Runs in the run store.", no_args_is_help=True)
app.add_typer(runs_app, name="runs")


def _store(db: str | None):
    from racelab.runs import RunStore

    return RunStore(db)


@runs_app.command("list")
def runs_list(
    db: str = typer.Option(None, help="Database URL (default $RACELAB_DB_URL or runs/racelab.db)."),
    status: str = typer.Option(None, help="waiting | queued | running | succeeded | failed | cancelled."),
    study: str = typer.Option(None, help="Only runs of this study."),
    limit: int = typer.Option(50, min=1, max=1000),
) -> None:
    """List runs, newest first.

    A recipe's stages show with their parent and stage name.
    """
    from racelab.runs import STATUSES

    if status is not None and status not in STATUSES:
        raise typer.BadParameter(f"{status!r}: choose one of {', '.join(STATUSES)}", param_hint="--status")
    runs, total = _store(db).list(status=status, study=study, limit=limit)
    typer.echo(f"{'id':>5}  {'status':9}  {'name':28}  {'stage (parent)':18}  {'study/trial':16}  {'3 laps':>7}  "
               f"{'success':>7}")
    for r in runs:
        st = f"{r.study}/{r.trial}" if r.study else "—"
        stage = "—" if r.stage is None else (r.stage_name or "") + (f" ({r.parent_id})" if r.parent_id else "")
        t = f"{r.three_lap_time_s:.2f}" if r.three_lap_time_s is not None else "—"
        sr = f"{100 * r.success_rate:.0f} %" if r.success_rate is not None else "—"
        typer.echo(f"{r.id:5d}  {r.status:9}  {r.name[:28]:28}  {stage[:18]:18}  {st[:16]:16}  {t:>7}  {sr:>7}")
    typer.echo(f"{len(runs)} of {total} runs")


@runs_app.command("show")
def runs_show(run_id: int = typer.Argument(...), db: str = typer.Option(None, help="Database URL.")) -> None:
    """Show one run in full (JSON) with its lineage.

    The lineage: parent, children, stage, and the recipe's stages.
    """
    store = _store(db)
    run = store.get(run_id)
    if run is None:
        _fail(f"no run {run_id} in {store.url}")
    record = run.to_dict()
    record["lineage"] = store.lineage(run_id)
    typer.echo(json.dumps(record, indent=2, default=str))


@runs_app.command("export")
def runs_export(
    ids: list[int] = typer.Argument(None, help="Run ids (with --with-lineage a stage brings its whole recipe, a "
                                                "population's member its population)."),
    to: Path = typer.Option(..., "--to", help="The tar file to write (.tar, or .tar.gz to compress)."),
    db: str = typer.Option(None, help="Database URL (default $RACELAB_DB_URL or runs/racelab.db)."),
    with_lineage: bool = typer.Option(True, help="Take each run's whole recipe or population and the runs it "
                                                 "goes on from."),
    all_runs: bool = typer.Option(False, "--all", help="Every run of the store."),
    study: str = typer.Option(None, help="The runs of this study."),
    checkpoints: str = typer.Option("last", help="Checkpoints of each run directory: last | all | none."),
) -> None:
    """Write runs (rows, run directories, lineage) to a tar file.

    `platform runs import` adds them to another store.
    """
    from racelab.runs.transfer import export_runs

    try:
        done = export_runs(_store(db), to, ids or (), all_runs=all_runs, study=study, with_lineage=with_lineage,
                           checkpoints=checkpoints)
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    if done.missing_dirs:
        typer.echo(f"warning: no run directory on this machine for run(s) {', '.join(map(str, done.missing_dirs))}: "
                   "their rows only", err=True)
    typer.echo(f"{done.path}: {len(done.runs)} run(s) ({', '.join(map(str, done.runs))}), {done.files} files, "
               f"{done.bytes / 2**20:.1f} MiB")


@runs_app.command("import")
def runs_import(
    file: Path = typer.Argument(..., help="A tar file of `platform runs export`."),
    db: str = typer.Option(None, help="Database URL to import into (default $RACELAB_DB_URL or runs/racelab.db)."),
    workspace: Path = typer.Option(None, help="Where the run directories go (default $RACELAB_WORKSPACE or runs)."),
) -> None:
    """Add the runs of an export file to a store, under new ids.

    Runs it already holds (same uid) are skipped, so importing twice changes nothing.
    """
    from racelab.runs.transfer import import_runs, read_manifest

    if not file.is_file():
        _fail(f"{file}: no such file")
    try:
        read_manifest(file)  # a file that is no export (or an unsafe one) is refused before a store is made
    except ValueError as exc:
        _fail(str(exc))
    if db and db.startswith("sqlite:///") and len(db) > len("sqlite:///"):  # a new laptop store: make its folder
        Path(db[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
    try:
        done = import_runs(_store(db), file, workspace=workspace)
    except (FileExistsError, ValueError, OSError) as exc:
        _fail(str(exc))
    for source, target in done.imported.items():
        typer.echo(f"run {source} -> {target}" + (f" in {done.dirs[target]}" if target in done.dirs else ""))
    if done.skipped:
        typer.echo(f"already here (same uid): {', '.join(f'{a} (as {b})' for a, b in done.skipped.items())}")
    for source, (target, here, there) in done.behind.items():
        typer.echo(f"run {source} is {there} in the file but {here} here (as {target}): not updated, an import never "
                   f"overwrites; to take the file's, `platform runs delete {target} --files` and import again")
    typer.echo(f"imported {len(done.imported)} run(s), skipped {len(done.skipped)}")


@runs_app.command("cancel")
def runs_cancel(
    run_ids: list[int] = typer.Argument(None, metavar="ID...", help="Ids of the runs to cancel."),
    study: str = typer.Option(None, help="Every run of this study that has not finished."),
    queued: bool = typer.Option(False, "--queued", help="Every run that has not started (queued, waiting)."),
    db: str = typer.Option(None, help="Database URL (default $RACELAB_DB_URL or runs/racelab.db)."),
) -> None:
    """Cancel runs: by id, a study's, or every queued one.

    A queued or waiting run is cancelled at once; a running one is stopped by its worker (within a
    heartbeat or two).
    """
    if sum(bool(x) for x in (run_ids, study, queued)) != 1:
        _fail("name the runs to cancel: run ids, --study NAME or --queued (one of them)")
    store = _store(db)
    if queued:
        pending = [r.id for status in ("queued", "waiting") for r in store.list(status=status, limit=10**6)[0]]
        done = store.cancel_pending(run_ids=pending) if pending else []
        typer.echo(f"cancelled {len(done)} run(s) that had not started" + (f": {_ids(done)}" if done else ""))
        return
    if study:
        runs = [r for r in store.list(study=study, limit=10**6)[0] if r.status not in ("succeeded", "failed",
                                                                                         "cancelled")]
        if not runs:
            typer.echo(f"study {study!r} has no run that has not finished")
            return
        run_ids = sorted(r.id for r in runs)
    missing = [i for i in run_ids if store.get(i) is None]
    if missing:
        _fail(f"no run {_ids(missing)} in {store.url}")
    for run_id in run_ids:
        before = store.get(run_id)
        after = store.request_cancel(run_id)
        if before.status == "running":
            typer.echo(f"run {run_id}: running; its worker stops it")
        elif after.status == "cancelled" and before.status != "cancelled":
            typer.echo(f"run {run_id}: cancelled")
        else:
            typer.echo(f"run {run_id}: already {before.status}")


def _ids(ids: list[int]) -> str:
    return ", ".join(map(str, ids))


@runs_app.command("delete")
def runs_delete(
    run_ids: list[int] = typer.Argument(..., metavar="ID...", help="Ids of the runs to delete."),
    files: bool = typer.Option(False, "--files", help="Also remove their run directories."),
    db: str = typer.Option(None, help="Database URL (default $RACELAB_DB_URL or runs/racelab.db)."),
) -> None:
    """Delete runs from the store (with --files, their folders).

    A running run is refused: cancel it first (`platform runs cancel ID`).
    """
    import shutil

    store = _store(db)
    try:
        deleted = store.delete(run_ids)
    except ValueError as exc:
        _fail(str(exc))
    gone = {r.id for r in deleted}
    for run in deleted:
        note = ""
        if files and run.run_dir:
            folder = Path(run.run_dir)
            shared = [r.id for r in store.list(limit=10**6)[0] if r.id not in gone and r.run_dir
                      and (Path(r.run_dir) == folder or folder in Path(r.run_dir).parents)]
            if shared:
                note = f"; kept {folder} (run {_ids(shared)} uses it)"
            elif folder.is_dir():
                shutil.rmtree(folder)
                note = f"; removed {folder}"
        typer.echo(f"run {run.id} ({run.name}, {run.status}) deleted{note}")


_EXECUTOR_HELP = "local (child processes of this one) or ray (Ray tasks on a Ray cluster: pip install 'racelab[ray]')."
_ADDRESS_HELP = ("With --executor ray: the Ray cluster's head, HOST:PORT (default $RAY_ADDRESS, else a cluster started "
                 "on this machine by `ray start`, else a new local one).")
_CPUS_HELP = "With --executor ray: CPUs each run's Ray task declares (default 1)."
_GPUS_HELP = ("With --executor ray: GPUs each run on a CUDA device declares (default 1; a fraction such as 0.25 puts "
              "several runs on one card).")


def _executor_options(executor: str, address: str | None, cpus_per_run: float | None,
                      gpus_per_run: float | None) -> dict:
    from racelab.runs.executors import EXECUTORS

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
    """Perform queued runs, each in its own process (or Ray task).

    Serves the whole queue (any command's runs but a foreground `platform train`'s): heartbeats,
    cancellation, stale-run recovery.
    """
    from racelab.runs.executor import ExecutorError
    from racelab.runs.executors import make_executor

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
    preset: str = typer.Option(
        None, help="Budget preset of the study file (presets in the study files: "
        f"{', '.join(_study_presets()) or 'none'})."
    ),
    db: str = typer.Option(None, help="Database URL for runs and the Optuna study."),
    device: str = typer.Option(None, help="Override train.device of every run (cpu, cuda[:N])."),
    slots: int = typer.Option(1, min=1, help="Trials (candidates) at a time (embedded worker slots)."),
    embedded: bool = typer.Option(
        True, "--worker/--no-worker", help="Perform the study's runs here (--no-worker: only queue them for "
        "separate `platform worker`s)."
    ),
    output: Path = typer.Option(None, help="Where to write the best configuration (default experiments/generated)."),
    executor: str = typer.Option("local", help="The embedded worker's executor: " + _EXECUTOR_HELP),
    address: str = typer.Option(None, help=_ADDRESS_HELP),
    cpus_per_run: float = typer.Option(None, min=0, help=_CPUS_HELP),
    gpus_per_run: float = typer.Option(None, min=0.0001, help=_GPUS_HELP),
    population: int = typer.Option(
        None, min=0, help="Train K trials (reward code: K candidates of a round) at a time as one population in "
        "this process; Optuna trials are pruned by successive halving (racelab/search/population_search.py). "
        "Default: 16 (at most the trials or the round) for a preset named full on cuda, unless the study's runs are "
        "recipes; else 0 (one run at a time)."
    ),
) -> None:
    """Run or resume a study (Optuna, or a reward-code search).

    An Optuna study over reward weights or curricula, or a reward-code search (Eureka-style, `--study
    reward_code`); writes the best configuration as YAML. Its embedded worker performs only the study's own
    runs; Ctrl-C cancels those that have not finished, and the same command resumes.
    """
    from racelab.config import ConfigError, resolve
    from racelab.runs.executor import ExecutorError
    from racelab.search.study import apply_preset, base_config, default_population, find_study, load_study, study_kind
    from racelab.tasks.tracks import TrackError

    options = _executor_options(executor, address, cpus_per_run, gpus_per_run)
    if not embedded and options:
        raise typer.BadParameter("--no-worker runs no executor here", param_hint="--executor")
    if embedded:
        _check_device(device)
    try:
        kind = study_kind(find_study(study))
        if population and (not embedded or options or slots != 1):
            raise typer.BadParameter("a population trains here, in one process (no --no-worker, --executor or "
                                     "--slots)", param_hint="--population")
        if kind == "reward_code":
            from racelab.search.code_search import load_code_study, run_code_search

            if trials is not None:
                raise typer.BadParameter("a reward-code study counts rounds and samples", param_hint="--trials")
            spec, _ = load_code_study(study)
            run_code_search(spec, store=_store(db), preset=preset, rounds=rounds, samples=samples, proposer=proposer,
                            proposer_timeout_s=proposer_timeout, device=device, slots=slots,
                            embedded_worker=embedded, output=output, executor=options, population=population)
            return
        for name, value in (("--rounds", rounds), ("--samples", samples), ("--proposer", proposer),
                            ("--proposer-timeout", proposer_timeout)):
            if value is not None:
                raise typer.BadParameter("only reward-code studies take it", param_hint=name)
        from racelab.search.runner import run_search

        spec, _ = load_study(study)
        if population is None and embedded and not options and slots == 1:
            budget, overrides = apply_preset(spec, preset)
            cfg = resolve({**overrides, **({"train.device": device} if device else {})}, base_config(spec))
            population = default_population(preset, cfg, trials or budget.trials)
        if population:
            from racelab.search.population_search import run_population_search

            run_population_search(spec, store=_store(db), population=population, preset=preset, trials=trials,
                                  device=device, output=output)
            return
        run_search(spec, store=_store(db), preset=preset, trials=trials, device=device, slots=slots,
                   embedded_worker=embedded, output=output, executor=options)
    except (ConfigError, TrackError, ExecutorError) as exc:
        _fail(str(exc))
    except KeyboardInterrupt:  # the search has cancelled its unfinished runs and said so
        raise typer.Exit(130) from None


report_app = _Typer(help="HTML reports (reports/).", no_args_is_help=True)
app.add_typer(report_app, name="report")


@report_app.command("ablations")
def report_ablations(
    preset: str = typer.Option(
        "quick", help="Budget preset of the reward_weights study file "
        f"({', '.join(_study_presets('reward_weights')) or 'none'})."
    ),
    seeds: int = typer.Option(1, min=1, help="Seeds per variant."),
    db: str = typer.Option(None, help="Database URL."),
    device: str = typer.Option(None, help="Override train.device (cpu, cuda[:N])."),
    slots: int = typer.Option(1, min=1, help="Runs at a time (one by one; a population trains all at once)."),
    population: bool = typer.Option(
        None, "--population/--no-population", help="Train the runs as one population in this process, on one "
        "device (default: on for train.device cuda with the full preset, off otherwise)."),
    out: Path = typer.Option(Path("reports/ablations.html"), help="Output file."),
) -> None:
    """Run the ablations and render reports/ablations.html.

    Runs (or reuses the finished runs of) the baseline and the paper's ablations, seeds × variants: one by
    one with an embedded worker that performs only these runs (Ctrl-C cancels those that have not
    finished), or as one population in this process. Run again after an interruption, it goes on with the
    runs from their checkpoints. The report shows each variant against the baseline with 95 % intervals
    over seeds, and the wall time of the training.
    """
    from racelab.config import ConfigError
    from racelab.report.build import build_ablation_report
    from racelab.runs.foreground import Cancelled
    from racelab.search.ablations import ablation_runs
    from racelab.tasks.tracks import TrackError

    _check_device(device)
    store = _store(db)
    try:
        runs, evaluation = ablation_runs(store, preset=preset, seeds=seeds, device=device, slots=slots,
                                         population=population)
    except (ConfigError, TrackError, Cancelled, FileNotFoundError, RuntimeError, ValueError) as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        raise typer.Exit(130) from None
    first = next(iter(runs.values()))[0].config
    budget = (f"preset {preset}: {first['train']['iterations']} iterations × {first['env']['num_envs']} envs "
              f"({first['train']['iterations'] * first['env']['num_envs'] * first['ppo']['num_steps_per_env']:,} "
              f"env steps) per run")
    path = build_ablation_report(store, runs, budget=budget, out=out, evaluation=evaluation)
    typer.echo(f"report written to {path}")


@report_app.command("recipes")
def report_recipes(
    db: str = typer.Option(None, help="Database URL."),
    root: list[int] = typer.Option(None, help="Only these recipes (their first stage's run id; repeatable)."),
    out: Path = typer.Option(None, help="Write the Markdown table here instead of printing it."),
) -> None:
    """The recipes in the run store as a Markdown table.

    Stages, lap times, card, commit and wall time of each recipe whose stages all succeeded.
    """
    from racelab.report.recipes import markdown_table, recipe_rows

    table = markdown_table(recipe_rows(_store(db), root_ids=root or None))
    if out is None:
        typer.echo(table, nl=False)
        return
    out.write_text(table)
    typer.echo(f"table written to {out}")


@report_app.command("study")
def report_study(
    name: str = typer.Argument(..., help="Study name."),
    db: str = typer.Option(None, help="Database URL."),
    out: Path = typer.Option(None, help="Output file (default reports/study-<name>.html)."),
) -> None:
    """Render a study's report (HTML).

    Optimisation history, parameter importances, best parameters, links to the runs; for a reward-code
    study its rounds, candidates, the best program and per-term reflection plots.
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
    """Serve the REST API with an embedded worker.

    OpenAPI at /openapi.json, docs at /docs; the embedded worker serves the whole queue.
    """
    import secrets

    import uvicorn

    from racelab.api import Settings, create_app
    from racelab.api.settings import write_secret
    from racelab.runs.executor import ExecutorError

    options = _executor_options(executor, address, cpus_per_run, gpus_per_run)
    if options and workers_embedded == 0:
        raise typer.BadParameter("--workers-embedded 0 runs no executor here", param_hint="--executor")
    try:
        settings = Settings(host=host) if db is None else Settings(host=host, db_url=db)
    except ValueError as exc:  # a RACELAB_API_* limit that is not a number
        _fail(str(exc))
    if not settings.token:
        if host not in _LOCAL_HOSTS:
            _fail(f"refusing to bind {host}: set RACELAB_API_TOKEN to serve beyond localhost")
        # Local use without a configured token: a fresh one per start, printed and kept in the workspace.
        settings.token = secrets.token_urlsafe(24)
        settings.workspace.mkdir(parents=True, exist_ok=True)
        token_file = settings.workspace / "api-token"
        write_secret(token_file, settings.token + "\n")
        typer.echo(f"no RACELAB_API_TOKEN set: this server's token is in {token_file}")
    if settings.reads_need_token:
        typer.echo("reads need a bearer token too (RACELAB_API_READ_TOKEN or RACELAB_API_TOKEN)")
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
