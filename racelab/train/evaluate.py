"""Lap-time evaluation by named protocols (REFERENCE §6).

- ``flying``: three flying laps, the seed's protocol: nominal dynamics, race start (one environment,
  seed 42, as the course grader), time from the first pass of gate 0 to the pass of gate 0 that completes
  lap 3 (3·N gate passes later).
- ``race``: the same runs, timed from t = 0 at the race start to the 3·N-th gate pass.
- ``robust``: many environments (default 1000), each with table-IV dynamics and its own race start;
  success = three flying laps without death inside the 30 s episode; mean, median and best times.
  The ranges are table IV's whatever the run trained with (`protocol_env_config`), so that a policy
  trained on narrower ranges is not graded on them.
- ``payload``: ``robust`` with each environment's mass also scaled by U(0.95, 1.05) and the motors
  unchanged (same thrust limit, thrust-to-weight down by the factor). The mass factor is drawn after the
  table-IV factors, so a seed gives the same race starts and table-IV vehicles as under ``robust``.

Every protocol also reports, per gate, the smallest approach-side margin of its passes over the pass
rule's 0.1 m threshold (`racelab.train.approach_margin`): a pass that the policy clears by millimetres
shows up there before a heavier drone misses it.

Times are policy steps × 0.02 s (the step on which the crossing test of eq. 4 fired). Lap times, gate
passes and deaths come from the task kernels only: the evaluation environment has no reward program (a
run's `env.reward.code` is never loaded or run here; rewards play no part in timing laps).
"""

from __future__ import annotations

import io
import json
import os
import statistics
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import get_args

import numpy as np
import torch

from racelab.config import EnvConfig, EvalProtocol, RaceConfig, RandomizationConfig, RangeFactor, load_config
from racelab.run_layout import CONFIG, POLICY, POLICY_ONNX
from racelab.tasks import RacingEnv
from racelab.tasks.racing_env import GATE_X
from racelab.train.approach_margin import ApproachMargins

Protocol = EvalProtocol
PROTOCOLS: tuple[str, ...] = get_args(EvalProtocol)
DEFAULT_ENVS = {"flying": 1, "race": 1, "robust": 1000, "payload": 1000}
#: Protocols that draw each environment's dynamics (the others fly the nominal vehicle).
RANDOMIZED_PROTOCOLS: tuple[str, ...] = ("robust", "payload")
#: The payload protocol's mass factor range: U(0.95, 1.05) × the nominal 0.0282 kg, motors unchanged.
PAYLOAD_MASS = RangeFactor(low=0.95, high=1.05)
DEFAULT_SEED = 42


class LapTimer:
    """Per-environment gate-pass bookkeeping of the first episode of every environment.

    Feed it once per policy step (after `env.step`) with which environments passed a gate and which
    episodes ended; later episodes (after the auto-reset) are ignored.
    """

    def __init__(self, num_envs: int, num_gates: int, dt: float, device: torch.device | str = "cpu") -> None:
        self.num_gates = num_gates
        self.dt = dt
        self.laps_passes = 3 * num_gates  # gate passes in three laps
        # Steps (1-based) of the first 3N+1 passes; −1 where not (yet) passed.
        self.pass_steps = torch.full((num_envs, self.laps_passes + 1), -1, dtype=torch.long, device=device)
        self.count = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.active = torch.ones(num_envs, dtype=torch.bool, device=device)
        self.died = torch.zeros(num_envs, dtype=torch.bool, device=device)
        self.end_step = torch.full((num_envs,), -1, dtype=torch.long, device=device)
        self.step_index = 0

    def update(self, passed: torch.Tensor, died: torch.Tensor, done: torch.Tensor) -> None:
        """Record one step. Shapes: (num_envs,) bool each."""
        self.step_index += 1
        rec = self.counted(passed)
        idx = self.count.clamp(max=self.laps_passes)
        rows = rec.nonzero(as_tuple=False).squeeze(-1)
        self.pass_steps[rows, idx[rows]] = self.step_index
        self.count += rec.long()
        ended = done & self.active
        self.died |= died & ended
        self.end_step = torch.where(ended, self.step_index, self.end_step)
        self.active &= ~done

    def laps_completed(self) -> torch.Tensor:
        """Per env: the three flying laps were flown (pass 3N+1, gate 0 for the fourth time, happened)."""
        return self.pass_steps[:, self.laps_passes] >= 0

    def flying_times(self) -> torch.Tensor:
        """Three flying laps per env [s]: pass 3N+1 − pass 1; NaN where not completed."""
        t = (self.pass_steps[:, self.laps_passes] - self.pass_steps[:, 0]).float() * self.dt
        return torch.where(self.laps_completed(), t, torch.nan)

    def lap_times(self) -> torch.Tensor:
        """The three flying laps one by one per env [s], shape (num_envs, 3): from the pass of gate 0 to its
        next pass; NaN where that lap was not completed. Their sum is `flying_times`.
        """
        marks = self.pass_steps[:, :: self.num_gates]  # passes 1, N+1, 2N+1, 3N+1: gate 0 each time
        done = marks[:, 1:] >= 0
        return torch.where(done, (marks[:, 1:] - marks[:, :-1]).float() * self.dt, torch.nan)

    def split_times(self) -> torch.Tensor:
        """Gate-to-gate split times per env [s], shape (num_envs, N): column j is the flight from the pass
        of gate j to the pass of gate j+1 (mod N), averaged over the three flying laps; NaN where the laps
        were not completed. They sum to one mean lap.
        """
        steps = self.pass_steps.float()
        gaps = (steps[:, 1:] - steps[:, :-1]) * self.dt  # pass k -> k+1; the target after pass k is gate k+1
        return torch.where(self.laps_completed()[:, None], gaps.view(-1, 3, self.num_gates).mean(dim=1), torch.nan)

    def counted(self, passed: torch.Tensor) -> torch.Tensor:
        """The passes of `passed` that the next `update` records (first episode, up to pass 3N+1)."""
        return passed & self.active & (self.count <= self.laps_passes)

    def race_times(self) -> torch.Tensor:
        """Race from the start per env [s]: the step of pass 3N; NaN where not completed."""
        done = self.pass_steps[:, self.laps_passes - 1] >= 0
        return torch.where(done, self.pass_steps[:, self.laps_passes - 1].float() * self.dt, torch.nan)


@dataclass
class EvalResult:
    """What `platform eval --json` prints."""

    protocol: str
    three_lap_time_s: float | None  # mean over the environments that completed the laps (one: its time)
    success_rate: float
    gates_passed_mean: float
    num_envs: int
    seed: int
    race_time_s: float | None = None
    three_lap_time_median_s: float | None = None
    three_lap_time_best_s: float | None = None
    death_rate: float = 0.0
    randomized_dynamics: bool = False
    policy: str = ""
    device: str = "cpu"
    steps: int = 0
    trajectories: str | None = None
    lap_times_s: list[float | None] = field(default_factory=list)  # laps 1-3, mean over the successful envs
    # gate j -> j+1 (mod N), mean of the three flying laps and of the successful envs: where a lap's time goes
    split_times_s: list[float | None] = field(default_factory=list)
    per_env_three_lap_s: list[float | None] = field(default_factory=list)
    # per gate in flight order: the smallest approach-side margin [m] of its passes (first episodes, up to
    # pass 3N+1 of each env) over the pass rule's 0.1 m threshold; None where the gate was never passed
    approach_margin_m: list[float | None] = field(default_factory=list)

    def to_dict(self) -> dict:
        """Plain dict for JSON."""
        return asdict(self)


def _finite(values: torch.Tensor) -> list[float]:
    return [float(v) for v in values.tolist() if v == v]


def _column_means(rows: torch.Tensor, width: int) -> list[float | None]:
    """Per-column means of the successful environments' rows; `width` Nones where none succeeded."""
    return [float(v) for v in rows.mean(dim=0).tolist()] if len(rows) else [None] * width


class _Policy:
    """A TorchScript actor (observation normaliser included): 36-D policy observation → 4 actions; or the
    actor of an rsl-rl checkpoint (model_<k>.pt), made into the same TorchScript as `platform train`
    exports (`checkpoint_actor`); or a policy.onnx of `platform export` (the same contract, onnxruntime).
    """

    def __init__(self, path: Path, device: torch.device, cfg: RaceConfig) -> None:
        if path.suffix == ".onnx":  # the ONNX export of such an actor, run by onnxruntime on the CPU
            from racelab.train.onnx_policy import OnnxPolicy

            self.module = OnnxPolicy(path, device)
            return
        try:
            self.module = torch.jit.load(str(path), map_location=device)
        except RuntimeError:  # not TorchScript: a training checkpoint?
            self.module = checkpoint_actor(path, cfg).to(device)
        self.module.eval()

    def __call__(self, obs) -> torch.Tensor:
        if not isinstance(self.module, torch.nn.Module):
            return self.module(obs)
        with torch.inference_mode():
            return self.module(obs["policy"])


def checkpoint_actor(path: str | Path, cfg: RaceConfig) -> torch.jit.ScriptModule:
    """The deterministic actor of the rsl-rl checkpoint at `path` (a run's model_<k>.pt) as TorchScript,
    built as `cfg` (the run's config.yaml) describes it: what `platform train` exports as policy.pt at the
    end of a run, for any saved iteration.
    """
    from rsl_rl.models import MLPModel
    from tensordict import TensorDict

    from racelab.train.checkpoints import mlp_output_dim
    from racelab.train.runner_config import runner_config

    try:  # weights only: tensors and plain containers, no code from the file is run
        saved = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - neither TorchScript nor a torch.save file of weights
        raise FileNotFoundError(f"{path} is neither a TorchScript policy nor a training checkpoint ({exc})") from exc
    state = saved.get("actor_state_dict") if isinstance(saved, dict) else None
    num_actions = mlp_output_dim(state) if isinstance(state, dict) else None
    if num_actions is None or "mlp.0.weight" not in state:
        raise FileNotFoundError(f"{path} is neither a TorchScript policy nor a training checkpoint with an MLP "
                                "actor (actor_state_dict)")
    spec = runner_config(cfg)["actor"]  # the architecture training built the actor with
    obs = TensorDict({"policy": torch.zeros(1, state["mlp.0.weight"].shape[1])}, batch_size=[1])
    actor = MLPModel(obs, {"actor": ["policy"]}, "actor", num_actions, hidden_dims=spec["hidden_dims"],
                     activation=spec["activation"], obs_normalization=spec["obs_normalization"])
    # The action distribution's std is not part of the deterministic policy (policy.pt leaves it out too).
    weights = {k: v for k, v in state.items() if not k.startswith("distribution.")}
    try:
        actor.load_state_dict(weights, strict=True)
    except RuntimeError as exc:
        raise RuntimeError(f"{path} does not fit the actor of its config.yaml (ppo.actor_hidden_dims, "
                           f"ppo.activation, ppo.obs_normalization): {exc}") from exc
    return torch.jit.script(actor.as_jit())


def resolve_policy(path: str | Path) -> tuple[Path, RaceConfig]:
    """PATH is a run directory / policy folder (policy.pt + config.yaml; a folder with policy.onnx alone
    flies that) or a policy file: TorchScript .pt, a training checkpoint or an ONNX export .onnx
    (config.yaml beside it, else the defaults).
    """
    path = Path(path)
    if path.is_dir():
        policy = path / POLICY
        if not policy.is_file() and (path / POLICY_ONNX).is_file():
            policy = path / POLICY_ONNX
        config = path / CONFIG
    else:
        policy, config = path, path.parent / CONFIG
    if not policy.is_file():
        raise FileNotFoundError(f"no policy at {policy} (expected a run directory or policy folder with "
                                "policy.pt, a .pt file or a policy .onnx file)")
    cfg = load_config(config) if config.is_file() else RaceConfig()
    return policy, cfg


def protocol_env_config(env: EnvConfig, protocol: Protocol, num_envs: int) -> EnvConfig:
    """The run's task configuration as `protocol` flies it: `num_envs` environments, dynamics nominal
    (flying, race), drawn from table IV's ranges (robust: REFERENCE §7, not the run's own
    env.randomization, which a fine-tune may have narrowed) or from those and the mass range of
    `PAYLOAD_MASS` (payload), no wrong-way termination, and no reward program (`reward.code`): an
    evaluation never runs the run's reward code, and its built-in reward is computed but unused.
    """
    env_cfg = env.model_copy(deep=True)
    env_cfg.num_envs = num_envs
    env_cfg.reward.code = None
    env_cfg.randomization = RandomizationConfig(enabled=protocol in RANDOMIZED_PROTOCOLS)
    if protocol == "payload":
        env_cfg.randomization.mass = PAYLOAD_MASS.model_copy()
    env_cfg.termination.wrong_way = False  # a training aid, not part of the race rules
    return env_cfg


def evaluate(
    path: str | Path,
    *,
    protocol: Protocol = "flying",
    num_envs: int | None = None,
    seed: int = DEFAULT_SEED,
    device: str = "cpu",
    record_envs: int = 16,
    trajectory_path: str | Path | None = None,
) -> EvalResult:
    """Fly the policy at `path` by `protocol` and time its laps."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    policy_path, cfg = resolve_policy(path)
    n = num_envs or DEFAULT_ENVS[protocol]
    env_cfg = protocol_env_config(cfg.env, protocol, n)
    torch.manual_seed(seed)
    if device == "cpu":
        torch.set_flush_denormal(True)
    env = RacingEnv(env_cfg, device=device, seed=seed, race_starts_only=True)
    policy = _Policy(policy_path, env.device, cfg)
    timer = LapTimer(n, env.num_gates, env.dt, env.device)
    margins = ApproachMargins(n, env.num_gates, GATE_X, env.device)
    k = min(record_envs, n)
    traj = [env.sim.pos[:k].cpu().clone()]
    vel = [env.sim.lin_vel[:k].cpu().clone()]
    acts = []
    obs = env.get_observations()
    for _ in range(env.max_episode_length):
        actions = policy(obs)
        running = timer.active[:k, None]  # before this step: its action belongs to the first episode
        acts.append(torch.where(running, actions[:k].clamp(-1.0, 1.0), torch.nan).cpu())
        margins.observe(env.target, env.prev_gate_x)  # what this step's pass test starts from
        obs, _, dones, extras = env.step(actions)
        margins.record(timer.counted(extras["gate_passed"]))
        timer.update(extras["gate_passed"], dones & ~extras["time_outs"], dones)
        alive = timer.active[:k, None]
        traj.append(torch.where(alive, env.sim.pos[:k], torch.nan).cpu())
        vel.append(torch.where(alive, env.sim.lin_vel[:k], torch.nan).cpu())
        # Done once every environment has ended its first episode or completed the three flying laps.
        if not bool((timer.active & (timer.count <= timer.laps_passes)).any()):
            break

    flying = timer.flying_times()
    race = timer.race_times()
    ok = ~torch.isnan(flying) & ~timer.died
    times = _finite(torch.where(ok, flying, torch.nan))
    lap_means = _column_means(timer.lap_times()[ok], 3)
    split_means = _column_means(timer.split_times()[ok], env.num_gates)
    result = EvalResult(
        protocol=protocol,
        three_lap_time_s=statistics.mean(times) if times else None,
        success_rate=float(ok.float().mean()),
        gates_passed_mean=float(timer.count.float().mean()),
        num_envs=n,
        seed=seed,
        race_time_s=(statistics.mean(r) if (r := _finite(race)) else None),
        three_lap_time_median_s=statistics.median(times) if times else None,
        three_lap_time_best_s=min(times) if times else None,
        death_rate=float(timer.died.float().mean()),
        randomized_dynamics=env_cfg.randomization.enabled,
        policy=str(policy_path),
        device=str(env.device),
        steps=timer.step_index,
        lap_times_s=lap_means,
        split_times_s=split_means,
        per_env_three_lap_s=[None if v != v else float(v) for v in flying.tolist()][:100],
        approach_margin_m=margins.per_gate(),
    )
    if trajectory_path is not None:
        save_npz_reproducibly(
            trajectory_path,
            positions=torch.stack(traj).numpy(),  # (steps + 1, k, 3), NaN after the first episode ended
            velocities=torch.stack(vel).numpy(),  # (steps + 1, k, 3) world frame, m/s
            actions=torch.stack(acts).numpy(),  # (steps, k, 4) as applied (clamped to [-1, 1]); row t leads to t+1
            gate_positions=env.gate_pos.cpu().numpy(),
            gate_corners=env.gate_corners.cpu().numpy(),
            pass_steps=timer.pass_steps[:k].cpu().numpy(),
            dt=env.dt,
            track=np.asarray(str(cfg.env.track)),  # name or path: racelab.report.flight_plot draws its gates
        )
        result.trajectories = str(trajectory_path)
    return result


def save_npz_reproducibly(path: str | Path, **arrays: object) -> None:
    """`np.savez_compressed`, but the same arrays always give the same bytes, written atomically.

    numpy stamps every member with the current time, so re-evaluating a committed policy folder
    rewrote its eval-*.npz although nothing flown had changed; a fixed stamp and member order keep
    such a check from modifying the tree. The temporary file + rename keeps a crash from leaving half
    a file behind.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")  # as numpy does
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for name, value in arrays.items():
                buffer = io.BytesIO()
                np.lib.format.write_array(buffer, np.asanyarray(value), allow_pickle=False)
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                zf.writestr(info, buffer.getvalue())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def format_table(r: EvalResult) -> str:
    """A short human-readable table."""

    def s(v: float | None) -> str:
        return "—" if v is None else f"{v:.2f} s"

    rows = [
        ("protocol", r.protocol + (" (randomised dynamics)" if r.randomized_dynamics else " (nominal dynamics)")),
        ("environments", str(r.num_envs)),
        ("three flying laps", s(r.three_lap_time_s) + (" mean" if r.num_envs > 1 else "")),
    ]
    if r.num_envs > 1:
        rows += [("  median / best", f"{s(r.three_lap_time_median_s)} / {s(r.three_lap_time_best_s)}")]
    if r.lap_times_s and None not in r.lap_times_s:
        rows += [("  laps 1 / 2 / 3", " / ".join(f"{v:.2f}" for v in r.lap_times_s) + " s"
                  + (" mean" if r.num_envs > 1 else ""))]
    if r.split_times_s and None not in r.split_times_s:
        n = len(r.split_times_s)
        rows += [(f"  splits 0→1 … {n - 1}→0", " / ".join(f"{v:.2f}" for v in r.split_times_s) + " s")]
    if r.approach_margin_m:
        n = len(r.approach_margin_m)
        rows += [(f"approach margin, gates 0 … {n - 1}", " / ".join("—" if v is None else f"{1000 * v:.1f}"
                                                                  for v in r.approach_margin_m) + " mm (min)")]
    rows += [
        ("race from the start", s(r.race_time_s)),
        ("success rate", f"{100 * r.success_rate:.1f} %"),
        ("gates passed (mean)", f"{r.gates_passed_mean:.2f}"),
        ("death rate", f"{100 * r.death_rate:.1f} %"),
        ("policy", r.policy),
    ]
    width = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{width}}  {b}" for a, b in rows)


def write_result(r: EvalResult, path: str | Path) -> None:
    """Write the result as JSON."""
    Path(path).write_text(json.dumps(r.to_dict(), indent=2))
