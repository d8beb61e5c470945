"""The expression parser: unsafe or malformed input is refused with a reason; the paper's
Duffing field is accepted and means what it says."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from models.expressions import ExpressionError, parse

X = ca.SX.sym("x", 2)
SYMBOLS = {"x1": X[0], "x2": X[1], "alpha": ca.SX(1.0), "t": ca.SX.sym("t")}

# (expression, words the refusal must contain)
REFUSED = [
    ("__import__('os').system('ls')", "only the allowed functions may be called"),
    ("__import__('os')", "unknown function"),
    ("x1.__class__", "Attribute"),
    ("x1.real", "Attribute"),
    ("open('/etc/passwd')", "unknown function"),
    ("eval('1')", "unknown function"),
    ("lambda: 1", "Lambda"),
    ("[x1 for x1 in (1, 2)]", "ListComp"),
    ("{x1: 1}", "Dict"),
    ("(x1, x2)", "Tuple"),
    ("x1[0]", "Subscript"),
    ("x1 if x2 else 1", "IfExp"),
    ("x1 < x2", "Compare"),
    ("x1 and x2", "BoolOp"),
    ("x1 % 2", "Mod"),
    ("x1 // 2", "FloorDiv"),
    ("x1 @ x2", "MatMult"),
    ("~x1", "Invert"),
    ("not x1", "Not"),
    ("'text'", "only numbers"),
    ("True", "only numbers"),
    ("1j", "only numbers"),
    ("y + 1", "unknown name 'y'"),
    ("sin", "is a function"),
    ("sin(x1, x2)", "exactly one argument"),
    ("sin(x=x1)", "keyword"),
    ("sin(*x1)", "exactly one argument"),
    ("x1 +", "not an expression"),
    ("x1 = 2", "not an expression"),
    ("", "empty"),
    ("x1" + " + x1" * 1000, "characters"),
    ("sin(" * 100 + "x1" + ")" * 100, "nested"),
    ("-" * 100 + "x1", "nested"),
    ("f'{x1}'", "JoinedStr"),
    ("1e999", "finite"),
    ("await x1", "Await"),
    ("(yield x1)", "Yield"),
]


@pytest.mark.parametrize("text,words", REFUSED, ids=[f"{i}" for i in range(len(REFUSED))])
def test_unsafe_or_malformed_expressions_are_refused(text, words):
    with pytest.raises(ExpressionError) as info:
        parse(text, SYMBOLS, "rhs[1]")
    assert words in str(info.value) and "rhs[1]" in str(info.value)


def test_parentheses_are_not_nesting():
    assert str(parse("(((x1)))", SYMBOLS)) == str(SYMBOLS["x1"])


def test_table_is_large_enough():
    assert len(REFUSED) >= 20


def test_duffing_field_is_parsed_exactly():
    f = parse("-alpha*x1**3 - beta*x1 - delta*x2", {**SYMBOLS, "beta": ca.SX(-1.0), "delta": ca.SX(0.5)})
    F = ca.Function("f", [X], [f])
    r = np.random.default_rng(0)
    for x in r.normal(size=(20, 2)):
        np.testing.assert_allclose(float(F(x)), -(x[0] ** 3) + x[0] - 0.5 * x[1], rtol=1e-14, atol=1e-14)


def test_functions_constants_and_time():
    f = parse("exp(-t) * sin(pi * x1) + sqrt(abs(x2)) - tanh(x1) / cosh(x2) ** 2 + atan(x1)", SYMBOLS)
    F = ca.Function("f", [X, SYMBOLS["t"]], [f])
    x, t = np.array([0.3, -0.7]), 0.4
    expected = (
        np.exp(-t) * np.sin(np.pi * x[0]) + np.sqrt(abs(x[1])) - np.tanh(x[0]) / np.cosh(x[1]) ** 2 + np.arctan(x[0])
    )
    np.testing.assert_allclose(float(F(x, t)), expected, rtol=1e-14)
