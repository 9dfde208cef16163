"""The reward terms of the racing task: one registry naming each term, its default scale, what it computes
and how it is logged (seed eq. 1, table I and section II).

Everything that speaks of a reward term reads it from here:
    the config     `env.reward.scales` has one field per term, with its default and description
                   (`racelab.config.RewardScales`); a term's older weight key (`w_prog`, `c_death`, ...) is
                   read as its scale with a deprecation warning
    the env        `RacingEnv` weighs the torch function of each term (`racelab.tasks.racing_env.
                   TERM_FUNCTIONS`) by its scale, in the order of `REWARD_TERMS`
    the logging    the mean per-episode sum of a term is `Episode_Reward/<name>` (`log_key`)
    the ablations  a term is switched on or off by one override, `env.reward.scales.<name>`
                   (`experiments/studies/ablations.yaml`)

Pure data beside the config (layer 0): it imports nothing heavy, so that the config loads it without torch
or Warp.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

#: Prefix of the per-episode reward metrics, one per term (Isaac Lab's naming).
LOG_PREFIX = "Episode_Reward/"


def log_key(name: str) -> str:
    """The metric of a term's mean per-episode sum: `Episode_Reward/<name>` (reward programs' terms too)."""
    return f"{LOG_PREFIX}{name}"


@dataclass(frozen=True)
class RewardTerm:
    """One reward term.

    Attributes:
        name: The term's name: the key of its scale (`env.reward.scales.<name>`) and of its metric.
        default_scale: The seed's scale (table I; 0 for the optional terms the paper ablated: off).
        description: What the term computes, per environment and policy step (unweighted).
        reads: The outputs of the task kernel (`racelab.tasks.task_kernels.task_step`) the term is computed
            from: fields of `StepTransition` of the same names, and the env's failure flag `died`.
        sign: "nonpositive" / "nonnegative": the scale must be ≤ 0 / ≥ 0 (a penalty / a bonus); "any".
        legacy_key: The older `env.reward` key of its weight, still read (mapped, with a warning).
        replaces_reward: True for the death cost: on a failure step the reward is the scale alone (the other
            terms are not added); otherwise the term is added to the step reward.
    """

    name: str
    default_scale: float
    description: str
    reads: tuple[str, ...]
    legacy_key: str
    sign: Literal["any", "nonpositive", "nonnegative"] = "any"
    replaces_reward: bool = False

    @property
    def log_key(self) -> str:
        """`Episode_Reward/<name>`."""
        return log_key(self.name)

    @property
    def config_key(self) -> str:
        """The dotted config key of the term's scale: `env.reward.scales.<name>`."""
        return f"env.reward.scales.{self.name}"


#: The terms in the order the env sums them and logs them (its per-episode sums have one column per term
#: with a non-zero scale, in this order, then the death cost).
REWARD_TERMS: tuple[RewardTerm, ...] = (
    RewardTerm(
        "progress", 15.0, "Dense progress r_prog = clamp(G(t) − G(t−1), −1, 1) (eqs. 2–3), G by "
        "env.reward.progress; 0 on a gate-pass step, negative increments clipped to 0 on a tight same-direction "
        "pair with env.reward.clip_tight_pair_progress.",
        ("progress_delta", "tight_pair", "passed"), "w_prog",
    ),
    RewardTerm("gate", 55.0, "Gate-pass bonus r_gate: 1 on the step the crossing test of eq. 4 fires, else 0.",
               ("passed",), "w_gate"),
    RewardTerm("time", -0.08, "Time term r_time: 1 every step (a negative scale makes it a time penalty).",
               (), "w_time"),
    RewardTerm("speed", 0.0, "Speed bonus tanh(|v| / env.reward.speed_scale) (ablated in the paper: off).",
               ("speed",), "w_speed"),
    RewardTerm("smooth", 0.0, "Action smoothness ‖a_t − a_{t−1}‖², a penalty (scale ≤ 0; ablated in the paper: "
               "off).", ("action_delta_sq",), "w_smooth", sign="nonpositive"),
    RewardTerm("crash", 0.0, "Crash: 1 on a step with a contact after env.termination.crash_warmup_steps, a "
               "penalty (scale ≤ 0; ablated in the paper: off).", ("crash",), "w_crash", sign="nonpositive"),
    RewardTerm("entry", 0.0, "Entry half-plane bonus: 1 once per visit, when the drone is back on the approach "
               "side (gate-frame x > env.reward.entry_threshold) of the second gate of a tight same-direction "
               "pair (scale ≥ 0; ablated in the paper: off).", ("entry",), "w_entry", sign="nonnegative"),
    RewardTerm("death", -80.0, "Death cost: on a failure step (REFERENCE §4) the reward is this scale alone, "
               "with or without a reward program.", ("died",), "c_death", replaces_reward=True),
)

#: The terms by name.
TERMS: dict[str, RewardTerm] = {t.name: t for t in REWARD_TERMS}
#: The terms added to the step reward (all but the death cost), in summation order.
SUMMED_TERMS: tuple[RewardTerm, ...] = tuple(t for t in REWARD_TERMS if not t.replaces_reward)
#: The older weight keys of `env.reward` → the term each weighs.
LEGACY_KEYS: dict[str, str] = {t.legacy_key: t.name for t in REWARD_TERMS}
