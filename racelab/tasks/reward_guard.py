"""Run-time bounds of reward programs: what holds on every state, not only on the numeric check's.

The numeric check (racelab.search.reward_sandbox) runs a program on probe states under time and memory
limits, but a program can take another path on the states of training: an `if` on the state, a comparison
used as a dimension, a boolean mask. Sizes, and with them time and memory, can depend on the data, and a
program can even tell the probe states from a track's (the probes' gates are all different). So every
loaded program runs under bounds that hold on any state, in the check process and in training alike:

- no tensor operation of two or more tensors (the only ones that grow beyond their operands: broadcasting,
  matmul) may yield more than `max_elements(num_envs)` elements (`MAX_ELEMENTS_PER_ENV` per environment,
  at least `MIN_ELEMENTS`); it is refused before it allocates. Every other whitelisted operation yields at
  most the elements of its operand, and the state's fields hold at most 4 per environment, so no tensor of
  a program grows past the bound;
- no index is an integer tensor or a sequence (a gather, which can yield more than it indexes);
- no arithmetic on Python integers yields more than `MAX_INT_BITS` bits (squaring doubles an integer's
  digits: a few dozen lines of it never finish, in one operation that cannot be interrupted);
- only numbers and tensors are operands of arithmetic and comparisons (no tuple repeated or joined, no
  tuple compared element by element).

`instrument` compiles the bounds into a checked program's syntax tree: each binary operator, comparison,
call and computed subscript becomes a call of a `Guard` method, which checks its operands and then does the
operation. The guard's names are not identifiers, so the program's own code cannot name or shadow them.
"""

from __future__ import annotations

import ast
import operator

import torch

from racelab.tasks.reward_check import RewardCodeError

#: Elements per environment an intermediate tensor may hold (a (N, 4, 4) outer product of quaternions).
MAX_ELEMENTS_PER_ENV = 16
#: Elements any intermediate tensor may hold, whatever the env count (small batches are not refused more).
MIN_ELEMENTS = 2**16
#: Bits of the largest Python integer a product, power or shift may yield (bounded from the operands' bits).
MAX_INT_BITS = 128

_BINARY = {
    "Add": operator.add, "Sub": operator.sub, "Mult": operator.mul, "MatMult": operator.matmul,
    "Div": operator.truediv, "FloorDiv": operator.floordiv, "Mod": operator.mod, "Pow": operator.pow,
    "LShift": operator.lshift, "RShift": operator.rshift, "BitOr": operator.or_, "BitXor": operator.xor,
    "BitAnd": operator.and_,
}
_SYMBOL = {"Add": "+", "Sub": "-", "Mult": "*", "MatMult": "@", "Div": "/", "FloorDiv": "//", "Mod": "%",
           "Pow": "**", "LShift": "<<", "RShift": ">>", "BitOr": "|", "BitXor": "^", "BitAnd": "&"}
_COMPARE = {
    "Eq": operator.eq, "NotEq": operator.ne, "Lt": operator.lt, "LtE": operator.le, "Gt": operator.gt,
    "GtE": operator.ge, "Is": operator.is_, "IsNot": operator.is_not,
    "In": lambda a, b: a in b, "NotIn": lambda a, b: a not in b,
}
_NUMBER = (int, float, complex)  # bool is an int
_OPERAND = (torch.Tensor, *_NUMBER)
#: Upper bounds of the bits of `a op b` for integers, from a's bits and b: a product, a power, a shift.
_INT_GROWTH = {"Mult": lambda bits, b: bits + b.bit_length(), "Pow": lambda bits, b: bits * max(b, 0),
               "LShift": lambda bits, b: bits + max(b, 0)}
#: The whitelisted callables (racelab.tasks.reward_check) that combine tensors: `torch.where(c, x, y)`,
#: `torch.clamp(x, lo, hi)`, `x.pow(y)`, `max(a, b)` compare or broadcast their tensor arguments. Every
#: other one yields at most the elements of its one tensor, so its calls are not instrumented.
COMBINING_TORCH = frozenset({"clamp", "where", "minimum", "maximum", "atan2"})
COMBINING_METHODS = frozenset({"clamp", "pow"})
COMBINING_BUILTINS = frozenset({"min", "max"})
#: The names the instrumented program calls (not identifiers: no source can spell them).
NAMES = {"binop": "guard:binop", "compare": "guard:compare", "call": "guard:call", "index": "guard:index",
         "item": "guard:item"}


class RewardLimitError(RewardCodeError):
    """A reward program's operation was refused by a run-time bound; the message names the line."""


def max_elements(num_envs: int) -> int:
    """The most elements an intermediate tensor may hold at `num_envs` environments."""
    return max(MAX_ELEMENTS_PER_ENV * num_envs, MIN_ELEMENTS)


def _broadcast_elements(shapes: list[torch.Size]) -> int:
    """An upper bound of the elements an operation of tensors of `shapes` yields: the product, over
    right-aligned dimensions, of the largest size (exact for broadcasting, an upper bound for matmul).
    """
    total = 1
    for k in range(1, max(len(s) for s in shapes) + 1):
        total *= max(s[-k] if len(s) >= k else 1 for s in shapes)
    return total


class Guard:
    """The bounds of one program; `limit` is set for each call from the state's env count."""

    def __init__(self) -> None:
        self.limit = MIN_ELEMENTS

    def set_envs(self, num_envs: int) -> None:
        """The bound of the next call, whose state has `num_envs` environments."""
        self.limit = max_elements(num_envs)

    def _tensors(self, line: int, what, tensors: list[torch.Tensor]) -> None:
        """Refuse an operation (`what`: its words, or the function called) of `tensors` beyond the bound."""
        shapes = [t.shape for t in tensors]
        if all(s == shapes[0] for s in shapes):
            return
        n = _broadcast_elements(shapes)
        if n > self.limit:
            if not isinstance(what, str):
                what = f"a call of {getattr(what, '__name__', 'a function')}"
            raise RewardLimitError(
                f"line {line}: {what} of shapes {', '.join(str(tuple(s)) for s in shapes)} would yield up to {n} "
                f"elements, more than the {self.limit} an intermediate may hold ({MAX_ELEMENTS_PER_ENV} per "
                "environment): does it combine the environments with each other (an outer product)?")

    @staticmethod
    def _operand(line: int, what: str, value: object) -> None:
        if not isinstance(value, _OPERAND):
            raise RewardLimitError(f"line {line}: {what} of a {type(value).__name__}: only numbers and tensors "
                                   "may be computed with (tuples may not be repeated, joined or compared)")

    def binop(self, line: int, op: str, a, b):
        """`a op b`."""
        if isinstance(a, torch.Tensor):
            if isinstance(b, torch.Tensor):
                if a.shape != b.shape:
                    self._tensors(line, f"`{_SYMBOL[op]}`", [a, b])
            elif not isinstance(b, _NUMBER):
                self._operand(line, f"`{_SYMBOL[op]}`", b)
        elif isinstance(b, torch.Tensor):
            if not isinstance(a, _NUMBER):
                self._operand(line, f"`{_SYMBOL[op]}`", a)
        elif isinstance(a, int) and isinstance(b, int):
            if op in _INT_GROWTH:
                bits = _INT_GROWTH[op](a.bit_length(), b)
                if bits > MAX_INT_BITS:
                    raise RewardLimitError(f"line {line}: integer arithmetic `{_SYMBOL[op]}` would yield about "
                                           f"{bits} bits, more than {MAX_INT_BITS} (write a float: 10.0 ** 16)")
        elif not (isinstance(a, _NUMBER) and isinstance(b, _NUMBER)):
            self._operand(line, f"`{_SYMBOL[op]}`", a)
            self._operand(line, f"`{_SYMBOL[op]}`", b)
        return _BINARY[op](a, b)

    def compare(self, line: int, ops: tuple[str, ...], *operands):
        """`operands[0] ops[0] operands[1] ops[1] …`, as Python chains it (the operands already evaluated)."""
        for i, op in enumerate(ops):
            a, b = operands[i], operands[i + 1]
            if op not in ("Is", "IsNot"):
                self._operand(line, "a comparison", a)
                self._operand(line, "a comparison", b)
                if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
                    self._tensors(line, "a comparison", [a, b])
            result = _COMPARE[op](a, b)
            if i == len(ops) - 1 or not result:
                return result
        raise AssertionError("a comparison has at least one operator")

    def call(self, line: int, f, *args, **kwargs):
        """`f(*args, **kwargs)`, its tensors (the tensor of a method included) checked together."""
        tensors = [v for v in args if isinstance(v, torch.Tensor)]
        if kwargs:
            tensors += [v for v in kwargs.values() if isinstance(v, torch.Tensor)]
        owner = getattr(f, "__self__", None)
        if isinstance(owner, torch.Tensor):
            tensors.append(owner)
        if f is min or f is max:  # they compare their arguments
            for v in (*args, *kwargs.values()):
                self._operand(line, f"{f.__name__}()", v)
        if len(tensors) > 1:
            self._tensors(line, f, tensors)
        return f(*args, **kwargs)

    def item(self, line: int, i):
        """One element of a subscript's index: no gather (integer tensor or sequence)."""
        if isinstance(i, torch.Tensor) and i.dtype != torch.bool and i.dim() > 0:
            raise RewardLimitError(f"line {line}: indexing by an integer tensor (a gather) is not allowed; use "
                                   "slices, boolean masks or torch.where")
        if isinstance(i, tuple | list):
            raise RewardLimitError(f"line {line}: indexing by a sequence (a gather) is not allowed; use slices")
        return i

    def index(self, line: int, i):
        """A subscript's whole index: a tuple of elements or one element."""
        if isinstance(i, tuple):
            for e in i:
                self.item(line, e)
            return i
        return self.item(line, i)


def _static_index(node: ast.AST) -> bool:
    """An index element that cannot gather: a constant, a slice (its bounds are converted to integers), a
    negated constant.
    """
    if isinstance(node, ast.Constant | ast.Slice):
        return True
    return isinstance(node, ast.UnaryOp) and isinstance(node.operand, ast.Constant)


def _float_literal(node: ast.expr) -> bool:
    """A float constant, or one negated (`-0.08`)."""
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.UAdd):
        node = node.operand
    return isinstance(node, ast.Constant) and type(node.value) is float


def _combining(func: ast.expr) -> bool:
    """Whether a call of `func` (a checked program's callee) may combine tensors (`COMBINING_TORCH`, …)."""
    if isinstance(func, ast.Name):
        return func.id in COMBINING_BUILTINS
    if isinstance(func, ast.Attribute):
        if isinstance(func.value, ast.Name) and func.value.id in ("torch", "math"):
            return func.value.id == "torch" and func.attr in COMBINING_TORCH
        return func.attr in COMBINING_METHODS
    return True


class _Instrument(ast.NodeTransformer):
    def _call(self, name: str, node: ast.AST, args: list[ast.expr], keywords=()) -> ast.Call:
        call = ast.Call(func=ast.Name(id=NAMES[name], ctx=ast.Load()),
                        args=[ast.Constant(node.lineno), *args], keywords=list(keywords))
        return ast.copy_location(call, node)

    def visit_BinOp(self, node: ast.BinOp) -> ast.AST:
        self.generic_visit(node)
        if _float_literal(node.left) or _float_literal(node.right):
            return node  # with a float: a float or a tensor of the other's size (a tuple raises TypeError)
        return self._call("binop", node, [ast.Constant(type(node.op).__name__), node.left, node.right])

    def visit_Compare(self, node: ast.Compare) -> ast.AST:
        self.generic_visit(node)
        ops = ast.Tuple(elts=[ast.Constant(type(op).__name__) for op in node.ops], ctx=ast.Load())
        return self._call("compare", node, [ops, node.left, *node.comparators])

    def visit_Call(self, node: ast.Call) -> ast.AST:
        self.generic_visit(node)
        if not _combining(node.func):
            return node
        return self._call("call", node, [node.func, *node.args], node.keywords)

    def visit_Subscript(self, node: ast.Subscript) -> ast.AST:
        self.generic_visit(node)
        index = node.slice
        if isinstance(index, ast.Tuple):
            index.elts = [e if _static_index(e) else self._call("item", e, [e]) for e in index.elts]
        elif not _static_index(index):
            node.slice = self._call("index", index, [index])
        return node


def instrument(tree: ast.Module) -> ast.Module:
    """The checked program `tree` with its bounds compiled in (see the module docstring); `tree` is changed."""
    return ast.fix_missing_locations(_Instrument().visit(tree))


def guard_namespace(guard: Guard) -> dict[str, object]:
    """The names an instrumented program calls, bound to `guard`."""
    return {NAMES[name]: getattr(guard, name) for name in NAMES}
