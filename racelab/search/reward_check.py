"""Static check of reward code before it is loaded (generated or supplied; issue 6's safety layer).

A reward module defines one function `reward_terms(s)` returning a dict of named per-environment tensors;
`s` is the environment's step state. The module is parsed (never executed) and rejected unless it uses
only: the parameter `s` and its whitelisted fields, local variables, numeric and short string constants,
arithmetic, comparisons, conditional expressions, subscripts, dict/tuple literals, and calls of
whitelisted `torch.*`, `math.*` functions, tensor methods and a few builtins. No imports, no loops or
comprehensions (so no Python-level loops over environments), no attribute names with a leading
underscore, no other global names, bounded size. Each rejection names the line and the reason.
"""

from __future__ import annotations

import ast

#: Fields of the step state a reward may read (see racelab.tasks.racing_env.StepTransition and the sim).
STATE_FIELDS = frozenset({
    "passed", "progress_delta", "tight_pair", "speed", "action_delta_sq", "crash", "entry",
    "pos", "lin_vel", "ang_vel", "quat", "actions", "gate_pos", "gate_normal", "next_gate_pos", "gate_local",
    "dt",
})
TORCH_FUNCS = frozenset({
    "tanh", "exp", "log", "sqrt", "abs", "clamp", "where", "minimum", "maximum", "sigmoid", "sum", "norm",
    "cos", "sin", "atan2", "zeros_like", "ones_like", "square", "sign", "relu",
})
MATH_NAMES = frozenset({"pi", "e", "sqrt", "exp", "log", "tanh", "cos", "sin"})
TENSOR_METHODS = frozenset({"clamp", "norm", "sum", "abs", "float", "pow", "mean", "sqrt", "square", "unsqueeze",
                            "squeeze", "tanh", "exp"})
BUILTINS = frozenset({"abs", "min", "max", "float"})
ENTRY = "reward_terms"
MAX_CHARS = 20_000
MAX_LINES = 200
MAX_STRING = 64

_ALLOWED_NODES = (
    ast.Module, ast.FunctionDef, ast.arguments, ast.arg, ast.Return, ast.Assign, ast.AugAssign, ast.Expr,
    ast.Name, ast.Load, ast.Store, ast.Constant, ast.BinOp, ast.UnaryOp, ast.BoolOp, ast.Compare, ast.IfExp,
    ast.Call, ast.keyword, ast.Attribute, ast.Subscript, ast.Slice, ast.Tuple, ast.Dict, ast.If, ast.Pass,
    ast.operator, ast.unaryop, ast.boolop, ast.cmpop, ast.expr_context,
)


class RewardCodeError(ValueError):
    """Reward code was rejected; the message names the line and the reason."""


def _fail(node: ast.AST, why: str) -> RewardCodeError:
    return RewardCodeError(f"line {getattr(node, 'lineno', '?')}: {why}")


def check_reward_code(source: str) -> ast.Module:
    """Parse and check `source`; returns its AST or raises `RewardCodeError`."""
    if len(source) > MAX_CHARS or source.count("\n") > MAX_LINES:
        raise RewardCodeError(f"line 1: module too large (at most {MAX_LINES} lines, {MAX_CHARS} characters)")
    try:
        tree = ast.parse(source)
    except SyntaxError as exc:
        raise RewardCodeError(f"line {exc.lineno}: syntax error: {exc.msg}") from None
    functions = [n for n in tree.body if isinstance(n, ast.FunctionDef)]
    for node in tree.body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            raise _fail(node, "imports are not allowed")
        if isinstance(node, ast.FunctionDef) or (isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)):
            continue
        raise _fail(node, f"only one function `{ENTRY}(s)` and a docstring may stand at the top level "
                          f"(found {type(node).__name__})")
    if len(functions) != 1 or functions[0].name != ENTRY:
        raise RewardCodeError(f"line 1: the module must define exactly one function `{ENTRY}(s)`")
    fn = functions[0]
    args = fn.args
    if fn.decorator_list or [a.arg for a in args.args] != ["s"] or args.vararg or args.kwarg or args.kwonlyargs \
            or args.defaults or args.posonlyargs:
        raise _fail(fn, f"`{ENTRY}` takes exactly one parameter `s`, no defaults or decorators")
    local_names = {"s"}
    for node in ast.walk(fn):
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            local_names.add(node.id)
    for node in ast.walk(tree):
        _check_node(node, local_names)
    return tree


def _check_node(node: ast.AST, local_names: set[str]) -> None:
    if not isinstance(node, _ALLOWED_NODES):
        kind = type(node).__name__
        hint = {"Import": "imports are not allowed", "ImportFrom": "imports are not allowed",
                "For": "loops are not allowed (use tensor operations)", "While": "loops are not allowed",
                "ListComp": "comprehensions are not allowed", "GeneratorExp": "comprehensions are not allowed",
                "Lambda": "lambdas are not allowed", "ClassDef": "classes are not allowed",
                "With": "`with` is not allowed", "Try": "`try` is not allowed", "Global": "`global` is not allowed"}
        raise _fail(node, hint.get(kind, f"{kind} is not allowed in reward code"))
    if isinstance(node, ast.FunctionDef) and node.name != ENTRY:
        raise _fail(node, "nested functions are not allowed")
    if isinstance(node, ast.Constant) and isinstance(node.value, str | bytes) and len(node.value) > MAX_STRING:
        raise _fail(node, f"string constants are limited to {MAX_STRING} characters")
    if isinstance(node, ast.Constant) and isinstance(node.value, bytes):
        raise _fail(node, "bytes constants are not allowed")
    if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load):
        if node.id not in local_names and node.id not in BUILTINS and node.id not in ("torch", "math"):
            raise _fail(node, f"name {node.id!r} is not allowed (use s.<field>, torch.*, math.* or locals)")
    if isinstance(node, ast.Attribute):
        if node.attr.startswith("_"):
            raise _fail(node, f"attribute {node.attr!r}: names starting with '_' are not allowed")
        base = node.value
        if isinstance(base, ast.Name) and base.id == "torch":
            if node.attr not in TORCH_FUNCS:
                raise _fail(node, f"torch.{node.attr} is not allowed; allowed: {', '.join(sorted(TORCH_FUNCS))}")
        elif isinstance(base, ast.Name) and base.id == "math":
            if node.attr not in MATH_NAMES:
                raise _fail(node, f"math.{node.attr} is not allowed")
        elif isinstance(base, ast.Name) and base.id == "s":
            if node.attr not in STATE_FIELDS:
                raise _fail(node, f"s.{node.attr} is not a state field; fields: {', '.join(sorted(STATE_FIELDS))}")
        elif node.attr not in TENSOR_METHODS:
            raise _fail(node, f".{node.attr} is not an allowed tensor method")
    if isinstance(node, ast.Assign | ast.AugAssign):
        targets = node.targets if isinstance(node, ast.Assign) else [node.target]
        for t in targets:
            if not isinstance(t, ast.Name):
                raise _fail(node, "only plain local names may be assigned")
            if t.id in ("s", "torch", "math") or t.id in BUILTINS:
                raise _fail(node, f"{t.id!r} may not be reassigned")
    if isinstance(node, ast.Call):
        f = node.func
        if isinstance(f, ast.Name):
            if f.id not in BUILTINS:
                raise _fail(node, f"name {f.id!r} is not allowed (calls: torch.*, math.*, tensor methods, "
                                  f"{', '.join(sorted(BUILTINS))})")
        elif not isinstance(f, ast.Attribute):
            _check_node(f, local_names)  # the callee's own reason (a lambda, …) first
            raise _fail(node, "only torch.*, math.*, tensor methods and abs/min/max/float may be called")
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
        exp = node.right
        if isinstance(exp, ast.Constant) and isinstance(exp.value, int | float) and abs(exp.value) > 16:
            raise _fail(node, "exponents are limited to |16|")
