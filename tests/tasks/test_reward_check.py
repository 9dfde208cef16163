"""The static checker of reward code: accepts tensor math over the step state, rejects hostile modules."""

from __future__ import annotations

import pytest

from racelab.tasks.reward_check import RewardCodeError, check_reward_code

GOOD = '''"""Progress, gates and a velocity-alignment term."""


def reward_terms(s):
    to_gate = s.gate_pos - s.pos
    align = (s.lin_vel * to_gate).sum(dim=1) / (to_gate.norm(dim=1) + 1e-6)
    return {
        "progress": torch.clamp(s.progress_delta, -1.0, 1.0) * 15.0,
        "gate": s.passed.float() * 55.0,
        "align": torch.tanh(align / 3.0) * 0.5 if True else align,
        "time": torch.ones_like(s.speed) * -0.08 * math.sqrt(1.0),
    }
'''


def test_accepts_tensor_math_over_the_state():
    check_reward_code(GOOD)


@pytest.mark.parametrize(
    ("source", "line", "reason"),
    [
        ("import os\ndef reward_terms(s):\n    return {}\n", 1, "imports are not allowed"),
        ("def reward_terms(s):\n    import os\n    return {}\n", 2, "imports are not allowed"),
        ("def reward_terms(s):\n    return {'x': s.__class__}\n", 2, "'__class__'"),
        ("def reward_terms(s):\n    return {'x': s.pos.__dict__}\n", 2, "'__dict__'"),
        ("def reward_terms(s):\n    f = open('/etc/passwd')\n    return {}\n", 2, "name 'open' is not allowed"),
        ("def reward_terms(s):\n    return {'x': eval('1')}\n", 2, "name 'eval' is not allowed"),
        ("def reward_terms(s):\n    return {'x': getattr(s, 'pos')}\n", 2, "name 'getattr' is not allowed"),
        ("def reward_terms(s):\n    while True:\n        pass\n", 2, "loops are not allowed"),
        ("def reward_terms(s):\n    for i in range(10**9):\n        pass\n    return {}\n", 2, "loops are not allowed"),
        ("def reward_terms(s):\n    return {'x': [v for v in s.pos]}\n", 2, "comprehensions are not allowed"),
        ("def reward_terms(s):\n    return {'x': torch.load('f')}\n", 2, "torch.load is not allowed"),
        ("def reward_terms(s):\n    return {'x': s.sim}\n", 2, "s.sim is not a state field"),
        ("def reward_terms(s):\n    return {'x': s.pos.cuda()}\n", 2, ".cuda is not an allowed tensor method"),
        ("def reward_terms(s):\n    torch = 1\n    return {}\n", 2, "'torch' may not be reassigned"),
        ("def reward_terms(s):\n    return {'x': 10 ** 100000}\n", 2, "exponents are limited"),
        ("def other(s):\n    return {}\n", 1, "exactly one function `reward_terms(s)`"),
        ("def reward_terms(s, t):\n    return {}\n", 1, "exactly one parameter `s`"),
        ("x = 1\ndef reward_terms(s):\n    return {}\n", 1, "only one function"),
        ("def reward_terms(s):\n    return {'x': (lambda: 1)()}\n", 2, "lambdas are not allowed"),
        ("def reward_terms(s)\n    return {}\n", 1, "syntax error"),
        ("def reward_terms(s):\n" + "    a = 1\n" * 500 + "    return {}\n", 1, "too large"),
    ],
    ids=lambda v: v if isinstance(v, str) and len(v) < 40 else None,
)
def test_rejects_hostile_modules_naming_line_and_reason(source, line, reason):
    with pytest.raises(RewardCodeError) as info:
        check_reward_code(source)
    msg = str(info.value)
    assert msg.startswith(f"line {line}:"), msg
    assert reason in msg, msg
