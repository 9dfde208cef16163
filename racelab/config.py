"""Experiment configuration: YAML files validated by typed, documented pydantic models.

`RaceConfig` is one experiment: the racing task (`env`), PPO (`ppo`) and the run (`train`). Defaults are
the seed paper's final configuration (tables I, III, IV, V); `experiments/racing.yaml` writes it out.
An unknown key or a bad value is an error naming the file, the key and what is allowed. The reward's
scales have one field per term of `racelab.reward_terms`; a renamed key (the reward weights'
w_prog, c_death, ...) is read as its new one with a `DeprecatedKeyWarning` that names both.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    create_model,
    field_validator,
    model_validator,
)

from racelab.reward_terms import LEGACY_KEYS, REWARD_TERMS, TERMS, RewardTerm

#: The lap-time protocols of `platform eval` (racelab.train.evaluate, docs/MODEL.md).
EvalProtocol = Literal["flying", "race", "robust", "payload"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class ConfigError(ValueError):
    """A configuration file or override is invalid."""


class DeprecatedKeyWarning(FutureWarning):
    """A configuration key that is still read but has a new name; the message names the new key.

    A FutureWarning, not a DeprecationWarning: Python shows it by default, and the people who write config
    files, `--set` options and API requests are users of the platform (the warnings module's guidance).
    """


def deprecation_message(old: str, new: str, where: str) -> str:
    """The one line a deprecated key gets: where it was written, its new name, and that it was mapped."""
    return f"{where}: {old} is deprecated; read as {new} (write that instead)"


def _warn_deprecated(messages: list[str]) -> None:
    for message in messages:
        warnings.warn(message, DeprecatedKeyWarning, stacklevel=3)


def canonical_key(dotted: str) -> str:
    """A dotted config key with an older reward weight key replaced by the scale it names
    (env.reward.w_prog → env.reward.scales.progress, racelab.reward_terms.LEGACY_KEYS); other keys as
    they are.
    """
    parts = dotted.split(".")
    if len(parts) == 3 and parts[:2] == ["env", "reward"] and parts[2] in LEGACY_KEYS:
        return TERMS[LEGACY_KEYS[parts[2]]].config_key
    return dotted


def rename_legacy_overrides(overrides: dict[str, Any], *, where: str) -> tuple[dict[str, Any], list[str]]:
    """Dotted overrides with deprecated keys renamed (`canonical_key`), and one deprecation message per
    renamed key (`where`: what the caller calls them, e.g. "--set"). Two keys that set the same field are a
    ConfigError naming both.
    """
    out: dict[str, Any] = {}
    given_as: dict[str, str] = {}
    messages = []
    for key, value in overrides.items():
        new = canonical_key(key)
        if new in given_as:
            raise ConfigError(f"{where}: {given_as[new]} and {key} both set {new}; keep {new}")
        given_as[new] = key
        if new != key:
            messages.append(deprecation_message(key, new, where))
        out[new] = value
    return out, messages


def rename_legacy_reward_keys(reward: dict[str, Any], *, where: str) -> tuple[dict[str, Any], list[str]]:
    """An `env.reward` mapping with its older weight keys (w_prog, c_death, ...) moved into `scales`, and one
    deprecation message per key. A weight given under both names with two values is a ValueError.
    """
    legacy = [k for k in reward if k in LEGACY_KEYS]
    if not legacy:
        return reward, []
    out = dict(reward)
    scales = out.get("scales")
    scales = dict(scales) if isinstance(scales, dict) else {}
    messages = []
    for key in legacy:
        term = TERMS[LEGACY_KEYS[key]]
        value = out.pop(key)
        if term.name in scales and scales[term.name] != value:
            raise ValueError(f"env.reward.{key} ({value!r}) and {term.config_key} ({scales[term.name]!r}) are both "
                             f"given; keep {term.config_key}")
        scales[term.name] = value
        messages.append(deprecation_message(f"env.reward.{key}", term.config_key, where))
    out["scales"] = scales
    return out, messages


def _scale_field(term: RewardTerm) -> tuple[type, Any]:
    bounds = {"nonpositive": {"le": 0}, "nonnegative": {"ge": 0}}.get(term.sign, {})
    description = f"{term.description} Per-episode sum of scale × term logged as {term.log_key}."
    return float, Field(term.default_scale, description=description, **bounds)


#: The scale of every reward term of `racelab.reward_terms.REWARD_TERMS`, one field each.
RewardScales = create_model(
    "RewardScales",
    __base__=_Model,
    __module__=__name__,
    __doc__="The scale (weight) of each reward term, keyed by the term's name (racelab.reward_terms).",
    **{term.name: _scale_field(term) for term in REWARD_TERMS},
)


class RewardConfig(_Model):
    """Reward terms, their scales and parameters (seed eq. 1, table I and section II).

    The step reward is the sum of scale × term over the terms of `scales` (racelab.reward_terms),
    replaced by `scales.death` on a failure step. The older weight keys (w_gate, w_prog, w_time, c_death,
    w_speed, w_smooth, w_crash, w_entry) are read as the scales they name, with a DeprecatedKeyWarning.
    """

    scales: RewardScales = Field(  # type: ignore[valid-type]
        default_factory=RewardScales,
        description="Scale of each reward term by name (progress, gate, time, speed, smooth, crash, entry, death). "
        "A scale of 0 switches an added term off (neither computed nor logged); the death cost is logged at any "
        "scale.",
    )
    sigma_d: float = Field(3.0, gt=0, description="Distance scale σ_d [m] of the global progress G (eq. 2).")
    progress: Literal["global", "projection"] = Field(
        "global",
        description="Progress measure G of the progress term. 'global': G = n_passed + 1 − tanh(d/σ_d) (eq. 2); "
        "'projection': advancement along the segment between the previous and the target gate centre (the "
        "paper's first attempt, Song et al.).",
    )
    clip_tight_pair_progress: bool = Field(
        True, description="Clip negative progress increments to 0 while the target is the second gate of a "
        "tight same-direction pair (powerloop gates 2→3)."
    )
    speed_scale: float = Field(3.0, gt=0, description="Speed scale of the speed term, tanh(|v|/speed_scale) [m/s].")
    entry_threshold: float = Field(
        0.15, description="Gate-frame x [m] beyond which the entry term counts the drone as back on the approach "
        "side."
    )
    code: str | None = Field(
        None, max_length=20_000,
        description="A reward program: Python source defining `reward_terms(s)` that returns named, already "
        "weighted per-environment terms (racelab.tasks.reward_program). It replaces the built-in terms and "
        "their scales; scales.death still replaces the reward on a failure step. Checked statically before it "
        "is loaded.",
    )

    @model_validator(mode="before")
    @classmethod
    def _legacy_weight_keys(cls, data: Any) -> Any:
        if isinstance(data, dict):
            data, messages = rename_legacy_reward_keys(data, where="config")
            _warn_deprecated(messages)
        return data


class TerminationConfig(_Model):
    """Deaths and time-outs (REFERENCE §4)."""

    z_max: float = Field(3.0, description="Death above this height [m].")
    z_min: float = Field(0.1, description="Death below this height [m] once `z_min_after_s` has passed.")
    z_min_after_s: float = Field(1.5, ge=0, description="Grace time for take-off [s].")
    crash_warmup_steps: int = Field(100, ge=0, description="Contacts count only after this many policy steps.")
    crash_threshold: int = Field(
        100, ge=1, description="Death once the number of policy steps with a contact (after the warm-up) exceeds this."
    )
    wrong_way: bool = Field(False, description="Training only: death when a gate is passed the wrong way.")
    episode_length_s: float = Field(30.0, gt=0, description="Time-out [s] (1500 policy steps).")


class CurriculumStage(_Model):
    """One stage of the reset curriculum (seed table III)."""

    until: float = Field(gt=0, le=1, description="The stage holds while ρ < until (ρ = iteration / iterations).")
    unlocked: int = Field(ge=1, description="Reset gates {0, …, unlocked − 1} are allowed.")
    p0: float = Field(ge=0, le=1, description="Probability of a gate-0 (take-off) reset.")


def _table_iii() -> list[CurriculumStage]:
    return [
        CurriculumStage(until=0.05, unlocked=1, p0=1.00),
        CurriculumStage(until=0.12, unlocked=2, p0=0.55),
        CurriculumStage(until=0.25, unlocked=4, p0=0.45),
        CurriculumStage(until=0.50, unlocked=6, p0=0.40),
        CurriculumStage(until=1.00, unlocked=7, p0=0.35),
    ]


class MidLoopConfig(_Model):
    """Powerloop mid-loop reset branch (seed section IV)."""

    enabled: bool = Field(True, description="Use the branch (only on tracks with a tight same-direction pair).")
    start: float = Field(0.10, ge=0, le=1, description="The branch opens once ρ > start.")
    full_at: float = Field(0.25, ge=0, le=1, description="Its share ramps linearly to `fraction` at this ρ.")
    fraction: float = Field(0.30, ge=0, le=1, description="Largest share of resets given to the branch.")
    theta_max_early: float = Field(2 * math.pi / 3, description="ϑ_max [rad] while ρ < theta_switch.")
    theta_max: float = Field(math.pi, description="ϑ_max [rad] from theta_switch on.")
    theta_switch: float = Field(0.25, ge=0, le=1, description="ρ at which ϑ_max grows.")
    height_base: float = Field(0.8, description="z = height_base + height_span·α ± height_noise [m].")
    height_span: float = Field(1.5, description="See height_base [m].")
    height_noise: float = Field(0.15, ge=0, description="See height_base [m].")
    speed: float = Field(2.0, ge=0, description="v_loop = speed·(1 − speed_drop·α) ± speed_noise [m/s].")
    speed_drop: float = Field(0.7, ge=0, le=1, description="See speed.")
    speed_noise: float = Field(0.3, ge=0, description="See speed [m/s].")


class CurriculumConfig(_Model):
    """Reset curriculum driven by the training progress ratio ρ (seed table III)."""

    enabled: bool = Field(True, description="Off: every reset is a take-off reset at gate 0.")
    stages: list[CurriculumStage] = Field(default_factory=_table_iii, description="Stages in order of ρ.")
    midloop: MidLoopConfig = Field(default_factory=MidLoopConfig, description="Mid-loop reset branch.")

    @model_validator(mode="after")
    def _stages_cover_rho(self) -> CurriculumConfig:
        ends = [s.until for s in self.stages]
        if not ends or ends != sorted(ends) or ends[-1] != 1.0:
            raise ValueError("curriculum.stages: 'until' must increase and the last stage must end at 1.0")
        return self


class ResetConfig(_Model):
    """Placement of gate resets (seed section IV) and of race starts (REFERENCE §5)."""

    distance: tuple[float, float] = Field((0.5, 3.0), description="Distance behind the gate along its normal [m].")
    lateral: float = Field(1.0, ge=0, description="Lateral offset U(−lateral, lateral) [m].")
    height_noise: float = Field(0.3, ge=0, description="Height noise U(±) around the gate centre [m].")
    attitude_noise: tuple[float, float, float] = Field(
        (0.1, 0.1, 0.2), description="Roll, pitch, yaw noise U(±) around facing the gate [rad]."
    )
    speed: tuple[float, float] = Field((1.5, 4.0), description="Mid-track resets: speed along −n [m/s].")
    start_height: float = Field(0.05, gt=0, description="Race start height (on the ground) [m].")


class RangeFactor(_Model):
    """A multiplicative range U(low, high) applied to a nominal value."""

    low: float = Field(gt=0, description="Lowest factor (> 0).")
    high: float = Field(gt=0, description="Highest factor (≥ low; equal to low: no randomisation).")

    @model_validator(mode="after")
    def _ordered(self) -> RangeFactor:
        if self.low > self.high:
            raise ValueError(f"low ({self.low}) must not exceed high ({self.high})")
        return self


def _rf(lo: float, hi: float, description: str) -> Any:
    return Field(default_factory=lambda: RangeFactor(low=lo, high=hi), description=description)


class RandomizationConfig(_Model):
    """Per-environment domain randomisation (seed table IV); factors multiply the nominal values."""

    enabled: bool = Field(True, description="Randomise at construction (training); evaluations set it per protocol.")
    thrust_to_weight: RangeFactor = _rf(0.95, 1.05, "Factor on the thrust-to-weight ratio.")
    drag_xy: RangeFactor = _rf(0.5, 2.0, "Factor on the body-frame x and y drag coefficients (one draw for both).")
    drag_z: RangeFactor = _rf(0.5, 2.0, "Factor on the vertical (body z) drag coefficient.")
    kp_roll_pitch: RangeFactor = _rf(0.85, 1.15, "Factor on the rate PID's P gain of roll and pitch.")
    ki_roll_pitch: RangeFactor = _rf(0.85, 1.15, "Factor on the rate PID's I gain of roll and pitch.")
    kd_roll_pitch: RangeFactor = _rf(0.7, 1.3, "Factor on the rate PID's D gain of roll and pitch.")
    kp_yaw: RangeFactor = _rf(0.85, 1.15, "Factor on the rate PID's P gain of yaw.")
    ki_yaw: RangeFactor = _rf(0.85, 1.15, "Factor on the rate PID's I gain of yaw.")
    mass: RangeFactor = Field(
        default_factory=lambda: RangeFactor(low=1.0, high=1.0),
        description="Total mass factor (a payload), not part of table IV: the motors and the collective "
        "command stay the nominal vehicle's, so the thrust limit stays 0.575 N and thrust-to-weight falls as "
        "1/factor. 1.0 (off) by default; the payload protocol draws U(0.95, 1.05).",
    )


class EnvConfig(_Model):
    """The racing task."""

    track: str = Field("powerloop", description="Track name (experiments/tracks) or YAML path.")
    num_envs: int = Field(4096, ge=1, description="Parallel environments.")
    privileged_critic: bool = Field(True, description="Critic also sees body rates and world position (42-D).")
    reward: RewardConfig = Field(default_factory=RewardConfig, description="Reward terms and their scales.")
    termination: TerminationConfig = Field(default_factory=TerminationConfig, description="Deaths and time-outs.")
    curriculum: CurriculumConfig = Field(
        default_factory=CurriculumConfig, description="Reset curriculum over the training progress ρ."
    )
    resets: ResetConfig = Field(default_factory=ResetConfig, description="Placement of gate resets and race starts.")
    randomization: RandomizationConfig = Field(
        default_factory=RandomizationConfig, description="Per-environment domain randomisation."
    )


class PPOConfig(_Model):
    """PPO and network hyper-parameters (seed table V), in rsl-rl-lib 5.x terms."""

    learning_rate: float = Field(3e-4, gt=0, description="Adam learning rate the training starts with.")
    schedule: Literal["adaptive", "fixed"] = Field(
        "adaptive", description="Learning-rate schedule. 'adaptive' (rsl-rl's rule, at every mini-batch): the rate "
        "÷ 1.5 when the KL divergence between the rollout's policy and the current one exceeds 2·desired_kl, "
        "× 1.5 below desired_kl / 2, kept in [1e-5, 1e-2]; 'fixed' keeps it."
    )
    desired_kl: float = Field(0.01, gt=0, description="Target KL divergence per update of the adaptive schedule.")
    clip_param: float = Field(0.2, gt=0, description="PPO clipping range ε of the probability ratio (and of the "
                              "clipped value loss).")
    gamma: float = Field(0.99, gt=0, le=1, description="Discount factor γ per policy step.")
    lam: float = Field(0.95, gt=0, le=1, description="GAE parameter λ of the advantage estimate.")
    entropy_coef: float = Field(0.0, ge=0, description="Weight of the policy's entropy bonus in the loss.")
    max_grad_norm: float = Field(1.0, gt=0, description="Gradients are clipped to this global L2 norm.")
    value_loss_coef: float = Field(1.0, gt=0, description="Weight of the critic's value loss in the loss.")
    num_learning_epochs: int = Field(5, ge=1, description="Passes over each iteration's rollout in the update.")
    num_mini_batches: int = Field(
        4, ge=1, description="Mini-batches per pass (each holds num_envs · num_steps_per_env / this samples)."
    )
    num_steps_per_env: int = Field(24, ge=1, description="Rollout length per iteration, in policy steps per "
                                   "environment.")
    actor_hidden_dims: list[int] = Field(
        default_factory=lambda: [128, 128], description="Hidden layer widths of the actor's MLP."
    )
    critic_hidden_dims: list[int] = Field(
        default_factory=lambda: [512, 256, 128, 128], description="Hidden layer widths of the critic's MLP."
    )
    activation: str = Field("elu", description="Activation of the hidden layers, by rsl-rl's name (elu, selu, "
                            "relu, lrelu, tanh, gelu, ...).")
    init_noise_std: float = Field(1.0, gt=0, description="Initial standard deviation of each action's Gaussian "
                                  "exploration noise.")
    obs_normalization: bool = Field(
        False, description="rsl-rl's running mean/std normaliser on the actor's and the critic's observations. "
        "Off, as in the public runner configurations of the course's template (empirical_normalization = False); "
        "table V does not name it."
    )
    critic_precision: Literal["float32", "bfloat16"] = Field(
        "float32", description="Number format of the critic's hidden layers in the PPO update (its output layer, "
        "the actor and the rollout stay float32). bfloat16 speeds up a CPU iteration where the CPU has AMX or "
        "AVX512-BF16 and slows it down many times where it has neither (torch emulates it; platform train "
        "warns); docs/PERFORMANCE.md has the measurements. Needs ppo.update sync_free or cuda_graph."
    )
    update: Literal["cuda_graph", "sync_free", "rsl_rl"] = Field(
        "cuda_graph", description="PPO update loop: cuda_graph = racelab.train.ppo.GraphedPPO (sync_free with "
        "each mini-batch step replayed from one captured CUDA graph; on a CPU device the same as sync_free); "
        "sync_free = "
        "racelab.train.ppo.SyncFreePPO (rsl-rl's PPO with the learning rate, losses and NaN check kept on the "
        "device: no host sync per mini-batch or step); rsl_rl = rsl_rl.algorithms.PPO as it is."
    )

    @model_validator(mode="after")
    def _precision_needs_own_update(self) -> PPOConfig:
        if self.critic_precision != "float32" and self.update == "rsl_rl":
            raise ValueError("ppo.critic_precision bfloat16 needs ppo.update sync_free or cuda_graph "
                             "(rsl-rl's own loop has no per-network precision)")
        return self


class StageConfig(_Model):
    """One stage of a training recipe: trains `iterations` more iterations, going on from the stage before.

    The stage's configuration is the recipe's own with `overrides` applied (each stage's overrides apply to
    the recipe's configuration, not to the previous stage's). The transition options say how the stage
    takes over the previous one's checkpoint, as `platform train --fork` does.
    """

    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]{0,31}$",
                      description="Stage name (lower case, digits, - and _): run names and progress lines use it.")
    iterations: int = Field(description="Iterations this stage trains (positive).")
    overrides: dict[str, Any] = Field(
        default_factory=dict, description="Dotted configuration keys and values for this stage, validated as "
        "`--set` is, e.g. {ppo.desired_kl: 0.01, env.num_envs: 8192}. Network shapes and train.stages, "
        "train.iterations cannot change between stages."
    )
    critic_warmup: int = Field(
        0, ge=0, description="Iterations at the start of the stage that train the critic alone, the actor held "
        "as the previous stage left it (e.g. after a change of reward weights). A new critic needs at least 1."
    )
    critic_warmup_lr: float | None = Field(
        None, gt=0, description="Learning rate of the critic warm-up iterations (default: the rate the stage "
        "starts with)."
    )
    learning_rate: float | None = Field(
        None, gt=0, description="Learning rate the stage goes on with (default: the previous stage's last; with "
        "ppo.schedule fixed it stays there)."
    )
    action_std_scale: float | None = Field(
        None, gt=0, description="Multiply each action's std (exploration noise) the stage starts from by this."
    )
    critic: Literal["parent", "new"] = Field(
        "parent", description="Go on with the previous stage's critic and optimiser, or start a new critic "
        "(the actor's weights, its observation normaliser and std are kept; needs critic_warmup ≥ 1)."
    )

    @field_validator("overrides", mode="before")
    @classmethod
    def _legacy_override_keys(cls, v: Any, info: ValidationInfo) -> Any:
        if isinstance(v, dict):
            v, messages = rename_legacy_overrides(v, where=f"train.stages ({info.data.get('name')}) overrides")
            _warn_deprecated(messages)
        return v

    @field_validator("iterations")
    @classmethod
    def _positive(cls, v: int) -> int:
        if v < 1:
            raise ValueError(f"must be a positive number of iterations (got {v})")
        return v


class TrainConfig(_Model):
    """The run."""

    iterations: int = Field(
        1500, ge=1, description="PPO iterations K (ρ = k / K drives the curriculum). With train.stages: the "
        "sum of the stages' iterations (set from them)."
    )
    stages: list[StageConfig] = Field(
        default_factory=list, description="A training recipe: stages trained one after another, each going on "
        "from the previous one's last checkpoint, each a run in the run store. The curriculum's ρ counts over "
        "the whole recipe (k / the sum of all stages' iterations). Empty: one stage of train.iterations."
    )
    recipe_iterations: int | None = Field(
        None, ge=1, description="Set by a recipe on its stage runs: the iterations of the whole recipe, ρ's "
        "denominator (None: train.iterations)."
    )
    seed: int = Field(0, description="Seeds torch, numpy, Python and the environment's generator.")
    device: str = Field("cpu", description="cpu or cuda[:N].")
    save_interval: int = Field(100, ge=1, description="Checkpoint every this many iterations.")
    eval_interval: int = Field(
        0, ge=0, description="Evaluate the current policy every this many iterations and at the end (0: off). "
        "Results go to metrics.csv (Eval/*); the best by the search objective is kept as policy_best.pt "
        "with best.json."
    )
    eval_protocol: EvalProtocol = Field("robust", description="Protocol of those evaluations.")
    eval_envs: int = Field(64, ge=1, le=4096, description="Environments per evaluation during training.")
    random_episode_clock: bool = Field(
        True, description="Start a fresh run's episode clocks at random values (rsl-rl's init_at_random_ep_len, "
        "as Isaac Lab's train.py does) so that the first time-outs are not all in the same iteration. "
        "A resumed run always does this."
    )


class RaceConfig(_Model):
    """One experiment."""

    @model_validator(mode="after")
    def _iterations_of_stages(self) -> RaceConfig:
        stages = self.train.stages
        if stages:
            total = sum(st.iterations for st in stages)
            if "iterations" in self.train.model_fields_set and self.train.iterations not in (total,):
                raise ValueError(f"train.iterations ({self.train.iterations}) is not the sum of the stages' "
                                 f"iterations ({total}); leave it out of a recipe")
            self.train.iterations = total
            names = [st.name for st in stages]
            if len(set(names)) != len(names):
                raise ValueError(f"train.stages: stage names must differ (got {', '.join(names)})")
        return self

    name: str = Field("racing", description="Experiment name.")
    env: EnvConfig = Field(default_factory=EnvConfig, description="The racing task.")
    ppo: PPOConfig = Field(default_factory=PPOConfig, description="PPO and network hyper-parameters.")
    train: TrainConfig = Field(default_factory=TrainConfig, description="The run: length, seed, device, "
                               "checkpoints, evaluations, recipe stages.")


def format_errors(exc: ValidationError, *, suggest: bool = True) -> str:
    """Pydantic's errors as one line: `key: message; key: message`. An unknown key names the closest valid
    key when one is close (`suggest`).
    """
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
            if loc.rpartition(".")[0] == "env.reward.scales":
                msg = f"unknown reward term (terms: {', '.join(TERMS)})"
            close = suggest_key(loc) if suggest else None
            if close:
                msg += f" (did you mean {close}?)"
        elif err["type"] == "literal_error":
            msg = f"{msg} (got {err.get('input')!r})"
        parts.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)


def config_keys(model: type[BaseModel] = None, prefix: str = "") -> list[str]:
    """Every dotted key of the configuration (mappings and their fields)."""
    model = model or RaceConfig
    keys = []
    for name, field in model.model_fields.items():
        key = f"{prefix}{name}"
        keys.append(key)
        sub = field.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            keys.extend(config_keys(sub, key + "."))
    return keys


def suggest_key(dotted: str) -> str | None:
    """The valid dotted key closest to a misspelt one, if one is close."""
    import difflib

    numeric = [p for p in dotted.split(".") if p.isdigit()]
    if numeric:  # keys inside lists (curriculum stages, recipe stages) are not suggested
        return None
    legacy = [f"env.reward.{k}" for k in LEGACY_KEYS]  # a misspelt older key gets its new name
    found = difflib.get_close_matches(dotted, config_keys() + legacy, n=1, cutoff=0.75)
    return canonical_key(found[0]) if found else None


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> RaceConfig:
    """Load an experiment YAML; `overrides` maps dotted keys ("env.num_envs") to values.

    A file may start from another: `base: racing.yaml` (a path relative to the file) takes that file's
    configuration and sets this file's keys over it, mapping by mapping (a list replaces the base's). A
    recipe on a base (this file sets train.stages) takes its length from its stages, not the base's
    train.iterations. A deprecated key in a file or an override is read as its new one, with a warning.
    """
    path = Path(path)
    raw = _read_yaml(path)
    overrides, messages = rename_legacy_overrides(overrides or {}, where="override")
    _warn_deprecated(messages)
    for key, value in overrides.items():
        apply_override(raw, key, value)
    try:
        return RaceConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(f"{path}: {format_errors(exc)}") from exc


def _read_yaml(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    """The mapping of a config file, its `base:` chain merged in."""
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist" + (f" (the base of {seen[-1]})" if seen else ""))
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    env = raw.get("env")
    reward = env.get("reward") if isinstance(env, dict) else None
    if isinstance(reward, dict):  # each file on its own, before a base's keys are merged in
        try:
            env["reward"], messages = rename_legacy_reward_keys(reward, where=str(path))
        except ValueError as exc:
            raise ConfigError(f"{path}: {exc}") from None
        _warn_deprecated(messages)
    base = raw.pop("base", None)
    if base is None:
        return raw
    if not isinstance(base, str):
        raise ConfigError(f"{path}: base: expected the path of a config file (got {base!r})")
    base_path = (path.parent / base).resolve()
    if base_path in seen or base_path == path.resolve():
        raise ConfigError(f"{path}: base: {base} leads back to itself")
    merged = _read_yaml(base_path, (*seen, path.resolve()))
    if "stages" in (raw.get("train") or {}) and "iterations" not in raw["train"]:
        merged.get("train", {}).pop("iterations", None)
    return _merge(merged, raw)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def apply_override(raw: dict, dotted: str, value: Any) -> None:
    """Set raw["a"]["b"] = value for dotted = "a.b" (creating mappings on the way); a numeric part indexes a
    list ("env.curriculum.stages.0.until"), which must then exist in `raw`. Under a recipe stage's `overrides`
    the rest of the path is one dotted key ("train.stages.1.overrides.ppo.desired_kl" sets the stage's
    "ppo.desired_kl"). A deprecated key is set as its new one (`canonical_key`), with a DeprecatedKeyWarning.
    """
    new = canonical_key(dotted)
    if new != dotted:
        _warn_deprecated([deprecation_message(dotted, new, "override")])
        dotted = new
    node: Any = raw
    keys = dotted.split(".")
    for i, k in enumerate(keys):
        last = i == len(keys) - 1
        if isinstance(node, list):
            if not k.isdigit() or int(k) >= len(node):
                raise ConfigError(f"override {dotted!r}: {k!r} is not an index of a list of {len(node)}")
            if last:
                node[int(k)] = value
            else:
                node = node[int(k)]
        elif isinstance(node, dict):
            if k == "overrides" and not last and keys[:2] == ["train", "stages"]:
                # A stage's overrides are keyed by dotted keys themselves: the rest of the path is one key.
                node.setdefault(k, {})[canonical_key(".".join(keys[i + 1:]))] = value
                return
            if last:
                node[k] = value
            else:
                node = node.setdefault(k, {})
        else:
            raise ConfigError(f"override {dotted!r}: {keys[i - 1]!r} is not a mapping or a list")


def resolve(overrides: dict[str, Any], base: RaceConfig | None = None, *, source: str = "override") -> RaceConfig:
    """`base` (default: the defaults) with dotted overrides applied, validated. A deprecated key
    (`canonical_key`) is read as its new one with a DeprecatedKeyWarning naming `source` (e.g. "--set").
    """
    overrides, messages = rename_legacy_overrides(overrides, where=source)
    _warn_deprecated(messages)
    raw = (base or RaceConfig()).model_dump(mode="json")
    for key, value in overrides.items():
        apply_override(raw, key, value)
    if raw.get("train", {}).get("stages") and "train.iterations" not in overrides:
        raw["train"].pop("iterations", None)  # a recipe's length follows its (possibly changed) stages
    try:
        return RaceConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(format_errors(exc)) from exc


def dump_config(cfg: RaceConfig, path: str | Path) -> None:
    """Write the fully resolved configuration as YAML."""
    Path(path).write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
