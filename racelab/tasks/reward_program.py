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

In training a program's calls are timed as the numeric check times them: on the start states the task
measures the seed reward (`SEED_REWARD`) and a program whose calls then take more than `MAX_SLOWDOWN`
times that (and at least `MIN_CALL_LIMIT_S`) `SLOW_CALLS` times in a row fails with the times, so a program
that is fast on the check's probe states and slow on a track's cannot stall a run or a population.
"""

from __future__ import annotations

import ast
import functools
import math
import time
from collections.abc import Callable
from types import SimpleNamespace

import torch

from racelab.tasks.reward_check import ENTRY, STATE_FIELDS, RewardCodeError, check_reward_code
from racelab.tasks.reward_guard import Guard, RewardLimitError, guard_namespace, instrument

RewardFunction = Callable[[object], dict[str, torch.Tensor]]

_SAFE_BUILTINS = {"abs": abs, "min": min, "max": max, "float": float}

#: The seed's reward (table I) as a program: the yardstick of the time a program may take per call.
SEED_REWARD = '''def reward_terms(s):
    prog = torch.clamp(s.progress_delta, -1.0, 1.0)
    prog = torch.where(s.tight_pair, prog.clamp(min=0.0), prog)
    prog = torch.where(s.passed, torch.zeros_like(prog), prog)
    return {"progress": 15.0 * prog, "gate": 55.0 * s.passed.float(), "time": -0.08 * torch.ones_like(s.speed)}
'''
#: A program may take at most this many times the seed reward's time per call, at the training env count.
#: On the CPU at thousands of environments the cost of a call is mostly per-operation overhead: a program
#: with one term of every template family (about ten times the seed's operations) measures 15–30×, so the
#: limit leaves it room on a loaded machine; three dozen powers of a (N, 4, 4) tensor measure hundreds of
#: times the seed at 4096 (an outer product over the environments is refused by the run-time bounds first).
MAX_SLOWDOWN = 100.0
#: The least time per call a program is allowed in training [s]: below it a machine's hiccup (a collection
#: of garbage, another process) is as large as the program's own time.
MIN_CALL_LIMIT_S = 0.02
#: Calls in a row over the limit after which a program fails in training (one slow call is the machine's).
SLOW_CALLS = 3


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
        self.time_limit_s: float | None = None  # set by the task (`call_time_limit_s`); None: not timed
        self._slow_calls = 0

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
        if self.time_limit_s is None:
            return self.fn(self.state_copy(s))
        start = time.perf_counter()
        terms = self.fn(self.state_copy(s))
        elapsed = time.perf_counter() - start
        self._slow_calls = self._slow_calls + 1 if elapsed > self.time_limit_s else 0
        if self._slow_calls >= SLOW_CALLS:
            raise RewardLimitError(
                f"too slow in training: {SLOW_CALLS} calls in a row over {self.time_limit_s * 1e3:.3g} ms (the last "
                f"{elapsed * 1e3:.3g} ms at {s.speed.shape[0]} envs; at most {MAX_SLOWDOWN:.0f}× the seed reward's "
                f"time on the start states, and at least {MIN_CALL_LIMIT_S * 1e3:.0f} ms)")
        return terms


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


@functools.cache
def seed_program() -> RewardProgram:
    """The seed's reward as a loaded program (`SEED_REWARD`)."""
    return load_reward_program(SEED_REWARD, "<seed reward>")


def best_call_time(fn: RewardFunction, s, repeats: int) -> float:
    """The shortest of `repeats` timed calls of `fn` on `s` (each through `evaluate_program`) [s]."""
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        evaluate_program(fn, s)
        best = min(best, time.perf_counter() - start)
    return best


def call_time_limit_s(s, repeats: int = 3) -> float:
    """The time a program may take per call in training on states like `s`: `MAX_SLOWDOWN` times the seed
    reward's best of `repeats` calls on them (after one untimed call), and at least `MIN_CALL_LIMIT_S`.
    """
    seed = seed_program()
    best_call_time(seed, s, 1)  # warm-up
    return max(MAX_SLOWDOWN * best_call_time(seed, s, repeats), MIN_CALL_LIMIT_S)
