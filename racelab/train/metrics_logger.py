"""The training's logger: rsl-rl's TensorBoard logger wrapped for one console line and a metrics.csv row per
iteration (racelab.run_layout.MetricsFile).

rsl-rl-lib 5.x's OnPolicyRunner calls its logger's `init_logging_writer`, `process_env_step`, `log`,
`save_model`, `stop_logging_writer` and `abort_logging_writer`, and reads its `writer`, `log_dir` and
`git_status_repos`; `MetricsLogger` answers each of them, most by handing them to rsl-rl's own logger.
"""

from __future__ import annotations

import contextlib
import io
import statistics
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from racelab.run_layout import METRICS, MetricsFile

if TYPE_CHECKING:
    from racelab.train.checkpoint_eval import CheckpointEvaluator


def iteration_row(it: int, *, wall_s: float, env_steps: int, steps: int, collect_s: float, learn_s: float,
                  returns, lengths, learning_rate: float, action_std: float, losses: dict[str, float],
                  episode: dict[str, float]) -> dict[str, Any]:
    """One iteration's metrics.csv row (a lone run's and a population member's): timing and throughput, the
    mean return and length of the last 100 episodes (`returns`, `lengths`: "" before any ended), the learning
    rate, the mean action std, `Loss/<name>` per loss and the episode log's keys as they are.
    """
    row: dict[str, Any] = {
        "iteration": it,
        "wall_s": round(wall_s, 3),
        "env_steps": env_steps,
        "steps_per_s": round(steps / max(collect_s + learn_s, 1e-9), 1),
        "collect_s": round(collect_s, 4),
        "learn_s": round(learn_s, 4),
        "mean_reward": statistics.mean(returns) if returns else "",
        "mean_episode_length": statistics.mean(lengths) if lengths else "",
        "learning_rate": learning_rate,
        "action_std": action_std,
    }
    row.update({f"Loss/{k}": v for k, v in losses.items()})
    row.update(episode)
    return row


class MetricsLogger:
    """Wraps rsl-rl's logger: keeps its TensorBoard scalars, replaces its per-iteration console block with one
    line, and appends a row to metrics.csv.
    """

    def __init__(self, inner, run_dir: Path, total_iterations: int,
                 evaluator: CheckpointEvaluator | None = None, defer_episode_sync: bool = False,
                 label: str | None = None) -> None:
        self.inner = inner
        self.prefix = f"[{label}] " if label else ""
        self.defer_episode_sync = defer_episode_sync
        self.evaluator = evaluator
        self.metrics = MetricsFile(run_dir / METRICS)
        self.total = total_iterations
        self.started = time.time()
        self.wall_offset = 0.0  # training time of the rows kept from before a resume
        self.first_it: int | None = None
        self.env_steps = 0
        self.purge_step: int | None = None  # set by resume_at
        self._ended: list[torch.Tensor] = []

    # ------------------------------------------------------------------ what rsl-rl's own logger does as it is
    @property
    def writer(self):
        """rsl-rl's log writer (TensorBoard); None until `init_logging_writer`."""
        return self.inner.writer

    @property
    def log_dir(self) -> str:
        """The run directory, where rsl-rl saves the checkpoints."""
        return self.inner.log_dir

    @property
    def git_status_repos(self) -> list[str]:
        """The repositories whose git diff rsl-rl stores with the run."""
        return self.inner.git_status_repos

    def save_model(self, path: str, it: int) -> None:
        """rsl-rl's hand-over of a saved checkpoint to the log writer."""
        self.inner.save_model(path, it)

    def stop_logging_writer(self) -> None:
        """Close the log writer after training."""
        self.inner.stop_logging_writer()

    def abort_logging_writer(self) -> None:
        """Close the log writer after a failed iteration."""
        self.inner.abort_logging_writer()

    # ------------------------------------------------------------------ what this logger does differently

    def resume_at(self, iteration: int) -> None:
        """Continue metrics.csv at `iteration` (the checkpoint's next): rows the stopped run wrote after its
        last checkpoint are dropped, since those iterations are trained again, and the wall time and env
        steps go on from the last row kept, so both columns stay cumulative over the whole run.
        """
        self.purge_step = iteration
        last = self.metrics.truncate(iteration)
        if last is not None:
            self.wall_offset = float(last["wall_s"] or 0.0)
            self.env_steps = int(float(last["env_steps"] or 0))

    def init_logging_writer(self) -> None:
        """rsl-rl's writer; on a resume, a TensorBoard writer that purges the stopped run's events from the
        resume iteration on, so that the iterations trained again are not shown twice (the same rule as
        metrics.csv's in `resume_at`).
        """
        from torch.utils.tensorboard import SummaryWriter

        inner = self.inner
        inner.init_logging_writer()
        if self.purge_step is not None and type(inner.writer) is SummaryWriter:
            inner.writer.close()
            inner.writer = SummaryWriter(log_dir=inner.log_dir, flush_secs=10, purge_step=self.purge_step)

    def process_env_step(self, rewards: torch.Tensor, dones: torch.Tensor, extras: dict,
                         intrinsic_rewards: torch.Tensor | None = None) -> None:
        """rsl-rl's per-step bookkeeping without its host sync: rsl-rl moves the returns and lengths of the
        episodes that ended to the host at every step (`nonzero` + `.cpu()`); here they stay on the device
        (NaN where no episode ended) and reach its 100-episode buffers in one copy per iteration, in the
        same order, so the logged means are the same.
        """
        inner = self.inner
        if not self.defer_episode_sync or intrinsic_rewards is not None or inner.writer is None:
            return inner.process_env_step(rewards, dones, extras, intrinsic_rewards)
        if "episode" in extras:
            inner.ep_extras.append(extras["episode"])
        elif "log" in extras:
            inner.ep_extras.append(extras["log"])
        inner.cur_reward_sum += rewards
        inner.cur_episode_length += 1
        ended = dones > 0
        self._ended.append(torch.stack([torch.where(ended, inner.cur_reward_sum, torch.nan),
                                        torch.where(ended, inner.cur_episode_length, torch.nan)]))
        inner.cur_reward_sum.masked_fill_(ended, 0.0)
        inner.cur_episode_length.masked_fill_(ended, 0.0)

    def _flush_ended_episodes(self) -> None:
        if not self._ended:
            return
        ended = torch.stack(self._ended).cpu().numpy()  # steps × (return, length) × envs
        self._ended.clear()
        for returns, lengths in ended:
            keep = ~np.isnan(returns)
            self.inner.rewbuffer.extend(returns[keep].tolist())
            self.inner.lenbuffer.extend(lengths[keep].tolist())

    def log(self, *, it: int, collect_time: float, learn_time: float, loss_dict: dict, learning_rate: float,
            action_std: torch.Tensor, **kwargs) -> None:
        """rsl-rl's end of an iteration: a metrics.csv row, rsl-rl's own scalars, one console line."""
        inner = self.inner
        self._flush_ended_episodes()
        extras: dict[str, list[float]] = {}
        for ep in inner.ep_extras:
            for k, v in ep.items():
                extras.setdefault(k, []).append(float(v.float().mean()) if isinstance(v, torch.Tensor) else float(v))
        steps = inner.cfg["num_steps_per_env"] * inner.num_envs
        self.env_steps += steps
        row = iteration_row(
            it, wall_s=self.wall_offset + time.time() - self.started, env_steps=self.env_steps, steps=steps,
            collect_s=collect_time, learn_s=learn_time, returns=inner.rewbuffer, lengths=inner.lenbuffer,
            learning_rate=learning_rate, action_std=float(action_std.detach().mean()),
            losses={k: float(v) for k, v in loss_dict.items()}, episode={k: sum(v) / len(v) for k, v in extras.items()})
        with contextlib.redirect_stdout(io.StringIO()):  # keep the scalars, drop the 40-line block
            inner.log(it=it, collect_time=collect_time, learn_time=learn_time, loss_dict=loss_dict,
                      learning_rate=learning_rate, action_std=action_std, **kwargs)
        if self.evaluator is not None and self.evaluator.due(it):
            row.update(self.evaluator(it))
        self.metrics.append(row)
        if self.first_it is None:
            self.first_it = it
        done = it + 1 - self.first_it
        remaining = self.total - it - 1
        eta = (time.time() - self.started) / done * remaining
        # Episode statistics exist once an episode has ended: "-" until then (not "nan").
        def stat(key: str, spec: str, width: int) -> str:
            value = row.get(key, "")
            return "-".rjust(width) if value == "" or value != value else format(value, spec)

        print(
            f"{self.prefix}it {it + 1:5d}/{self.total} | {row['steps_per_s']:9.0f} steps/s | "
            f"reward {stat('mean_reward', '8.2f', 8)} | gates/ep {stat('Episode/gates_passed', '5.2f', 5)} | "
            f"death {stat('Episode/death_rate', '4.2f', 4)} | stage {int(row.get('Curriculum/stage', 0))} | "
            f"ETA {int(eta) // 60}:{int(eta) % 60:02d}",
            flush=True,
        )
        if "Eval/objective" in row:
            lap = row["Eval/three_lap_time_s"]
            print(f"   eval at it {it + 1}: {self.evaluator.cfg.train.eval_protocol}, success "
                  f"{100 * row['Eval/success_rate']:.1f} %, gates {row['Eval/gates_passed']:.2f}, three laps "
                  f"{'—' if lap == '' else f'{lap:.2f} s'}, objective {row['Eval/objective']:.2f} "
                  f"(best {self.evaluator.best:.2f})", flush=True)
