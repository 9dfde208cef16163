"""Static check of reward code before it is loaded (generated or supplied): the reward sandbox's first layer.

A reward module defines one function `reward_terms(s)` returning a dict of named per-environment tensors;
`s` is the environment's step state. The module is parsed and compiled (never executed) and rejected
unless it uses only: the parameter `s` and its whitelisted fields, local variables, numeric constants,
short strings as dict keys and subscripts, arithmetic, comparisons, conditional expressions, subscripts,
dict/tuple literals, and calls of whitelisted `torch.*`, `math.*` functions, tensor methods and a few
builtins, with whitelisted keywords (`KEYWORDS`: no `device=`, `dtype=`, `requires_grad=`, …). No imports, no
loops or comprehensions, and `min`/`max` only of two or more values, without `key=` (so no Python-level
loops over environments), no attribute names with a leading underscore, no other global names, bounded
size and nesting.

A program may only compute and return: it cannot write anything. Assignments bind plain local names only
(no subscript or attribute targets), augmented assignment (`x += …`, in place on a tensor) is refused, and
so are the `out=` keyword (and `torch.norm`'s fifth positional parameter, which is `out`) and every
in-place method (names ending in `_`: `add_`, `copy_`, …). Nor may it
build things whose cost is not bounded by its size: powers need a literal exponent of at most
`MAX_EXPONENT` (no towers), strings and tuples may not be repeated or concatenated, integer literals are
bounded, and no allocator taking a size is whitelisted (only `zeros_like`/`ones_like`); what depends on
values (sizes that follow the state, integers from comparisons) is bounded when the program runs
(racelab.tasks.reward_guard). Every rejection is
a `RewardCodeError` naming the line and the reason, also when the parser or the compiler itself gives up
(a MemoryError or RecursionError on a pathological module is a rejection, not a crash of the caller).
"""

from __future__ import annotations

import ast

#: Fields of the step state a reward may read (see racelab.tasks.transition.StepTransition and the sim).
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
#: Keyword arguments a call may name: dimensions, bounds, norms and the tensor functions' own parameter
#: names. Nothing that picks a device, a dtype, autograd or an output buffer.
KEYWORDS = frozenset({"dim", "keepdim", "min", "max", "p", "exponent", "input", "other", "condition"})
#: Positional arguments torch.norm takes before its fifth, `out`: (input, p, dim, keepdim).
NORM_ARGS = 4
ENTRY = "reward_terms"
MAX_CHARS = 20_000
MAX_LINES = 200
MAX_STRING = 64
#: Deepest nesting of the syntax tree (the templates reach about 15; the compiler recurses per level).
MAX_DEPTH = 64
#: Largest |exponent| of `**`; the exponent must be a numeric literal (or +, −, ×, ÷ of two, as `1 / 3`).
MAX_EXPONENT = 16
#: Largest |integer literal|.
MAX_INT = 2**31

_ALLOWED_NODES = (
    ast.Module, ast.FunctionDef, ast.arguments, ast.arg, ast.Return, ast.Assign, ast.Expr,
    ast.Name, ast.Load, ast.Store, ast.Constant, ast.BinOp, ast.UnaryOp, ast.BoolOp, ast.Compare, ast.IfExp,
    ast.Call, ast.keyword, ast.Attribute, ast.Subscript, ast.Slice, ast.Tuple, ast.Dict, ast.If, ast.Pass,
    ast.operator, ast.unaryop, ast.boolop, ast.cmpop, ast.expr_context,
)
_HINTS = {
    "Import": "imports are not allowed", "ImportFrom": "imports are not allowed",
    "For": "loops are not allowed (use tensor operations)", "AsyncFor": "loops are not allowed",
    "While": "loops are not allowed",
    "ListComp": "comprehensions are not allowed", "SetComp": "comprehensions are not allowed",
    "DictComp": "comprehensions are not allowed", "GeneratorExp": "comprehensions are not allowed",
    "comprehension": "comprehensions are not allowed",
    "Lambda": "lambdas are not allowed", "ClassDef": "classes are not allowed",
    "With": "`with` is not allowed", "withitem": "`with` is not allowed", "Try": "`try` is not allowed",
    "Global": "`global` is not allowed",
    "Nonlocal": "`nonlocal` is not allowed", "NamedExpr": "the walrus operator `:=` is not allowed",
    "Starred": "starred unpacking is not allowed", "JoinedStr": "f-strings are not allowed",
    "FormattedValue": "f-strings are not allowed", "AugAssign":
    "augmented assignment (`x += …`) is not allowed: it writes a tensor in place; write `x = x + …`",
    "Delete": "`del` is not allowed", "List": "lists are not allowed (use tuples or tensors)",
    "Set": "sets are not allowed", "Yield": "`yield` is not allowed", "YieldFrom": "`yield` is not allowed",
    "Await": "`await` is not allowed", "AsyncFunctionDef": "async functions are not allowed",
    "Raise": "`raise` is not allowed", "Assert": "`assert` is not allowed", "AnnAssign":
    "annotated assignment is not allowed",
}


class RewardCodeError(ValueError):
    """Reward code was rejected; the message names the line and the reason."""


class _Checker:
    """One module's check: the parent of every node (for lines and contexts) and the local names."""

    def __init__(self, tree: ast.Module) -> None:
        self.parent: dict[ast.AST, ast.AST] = {}
        for node in ast.walk(tree):  # iterative: safe on a deep tree
            for child in ast.iter_child_nodes(node):
                self.parent[child] = node
        self.tuple_names: set[str] = set()

    def line(self, node: ast.AST) -> int | str:
        while node is not None:
            if getattr(node, "lineno", None) is not None:
                return node.lineno
            node = self.parent.get(node)
        return 1

    def fail(self, node: ast.AST, why: str) -> RewardCodeError:
        return RewardCodeError(f"line {self.line(node)}: {why}")


def _fail(node: ast.AST, why: str) -> RewardCodeError:
    return RewardCodeError(f"line {getattr(node, 'lineno', 1)}: {why}")


def _depth_check(tree: ast.AST) -> None:
    """Refuse a tree nested deeper than MAX_DEPTH (iteratively: the check itself must not recurse)."""
    stack = [(tree, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise _fail(node, f"expression nested too deeply (at most {MAX_DEPTH} levels)")
        stack.extend((child, depth + 1) for child in ast.iter_child_nodes(node))


def check_reward_code(source: str) -> ast.Module:
    """Parse, compile and check `source`; returns its AST or raises `RewardCodeError`. Never raises
    anything else for a string argument (the parser's and the compiler's own failures are rejections).
    """
    if not isinstance(source, str):
        raise RewardCodeError("line 1: reward code must be a string")
    if len(source) > MAX_CHARS or source.count("\n") > MAX_LINES:
        raise RewardCodeError(f"line 1: module too large (at most {MAX_LINES} lines, {MAX_CHARS} characters)")
    try:
        tree = ast.parse(source)
    except SyntaxError as exc:
        raise RewardCodeError(f"line {exc.lineno or 1}: syntax error: {exc.msg}") from None
    except Exception as exc:  # noqa: BLE001 - MemoryError, RecursionError, ValueError (NUL bytes, huge ints), …
        raise RewardCodeError(f"line 1: the parser gave up ({type(exc).__name__}: {str(exc)[:200]})") from None
    _depth_check(tree)
    _check_module(tree)
    try:
        compile(tree, "<reward program>", "exec")
    except SyntaxError as exc:
        raise RewardCodeError(f"line {exc.lineno or 1}: {exc.msg}") from None
    except Exception as exc:  # noqa: BLE001 - as for the parser
        raise RewardCodeError(f"line 1: the compiler gave up ({type(exc).__name__}: {str(exc)[:200]})") from None
    return tree


def _check_module(tree: ast.Module) -> None:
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
            or args.defaults or args.kw_defaults or args.posonlyargs or fn.returns or args.args[0].annotation:
        raise _fail(fn, f"`{ENTRY}` takes exactly one parameter `s`, no defaults, annotations or decorators")
    checker = _Checker(tree)
    local_names = {"s"}
    for node in ast.walk(fn):
        if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            local_names.add(node.id)
    checker.tuple_names = _tuple_names(fn)
    # Nodes in source order (line, column), so that the first problem of the module is the one reported.
    nodes = sorted(ast.walk(tree), key=lambda n: (getattr(n, "lineno", 0) or 0, getattr(n, "col_offset", 0) or 0))
    for node in nodes:
        _check_node(node, local_names, checker)


def _tuple_names(fn: ast.FunctionDef) -> set[str]:
    """Local names ever bound to a tuple literal (or to such a name): they may not be repeated or added."""
    names: set[str] = set()
    assigns = [n for n in ast.walk(fn) if isinstance(n, ast.Assign)]
    changed = True
    while changed:
        changed = False
        for a in assigns:
            if _is_sequence(a.value, names):
                for t in a.targets:
                    if isinstance(t, ast.Name) and t.id not in names:
                        names.add(t.id)
                        changed = True
    return names


def _is_sequence(node: ast.AST, tuple_names: set[str]) -> bool:
    """A tuple, string or a name bound to a tuple (through conditional expressions too)."""
    if isinstance(node, ast.Tuple):
        return True
    if isinstance(node, ast.Constant) and isinstance(node.value, str | bytes | tuple):
        return True
    if isinstance(node, ast.Name):
        return node.id in tuple_names
    if isinstance(node, ast.IfExp):
        return _is_sequence(node.body, tuple_names) or _is_sequence(node.orelse, tuple_names)
    if isinstance(node, ast.BoolOp):
        return any(_is_sequence(v, tuple_names) for v in node.values)
    return False


def _string_allowed(node: ast.Constant, checker: _Checker) -> bool:
    """Strings may stand as a docstring, a dict key, a subscript, a keyword's value or float's argument."""
    parent = checker.parent.get(node)
    if isinstance(parent, ast.Expr):
        return isinstance(checker.parent.get(parent), ast.Module | ast.FunctionDef)
    if isinstance(parent, ast.Dict):
        return any(k is node for k in parent.keys)
    if isinstance(parent, ast.Subscript):
        return parent.slice is node
    if isinstance(parent, ast.keyword):
        return True
    if isinstance(parent, ast.Call):
        return isinstance(parent.func, ast.Name) and parent.func.id == "float" and node in parent.args
    return False


def _literal_value(node: ast.AST, depth: int = 0) -> float | None:
    """The value of a numeric literal, a signed one or +, −, ×, ÷ of two such (`1 / 3`), each of magnitude
    at most MAX_EXPONENT; None for anything else (names, calls, powers, larger numbers).
    """
    if depth > 3:
        return None
    if isinstance(node, ast.Constant):
        v = node.value
        ok = isinstance(v, int | float) and not isinstance(v, bool) and abs(v) <= MAX_EXPONENT
        return float(v) if ok else None
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        v = _literal_value(node.operand, depth + 1)
        return None if v is None else (-v if isinstance(node.op, ast.USub) else v)
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add | ast.Sub | ast.Mult | ast.Div):
        a, b = _literal_value(node.left, depth + 1), _literal_value(node.right, depth + 1)
        if a is None or b is None or (isinstance(node.op, ast.Div) and b == 0.0):
            return None
        if isinstance(node.op, ast.Add):
            v = a + b
        elif isinstance(node.op, ast.Sub):
            v = a - b
        elif isinstance(node.op, ast.Mult):
            v = a * b
        else:
            v = a / b
        return v if abs(v) <= MAX_EXPONENT else None
    return None


def _small_number(node: ast.AST) -> bool:
    """A numeric literal expression of magnitude at most MAX_EXPONENT (see `_literal_value`)."""
    return _literal_value(node) is not None


def _check_node(node: ast.AST, local_names: set[str], checker: _Checker) -> None:
    fail = checker.fail
    if not isinstance(node, _ALLOWED_NODES):
        kind = type(node).__name__
        raise fail(node, _HINTS.get(kind, f"{kind} is not allowed in reward code"))
    if isinstance(node, ast.FunctionDef) and node.name != ENTRY:
        raise fail(node, "nested functions are not allowed")
    if isinstance(node, ast.Constant):
        value = node.value
        if isinstance(value, bytes):
            raise fail(node, "bytes constants are not allowed")
        if isinstance(value, str):
            if len(value) > MAX_STRING:
                raise fail(node, f"string constants are limited to {MAX_STRING} characters")
            if not _string_allowed(node, checker):
                raise fail(node, "strings may only be dict keys, subscripts, keyword values or docstrings")
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) > MAX_INT:
            raise fail(node, f"integer constants are limited to |{MAX_INT}| (write a float)")
        if isinstance(value, complex):
            raise fail(node, "complex constants are not allowed")
    if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load):
        if node.id not in local_names and node.id not in BUILTINS and node.id not in ("torch", "math"):
            raise fail(node, f"name {node.id!r} is not allowed (use s.<field>, torch.*, math.* or locals)")
        parent = checker.parent.get(node)
        if node.id in ("torch", "math") and not (isinstance(parent, ast.Attribute) and parent.value is node):
            raise fail(node, f"{node.id!r} may only be used as `{node.id}.<name>`")
        if node.id in BUILTINS and node.id not in local_names and not (
                isinstance(parent, ast.Call) and parent.func is node):
            raise fail(node, f"the builtin {node.id!r} may only be called")
    if isinstance(node, ast.Attribute):
        if node.attr.startswith("_"):
            raise fail(node, f"attribute {node.attr!r}: names starting with '_' are not allowed")
        if node.attr.endswith("_"):
            raise fail(node, f".{node.attr} is an in-place method: reward code may only compute and return values")
        if isinstance(node.ctx, ast.Store | ast.Del):
            raise fail(node, "attribute assignment is not allowed (the state is read-only)")
        base = node.value
        if isinstance(base, ast.Name) and base.id == "torch":
            if node.attr not in TORCH_FUNCS:
                raise fail(node, f"torch.{node.attr} is not allowed; allowed: {', '.join(sorted(TORCH_FUNCS))}")
        elif isinstance(base, ast.Name) and base.id == "math":
            if node.attr not in MATH_NAMES:
                raise fail(node, f"math.{node.attr} is not allowed")
        elif isinstance(base, ast.Name) and base.id == "s":
            if node.attr not in STATE_FIELDS:
                raise fail(node, f"s.{node.attr} is not a state field; fields: {', '.join(sorted(STATE_FIELDS))}")
        elif node.attr not in TENSOR_METHODS:
            raise fail(node, f".{node.attr} is not an allowed tensor method")
    if isinstance(node, ast.Subscript) and isinstance(node.ctx, ast.Store | ast.Del):
        raise fail(node, "subscript assignment is not allowed (the state is read-only; build a new tensor with "
                         "torch.where)")
    if isinstance(node, ast.Assign):
        for t in node.targets:
            if isinstance(t, ast.Subscript):
                raise fail(node, "subscript assignment is not allowed (the state is read-only; build a new "
                                 "tensor with torch.where)")
            if isinstance(t, ast.Attribute):
                raise fail(node, "attribute assignment is not allowed (the state is read-only)")
            if not isinstance(t, ast.Name):
                raise fail(node, "only plain local names may be assigned")
            if t.id in ("s", "torch", "math") or t.id in BUILTINS:
                raise fail(node, f"{t.id!r} may not be reassigned")
    if isinstance(node, ast.keyword):
        if node.arg is None:
            raise fail(node, "`**` unpacking of keyword arguments is not allowed")
        if node.arg == "out":
            raise fail(node, "the `out=` keyword is not allowed: reward code may only compute and return values")
        if node.arg not in KEYWORDS:
            raise fail(node, f"the keyword {node.arg}= is not allowed; keywords: {', '.join(sorted(KEYWORDS))}")
    if isinstance(node, ast.Call):
        f = node.func
        if isinstance(f, ast.Name):
            if f.id not in BUILTINS:
                raise fail(node, f"name {f.id!r} is not allowed (calls: torch.*, math.*, tensor methods, "
                                 f"{', '.join(sorted(BUILTINS))})")
            if f.id in ("min", "max") and (len(node.args) < 2 or node.keywords):
                raise fail(node, f"{f.id}() takes two or more values and no keywords (of one argument it loops "
                                 f"over its elements in Python; use torch.{f.id}imum or a tensor reduction)")
        elif not isinstance(f, ast.Attribute):
            _check_node(f, local_names, checker)  # the callee's own reason (a lambda, …) first
            raise fail(node, "only torch.*, math.*, tensor methods and abs/min/max/float may be called")
        elif isinstance(f.value, ast.Name) and f.value.id == "torch" and f.attr == "where" and len(node.args) != 3:
            raise fail(node, "torch.where takes exactly (condition, x, y)")
        elif isinstance(f.value, ast.Name) and f.value.id == "torch" and f.attr == "norm" \
                and len(node.args) > NORM_ARGS:
            raise fail(node, "torch.norm takes at most (input, p, dim, keepdim) positionally: its fifth "
                             "parameter is `out`, a write; reward code may only compute and return values")
    if isinstance(node, ast.BinOp):
        if isinstance(node.op, ast.Pow):
            if isinstance(node.left, ast.BinOp) and isinstance(node.left.op, ast.Pow):
                raise fail(node, "power towers are not allowed")
            if not _small_number(node.right):
                raise fail(node, f"exponents are limited to |{MAX_EXPONENT}| and must be numeric literals "
                                 "(power towers are not allowed)")
        if _is_sequence(node.left, checker.tuple_names) or _is_sequence(node.right, checker.tuple_names):
            raise fail(node, "tuples and strings may not be repeated, concatenated or formatted")
