"""Reward programs: user or generated Python source that computes the reward terms of a step.

A program is a module defining `reward_terms(s) -> dict[str, Tensor]`: named, already weighted
per-environment terms whose sum is the step reward (the death cost still overrides it on a failure step).
`s` is a `racelab.tasks.racing_env.StepTransition`; the fields a program may read are
`racelab.search.reward_check.STATE_FIELDS`. Every program is checked statically first (no imports, no
loops, whitelisted names only) and then run with a namespace holding nothing but `torch`, `math` and
four builtins, so the check is the only way in.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from racelab.search.reward_check import ENTRY, RewardCodeError, check_reward_code

RewardFunction = Callable[[object], dict[str, torch.Tensor]]

_SAFE_BUILTINS = {"abs": abs, "min": min, "max": max, "float": float}


def load_reward_program(source: str, filename: str = "<reward program>") -> RewardFunction:
    """Check `source` and return its `reward_terms` function; raises `RewardCodeError` naming the line."""
    tree = check_reward_code(source)
    namespace: dict[str, object] = {"__builtins__": dict(_SAFE_BUILTINS), "torch": torch, "math": math}
    exec(compile(tree, filename, "exec"), namespace)  # noqa: S102 - the AST passed the whitelist check
    return namespace[ENTRY]  # type: ignore[return-value]


def evaluate_program(fn: RewardFunction, s) -> dict[str, torch.Tensor]:
    """Call a program and validate what it returns: a non-empty dict of short names to float tensors of
    shape (num_envs,) (a scalar broadcasts). Raises `RewardCodeError` otherwise.
    """
    num_envs, device = s.speed.shape[0], s.speed.device
    try:
        terms = fn(s)
    except Exception as exc:  # the program's own error, reported with its type
        raise RewardCodeError(f"reward_terms raised {type(exc).__name__}: {exc}") from None
    if not isinstance(terms, dict) or not terms:
        raise RewardCodeError("reward_terms must return a non-empty dict of name -> tensor")
    out = {}
    for name, value in terms.items():
        if not isinstance(name, str) or not name.isidentifier() or len(name) > 32:
            raise RewardCodeError(f"term name {name!r}: use a Python identifier of at most 32 characters")
        if name == "death":
            raise RewardCodeError("term name 'death' is reserved for the death cost")
        if isinstance(value, int | float):
            value = torch.full((num_envs,), float(value), device=device)
        if not isinstance(value, torch.Tensor):
            raise RewardCodeError(f"term {name!r} is a {type(value).__name__}, not a tensor")
        value = value.float()
        if value.dim() == 0:
            value = value.expand(num_envs)
        if value.shape != (num_envs,):
            raise RewardCodeError(f"term {name!r} has shape {tuple(value.shape)}, expected ({num_envs},)")
        out[name] = value
    return out


def check_finite(fn: RewardFunction, s) -> dict[str, torch.Tensor]:
    """The numeric check before training: every term finite on a batch of states."""
    terms = evaluate_program(fn, s)
    num_envs = s.speed.shape[0]
    for name, value in terms.items():
        bad = ~torch.isfinite(value)
        if bool(bad.any()):
            raise RewardCodeError(f"term {name!r} is not finite in {int(bad.sum())} of {num_envs} states")
    return terms
