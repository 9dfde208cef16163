"""Which configuration keys a population's members may set each their own way, and the check of the rest.

A population is K `RaceConfig`s trained in one process on one environment of K·N envs. Everything a
member's numbers depend on that the batched computation can hold per member may differ:

- reward: every scale (`scales.<term>`, death included), the progress measure (`progress`, `sigma_d`),
  `entry_threshold`, `clip_tight_pair_progress`, `speed_scale`, and the reward program (`code`, one per
  member: the reward-code search trains a round's candidates as one population);
- curriculum: `enabled`, its stages, the mid-loop branch's schedule (`enabled`, `start`, `full_at`,
  `fraction`, `theta_*`);
- domain randomisation: `enabled` and every range;
- PPO: learning rate, schedule, desired KL, clip, entropy and value-loss coefficients, γ, λ, max grad
  norm, the initial action std;
- the run: name, seed.

The keys in `SHARED_KEYS` are constants of one kernel launch, one network shape or one loop for all
members (a key names itself and everything under it); they must be equal, and `check_members` says
which key differs between which members. `UNSUPPORTED` are features a population does not run at all.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from racelab.config import ConfigError, RaceConfig

#: Keys (and the keys under them) that every member must set to the same value, with why.
SHARED_KEYS: dict[str, str] = {
    "env.num_envs": "N, the environments per member",
    "env.track": "one track for the simulator of all members",
    "env.privileged_critic": "the critic's observation groups (its input shape)",
    "env.termination": "constants of the task kernel",
    "env.resets": "constants of the reset kernel",
    "env.curriculum.midloop.height_base": "a constant of the reset kernel",
    "env.curriculum.midloop.height_span": "a constant of the reset kernel",
    "env.curriculum.midloop.height_noise": "a constant of the reset kernel",
    "env.curriculum.midloop.speed": "a constant of the reset kernel",
    "env.curriculum.midloop.speed_drop": "a constant of the reset kernel",
    "env.curriculum.midloop.speed_noise": "a constant of the reset kernel",
    "ppo.num_learning_epochs": "one update loop for all members",
    "ppo.num_mini_batches": "one update loop for all members",
    "ppo.num_steps_per_env": "one rollout for all members",
    "ppo.actor_hidden_dims": "the batched actor's shape",
    "ppo.critic_hidden_dims": "the batched critic's shape",
    "ppo.activation": "the batched networks' activation",
    "ppo.obs_normalization": "the batched networks' layers",
    "train.iterations": "one training loop (and ρ) for all members",
    "train.device": "one device for the batched computation",
    "train.save_interval": "checkpoints of all members at the same iterations",
    "train.random_episode_clock": "one start of the episode clocks",
    "train.recipe_iterations": "ρ's denominator",
}

#: Settings a population does not train, with the value it needs.
UNSUPPORTED: dict[str, tuple[Any, str]] = {
    "train.stages": ([], "a population trains one stage; train the recipes' stages as runs"),
    "train.eval_interval": (0, "a population evaluates its members after training"),
    "ppo.critic_precision": ("float32", "the batched critic runs in float32"),
}


def _flatten(raw: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(raw, dict):
        out: dict[str, Any] = {}
        for key, value in raw.items():
            out.update(_flatten(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: raw}


def _value_at(flat: dict[str, Any], key: str) -> Any:
    """The value of `key` (a leaf) or of every leaf under it (a mapping), comparable with ==."""
    if key in flat:
        return flat[key]
    return {k: v for k, v in flat.items() if k.startswith(key + ".")}


def member_label(cfg: RaceConfig, k: int) -> str:
    """How errors and progress lines name member k."""
    return f"member {k} ({cfg.name})"


def check_members(members: Sequence[RaceConfig]) -> None:
    """Raise a ConfigError naming the key and the members when a shared key differs or a member sets
    something a population does not run; also when there are no members or two share a name.
    """
    if not members:
        raise ConfigError("a population needs at least one member")
    names = [m.name for m in members]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ConfigError(f"population members need distinct names (name): {', '.join(repeated)} repeated")
    flats = [_flatten(m.model_dump(mode="json")) for m in members]
    for k, (member, flat) in enumerate(zip(members, flats, strict=True)):
        for key, (needed, why) in UNSUPPORTED.items():
            value = flat.get(key, _value_at(flat, key))
            if value != needed:
                raise ConfigError(f"{key}: {member_label(member, k)} sets {_short(value)}; a population needs "
                                  f"{needed!r} ({why})")
    for key, why in SHARED_KEYS.items():
        values = [_value_at(f, key) for f in flats]
        if all(v == values[0] for v in values[1:]):
            continue
        differ = [k for k, v in enumerate(values) if v != values[0]]
        shown = ", ".join(f"{member_label(members[k], k)}: {_short(values[k])}" for k in [0, *differ])
        raise ConfigError(f"{key} must be the same for every member of a population ({why}); it differs: {shown}")


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def check_varied_keys(keys: Sequence[str], where: str) -> None:
    """Refuse up front dotted keys that would have to differ between members (a search space's): a key of
    `SHARED_KEYS` (or one under or above it) or an `UNSUPPORTED` setting; the error names `where` and the key.
    """
    for key in keys:
        for fixed in [*SHARED_KEYS, *UNSUPPORTED]:
            if key == fixed or key.startswith(fixed + ".") or fixed.startswith(key + "."):
                why = SHARED_KEYS.get(fixed) or UNSUPPORTED[fixed][1]
                raise ConfigError(f"{where}: {key} cannot differ between the members of a population ({why})")
