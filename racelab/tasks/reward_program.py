"""Reward programs: user or generated Python source that computes the reward terms of a step.

A program is a module defining `reward_terms(s) -> dict[str, Tensor]`: named, already weighted
per-environment terms whose sum is the step reward (the death cost still overrides it on a failure step).
`s` is a `racelab.tasks.transition.StepTransition`; the fields a program may read are
`racelab.tasks.reward_check.STATE_FIELDS`. Every program is checked statically first (no imports, no
loops, no writes, whitelisted names only) and then run with a namespace holding nothing but `torch`, `math`,
four builtins and its run-time bounds (racelab.tasks.reward_guard: no intermediate tensor beyond a few
elements per environment, no gather, no unbounded integer), so the check is the only way in and no state,
probe or real, makes a call take unbounded time or memory.

A program never sees the caller's tensors: `RewardProgram` hands it a fresh state holding clones of the
fields it reads (found in its syntax tree), so even code that got past the checker cannot change the
simulator or the task's buffers; lap times, gate passes, crashes and deaths come only from the task kernels.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable
from types import SimpleNamespace

import torch

from racelab.tasks.reward_check import ENTRY, STATE_FIELDS, RewardCodeError, check_reward_code
from racelab.tasks.reward_guard import Guard, guard_namespace, instrument

RewardFunction = Callable[[object], dict[str, torch.Tensor]]

_SAFE_BUILTINS = {"abs": abs, "min": min, "max": max, "float": float}


class RewardProgram:
    """A loaded program: calling it with a step state runs `reward_terms` on a copy of that state.

    Copies, not read-only views: torch has no tensor a callee cannot write (`inference_mode` tensors and
    `requires_grad` leaves can still be changed in place, `.data` and `out=` get around flags), while a
    clone of each field the program reads is exact, cannot alias the simulator's or the task's buffers,
    and costs a few (num_envs × ≤ 4) copies per step, next to nothing beside the simulation.

    Attributes:
        fn: The module's `reward_terms`.
        fields: The state fields the program reads (`s.<field>` in its source); only these are copied.
        guard: The run-time bounds compiled into `fn` (`load_reward_program`), set to the state's env count
            on each call; None for a function that has none.
    """

    def __init__(self, fn: RewardFunction, fields: frozenset[str] = STATE_FIELDS, guard: Guard | None = None) -> None:
        self.fn = fn
        self.fields = frozenset(fields) & STATE_FIELDS
        self.guard = guard

    def state_copy(self, s) -> SimpleNamespace:
        """The fields of `s` the program reads, cloned (tensors) or copied (the step `dt`)."""
        out = SimpleNamespace()
        for name in self.fields:
            value = getattr(s, name, None)
            setattr(out, name, value.clone() if isinstance(value, torch.Tensor) else value)
        return out

    def __call__(self, s) -> dict[str, torch.Tensor]:
        """The program's terms for the step state `s` (which it cannot change)."""
        if self.guard is not None:
            self.guard.set_envs(s.speed.shape[0])
        return self.fn(self.state_copy(s))


def fields_read(tree: ast.AST) -> frozenset[str]:
    """The state fields a checked program reads: every `s.<field>`."""
    return frozenset(n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)
                     and n.value.id == "s" and n.attr in STATE_FIELDS)


def load_reward_program(source: str, filename: str = "<reward program>") -> RewardProgram:
    """Check `source` and return its program, its run-time bounds compiled in; raises `RewardCodeError`
    naming the line.
    """
    tree = check_reward_code(source)
    fields = fields_read(tree)
    guard = Guard()
    namespace: dict[str, object] = {"__builtins__": dict(_SAFE_BUILTINS), "torch": torch, "math": math,
                                    **guard_namespace(guard)}
    try:
        code = compile(instrument(tree), filename, "exec")
    except Exception as exc:  # noqa: BLE001 - the checker compiled it already; any failure is a rejection
        raise RewardCodeError(f"line 1: the compiler gave up ({type(exc).__name__})") from None
    exec(code, namespace)  # noqa: S102 - the AST passed the whitelist check; it only defines the function
    return RewardProgram(namespace[ENTRY], fields, guard)  # type: ignore[arg-type]


def evaluate_program(fn: RewardFunction, s) -> dict[str, torch.Tensor]:
    """Call a program and validate what it returns: a non-empty dict of short names to float tensors of
    shape (num_envs,) (a scalar broadcasts). Raises `RewardCodeError` otherwise.
    """
    num_envs, device = s.speed.shape[0], s.speed.device
    try:
        terms = fn(s)
    except Exception as exc:  # the program's own error, reported with its type
        raise RewardCodeError(f"reward_terms raised {type(exc).__name__}: {str(exc)[:500]}") from None
    if not isinstance(terms, dict) or not terms:
        raise RewardCodeError("reward_terms must return a non-empty dict of name -> tensor")
    out = {}
    for name, value in terms.items():
        if not isinstance(name, str) or not name.isidentifier() or len(name) > 32:
            # a key that is no string is named by its type: printed, a tuple of tensors runs to megabytes
            shown = repr(name[:40]) if isinstance(name, str) else f"of type {type(name).__name__}"
            raise RewardCodeError(f"term name {shown}: use a Python identifier of at most 32 characters")
        if name == "death":
            raise RewardCodeError("term name 'death' is reserved for the death cost")
        if isinstance(value, int | float):
            try:
                value = torch.full((num_envs,), float(value), device=device)
            except OverflowError:
                raise RewardCodeError(f"term {name!r} is a number too large for a float") from None
        if not isinstance(value, torch.Tensor):
            raise RewardCodeError(f"term {name!r} is a {type(value).__name__}, not a tensor")
        if value.is_complex():
            raise RewardCodeError(f"term {name!r} is complex")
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
