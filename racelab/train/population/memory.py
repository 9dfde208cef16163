"""How much device memory a population needs, checked before anything is built on a CUDA device.

The estimate counts the buffers that grow with K·N and the mini-batch, from the configuration alone:

- the rollout storage of `BatchedPPO`: per member T·N transitions of the observation groups (36 + 6
  floats with the privileged critic), actions, means and stds (3 × 4), and rewards, dones, values,
  log-probabilities, returns and advantages (6), float32;
- the update: the gathered mini-batch (the same fields for T·N / M samples) and the activations autograd
  keeps for the backward of both networks (two tensors per hidden layer per sample), per member;
- the simulator and task state: about 200 float32 values per environment;
- the networks with their gradients and Adam's two moments (four copies of the parameters).

It leaves out the CUDA context, allocator rounding and the captured graphs' pools, so it is a lower bound:
a population it refuses cannot fit, one it accepts may still not.
"""

from __future__ import annotations

from collections.abc import Sequence

from racelab.config import ConfigError, RaceConfig

_FLOAT = 4  # bytes
_ENV_STATE_FLOATS = 200  # simulator, task and observation buffers per environment
_OBS, _PRIVILEGED, _ACTIONS = 36, 6, 4


def _parameters(inputs: int, hidden: Sequence[int], outputs: int) -> int:
    sizes = [inputs, *hidden, outputs]
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


def estimate_bytes(members: Sequence[RaceConfig]) -> int:
    """The lower-bound estimate of the module docstring for the population `members`, in bytes."""
    if not members:
        return 0
    cfg = members[0]
    k, n, t = len(members), cfg.env.num_envs, cfg.ppo.num_steps_per_env
    critic_in = _OBS + (_PRIVILEGED if cfg.env.privileged_critic else 0)
    per_sample = _OBS + (critic_in - _OBS) + 3 * _ACTIONS + 6
    storage = k * t * n * per_sample
    batch = max(1, t * n // cfg.ppo.num_mini_batches)
    activations = 2 * (sum(cfg.ppo.actor_hidden_dims) + sum(cfg.ppo.critic_hidden_dims))
    update = k * batch * (per_sample + activations)
    env = k * n * _ENV_STATE_FLOATS
    params = _parameters(_OBS, cfg.ppo.actor_hidden_dims, _ACTIONS) + _ACTIONS
    params += _parameters(critic_in, cfg.ppo.critic_hidden_dims, 1)
    return _FLOAT * (storage + update + env + 4 * k * params)


def check_fits(members: Sequence[RaceConfig], free_bytes: int) -> None:
    """A ConfigError with the estimate when the population cannot fit in `free_bytes` of device memory."""
    need = estimate_bytes(members)
    if need > free_bytes:
        cfg = members[0]
        per_member = need / len(members)
        fits = max(0, int(free_bytes // per_member))
        raise ConfigError(
            f"a population of {len(members)} members × {cfg.env.num_envs} envs needs at least "
            f"{need / 2**30:.1f} GiB of device memory ({per_member / 2**20:.0f} MiB per member: rollout storage, "
            f"mini-batch and activations, simulator state, networks and Adam), but {cfg.train.device} has "
            f"{free_bytes / 2**30:.1f} GiB free; at most {fits} such members fit, or lower env.num_envs")
