"""The run-time bounds of reward programs: which calls they check, what they let through."""

from __future__ import annotations

import math

import pytest
import torch

from racelab.search.reward_sandbox import probe_states
from racelab.tasks.reward_check import BUILTINS, TENSOR_METHODS, TORCH_FUNCS, RewardCodeError
from racelab.tasks.reward_guard import (
    COMBINING_BUILTINS,
    COMBINING_METHODS,
    COMBINING_TORCH,
    NAMES,
    max_elements,
)
from racelab.tasks.reward_program import evaluate_program, load_reward_program

N = 64
A, B = torch.rand(N, 1) + 0.5, torch.rand(N) + 0.5  # they broadcast to (N, N)


def grows(call) -> bool:
    """Whether `call()` yields more elements than its largest tensor holds (raising counts as not)."""
    try:
        out = call()
    except Exception:  # noqa: BLE001 - an argument it does not take is one it cannot combine
        return False
    return isinstance(out, torch.Tensor) and out.numel() > N


#: Ways of handing a callable a second tensor: as an operand, as torch.where's branches, as a bound.
SECOND_TENSOR = (lambda f: f(A, B), lambda f: f(A > 1.0, A, B), lambda f: f(A, min=B))


def test_the_calls_left_unchecked_cannot_combine_tensors():
    """Every whitelisted callable the guard leaves alone yields at most its largest tensor's elements, given a
    second tensor wherever it takes one; the combining ones it checks do grow (so the classification is the
    functions' own, and a function added to the whitelist must be classified).
    """
    for name in TORCH_FUNCS:
        f = getattr(torch, name)
        assert any(grows(lambda c=c, f=f: c(f)) for c in SECOND_TENSOR) == (name in COMBINING_TORCH), name
    for name in TENSOR_METHODS:
        f = getattr(A, name)
        assert any(grows(lambda c=c, f=f: c(lambda *a, **k: f(*a[1:], **k))) for c in SECOND_TENSOR) \
            == (name in COMBINING_METHODS), name
    assert COMBINING_BUILTINS <= BUILTINS
    for name in BUILTINS - COMBINING_BUILTINS:
        assert not grows(lambda name=name: {"abs": abs, "float": float}[name](A, B)), name
    for name in ("sqrt", "exp", "log", "tanh", "cos", "sin"):
        assert not grows(lambda name=name: getattr(math, name)(A))


def test_the_guards_names_cannot_be_spelled_by_a_program():
    assert not any(name.isidentifier() for name in NAMES.values())


def test_what_legitimate_programs_build_passes_at_any_env_count():
    """A (N, 4, 4) outer product of quaternions, a rotation's (N, 3, 3), boolean masks, integer arithmetic
    on literals, comparisons and max of scalars: within the bounds at the small batch and at 4096 envs."""
    program = load_reward_program('''def reward_terms(s):
    q = s.quat.unsqueeze(2) * s.quat.unsqueeze(1)
    r = s.lin_vel.unsqueeze(2) * s.gate_normal.unsqueeze(1)
    fast = s.speed[s.speed > 3.0].sum() / float(2 ** 16 * 65536 * 4)
    w = torch.where(s.passed, s.speed, torch.zeros_like(s.speed)).clamp(max=s.speed)
    top = max(s.dt, 0.01) * (10 ** 16 // 10 ** 15)
    return {"q": q.sum(dim=2).sum(dim=1), "r": r.sum(dim=2).sum(dim=1) + fast * 0.0, "w": w * top}
''')
    for n in (256, 4096):
        assert max_elements(n) >= 16 * n
        terms = evaluate_program(program, probe_states(n))
        assert sorted(terms) == ["q", "r", "w"] and all(v.shape == (n,) for v in terms.values())


def test_a_bound_names_the_line_and_the_shapes():
    program = load_reward_program('def reward_terms(s):\n    x = s.speed * 2.0\n'
                                  '    d = s.pos[:, 0:1] - x\n    return {"x": d.sum(dim=1)}\n')
    assert evaluate_program(program, probe_states(256))["x"].shape == (256,)  # (256, 256): within the bound
    with pytest.raises(RewardCodeError, match=r"RewardLimitError: line 3: `-` of shapes \(4096, 1\), \(4096,\) "
                                              r"would yield up to 16777216 elements, more than the 65536"):
        evaluate_program(program, probe_states(4096))
