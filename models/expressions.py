"""Right-hand sides and output maps written as expression strings, parsed safely into CasADi.

An expression is parsed by Python's ``ast`` and accepted only if every node is on a
whitelist: numbers, the names of states, parameters and ``t``, the operators + − * / **,
unary ± and calls of a fixed set of functions (:data:`FUNCTIONS`) by name. Everything else
— attribute access, subscripts, calls of other names, keyword arguments, lambdas,
comprehensions, comparisons, strings — is refused with a message saying what and where.
Nothing is ever evaluated by Python: the accepted tree is translated node by node into
CasADi SX.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Mapping
from typing import NoReturn

import casadi as ca

MAX_LENGTH = 2000
MAX_DEPTH = 50
MAX_NODES = 2000

FUNCTIONS = {
    "sin": ca.sin,
    "cos": ca.cos,
    "tan": ca.tan,
    "exp": ca.exp,
    "log": ca.log,
    "sqrt": ca.sqrt,
    "tanh": ca.tanh,
    "sinh": ca.sinh,
    "cosh": ca.cosh,
    "arctan": ca.atan,
    "atan": ca.atan,
    "abs": ca.fabs,
    "sign": ca.sign,
}
CONSTANTS = {"pi": math.pi}
RESERVED = set(FUNCTIONS) | set(CONSTANTS) | {"t"}

_BINARY = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.Pow: lambda a, b: a**b,
}
_UNARY = {ast.USub: lambda a: -a, ast.UAdd: lambda a: a}


class ExpressionError(ValueError):
    """An expression that is not allowed; the message says why."""


def check_names(states, parameters) -> None:
    """State and parameter names must be distinct and none reserved (``t``, ``pi``, functions)."""
    names = list(states) + list(parameters)
    reserved = [n for n in names if n in RESERVED]
    if reserved:
        raise ValueError(
            f"{reserved[0]!r} is reserved (t, pi and the function names) and cannot name a state or parameter"
        )
    if len(set(names)) != len(names):
        raise ValueError("state and parameter names must be distinct")


def parse(text: str, symbols: Mapping[str, ca.SX], where: str = "expression") -> ca.SX:
    """The CasADi expression of ``text`` over ``symbols`` (name → SX; include ``t``)."""
    if not isinstance(text, str) or not text.strip():
        raise ExpressionError(f"{where}: empty expression")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"{where}: {len(text)} characters, more than {MAX_LENGTH}")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"{where}: not an expression ({exc.msg} at column {exc.offset})") from None
    except (ValueError, RecursionError, MemoryError, SystemError):  # SystemError: CPython's AST depth guard
        raise ExpressionError(f"{where}: cannot be parsed (too deeply nested?)") from None
    count = sum(1 for _ in ast.walk(tree))
    if count > MAX_NODES:
        raise ExpressionError(f"{where}: {count} syntax nodes, more than {MAX_NODES}")
    return _Translator(symbols, where).visit_root(tree.body)


class _Translator:
    def __init__(self, symbols: Mapping[str, ca.SX], where: str):
        self.symbols = symbols
        self.where = where

    def fail(self, node: ast.AST, why: str) -> NoReturn:
        col = getattr(node, "col_offset", None)
        at = f" at column {col + 1}" if col is not None else ""
        raise ExpressionError(f"{self.where}: {why}{at}")

    def visit_root(self, node: ast.AST) -> ca.SX:
        return self.visit(node, 0)

    def visit(self, node: ast.AST, depth: int) -> ca.SX:
        if depth > MAX_DEPTH:
            self.fail(node, f"nested more than {MAX_DEPTH} levels deep")
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                self.fail(node, f"only numbers are allowed as constants, not {type(node.value).__name__}")
            if not math.isfinite(float(node.value)):
                self.fail(node, "numbers must be finite")
            return ca.SX(float(node.value))
        if isinstance(node, ast.Name):
            if node.id in self.symbols:
                return self.symbols[node.id]
            if node.id in CONSTANTS:
                return ca.SX(CONSTANTS[node.id])
            if node.id in FUNCTIONS:
                self.fail(node, f"{node.id} is a function; call it as {node.id}(...)")
            known = ", ".join(sorted(self.symbols)) or "none"
            self.fail(node, f"unknown name {node.id!r} (states, parameters and t: {known})")
        if isinstance(node, ast.BinOp):
            op = _BINARY.get(type(node.op))
            if op is None:
                self.fail(node, f"operator {type(node.op).__name__} is not allowed (only + - * / **)")
            return op(self.visit(node.left, depth + 1), self.visit(node.right, depth + 1))
        if isinstance(node, ast.UnaryOp):
            unary = _UNARY.get(type(node.op))
            if unary is None:
                self.fail(node, f"unary operator {type(node.op).__name__} is not allowed")
            return unary(self.visit(node.operand, depth + 1))
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name):
                self.fail(node, "only the allowed functions may be called, by name")
            name = node.func.id
            if name not in FUNCTIONS:
                self.fail(node, f"unknown function {name!r} (allowed: {', '.join(sorted(FUNCTIONS))})")
            if node.keywords:
                self.fail(node, f"{name}() takes no keyword arguments")
            if len(node.args) != 1 or any(isinstance(a, ast.Starred) for a in node.args):
                self.fail(node, f"{name}() takes exactly one argument")
            return FUNCTIONS[name](self.visit(node.args[0], depth + 1))
        self.fail(node, f"{type(node).__name__} is not allowed in an expression")
