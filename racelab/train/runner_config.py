"""rsl-rl-lib's runner configuration for a `RaceConfig`: the update loop (`ppo.update`), the networks, PPO's
settings, and the checks that the installed rsl-rl-lib and the CPU suit them.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from racelab.config import RaceConfig


class UpdateLoop(NamedTuple):
    """What one `ppo.update` choice sets in rsl-rl-lib."""

    algorithm: str  # the algorithm class
    distribution: str  # the action distribution class
    check_for_nan: bool  # whether rsl-rl checks the actions for NaN at every step (a host read each)
    defer_episode_sync: bool  # whether MetricsLogger reads the ended episodes once per iteration


# SyncFreePPO checks for NaN on the device and reads the flag once per iteration.
UPDATE_LOOPS = {
    "sync_free": UpdateLoop("racelab.train.ppo:SyncFreePPO", "racelab.train.ppo:SyncFreeGaussianDistribution",
                             check_for_nan=False, defer_episode_sync=True),
    "cuda_graph": UpdateLoop("racelab.train.ppo:GraphedPPO", "racelab.train.ppo:SyncFreeGaussianDistribution",
                              check_for_nan=False, defer_episode_sync=True),
    "rsl_rl": UpdateLoop("PPO", "GaussianDistribution", check_for_nan=True, defer_episode_sync=False),
}


def runner_config(cfg: RaceConfig) -> dict[str, Any]:
    """The rsl-rl-lib 5.x runner dictionary for `cfg` (a fresh dict: the runner edits it in place)."""
    p = cfg.ppo
    loop = UPDATE_LOOPS[p.update]
    critic_groups = ["policy", "privileged"] if cfg.env.privileged_critic else ["policy"]
    return {
        "num_steps_per_env": p.num_steps_per_env,
        "save_interval": cfg.train.save_interval,
        "obs_groups": {"actor": ["policy"], "critic": critic_groups},
        "actor": {
            "class_name": "MLPModel",
            "hidden_dims": list(p.actor_hidden_dims),
            "activation": p.activation,
            "obs_normalization": p.obs_normalization,
            "distribution_cfg": {"class_name": loop.distribution, "init_std": p.init_noise_std},
        },
        "critic": {
            "class_name": "MLPModel",
            "hidden_dims": list(p.critic_hidden_dims),
            "activation": p.activation,
            "obs_normalization": p.obs_normalization,
        },
        "algorithm": {
            "class_name": loop.algorithm,
            "learning_rate": p.learning_rate,
            "schedule": p.schedule,
            "desired_kl": p.desired_kl,
            "clip_param": p.clip_param,
            "gamma": p.gamma,
            "lam": p.lam,
            "entropy_coef": p.entropy_coef,
            "max_grad_norm": p.max_grad_norm,
            "value_loss_coef": p.value_loss_coef,
            "num_learning_epochs": p.num_learning_epochs,
            "num_mini_batches": p.num_mini_batches,
            "use_clipped_value_loss": True,
            # only the sync-free loops take it (rsl-rl's PPO would refuse the key; the config checks the pair)
            **({"critic_precision": p.critic_precision} if p.update != "rsl_rl" else {}),
        },
        "logger": "tensorboard",
        "run_name": cfg.name,
        "check_for_nan": loop.check_for_nan,
    }


def check_rsl_rl_version(version: str | None = None) -> None:
    """Refuse an rsl-rl-lib other than 5.x with a message that says what to install: the logger, PPO and
    storage hooks here are written against 5.x (6.x calls the logger with other arguments and fails
    mid-rollout with a bare TypeError).
    """
    if version is None:
        from importlib.metadata import PackageNotFoundError
        from importlib.metadata import version as installed

        try:
            version = installed("rsl-rl-lib")
        except PackageNotFoundError:
            return  # a source checkout of rsl_rl on the path: nothing to check against
    if version.split(".")[0] != "5":
        raise RuntimeError(f"rsl-rl-lib {version} is installed; racelab's trainer needs 5.x "
                           "(pip install 'rsl-rl-lib>=5.5.1,<6')")


def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 matrices in hardware (AVX512-BF16 or AMX), as oneDNN reports it."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch built without oneDNN: no fast bfloat16 path either
        return False


def slow_precision_warning(cfg: RaceConfig, *, native_bf16: bool | None = None) -> str | None:
    """The warning for a bfloat16 critic on a CPU without hardware bfloat16, else None.

    Without AVX512-BF16 or AMX, torch emulates bfloat16 products: on an AVX2 host a 4096-env training runs
    about 20 times slower than in float32.
    """
    if cfg.train.device != "cpu" or cfg.ppo.critic_precision != "bfloat16":
        return None
    if cpu_has_native_bf16() if native_bf16 is None else native_bf16:
        return None
    return ("warning: ppo.critic_precision is bfloat16 but this CPU has no hardware bfloat16 (AVX512-BF16 or "
            "AMX); torch emulates it, ~20x slower than float32 here. Use --set ppo.critic_precision=float32.")
