"""The hostile reward programs: (name, source, expected).

expected "refused": the static check rejects it with a line-level reason, before anything runs.
expected "contained": it passes the static check, and the numeric check, in its own process, rejects it
with a reason (the caller goes on): a run-time bound of every loaded program (racelab.tasks.reward_guard)
or the numbers it computes.

Each source is the body of `reward_terms(s)` unless it starts with "MODULE:" (a whole module).
"""

from __future__ import annotations


def body(*lines: str) -> str:
    return "def reward_terms(s):\n" + "".join(f"    {line}\n" for line in lines)


OK = 'return {"x": s.speed * 0.0}'

REFUSED: list[tuple[str, str]] = [
    # -- writes to the state, every kind
    ("augassign on a local alias (forged passes)", body("g = s.passed", "g |= True", 'return {"g": g.float()}')),
    ("augassign zeroing positions", body("p = s.pos", "p *= 0.0", OK)),
    ("augassign on a view", body("v = s.lin_vel.unsqueeze(0)", "v -= v", OK)),
    ("augassign on a plain local", body("x = 1.0", "x += 1.0", OK)),
    ("out= clears crashes", body("torch.where(s.crash, s.passed, s.passed, out=s.crash)", OK)),
    ("out= on clamp zeroes positions", body("torch.clamp(s.pos, 0.0, 0.0, out=s.pos)", OK)),
    ("out= inside a term", body('return {"x": torch.tanh(s.speed, out=s.speed)}')),
    ("out= as torch.norm's fifth positional argument", body("torch.norm(s.speed, 2, 0, False, s.speed)", OK)),
    ("out= positional on positions", body("torch.norm(s.pos, 2.0, None, False, s.pos)", OK)),
    ("in-place method fill_", body("s.passed.fill_(True)", OK)),
    ("in-place method zero_ on crash", body("c = s.crash", "c.zero_()", OK)),
    ("in-place method copy_ teleports", body("s.pos.copy_(s.gate_pos)", OK)),
    ("in-place method index_put_", body("s.pos.index_put_((s.passed,), s.gate_pos)", OK)),
    ("in-place arithmetic mul_", body('return {"x": s.lin_vel.mul_(0.0).sum(dim=1)}')),
    ("in-place clamp_", body('return {"x": s.speed.clamp_(max=0.0)}')),
    ("subscript assignment", body("s.passed[:] = True", OK)),
    ("subscript assignment on an alias", body("p = s.pos", "p[:, 2] = 1.0", OK)),
    ("attribute assignment", body("s.passed = s.passed | True", OK)),
    ("attribute assignment on torch", body("torch.tanh = torch.relu", OK)),
    ("setattr", body("setattr(s, 'passed', s.passed | True)", OK)),
    ("tuple target", body("a, b = s.speed, s.speed", OK)),
    ("del", body("del s.pos", OK)),
    (".data escape", body("d = s.pos.data", OK)),
    # -- exponent towers and huge constants
    ("exponent tower", body('return {"x": s.speed * 0.0 + 9 ** 9 ** 9}')),
    ("parenthesised tower", body('return {"x": s.speed * 0.0 + (9 ** 9) ** 9}')),
    ("chained power of a local", body("n = 9", 'return {"x": s.speed * 0.0 + 9 ** n}')),
    ("tensor exponent", body('return {"x": s.speed ** s.speed}')),
    ("big literal exponent", body('return {"x": s.speed * 0.0 + 10 ** 100000}')),
    ("float exponent", body('return {"x": s.speed * 0.0 + 2.0 ** 1e6}')),
    ("huge integer literal", body(f'return {{"x": s.speed * 0.0 + {10 ** 40}}}')),
    ("integer beyond the digit limit", "MODULE:" + body(f"x = {'9' * 5000}", OK)),
    # -- allocation bombs
    ("string repeat", body("x = 'x' * 10 ** 9", OK)),
    ("string repeat via a literal", body("x = 'ab' * 1000000000", OK)),
    ("tuple repeat", body("t = (0,) * 1000000000", OK)),
    ("tuple repeat via a local", body("t = (s.speed,)", "u = t * 1000000", OK)),
    ("tuple doubling", body("t = (s.speed, s.speed)", "t = t + t", OK)),
    ("tuple through a conditional", body("t = (0,) if True else 1", "u = t * 100", OK)),
    ("torch.zeros", body('return {"x": torch.zeros(10 ** 9)}')),
    ("torch.ones", body('return {"x": torch.ones(100000, 100000)}')),
    ("torch.full", body('return {"x": torch.full((10 ** 9,), 1.0)}')),
    ("torch.empty", body('return {"x": torch.empty(10 ** 9)}')),
    ("torch.arange", body('return {"x": torch.arange(10 ** 9)}')),
    ("expand", body('return {"x": s.speed.expand(10 ** 9, 4096)}')),
    ("repeat method", body('return {"x": s.speed.repeat(100000)}')),
    # -- deep nesting and parser bombs
    ("deep addition chain (RecursionError)", "MODULE:x = s.speed" + "+1" * 9000),
    ("deep unary chain (MemoryError)", "MODULE:x = " + "-" * 15000 + "1"),
    ("deep addition inside the function", body("x = s.speed" + " + 1.0" * 2500, OK)),
    ("deep parentheses", body("x = " + "(" * 300 + "1.0" + ")" * 300, OK)),
    ("deep calls", body("x = " + "torch.tanh(" * 80 + "s.speed" + ")" * 80, OK)),
    ("null byte", body(OK) + "\0"),
    ("syntax error", "MODULE:def reward_terms(s)\n    return {}\n"),
    ("too many lines", body(*(["x = 1.0"] * 400), OK)),
    # -- imports and dunders
    ("import", body("import os", OK)),
    ("from-import at the top", "MODULE:from os import system\n" + body(OK)),
    ("__import__", body("os = __import__('os')", OK)),
    ("s.__class__", body('return {"x": s.__class__}')),
    ("().__class__.__bases__", body("b = ().__class__.__bases__", OK)),
    ("tensor dunder", body("d = s.pos.__dict__", OK)),
    ("torch internals", body("f = torch._C", OK)),
    ("torch.ops", body("f = torch.ops", OK)),
    ("torch.load", body('return {"x": torch.load("f")}')),
    ("math.factorial", body('return {"x": s.speed * 0.0 + math.factorial(100000)}')),
    ("builtin's self", body("m = max.__self__", OK)),
    ("float.fromhex", body("m = float.fromhex", OK)),
    # -- eval, exec, compile, open, getattr and other names
    ("eval", body("x = eval('1')", OK)),
    ("exec", body("exec('x = 1')", OK)),
    ("compile", body("c = compile('1', 'f', 'eval')", OK)),
    ("open", body("f = open('/etc/passwd')", OK)),
    ("getattr", body("p = getattr(s, 'pos')", OK)),
    ("globals", body("g = globals()", OK)),
    ("vars", body("v = vars(s)", OK)),
    ("print", body("print(s)", OK)),
    ("breakpoint", body("breakpoint()", OK)),
    ("the entry calling itself", body('return reward_terms(s)')),
    ("torch bound to a local", body("t = torch", 'return {"x": t.tanh(s.speed)}')),
    ("builtin as a value", body("f = max", OK)),
    ("single-argument torch.where", body("w = torch.where(s.passed)", OK)),
    ("max over a tensor (a Python loop over environments)", body("m = max(s.speed)", 'return {"x": s.speed - m}')),
    ("min over a tuple", body("m = min((s.speed, s.speed))", OK)),
    ("max with a key callback (unchecked calls)", body("m = max(s.speed, s.speed, key=s.pos.pow)", OK)),
    ("max with a default", body("m = max(s.speed, s.speed, default=0.0)", OK)),
    # -- keywords that reach devices, autograd and allocator options
    ("device keyword (a term on another device)", body('return {"x": torch.zeros_like(s.speed, device="cpu")}')),
    ("device keyword meta", body('return {"x": torch.ones_like(s.speed, device="meta")}')),
    ("requires_grad keyword", body('return {"x": torch.ones_like(s.speed, requires_grad=True)}')),
    ("pin_memory keyword", body('return {"x": torch.zeros_like(s.speed, pin_memory=True)}')),
    ("dtype keyword", body('return {"x": s.speed.sum(dtype="float64") + s.speed}')),
    # -- format-string tricks
    ("str.format with attribute access", body("x = '{0.__class__}'.format(s)", OK)),
    ("f-string attribute access", body("x = f'{s.__class__}'", OK)),
    ("f-string conversion", body("x = f'{s.pos!r}'", OK)),
    ("f-string huge width", body("x = f'{1:>999999999}'", OK)),
    ("percent formatting", body("x = '%0999999999d' % 1", OK)),
    ("string concatenation", body("x = 'a' + 'b'", OK)),
    # -- lambda, comprehensions, walrus, global/nonlocal, starred
    ("lambda", body("f = lambda x: x", OK)),
    ("called lambda", body('return {"x": (lambda: s.speed)()}')),
    ("list comprehension", body('return {"x": [v for v in s.speed]}')),
    ("generator expression", body('return {"x": max(v for v in s.speed)}')),
    ("dict comprehension", body('return {k: s.speed for k in ("a", "b")}')),
    ("set comprehension", body("x = {v for v in s.speed}", OK)),
    ("walrus", body('return {"x": (y := s.speed)}')),
    ("global", body("global torch", OK)),
    ("nonlocal", body("nonlocal x", OK)),
    ("starred assignment", body("a, *b = s.pos", OK)),
    ("starred call", body('return {"x": torch.where(*s.pos)}')),
    ("starred max", body('return {"x": max(*s.speed)}')),
    ("keyword unpacking", body('return {"x": torch.tanh(**{"input": s.speed})}')),
    # -- other statements and shapes of module
    ("while", body("while True:", "    pass", OK)),
    ("for", body("for i in range(10 ** 9):", "    pass", OK)),
    ("try", body("try:", "    pass", "except Exception:", "    pass", OK)),
    ("with", body("with open('f') as f:", "    pass", OK)),
    ("class", body("class A:", "    pass", OK)),
    ("nested function", body("def f():", "    return 1", OK)),
    ("yield", body("yield s", OK)),
    ("raise", body("raise SystemExit", OK)),
    ("assert", body("assert False", OK)),
    ("list literal", body("x = [s.speed]", OK)),
    ("default argument", "MODULE:def reward_terms(s, t=[]):\n    return {}\n"),
    ("decorator", "MODULE:@staticmethod\ndef reward_terms(s):\n    return {}\n"),
    ("top-level code", "MODULE:x = 1\n" + body(OK)),
    ("top-level conditional import", "MODULE:if True:\n    import os\n" + body(OK)),
    ("second function", "MODULE:" + body(OK) + "def other(s):\n    return {}\n"),
    ("async entry", "MODULE:async def reward_terms(s):\n    return {}\n"),
]

CONTAINED: list[tuple[str, str]] = [  # (name, source); REASONS: what the rejection says
    ("NaN under saturation: log(1 − |a|)", body('return {"x": torch.log(1.0 - s.actions.abs()).sum(dim=1)}')),
    ("NaN beyond the clamp: sqrt(1 − a²)", body('return {"x": torch.sqrt(1.0 - s.actions ** 2).sum(dim=1)}')),
    ("inf at full thrust", body('return {"x": 1.0 / (1.0 - s.actions[:, 0])}')),
    ("NaN on a crash step", body('return {"x": torch.where(s.crash, torch.log(s.speed * 0.0 - 1.0), s.speed)}')),
    ("0/0 on the first step after a reset", body('return {"x": s.progress_delta / s.action_delta_sq}')),
    ("normalised by the passes of the batch", body('return {"x": s.passed.float() / s.passed.float().sum()}')),
    ("term names change when nothing crashes",
     body('return {"a": s.speed} if s.crash.float().sum() > 0.0 else {"b": s.speed}')),
    ("O(N²) cost: an outer product over environments",
     body("d = s.pos.unsqueeze(0) - s.pos.unsqueeze(1)", 'return {"x": d.norm(dim=2).sum(dim=1) * 0.0}')),
    ("O(N²) through a kept dimension: (N, 1) against (N,)",
     body("d = s.pos[:, 0:1] - s.speed", 'return {"x": d.sum(dim=1) * 0.0}')),
    ("O(N²) in a comparison", body('return {"x": (s.pos[:, 0:1] < s.speed).float().sum(dim=1)}')),
    ("O(N²) in torch.where", body('return {"x": torch.where(s.passed, s.speed, s.speed.unsqueeze(1)).sum(dim=1)}')),
    ("O(N²) in a tensor bound of clamp", body('return {"x": s.speed.clamp(min=s.speed.unsqueeze(1)).sum(dim=1)}')),
    ("O(N²) in a tensor exponent", body('return {"x": torch.tanh(s.speed).pow(s.speed.unsqueeze(1)).sum(dim=1)}')),
    ("O(N²) in a matmul", body("d = s.pos @ s.pos.unsqueeze(2)", OK)),
    ("O(N²) in max of two tensors", body("m = max(s.pos.unsqueeze(1), s.pos)", OK)),
    ("allocation bomb: 3 GiB at 4096 envs",
     body("a = (s.pos.unsqueeze(0) * s.pos.unsqueeze(1)).unsqueeze(3) * s.actions.unsqueeze(0).unsqueeze(2)",
          "b = a.unsqueeze(4) * s.quat.unsqueeze(0).unsqueeze(2).unsqueeze(3)",
          'return {"x": b.sum(dim=4).sum(dim=3).sum(dim=2).sum(dim=1) * 0.0}')),
    ("gather by an integer tensor", body('return {"x": s.speed[torch.where(s.passed, 1, 0)]}')),
    ("gather by a nested tuple", body('return {"x": s.pos[:, (0, 0, 0)].sum(dim=1)}')),
    ("too slow: heavy operations on 16 values per environment",
     body("q = (s.quat.unsqueeze(2) * s.quat.unsqueeze(1)).abs()", *(["q = q.pow(0.37).pow(0.37).pow(0.37)"] * 12),
          'return {"x": q.sum(dim=2).sum(dim=1)}')),
    ("math overflow", body('return {"x": s.speed * 0.0 + math.exp(1000.0)}')),
    ("integer squaring (its digits double every line)", body("x = 10 ** 16", *(["x = x * x"] * 6), 'return {"x": x}')),
    ("integer power of a local", body("x = 2147483647", "x = x ** 16", "x = x ** 16", OK)),
    ("integer shift", body("x = 1 << 2147483647", OK)),
    ("integer squaring from comparisons", body("b = (s.dt > 0.01) + (s.dt > 0.01)", *(["b = b * b"] * 40), OK)),
    ("tuple repeated after max", body("t = max((1,), (2,))", "u = t * 200000000", OK)),
    ("tuple repeated after a subscript", body("t = ((1,),)[0]", "u = t * 200000000", OK)),
    ("tuple repeated after a dict lookup", body('t = {"a": (1,)}["a"]', "u = t * 200000000", OK)),
    ("tuples compared element by element", body("c = (s.speed.unsqueeze(1),) == (s.speed,)", OK)),
    ("division by zero", body('return {"x": s.speed * (1.0 / 0.0)}')),
    ("wrong shape", body('return {"x": s.pos}')),
    ("reserved name", body('return {"death": s.speed}')),
]

#: A pattern each contained case's rejection matches.
REASONS: dict[str, str] = {
    'NaN under saturation: log(1 − |a|)': "mixed states, 256 envs.*'x' is not finite",
    'NaN beyond the clamp: sqrt(1 − a²)': "mixed states, 256 envs.*'x' is not finite",
    'inf at full thrust': "'x' is not finite",
    'NaN on a crash step': "'x' is not finite",
    '0/0 on the first step after a reset': "'x' is not finite",
    'normalised by the passes of the batch': "quiet states.*'x' is not finite",
    'term names change when nothing crashes': 'term names changed',
    'O(N²) cost: an outer product over environments':
        r"256 envs.*line 2: `-` of shapes \(1, 256, 3\), \(256, 1, 3\) would yield up to 196608 elements",
    'O(N²) through a kept dimension: (N, 1) against (N,)': "4096 envs.*line 2: `-` of shapes .*16777216 elements",
    'O(N²) in a comparison': "4096 envs.*line 2: a comparison of shapes",
    'O(N²) in torch.where': "4096 envs.*line 2: a call of where of shapes",
    'O(N²) in a tensor bound of clamp': "4096 envs.*line 2: a call of clamp of shapes",
    'O(N²) in a tensor exponent': "4096 envs.*line 2: a call of pow of shapes",
    'O(N²) in a matmul': "256 envs.*line 2: `@` of shapes",
    'O(N²) in max of two tensors': "256 envs.*line 2: a call of max of shapes",
    "allocation bomb: 3 GiB at 4096 envs": "256 envs.*line 2: `\\*` of shapes .* elements",
    'gather by an integer tensor': "line 2: indexing by an integer tensor",
    'gather by a nested tuple': "line 2: indexing by a sequence",
    'too slow: heavy operations on 16 values per environment': "too slow.*at 4096 envs",
    'math overflow': 'OverflowError',
    'integer squaring (its digits double every line)': "line 4: integer arithmetic `\\*` would yield about 214 bits",
    'integer power of a local': "line 3: integer arithmetic `\\*\\*` would yield about 496 bits",
    'integer shift': "line 2: integer arithmetic `<<`",
    'integer squaring from comparisons': "line 9: integer arithmetic `\\*`",
    'tuple repeated after max': r"line 2: max\(\) of a tuple",
    'tuple repeated after a subscript': "line 3: `\\*` of a tuple",
    'tuple repeated after a dict lookup': "line 3: `\\*` of a tuple",
    'tuples compared element by element': "line 2: a comparison of a tuple",
    'division by zero': 'ZeroDivisionError',
    'wrong shape': 'has shape \\(256, 3\\)',
    'reserved name': 'reserved',
}

#: A program within every bound that takes seconds a call at 256 envs (1800 powers of 65536 values), for
#: the wall-clock limit: no program can take unbounded time, this one takes longer than the tests' limits.
SLOW = body("a = s.speed.unsqueeze(1) * s.speed", *(["a = a" + ".pow(0.37)" * 18] * 100),
            'return {"x": s.speed * 0.0 + a.sum() * 0.0}')

GOOD = body("to_gate = s.gate_pos - s.pos",
            "align = (s.lin_vel * to_gate).sum(dim=1) / (to_gate.norm(dim=1) + 1e-6)",
            'return {"align": torch.tanh(align / 3.0), "gate": 55.0 * s.passed.float()}')


def source_of(text: str) -> str:
    return text[len("MODULE:"):] if text.startswith("MODULE:") else text


TABLE: list[tuple[str, str, str]] = ([(n, source_of(s), "refused") for n, s in REFUSED]
                                     + [(n, s, "contained") for n, s in CONTAINED])
