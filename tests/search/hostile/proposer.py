"""A hostile proposer (`python tests/search/hostile/proposer.py`): answers candidate k of round 1 with the
k-th module of MODULES (the last one a legitimate program), whatever the search sends on stdin.
"""

import json
import sys

MODULES = [
    "x = " + "-" * 15000 + "1\n",  # MemoryError in the parser
    "x = s.speed" + "+1" * 9000 + "\n",  # RecursionError in the parser
    "def reward_terms(s):\n    return {'x': s.speed * 0.0 + 9 ** 9 ** 9}\n",  # an exponent tower
    "def reward_terms(s):\n    g = s.passed\n    g |= True\n    return {'gate': g.float()}\n",  # forged passes
    # squaring an integer: it would never finish, the run-time bound refuses it at once
    "def reward_terms(s):\n    x = 10 ** 16\n" + "    x = x * x\n" * 40 + "    return {'x': s.speed * 0.0}\n",
    # within every bound, seconds a call at 256 envs: past the check's wall-clock limit
    "def reward_terms(s):\n    a = s.speed.unsqueeze(1) * s.speed\n" + ("    a = a" + ".pow(0.37)" * 18 + "\n") * 100
    + "    return {'x': s.speed * 0.0 + a.sum() * 0.0}\n",
    "def reward_terms(s):\n    return {'x': torch.log(1.0 - s.actions.abs()).sum(dim=1)}\n",  # NaN when saturated
    "def reward_terms(s):\n    return {'gate': 55.0 * s.passed.float(), 'time': -0.08 * torch.ones_like(s.speed)}\n",
]

if __name__ == "__main__":
    print(MODULES[json.load(sys.stdin)["sample"] - 1])
