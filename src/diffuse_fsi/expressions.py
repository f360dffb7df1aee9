"""Expressions of case files (``initial.phi``, string components of a wall velocity):
a small arithmetic language, parsed and checked as *data*.

A string is parsed with :func:`ast.parse` and accepted only if every node of its
tree is on an allow-list (numbers, the caller's variables, ``pi``, ``e``, the
operators ``+ - * / **``, comparisons, ``and``/``or``/``not``, ``a if c else b``
and calls of the functions of :data:`FUNCTIONS`). Nothing is ever compiled or
executed: :func:`to_ufl` and :func:`to_float` walk the checked tree and build a
UFL expression or a Python float. Every refusal is an :class:`ExpressionError`
with a one-line message naming the key, the position and what is allowed.

Grammar (Python's precedence, lowest first)::

    expr  := a if cond else b | arith
    cond  := cond or cond | cond and cond | not cond | arith CMP arith [CMP arith ...]
    arith := arith (+|-) arith | arith (*|/) arith | (+|-) arith | arith ** arith
           | NUMBER | VARIABLE | pi | e | FUNCTION(arith, ...) | (expr)

``CMP`` is one of ``< <= > >= == !=``; a chain ``0 < x < 1`` means
``0 < x and x < 1``. Conditions are only allowed where a condition is expected
(the test of ``a if c else b`` and the operands of and/or/not); the whole
expression is a number.

This module imports UFL only inside :func:`to_ufl`.

(~530 lines, most of them the allow-list, the messages and the two tree walkers of
one small grammar; nothing else lives here.)
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

#: named constants (always allowed)
CONSTANTS: dict[str, float] = {"pi": math.pi, "e": math.e}

#: the variables a case expression may use, in the order of the messages
VARIABLES: tuple[str, ...] = ("x", "y", "z", "t", "eps")

#: function name -> (minimum, maximum number of arguments; None: unbounded)
FUNCTIONS: dict[str, tuple[int, int | None]] = {
    **{name: (1, 1) for name in (
        "sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh",
        "exp", "log", "ln", "sqrt", "abs", "erf",
    )},
    "atan2": (2, 2),
    "pow": (2, 2),
    "min": (2, None),
    "max": (2, None),
}  # fmt: skip

#: the longest accepted text and the deepest accepted nesting (bounds every walk)
MAX_LENGTH = 2000
MAX_DEPTH = 100

_BINOPS: dict[type, str] = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
_CMPOPS: dict[type, str] = {
    ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!=",
}  # fmt: skip
_REFUSED_OPS: dict[type, str] = {
    ast.FloorDiv: "//", ast.Mod: "%", ast.MatMult: "@", ast.LShift: "<<", ast.RShift: ">>",
    ast.BitOr: "|", ast.BitAnd: "&", ast.BitXor: "^", ast.Invert: "~",
    ast.In: "in", ast.NotIn: "not in", ast.Is: "is", ast.IsNot: "is not",
}  # fmt: skip
_REFUSED_NODES: dict[type, str] = {
    ast.Attribute: "attribute access",
    ast.Subscript: "subscript",
    ast.Slice: "slice",
    ast.Lambda: "lambda",
    ast.ListComp: "list comprehension",
    ast.SetComp: "set comprehension",
    ast.DictComp: "dict comprehension",
    ast.GeneratorExp: "generator expression",
    ast.JoinedStr: "f-string",
    ast.FormattedValue: "f-string",
    ast.NamedExpr: "assignment expression ':='",
    ast.Starred: "starred argument",
    ast.List: "list",
    ast.Tuple: "tuple",
    ast.Set: "set",
    ast.Dict: "dict",
    ast.Await: "await",
    ast.Yield: "yield",
    ast.YieldFrom: "yield",
}

NUMBER = "number"
CONDITION = "condition"


class ExpressionError(ValueError):
    """A refused expression; the one-line message names the key and the position."""


@dataclass(frozen=True)
class Expression:
    """A checked expression: its text, the key it came from, the variables it may
    use and its syntax tree (only read by :func:`to_ufl` and :func:`to_float`)."""

    text: str
    key: str
    variables: tuple[str, ...]
    tree: ast.expr = field(repr=False, compare=False)

    @property
    def used(self) -> frozenset[str]:
        """The variables the expression refers to."""
        names = (n.id for n in ast.walk(self.tree) if isinstance(n, ast.Name))
        return frozenset(name for name in names if name in self.variables)


def case_variables(dim: int) -> tuple[str, ...]:
    """The variables of a case expression in ``dim`` dimensions: x, y (, z), t, eps."""
    return (*("x", "y", "z")[:dim], "t", "eps")


def allowed_summary(variables: Collection[str]) -> str:
    """The ``allowed: ...`` tail of every message."""
    names = ", ".join([*_ordered(variables), *CONSTANTS])
    return (
        f"allowed: numbers, {names}, + - * / **, comparisons < <= > >= == !=, and/or/not, "
        f"'a if c else b', functions {', '.join(FUNCTIONS)}"
    )


def _ordered(variables: Collection[str]) -> list[str]:
    known = [v for v in VARIABLES if v in variables]
    return known + sorted(set(variables) - set(known))


# --- parsing -----------------------------------------------------------------------


class _Checker:
    """Walks a tree top-down, refusing the first node that is not on the allow-list."""

    def __init__(self, text: str, key: str, variables: tuple[str, ...]) -> None:
        self.text = text
        self.key = key
        self.variables = variables
        self.source = text.lstrip(" \t")  # what is parsed: leading blanks would be an indent
        self.shift = len(text) - len(self.source)

    def refuse(
        self, what: str, node: ast.AST | None = None, *, line: int = 1, col: int | None = None
    ) -> ExpressionError:
        """The error for ``node`` (or the 0-based character column ``col`` of ``line``)."""
        if node is not None:
            line, col = self.node_position(node)
        where = "" if col is None else self.position(line, col)
        allowed = allowed_summary(self.variables)
        return ExpressionError(f"{self.key}: {what}{where} of {self.text!r}; {allowed}")

    def node_position(self, node: ast.AST) -> tuple[int, int]:
        """(line, 0-based character column) of ``node`` (ast counts UTF-8 bytes)."""
        line = getattr(node, "lineno", 1)
        col = getattr(node, "col_offset", 0)
        return line, len(self.line(line).encode()[:col].decode(errors="ignore"))

    def line(self, line: int) -> str:
        lines = self.source.split("\n")
        return lines[line - 1] if 0 < line <= len(lines) else ""

    def position(self, line: int, col: int) -> str:
        """`` at column C`` (1-based, in the original text), with the line for a multi-line text."""
        col = col + 1 + (self.shift if line == 1 else 0)
        if "\n" in self.text:
            return f" at line {line}, column {col}"
        return f" at column {col}"

    def check(self, node: ast.AST, expect: str, depth: int) -> None:
        """Refuse ``node`` unless it is allowed and of kind ``expect`` (NUMBER or CONDITION)."""
        if depth > MAX_DEPTH:
            raise self.refuse(f"nesting deeper than {MAX_DEPTH} levels", node)
        kind = self.kind(node, depth)
        if kind != expect:
            if expect == NUMBER:
                raise self.refuse("a condition where a number is expected (use 'a if c else b')", node)
            raise self.refuse("a number where a condition is expected (e.g. x < 0.5)", node)

    def kind(self, node: ast.AST, depth: int) -> str:
        """Check the children of ``node``; return the kind of its value."""
        if isinstance(node, ast.Constant):
            value = node.value
            if isinstance(value, bool) or value is None or value is Ellipsis:
                raise self.refuse(f"constant {value!r}", node)
            if isinstance(value, (str, bytes)):
                raise self.refuse(f"string literal {value!r}", node)
            if isinstance(value, complex):
                raise self.refuse(f"complex number {value!r}", node)
            if not isinstance(value, (int, float)):  # pragma: no cover
                raise self.refuse(f"constant {value!r}", node)
            return NUMBER
        if isinstance(node, ast.Name):
            if node.id in self.variables or node.id in CONSTANTS:
                return NUMBER
            if node.id in FUNCTIONS:
                raise self.refuse(f"function {node.id!r} without a call", node)
            if node.id.startswith("__"):
                raise self.refuse(f"dunder name {node.id!r}", node)
            raise self.refuse(f"unknown name {node.id!r}", node)
        if isinstance(node, ast.BinOp):
            if type(node.op) not in _BINOPS:
                raise self.refuse(f"operator {_REFUSED_OPS.get(type(node.op), type(node.op).__name__)}", node)
            self.check(node.left, NUMBER, depth + 1)
            self.check(node.right, NUMBER, depth + 1)
            return NUMBER
        if isinstance(node, ast.UnaryOp):
            if isinstance(node.op, (ast.UAdd, ast.USub)):
                self.check(node.operand, NUMBER, depth + 1)
                return NUMBER
            if isinstance(node.op, ast.Not):
                self.check(node.operand, CONDITION, depth + 1)
                return CONDITION
            raise self.refuse(f"operator {_REFUSED_OPS.get(type(node.op), type(node.op).__name__)}", node)
        if isinstance(node, ast.Compare):
            for op in node.ops:
                if type(op) not in _CMPOPS:
                    raise self.refuse(f"operator {_REFUSED_OPS.get(type(op), type(op).__name__)}", node)
            for i, operand in enumerate([node.left, *node.comparators]):
                self.check(operand, NUMBER, depth + 1 + i)
            return CONDITION
        if isinstance(node, ast.BoolOp):
            for i, operand in enumerate(node.values):
                self.check(operand, CONDITION, depth + 1 + i)
            return CONDITION
        if isinstance(node, ast.IfExp):
            self.check(node.test, CONDITION, depth + 1)
            self.check(node.body, NUMBER, depth + 1)
            self.check(node.orelse, NUMBER, depth + 1)
            return NUMBER
        if isinstance(node, ast.Call):
            self.check_call(node, depth)
            return NUMBER
        if isinstance(node, ast.Attribute):
            line, col = self.node_position(node)
            if node.end_lineno == line and node.end_col_offset is not None:  # point at the attribute name
                end = self.line(line).encode()[: node.end_col_offset].decode(errors="ignore")
                col = len(end) - len(node.attr)
            raise self.refuse(f"attribute access '.{node.attr}'", line=line, col=col)
        what = _REFUSED_NODES.get(type(node), f"{type(node).__name__} expression")
        raise self.refuse(what, node)

    def check_call(self, node: ast.Call, depth: int) -> None:
        func = node.func
        if not isinstance(func, ast.Name):
            self.kind(func, depth + 1)  # refuses attributes, subscripts, lambdas ...
            raise self.refuse("call of an expression (only the listed functions may be called)", node)
        name = func.id
        if name not in FUNCTIONS:
            if name in self.variables or name in CONSTANTS:
                raise self.refuse(f"call of {name!r}, which is not a function", node)
            label = "dunder name" if name.startswith("__") else "unknown function"
            raise self.refuse(f"{label} {name!r}", node)
        if node.keywords:
            kw = node.keywords[0]
            label = f"keyword argument '{kw.arg}='" if kw.arg else "keyword arguments '**'"
            raise self.refuse(f"{label} in {name}()", kw)
        for arg in node.args:
            if isinstance(arg, ast.Starred):
                raise self.refuse("starred argument", arg)
        for i, arg in enumerate(node.args):
            self.check(arg, NUMBER, depth + 1 + i)
        lo, hi = FUNCTIONS[name]
        n = len(node.args)
        if n < lo or (hi is not None and n > hi):
            expected = f"{lo}" if lo == hi else f"at least {lo}" if hi is None else f"{lo} to {hi}"
            raise self.refuse(f"{name}() takes {expected} argument{'s' if hi != 1 else ''}, got {n}", node)


def parse(text: str, key: str, *, names: Collection[str]) -> Expression:
    """Parse and check ``text`` (the value of ``key``) with the variables ``names``;
    raise :class:`ExpressionError` naming the key and the position."""
    variables = tuple(_ordered(names))
    for v in variables:
        if not v.isidentifier() or v.startswith("__") or v in FUNCTIONS or v in CONSTANTS:
            raise ValueError(f"{v!r} cannot be an expression variable")
    if not isinstance(text, str):
        raise ExpressionError(f"{key}: expected an expression string, got {text!r}")
    checker = _Checker(text, key, variables)
    if not text.strip():
        raise ExpressionError(f"{key}: empty expression; {allowed_summary(variables)}")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"{key}: expression longer than {MAX_LENGTH} characters")
    try:
        tree = ast.parse(checker.source, mode="eval")
    except SyntaxError as exc:
        line = exc.lineno or 1
        src = checker.line(line)
        col = (exc.offset or 0) - 1  # 1-based characters
        if not 0 <= col <= len(src):
            col = len(src)  # at the end
        where = checker.position(line, col)
        raise ExpressionError(f"{key}: syntax error ({exc.msg}){where} of {text!r}") from None
    except (ValueError, MemoryError, RecursionError) as exc:  # null bytes, absurd nesting
        raise ExpressionError(f"{key}: cannot parse {text!r} ({exc})") from None
    try:
        checker.check(tree.body, NUMBER, 0)
    except RecursionError:  # pragma: no cover  (MAX_DEPTH keeps far below the limit)
        raise ExpressionError(f"{key}: expression nested too deeply") from None
    expr = Expression(text=text, key=key, variables=variables, tree=tree.body)
    _check_constants(expr, checker)
    return expr


def _check_constants(expr: Expression, checker: _Checker) -> None:
    """Evaluate the largest constant sub-expressions now: ``1/0``, ``log(0)`` or
    ``10**400`` are refused at parse time, not when the expression is used."""
    pending: list[ast.AST] = [expr.tree]
    while pending:
        node = pending.pop()
        if _is_constant(node):
            try:
                value = _float_unchecked(node, {})
            except (ArithmeticError, ValueError) as exc:
                raise checker.refuse(f"{exc} in a constant", node) from None
            if not isinstance(value, bool) and not math.isfinite(value):
                raise checker.refuse(f"constant value {value!r} (not finite)", node)
        elif isinstance(node, ast.Call):
            pending.extend(node.args)  # not the function's name
        else:
            pending.extend(n for n in ast.iter_child_nodes(node) if isinstance(n, ast.expr))


def _is_constant(node: ast.AST) -> bool:
    """True when a checked node uses no variable (function names are not variables)."""
    return not any(
        isinstance(n, ast.Name) and n.id not in CONSTANTS and n.id not in FUNCTIONS for n in ast.walk(node)
    )


# --- evaluation ----------------------------------------------------------------------

_MATH: dict[str, Callable[..., float]] = {
    "sin": math.sin, "cos": math.cos, "tan": math.tan, "asin": math.asin, "acos": math.acos,
    "atan": math.atan, "atan2": math.atan2, "sinh": math.sinh, "cosh": math.cosh, "tanh": math.tanh,
    "exp": math.exp, "log": math.log, "ln": math.log, "sqrt": math.sqrt, "abs": abs, "erf": math.erf,
    "pow": math.pow, "min": min, "max": max,
}  # fmt: skip


def to_float(expr: Expression, **values: float) -> float:
    """The value of ``expr`` in Python floats (``math``), with a value for every
    variable it uses; math errors (``sqrt(-1)``, ``1/0``, overflow) raise
    :class:`ExpressionError`."""
    missing = sorted(expr.used - set(values))
    if missing:
        raise ExpressionError(f"{expr.key}: no value for {', '.join(missing)} in {expr.text!r}")
    env = {name: float(v) for name, v in values.items()}
    return float(_float(expr.tree, env, expr))


def _float(node: ast.AST, env: Mapping[str, float], expr: Expression) -> Any:
    """Float (or, for conditions, bool) value of a checked node."""
    try:
        return _float_unchecked(node, env)
    except (ArithmeticError, ValueError) as exc:  # ZeroDivisionError, OverflowError, math domain error
        raise ExpressionError(f"{expr.key}: {exc} evaluating {expr.text!r}") from None


def _float_unchecked(node: ast.AST, env: Mapping[str, float]) -> Any:
    ev = _float_unchecked
    if isinstance(node, ast.Constant):
        return float(node.value)
    if isinstance(node, ast.Name):
        return CONSTANTS[node.id] if node.id in CONSTANTS else env[node.id]
    if isinstance(node, ast.BinOp):
        a, b = ev(node.left, env), ev(node.right, env)
        op = type(node.op)
        if op is ast.Add:
            return a + b
        if op is ast.Sub:
            return a - b
        if op is ast.Mult:
            return a * b
        if op is ast.Div:
            return a / b
        return math.pow(a, b)  # real-valued: a negative base with a fractional power is an error
    if isinstance(node, ast.UnaryOp):
        if isinstance(node.op, ast.Not):
            return not ev(node.operand, env)
        value = ev(node.operand, env)
        return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.Compare):
        operands = [ev(n, env) for n in (node.left, *node.comparators)]
        return all(_compare(type(op), a, b) for op, a, b in zip(node.ops, operands, operands[1:]))
    if isinstance(node, ast.BoolOp):
        if isinstance(node.op, ast.And):
            return all(ev(v, env) for v in node.values)
        return any(ev(v, env) for v in node.values)
    if isinstance(node, ast.IfExp):
        return ev(node.body, env) if ev(node.test, env) else ev(node.orelse, env)
    if isinstance(node, ast.Call):
        assert isinstance(node.func, ast.Name)
        return float(_MATH[node.func.id](*(ev(a, env) for a in node.args)))
    raise AssertionError(f"unchecked node {type(node).__name__}")  # pragma: no cover


_PY_COMPARE: dict[type, Callable[[Any, Any], bool]] = {
    ast.Lt: lambda a, b: a < b, ast.LtE: lambda a, b: a <= b, ast.Gt: lambda a, b: a > b,
    ast.GtE: lambda a, b: a >= b, ast.Eq: lambda a, b: a == b, ast.NotEq: lambda a, b: a != b,
}  # fmt: skip
_UFL_COMPARE: dict[type, str] = {
    ast.Lt: "lt", ast.LtE: "le", ast.Gt: "gt", ast.GtE: "ge", ast.Eq: "eq", ast.NotEq: "ne",
}  # fmt: skip


def _compare(op: type, a: Any, b: Any) -> Any:
    """``a op b`` with Python numbers (bool) or UFL operands (a UFL condition)."""
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return _PY_COMPARE[op](a, b)
    import ufl

    return getattr(ufl, _UFL_COMPARE[op])(a, b)


# --- UFL -------------------------------------------------------------------------------


def to_ufl(expr: Expression, x: Any, t: Any, eps: Any) -> Any:
    """A UFL expression of ``expr``: ``x``, ``y``, ``z`` are the components of the
    coordinate ``x`` (a :func:`ufl.SpatialCoordinate`), ``t`` and ``eps`` are
    numbers or UFL constants. Constant sub-expressions are folded to Python floats
    (a constant expression gives a float)."""
    env: dict[str, Any] = {"t": t, "eps": eps}
    for i, name in enumerate(("x", "y", "z")[: len(x)]):
        env[name] = x[i]
    unbound = sorted(expr.used - set(env))
    if unbound:
        names = ", ".join(unbound)
        raise ExpressionError(f"{expr.key}: {names} is not a coordinate of this mesh in {expr.text!r}")
    return _ufl(expr.tree, env, expr)


def _ufl(node: ast.AST, env: Mapping[str, Any], expr: Expression) -> Any:
    """UFL value of a checked node; constant sub-trees are Python floats (numbers)
    or bools (conditions), number literals keep their type (``x**2`` stays integral)."""
    import ufl

    if isinstance(node, ast.Constant):
        return node.value
    if _is_constant(node):
        return _float(node, {}, expr)
    ev = _ufl
    if isinstance(node, ast.Name):
        return env[node.id]
    if isinstance(node, ast.BinOp):
        a, b = ev(node.left, env, expr), ev(node.right, env, expr)
        op = type(node.op)
        if op is ast.Add:
            return a + b
        if op is ast.Sub:
            return a - b
        if op is ast.Mult:
            return a * b
        if op is ast.Div:
            return a / b
        return a**b
    if isinstance(node, ast.UnaryOp):
        value = ev(node.operand, env, expr)
        if isinstance(node.op, ast.Not):
            return ufl.Not(value)
        return -value if isinstance(node.op, ast.USub) else value
    if isinstance(node, ast.Compare):
        operands = [ev(n, env, expr) for n in (node.left, *node.comparators)]
        parts = [_compare(type(op), a, b) for op, a, b in zip(node.ops, operands, operands[1:])]
        return _all(parts)
    if isinstance(node, ast.BoolOp):
        values = [ev(v, env, expr) for v in node.values]
        return _all(values) if isinstance(node.op, ast.And) else _any(values)
    if isinstance(node, ast.IfExp):
        test = ev(node.test, env, expr)
        if isinstance(test, bool):
            return ev(node.body if test else node.orelse, env, expr)
        return ufl.conditional(test, ev(node.body, env, expr), ev(node.orelse, env, expr))
    if isinstance(node, ast.Call):
        assert isinstance(node.func, ast.Name)
        args = [ev(a, env, expr) for a in node.args]
        return _ufl_function(node.func.id, args)
    raise AssertionError(f"unchecked node {type(node).__name__}")  # pragma: no cover


def _all(conditions: list[Any]) -> Any:
    """UFL ``And`` of conditions; constant (bool) members are folded."""
    import ufl

    return _fold(conditions, False, ufl.And)


def _any(conditions: list[Any]) -> Any:
    """UFL ``Or`` of conditions; constant (bool) members are folded."""
    import ufl

    return _fold(conditions, True, ufl.Or)


def _fold(conditions: list[Any], absorbing: bool, op: Any) -> Any:
    """``op`` over the conditions: ``absorbing`` if one of them is that constant, the
    other constant (the neutral one) if none is left after dropping it."""
    if any(c is absorbing for c in conditions):
        return absorbing
    rest = [c for c in conditions if c is not (not absorbing)]
    if not rest:
        return not absorbing
    out = rest[0]
    for c in rest[1:]:
        out = op(out, c)
    return out


def _ufl_function(name: str, args: list[Any]) -> Any:
    import ufl

    if name == "abs":
        return abs(args[0])
    if name == "pow":
        return args[0] ** args[1]
    if name in ("min", "max"):
        fold = ufl.min_value if name == "min" else ufl.max_value
        out = args[0]
        for a in args[1:]:
            out = fold(out, a)
        return out
    if name == "atan2":
        return ufl.atan2(args[0], args[1])
    func = ufl.ln if name in ("log", "ln") else getattr(ufl, name)
    return func(args[0])
