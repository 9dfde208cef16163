"""Population training: K members in one process, one environment of K·N envs, one batched PPO.

Each member is a run of its own: its run directory holds what a lone `racelab.train.trainer.train` writes
(config.yaml, reward.py, model_<k>.pt checkpoints, metrics.csv with the same columns, policy.pt,
train.json), so evaluation, export and the reports read it as any run. The loop reads top to bottom as a
lone run's: act → step → store → returns → update → log → save, for all members at once.

Random streams: a lone run seeds torch's global generator with `train.seed`, builds its actor and critic
from it (on the CPU), draws the random episode clocks, then the action noise of every rollout step and one
mini-batch permutation per update from the device's global generator. Here member k gets its own
`torch.Generator` on the device in exactly that state: its models are built under a forked global CPU
generator seeded with its seed, and its device generator continues from the state the build left (on a
CUDA device: seeded with its seed, as `torch.cuda.manual_seed_all` seeds a lone run's). Every draw of the
member (clock, noise, permutation) has the shape a lone run's has, so it gets the same numbers. The
environment's per-environment streams (Warp RNG states, randomisation) depend on (seed, index within the
member) (`racelab.tasks.population_env`). So member k of a population is the same run as its config
trained alone with the same seed; tests/train/population checks losses, learning rates and weights.

Failed members: a member whose rollout has NaN observations or rewards, or whose losses are not finite,
fails alone. Its iteration is not logged or saved, `failure.json` in its run directory records the
iteration and the reason (a lone run's error message), its slot stops learning (`BatchedPPO.stop`) and
its environments go on with zero actions; the other members are not affected. Its last checkpoint stays.
A pruned member (a search's successive halving, `on_iteration`) stops the same way, with `pruned.json`.
Its slot is left idle rather than refilled: the members share one iteration counter, so a new trial in
the slot would start its curriculum at the population's ρ instead of 0 and train fewer iterations; and
an idle slot costs only its share of the batched rollout.

Resume (after a kill -9): every member that has not failed goes on from its newest readable checkpoint;
all of them must be at the same iteration (they save together), and each draws as a resumed lone run
does (seed again, environment seed `train.seed + start iteration`, random episode clocks).
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rsl_rl.utils import resolve_class, resolve_obs_groups
from tensordict import TensorDict

from racelab.config import RaceConfig, dump_config
from racelab.run_layout import (
    CONFIG,
    MEMBER_FAILURE,
    MEMBER_PRUNED,
    METRICS,
    POLICY,
    REWARD_PROGRAM,
    TRAIN_SUMMARY,
    MetricsFile,
)
from racelab.tasks.population_env import PopulationEnv
from racelab.train.metrics_logger import iteration_row
from racelab.train.population.batched_policy import BatchedMLPModels
from racelab.train.population.batched_ppo import BatchedPPO, MemberUpdate
from racelab.train.population.members import check_members
from racelab.train.population.memory import check_fits
from racelab.train.trainer import latest_checkpoint, runner_config


def member_models(cfg: RaceConfig, obs: TensorDict, device: str | torch.device):
    """Member `cfg`'s actor and critic (rsl-rl MLPModels, as a lone run's runner builds them from
    `train.seed`) and its device generator in the state a lone run's global generator is in after the
    build. `obs`: the member's observations (shapes only). Returns: (actor, critic, generator).
    """
    rc = runner_config(cfg)
    actor_class, actor_cfg = resolve_class(rc["actor"])
    critic_class, critic_cfg = resolve_class(rc["critic"])
    num_actions = PopulationEnv.num_actions
    with torch.random.fork_rng(devices=[]), contextlib.redirect_stdout(io.StringIO()):  # rsl-rl prints
        groups = resolve_obs_groups(obs, rc["obs_groups"], ["actor", "critic"])
        torch.manual_seed(cfg.train.seed)
        actor = actor_class(obs, groups, "actor", num_actions, **actor_cfg).to(device)
        critic = critic_class(obs, groups, "critic", 1, **critic_cfg).to(device)
        cpu_state = torch.get_rng_state()
    generator = torch.Generator(device=device)
    if torch.device(device).type == "cpu":
        generator.set_state(cpu_state)  # a lone CPU run draws everything from the one generator
    else:
        generator.manual_seed(cfg.train.seed)
    return actor, critic, generator


@dataclass
class _Member:
    """One member's run: its config, directory, log state and outcome."""

    index: int
    cfg: RaceConfig
    run_dir: Path
    metrics: MetricsFile
    wall_offset: float = 0.0  # training time of the rows kept from before a resume
    started: float = 0.0  # when this process started training it
    env_steps: int = 0
    rewards: deque = field(default_factory=lambda: deque(maxlen=100))  # rsl-rl's 100-episode buffers
    lengths: deque = field(default_factory=lambda: deque(maxlen=100))
    error: str | None = None
    failed_at: int | None = None
    pruned_at: int | None = None
    last_row: dict[str, Any] = field(default_factory=dict)

    @property
    def stopped(self) -> bool:
        """Failed or pruned: its slot no longer learns."""
        return self.error is not None or self.pruned_at is not None


class _EpisodeReturns:
    """Per-environment returns and lengths of the running episodes (rsl-rl's logger bookkeeping), read to the
    host once per iteration and split by member.
    """

    def __init__(self, num_members: int, num_envs: int, device) -> None:
        self.k, self.n = num_members, num_envs
        self.reward_sum = torch.zeros(num_members * num_envs, device=device)
        self.length = torch.zeros(num_members * num_envs, device=device)
        self._ended: list[torch.Tensor] = []

    def step(self, rewards: torch.Tensor, dones: torch.Tensor) -> None:
        self.reward_sum += rewards
        self.length += 1
        ended = dones > 0
        self._ended.append(torch.stack([torch.where(ended, self.reward_sum, torch.nan),
                                        torch.where(ended, self.length, torch.nan)]))
        self.reward_sum.masked_fill_(ended, 0.0)
        self.length.masked_fill_(ended, 0.0)

    def flush(self, members: Sequence[_Member]) -> None:
        """Move the episodes that ended into each member's 100-episode buffers, in step and env order."""
        if not self._ended:
            return
        ended = torch.stack(self._ended).cpu().numpy().reshape(len(self._ended), 2, self.k, self.n)
        self._ended.clear()
        for m in members:
            for returns, lengths in ended[:, :, m.index]:
                keep = ~np.isnan(returns)
                m.rewards.extend(returns[keep].tolist())
                m.lengths.extend(lengths[keep].tolist())


def _start_iteration(run_dirs: Sequence[Path], resume: bool) -> tuple[int, dict[int, Path], set[int]]:
    """(start iteration, the checkpoint each live member resumes from, the members that had failed)."""
    if not resume:
        for d in run_dirs:
            if latest_checkpoint(d) is not None:
                raise FileExistsError(f"{d} already holds checkpoints; resume the population or use other "
                                      "run directories")
        return 0, {}, set()
    failed = {k for k, d in enumerate(run_dirs) if (d / MEMBER_FAILURE).is_file() or (d / MEMBER_PRUNED).is_file()}
    found: dict[int, Path] = {}
    live = [k for k in range(len(run_dirs)) if k not in failed]
    if all(_newest_readable(run_dirs[k]) is None for k in live):
        return 0, {}, failed  # stopped before the first checkpoint (a member failed or was pruned before it)
    for k in live:
        path = _newest_readable(run_dirs[k])
        if path is None:
            raise FileNotFoundError(f"--resume: no readable model_<k>.pt checkpoint in {run_dirs[k]}")
        found[k] = path
    iterations = {k: int(p.stem.split("_")[1]) for k, p in found.items()}
    common = min(iterations.values(), default=-1)
    for k, it in iterations.items():
        if it != common:  # a kill while the members were saving: go back to the checkpoint all have
            path = run_dirs[k] / f"model_{common}.pt"
            if not path.is_file():
                raise FileNotFoundError(f"--resume: the members' newest checkpoints differ ({iterations}) and "
                                        f"{run_dirs[k]} has no model_{common}.pt")
            found[k] = path
    return common + 1, found, failed


def _newest_readable(run_dir: Path) -> Path | None:
    """The newest checkpoint of `run_dir` that loads; a truncated one (a kill while writing) is renamed to
    `*.pt.corrupt`, as a lone run's resume does.
    """
    while (path := latest_checkpoint(run_dir)) is not None:
        try:
            torch.load(path, map_location="cpu", weights_only=False)
            return path
        except Exception as exc:  # noqa: BLE001 - any unreadable file: fall back to the previous one
            path.replace(path.with_name(path.name + ".corrupt"))
            print(f"warning: {path} is unreadable ({type(exc).__name__}: {exc}); resuming from the checkpoint "
                  "before it", flush=True)
    return None


def _save(path: Path, actor, critic, ppo: BatchedPPO, k: int, iteration: int) -> None:
    """Member k's checkpoint in a lone run's format (rsl-rl's runner.save)."""
    torch.save({"actor_state_dict": actor.state_dict(), "critic_state_dict": critic.state_dict(),
                "optimizer_state_dict": ppo.member_optimizer_state(k), "iter": iteration, "infos": None}, path)


def _export(actor, path: Path) -> None:
    """policy.pt as `OnPolicyRunner.export_policy_to_jit` writes it."""
    jit_model = actor.as_jit()
    jit_model.to("cpu")
    torch.jit.script(jit_model).save(str(path))


def train_population(members: Sequence[RaceConfig], run_dirs: Sequence[str | Path], *, resume: bool = False,
                     label: str | None = None, log: Callable[[str], None] | None = None,
                     on_iteration: Callable[[int, list[dict[str, Any]]], list[int] | None] | None = None,
                     on_failure: Callable[[int, str], None] | None = None) -> list[dict[str, Any]]:
    """Train the K `members` together, member k into `run_dirs[k]`; returns each member's summary (a lone
    run's train.json; a failed member's has "error" and "failed_at" instead of the final numbers).

    `resume`: go on from every member's last checkpoint. `label` starts every progress line; `log` prints
    them (default: stdout). `on_iteration(it, rows)`: called after each iteration with every member's
    metrics row (empty for a stopped member); it may return the indices of members to prune: they stop
    learning from the next iteration on, keep their checkpoints and end with "pruned_at" in their summary
    (and `pruned.json`). `on_failure(k, reason)`: called when member k fails.
    """
    check_members(members)
    log = log or (lambda line: print(line, flush=True))
    prefix = f"[{label}] " if label else ""
    run_dirs = [Path(d) for d in run_dirs]
    k_members = len(members)
    if len(run_dirs) != k_members:
        raise ValueError(f"{k_members} members but {len(run_dirs)} run directories")
    if len({d.resolve() for d in run_dirs}) != k_members:
        raise ValueError("every member needs its own run directory")
    first = members[0]
    device = first.train.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError("train.device is cuda but torch sees no CUDA device")
    if device == "cpu":
        torch.set_flush_denormal(True)
    if device.startswith("cuda"):
        check_fits(members, torch.cuda.mem_get_info(torch.device(device))[0])
    start_iteration, checkpoints, failed_before = _start_iteration(run_dirs, resume)
    state = []
    for k, (cfg, d) in enumerate(zip(members, run_dirs, strict=True)):
        d.mkdir(parents=True, exist_ok=True)
        dump_config(cfg, d / CONFIG)
        if cfg.env.reward.code:
            (d / REWARD_PROGRAM).write_text(cfg.env.reward.code)
        state.append(_Member(k, cfg, d, MetricsFile(d / METRICS)))
        if k not in failed_before and not checkpoints:
            state[k].metrics.truncate(0)  # a resume from the start: the rows of the stopped attempt go
    for k in failed_before:
        if (run_dirs[k] / MEMBER_PRUNED).is_file():
            state[k].pruned_at = int(json.loads((run_dirs[k] / MEMBER_PRUNED).read_text())["iteration"])
        else:
            state[k].error = json.loads((run_dirs[k] / MEMBER_FAILURE).read_text()).get("error", "failed")

    t, n = first.ppo.num_steps_per_env, first.env.num_envs
    env = PopulationEnv([m.env for m in members], seeds=[m.train.seed + start_iteration for m in members],
                        device=device, total_iterations=first.train.recipe_iterations or first.train.iterations,
                        num_steps_per_env=t, start_iteration=start_iteration)
    obs = env.get_observations()
    built = [member_models(m, obs[env.member_slice(k)], env.device) for k, m in enumerate(members)]
    actors, critics, generators = (list(x) for x in zip(*built, strict=True))
    ppo = BatchedPPO(BatchedMLPModels(actors), BatchedMLPModels(critics), [m.ppo for m in members], obs=obs,
                     num_steps=t, generators=generators, device=env.device,
                     capture=first.ppo.update == "cuda_graph")
    for k, path in checkpoints.items():
        saved = torch.load(path, map_location=env.device, weights_only=False)
        actors[k].load_state_dict(saved["actor_state_dict"])
        critics[k].load_state_dict(saved["critic_state_dict"])
        ppo.load_member_optimizer_state(k, saved["optimizer_state_dict"])
        last = state[k].metrics.truncate(start_iteration)
        if last:
            state[k].wall_offset = float(last["wall_s"] or 0.0)
            state[k].env_steps = int(float(last["env_steps"] or 0))
        log(f"{prefix}resuming {state[k].run_dir} from {path.name} at iteration {start_iteration}")
    for k in failed_before:
        ppo.stop(k)
    if checkpoints or first.train.random_episode_clock:
        # rsl-rl's init_at_random_ep_len (a lone run's resume always draws it), one draw per member.
        env.episode_length_buf = torch.cat([
            torch.randint(0, int(env.max_episode_length), (n,), dtype=env.episode_length_buf.dtype,
                          generator=g, device=env.device) for g in generators])

    episodes = _EpisodeReturns(k_members, n, env.device)
    total = first.train.iterations
    started = time.time()
    for m in state:
        m.started = started
    obs = env.get_observations()
    extras: dict = {}
    for it in range(start_iteration, total):
        t0 = time.time()
        with torch.inference_mode():
            ppo.begin_rollout()
            for _ in range(t):
                actions = ppo.act(obs)
                obs, rewards, dones, extras = env.step(actions)
                ppo.process_env_step(obs, rewards, dones, extras)
                episodes.step(rewards, dones)
            collect = time.time() - t0
            t1 = time.time()
            ppo.compute_returns(obs)
        updates = ppo.update()
        learn = time.time() - t1
        live = [m for m in state if not m.stopped]
        episodes.flush(live)
        rows = [{} for _ in state]
        for m in live:
            result = updates[m.index]
            if result.error is not None:
                # a reward program that raised gave NaN rewards: its own error is the reason
                error = env.member_errors.get(m.index, result.error)
                _fail(m, it, error, ppo, log, prefix)
                if on_failure is not None:
                    on_failure(m.index, error)
                continue
            rows[m.index] = _row(m, it, result, extras["log"][m.index], collect, learn, t * n)
            m.metrics.append(rows[m.index])
            m.last_row = rows[m.index]
        for m in state:
            if not m.stopped and it % first.train.save_interval == 0:
                _save(m.run_dir / f"model_{it}.pt", actors[m.index], critics[m.index], ppo, m.index, it)
        log(_progress_line(prefix, it, total, state, collect + learn, t * n, started, start_iteration))
        if on_iteration is not None:
            for k in on_iteration(it, rows) or ():
                if not state[k].stopped:
                    _prune(state[k], it, ppo, log, prefix)
    wall = time.time() - started
    remaining = total - start_iteration
    summaries = []
    for m in state:
        if m.error is not None:
            summaries.append({"name": m.cfg.name, "error": m.error, "failed_at": m.failed_at,
                              "seed": m.cfg.train.seed})
            continue
        if m.pruned_at is not None:
            summaries.append({"name": m.cfg.name, "pruned_at": m.pruned_at, "seed": m.cfg.train.seed})
            continue
        actor = actors[m.index]
        if remaining > 0:
            _save(m.run_dir / f"model_{total - 1}.pt", actor, critics[m.index], ppo, m.index, total - 1)
        _export(actor, m.run_dir / POLICY)
        summary = {
            "name": m.cfg.name,
            "iterations": total,
            "start_iteration": start_iteration,
            "wall_s": wall,
            "env_steps": remaining * t * n,
            "steps_per_s": remaining * t * n / max(wall, 1e-9),
            "device": device,
            "device_name": torch.cuda.get_device_name(device) if device.startswith("cuda") else "cpu",
            "num_envs": n,
            "seed": m.cfg.train.seed,
            "action_std": [float(v) for v in actor.distribution.std_param.detach().flatten()],
            "population": {"members": k_members, "member": m.index,
                           "env_steps_per_s": remaining * t * n * k_members / max(wall, 1e-9)},
        }
        (m.run_dir / TRAIN_SUMMARY).write_text(json.dumps(summary, indent=2))
        summaries.append(summary)
    return summaries


def _fail(m: _Member, it: int, error: str, ppo: BatchedPPO, log: Callable[[str], None], prefix: str) -> None:
    m.error, m.failed_at = error, it
    ppo.stop(m.index)
    (m.run_dir / MEMBER_FAILURE).write_text(json.dumps({"iteration": it, "error": error}, indent=2))
    log(f"{prefix}{m.cfg.name} failed at iteration {it + 1}: {error}")
    print(f"{prefix}{m.cfg.name}: {error}", file=sys.stderr, flush=True)


def _prune(m: _Member, it: int, ppo: BatchedPPO, log: Callable[[str], None], prefix: str) -> None:
    m.pruned_at = it
    ppo.stop(m.index)
    (m.run_dir / MEMBER_PRUNED).write_text(json.dumps({"iteration": it}, indent=2))
    log(f"{prefix}{m.cfg.name} pruned after iteration {it + 1}")


def _row(m: _Member, it: int, result: MemberUpdate, episode_log: dict, collect: float, learn: float,
         steps: int) -> dict[str, Any]:
    """A metrics.csv row with a lone run's columns (racelab.train.metrics_logger.iteration_row)."""
    m.env_steps += steps
    return iteration_row(it, wall_s=m.wall_offset + time.time() - m.started, env_steps=m.env_steps, steps=steps,
                         collect_s=collect, learn_s=learn, returns=m.rewards, lengths=m.lengths,
                         learning_rate=result.learning_rate, action_std=result.action_std, losses=result.losses,
                         episode={k: float(v) for k, v in episode_log.items()})


def _progress_line(prefix: str, it: int, total: int, state: Sequence[_Member], seconds: float, steps: int,
                   started: float, first_it: int) -> str:
    """One line per iteration: throughput of the population, then each member's reward and gates."""
    live = [m for m in state if not m.stopped]
    done = it + 1 - first_it
    eta = (time.time() - started) / done * (total - it - 1)
    parts = []
    for m in state:
        if m.stopped:
            parts.append(f"{m.cfg.name} {'failed' if m.error is not None else 'pruned'}")
            continue
        reward, gates = m.last_row.get("mean_reward", ""), m.last_row.get("Episode/gates_passed", "")
        parts.append(f"{m.cfg.name} {'-' if reward == '' else format(reward, '.2f')}"
                     f"/{'-' if gates == '' else format(gates, '.2f')}")
    rate = steps * len(live) / max(seconds, 1e-9)
    return (f"{prefix}it {it + 1:5d}/{total} | {rate:9.0f} steps/s | {len(live)}/{len(state)} members | "
            f"ETA {int(eta) // 60}:{int(eta) % 60:02d} | reward/gates: " + ", ".join(parts))
