"""Case-file expressions are parsed and checked as data: refusals name the key and the
position; accepted ones give the same values through UFL and through Python floats."""

from __future__ import annotations

import math
import re
from collections.abc import Callable

import numpy as np
import pytest

from diffuse_fsi.expressions import ExpressionError, case_variables, parse, to_float, to_ufl

NAMES = case_variables(2)  # x, y, t, eps


@pytest.mark.parametrize(
    "text, what, column",
    [
        ("().__class__.__base__.__subclasses__()", "attribute access '.__subclasses__'", 23),
        ("x + ().__class__", "attribute access '.__class__'", 8),
        ("__import__('os').system('true')", "attribute access '.system'", 18),
        ("__import__('os')", "dunder name '__import__'", 1),
        ("x + __builtins__", "dunder name '__builtins__'", 5),
        ("open('x')", "unknown function 'open'", 1),
        ("tanhh(x)", "unknown function 'tanhh'", 1),
        ("1 + tanhh(x)", "unknown function 'tanhh'", 5),
        ("x + q", "unknown name 'q'", 5),
        ("z", "unknown name 'z'", 1),  # 2D: no z
        ("(lambda: 1)()", "lambda", 2),
        ("[x for x in (1, 2)]", "list comprehension", 1),
        ("max(x for x in (1, 2))", "generator expression", 4),  # (its parenthesis)
        ("'abc'", "string literal 'abc'", 1),
        ("x + f'{y}'", "f-string", 5),
        ("x[0]", "subscript", 1),
        ("sin(x=1)", "keyword argument 'x='", 5),
        ("max(**x)", "keyword arguments '**'", 5),
        ("max(*x)", "starred argument", 5),
        ("(y := 2) + x", "assignment expression ':='", 2),
        ("x // 2", "operator //", 1),
        ("x % 2", "operator %", 1),
        ("x in y", "operator in", 1),
        ("True", "constant True", 1),
        ("1j * x", "complex number 1j", 1),
        ("[x, y]", "list", 1),
        ("sin", "function 'sin' without a call", 1),
        ("x(1)", "call of 'x', which is not a function", 1),
        ("atan2(x)", "atan2() takes 2 arguments, got 1", 1),
        ("max(x)", "max() takes at least 2 arguments, got 1", 1),
        ("sin(x, y)", "sin() takes 1 argument, got 2", 1),
        ("x if 1 else 2", "a number where a condition is expected", 6),
        ("x and y", "a number where a condition is expected", 1),
        ("x < y", "a condition where a number is expected", 1),
        ("x + 1/0", "float division by zero in a constant", 5),
        ("log(0) * x", "math domain error in a constant", 1),
        ("9**9**9", "math range error in a constant", 1),
        ("  x + q", "unknown name 'q'", 7),  # columns of the text as written
    ],
)
def test_refusals_name_key_and_position(text, what, column):
    with pytest.raises(ExpressionError) as err:
        parse(text, "initial.phi", names=NAMES)
    msg = str(err.value)
    assert msg.startswith(f"initial.phi: {what}"), msg
    assert f" at column {column} of {text!r}; allowed: numbers, x, y, t, eps, pi, e," in msg, msg
    assert "\n" not in msg


@pytest.mark.parametrize(
    "text, message",
    [
        ("x +", "syntax error (invalid syntax) at column 4 of 'x +'"),
        ("(x", "syntax error ('(' was never closed) at column 1 of '(x'"),
        ("x = 1", "syntax error (invalid syntax) at column 3 of 'x = 1'"),
        ("", "empty expression"),
        ("(x\n+ q)", "unknown name 'q' at line 2, column 3"),
        ("-" * 200 + "x", "nesting deeper than 100 levels"),
    ],
)
def test_syntax_errors_are_one_line(text, message):
    with pytest.raises(ExpressionError) as err:
        parse(text, "boundary.top.velocity[0]", names=NAMES)
    msg = str(err.value)
    assert msg.startswith("boundary.top.velocity[0]: ") and message in msg, msg
    assert "\n" not in msg.replace(repr(text), "")


def test_variables_follow_the_caller():
    assert parse("z * t", "k", names=case_variables(3)).used == {"z", "t"}
    with pytest.raises(ExpressionError, match="unknown name 't'"):
        parse("x * t", "k", names=("x", "y"))
    # the message lists the caller's variables
    with pytest.raises(ExpressionError, match=re.escape("allowed: numbers, x, y, z, t, eps, pi, e,")):
        parse("w", "k", names=case_variables(3))


#: expression -> the same written with numpy, of (x, y, t, eps)
VALID: dict[str, Callable[..., np.ndarray]] = {
    "0.5*(1 - tanh((sqrt((x-0.5)**2+(y-0.7)**2)-0.2)/(sqrt(2)*eps)))": (
        lambda x, y, t, eps: 0.5 * (1 - np.tanh((np.hypot(x - 0.5, y - 0.7) - 0.2) / (np.sqrt(2) * eps)))
    ),
    "x if x < 0.5 else 1 - x": lambda x, y, t, eps: np.where(x < 0.5, x, 1 - x),
    "max(x, y)**2": lambda x, y, t, eps: np.maximum(x, y) ** 2,
    "-2**2 + x": lambda x, y, t, eps: -4.0 + x,
    "min(x, y, 0.5) - abs(x - y) / pow(2, 3)": (
        lambda x, y, t, eps: np.minimum(np.minimum(x, y), 0.5) - np.abs(x - y) / 8
    ),
    "tanh(2*t) * sin(pi*x) * cos(pi*y)": (
        lambda x, y, t, eps: np.tanh(2 * t) * np.sin(np.pi * x) * np.cos(np.pi * y)
    ),
    "exp(-x) + log(1 + y) + ln(2 + x) + e": (
        lambda x, y, t, eps: np.exp(-x) + np.log(1 + y) + np.log(2 + x) + np.e
    ),
    "atan2(y - 0.5, x - 0.5) + atan(x) + asin(y/2) + acos(x/2)": (
        lambda x, y, t, eps: np.arctan2(y - 0.5, x - 0.5) + np.arctan(x) + np.arcsin(y / 2) + np.arccos(x / 2)
    ),
    "sinh(x) - cosh(y) + tan(x/2) + sqrt(eps)": (
        lambda x, y, t, eps: np.sinh(x) - np.cosh(y) + np.tan(x / 2) + np.sqrt(eps)
    ),
    "erf((x - 0.5)/eps)": lambda x, y, t, eps: np.vectorize(math.erf)((x - 0.5) / eps),
    # (thresholds off the dof coordinates, multiples of 1/8: no ties with round-off)
    "1 if (0.3 <= x < 0.7 and not y > 0.55) or x >= 0.95 else -1": (
        lambda x, y, t, eps: np.where(((0.3 <= x) & (x < 0.7) & ~(y > 0.55)) | (x >= 0.95), 1.0, -1.0)
    ),
    "x if x != 0.3 and y == y else 0.0": lambda x, y, t, eps: np.where(x != 0.3, x, 0.0),
    "y if x <= 0.3 or x > 0.8 else -y": lambda x, y, t, eps: np.where((x <= 0.3) | (x > 0.8), y, -y),
    "y if 1 < 2 else x": lambda x, y, t, eps: y,  # a constant condition is folded
    "+x - -y": lambda x, y, t, eps: x + y,
    "2.5": lambda x, y, t, eps: 2.5 + 0 * x,
}
T, EPS = 0.3, 0.05


@pytest.fixture(scope="module")
def p2_space():
    from mpi4py import MPI

    import dolfinx
    import dolfinx.fem as fem
    import ufl

    msh = dolfinx.mesh.create_unit_square(MPI.COMM_SELF, 4, 4)
    V = fem.functionspace(msh, ("Lagrange", 2))
    return msh, V, ufl.SpatialCoordinate(msh), fem.Constant(msh, T)


@pytest.mark.parametrize("text", sorted(VALID))
def test_to_ufl_matches_numpy(text, p2_space):
    import dolfinx.fem as fem

    msh, V, x, t = p2_space
    expr = parse(text, "initial.phi", names=NAMES)
    value = to_ufl(expr, x, t, EPS) + fem.Constant(msh, 0.0)  # (a constant needs a domain)
    u = fem.Function(V)
    u.interpolate(fem.Expression(value, V.element.interpolation_points))  # Lagrange: point values at the dofs
    xy = V.tabulate_dof_coordinates()
    expected = VALID[text](xy[:, 0], xy[:, 1], T, EPS)
    assert np.allclose(u.x.array, expected, rtol=0, atol=1e-12), np.abs(u.x.array - expected).max()


@pytest.mark.parametrize("text", sorted(VALID))
def test_to_float_matches_numpy(text):
    expr = parse(text, "initial.phi", names=NAMES)
    rng = np.random.default_rng(1)
    points = [(0.0, 0.3), (0.25, 0.5), (0.5, 0.5), *rng.uniform(0.0, 1.0, (8, 2))]
    for px, py in points:
        expected = float(VALID[text](np.array([px]), np.array([py]), T, EPS)[0])
        got = to_float(expr, x=px, y=py, t=T, eps=EPS)
        assert math.isclose(got, expected, rel_tol=0, abs_tol=1e-12), (px, py, got, expected)


def test_to_float_errors_are_expression_errors():
    expr = parse("sqrt(x)", "k", names=NAMES)
    with pytest.raises(ExpressionError, match="math domain error"):
        to_float(expr, x=-1.0)
    with pytest.raises(ExpressionError, match="no value for y"):
        to_float(parse("x + y", "k", names=NAMES), x=1.0)
    assert to_float(parse("-2**2", "k", names=NAMES)) == -4.0  # ** binds tighter than unary minus


@pytest.mark.parametrize("module", ["expressions", "config", "cases"])
def test_no_eval_or_exec_in_the_sources(module):
    from importlib.util import find_spec
    from pathlib import Path

    spec = find_spec(f"diffuse_fsi.{module}")
    assert spec is not None and spec.origin is not None
    source = Path(spec.origin).read_text()
    assert not re.search(r"\b(eval|exec)\(", source)
    assert not re.search(r"(?<!re\.)\bcompile\(", source)  # (re.compile is a regex)
