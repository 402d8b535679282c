"""Property tests of the expression parser (hypothesis, derandomised).

1. Any text either parses to an expression in the declared symbols or raises
   SpecError (never another exception), quickly, and runs nothing.
2. Random valid expressions from a small grammar always parse, and agree with
   an independent evaluator (a walk of the generated tree in mpmath).
3. Huge or deeply nested inputs are rejected in well under a second.
"""

from __future__ import annotations

import math
import time

import mpmath
import pytest
import sympy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_expr import install_execution_guards

from mmcsa_sym.errors import SpecError
from mmcsa_sym.expr import MAX_DEPTH, MAX_INT_EXPONENT, parse_expression

WHERE = "fuzz.toml: component[1].expr"
VARIABLES = ["u", "v"]
PARAMS = ["a", "b", "c"]
NAMES = VARIABLES + PARAMS
SYMBOLS = {sympy.Symbol(n, real=True) for n in NAMES}

FUZZ = settings(
    derandomize=True,
    max_examples=300,
    deadline=500,
    suppress_health_check=[HealthCheck.too_slow],
)


def check_outcome(text: str) -> None:
    """The contract for arbitrary text: an expression in the symbols, or SpecError."""
    start = time.perf_counter()
    try:
        result = parse_expression(text, VARIABLES, PARAMS, where=WHERE)
    except SpecError as exc:
        message = str(exc)
        assert message.startswith(WHERE + ": ")
        assert "\n" not in message and "\r" not in message
    else:
        assert isinstance(result, sympy.Expr)
        assert result.free_symbols <= SYMBOLS
    assert time.perf_counter() - start < 0.5


# ---------------------------------------------------------------------------
# 1. Arbitrary text
# ---------------------------------------------------------------------------


@FUZZ
@given(st.text())
def test_arbitrary_text(text):
    check_outcome(text)


# Pieces of valid and invalid syntax, so that the soup gets past the parser and
# into the walk, the limits and the value checks.
TOKENS = [
    *NAMES, "t", "x", "pi", "e", "sin", "cos", "tan", "exp", "log", "sqrt", "sinh", "cosh",
    "tanh", "asin", "acos", "atan", "abs", "open", "eval", "__import__", "__class__",
    "lambda", "if", "else", "and", "or", "not", "for", "in", "None", "True",
    "0", "1", "2", "9", "16", "17", "0.5", "1e400", "1e-400", "1e300", "1j", "'s'", "b's'",
    "+", "-", "*", "/", "**", "//", "%", "@", "^", "&", "|", "~", "<", "==", ":=", ",", ".",
    ":", "(", ")", "[", "]", "{", "}", " ", "\n", "#",
]  # fmt: skip


# Operands and operators in alternation: most of these get past the parser.
OPERANDS = [
    *NAMES, "t", "pi", "e", "0", "2", "0.5", "1e300", "1e400", "1e-400", "9**9", "17", "1j",
    "sin(u)", "log(a)", "sqrt(b)", "asin(c)", "abs(v)", "exp(1e3)", "[u]", "u.real",
    "__class__", "open('f')", "True", "'s'", "(a+b+c+u+v)**16", "(u**16)", "-u",
]  # fmt: skip
OPERATORS = ["+", "-", "*", "/", "**", "//", "%", "@", "^", "<", " and ", " if u else ", ","]
soups = st.one_of(
    st.lists(st.sampled_from(TOKENS), max_size=40).map("".join),
    st.builds(
        lambda pairs, last: "".join(x + op for x, op in pairs) + last,
        st.lists(st.tuples(st.sampled_from(OPERANDS), st.sampled_from(OPERATORS)), max_size=12),
        st.sampled_from(OPERANDS),
    ),
)


@FUZZ
@given(soups)
def test_token_soup_and_nothing_is_executed(text):
    calls: list[str] = []
    with pytest.MonkeyPatch.context() as patch:
        install_execution_guards(patch, calls)
        check_outcome(text)
    assert calls == []


# ---------------------------------------------------------------------------
# 2. Grammar of valid expressions with an independent reference evaluator
# ---------------------------------------------------------------------------
#
# A tree is a tuple (kind, ...). The generator keeps every expression inside
# the parser's limits by construction: a "weight" bounds the sum of exponents
# SymPy could merge into one power (a name or number weighs 1, a product adds,
# x**k multiplies by k), and it stays <= MAX_INT_EXPONENT; numbers are at most
# 200, so 200**16 bounds every magnitude; functions with a restricted domain
# only get arguments inside it, and denominators are y**2 + c with c > 0.

LITERALS = ["0", "1", "2", "3", "7", "10", "200", "0.5", "2.25", "1e-3", "3.0", "1.5e1"]
POSITIVE = ["0.5", "1", "2", "3.5"]
FREE_FUNCTIONS = ["sin", "cos", "atan", "tanh", "abs"]
BOUNDED = ["sin", "cos", "tanh", "atan"]  # |f| <= pi/2 < the poles of tan
OF_BOUNDED = ["exp", "sinh", "cosh", "tan"]
ROOT_EXPONENTS = {"0.5": 0.5, "(1/2)": 0.5, "1.5": 1.5, "(3/2)": 1.5}


@st.composite
def trees(draw, depth: int = 4, budget: int = MAX_INT_EXPONENT):
    """A random tree and its weight (<= budget)."""
    choices = ["leaf"]
    if depth > 0:
        choices += ["neg", "pos", "add", "sub", "func", "bounded", "inverse"]
        if budget >= 2:
            choices += ["mul", "pow", "sqrt", "log"]
        if budget >= 3:
            choices += ["div"]
        if budget >= 4:
            choices += ["root"]
    kind = draw(st.sampled_from(choices))
    sub = depth - 1
    if kind == "leaf":
        leaf = draw(
            st.one_of(
                st.sampled_from(LITERALS).map(lambda s: ("num", s)),
                st.sampled_from(NAMES).map(lambda s: ("name", s)),
                st.sampled_from(["pi", "e"]).map(lambda s: ("const", s)),
            )
        )
        return leaf, 1
    if kind in ("neg", "pos"):
        child, w = draw(trees(sub, budget))
        return (kind, child), w
    if kind in ("add", "sub"):
        left, wl = draw(trees(sub, budget))
        right, wr = draw(trees(sub, budget))
        return (kind, left, right), max(wl, wr)
    if kind == "mul":
        left, wl = draw(trees(sub, draw(st.integers(1, budget - 1))))
        right, wr = draw(trees(sub, budget - wl))
        return ("mul", left, right), wl + wr
    if kind == "div":
        y, wy = draw(trees(sub, (budget - 1) // 2))
        den = max(1, 2 * wy)
        x, wx = draw(trees(sub, budget - den))
        return ("div", x, y, draw(st.sampled_from(POSITIVE))), wx + den
    if kind == "pow":
        k = draw(st.integers(0, min(4, budget)))
        x, wx = draw(trees(sub, budget // max(k, 1)))
        return ("pow", x, k), max(1, k * wx)
    if kind == "root":  # (y**2 + c)**r, r in {1/2, 3/2}
        y, wy = draw(trees(sub, budget // 4))
        r = draw(st.sampled_from(sorted(ROOT_EXPONENTS)))
        return ("root", y, draw(st.sampled_from(POSITIVE)), r), 2 * max(1, 2 * wy)
    if kind in ("sqrt", "log"):  # of y**2 + c
        y, wy = draw(trees(sub, budget // 2))
        return (kind, y, draw(st.sampled_from(POSITIVE))), max(1, 2 * wy)
    if kind == "func":
        x, w = draw(trees(sub, budget))
        return ("func", draw(st.sampled_from(FREE_FUNCTIONS)), x), max(1, w)
    if kind == "bounded":  # exp(sin(y)) and the like
        outer = draw(st.sampled_from(OF_BOUNDED))
        inner = draw(st.sampled_from(BOUNDED))
        y, w = draw(trees(sub, budget))
        return ("bounded", outer, inner, y), max(1, w)
    # asin/acos of tanh(y), which lies in (-1, 1)
    y, w = draw(trees(sub, budget))
    return ("inverse", draw(st.sampled_from(["asin", "acos"])), y), max(1, w)


def render(node) -> str:
    """Source text of a tree, fully bracketed."""
    kind = node[0]
    if kind in ("num", "name", "const"):
        return node[1]
    if kind == "neg":
        return f"-({render(node[1])})"
    if kind == "pos":
        return f"+({render(node[1])})"
    if kind in ("add", "sub", "mul"):
        op = {"add": "+", "sub": "-", "mul": "*"}[kind]
        return f"({render(node[1])}) {op} ({render(node[2])})"
    if kind == "div":
        return f"({render(node[1])})/(({render(node[2])})**2 + {node[3]})"
    if kind == "pow":
        return f"({render(node[1])})**{node[2]}"
    if kind == "root":
        return f"(({render(node[1])})**2 + {node[2]})**{node[3]}"
    if kind in ("sqrt", "log"):
        return f"{kind}(({render(node[1])})**2 + {node[2]})"
    if kind == "func":
        return f"{node[1]}({render(node[2])})"
    if kind == "bounded":
        return f"{node[1]}({node[2]}({render(node[3])}))"
    return f"{node[1]}(tanh({render(node[2])}))"


class Reference:
    """Evaluate a tree in mpmath, tracking the largest intermediate magnitude."""

    def __init__(self, values):
        self.values = values
        self.scale = mpmath.mpf(0)

    def __call__(self, node):
        value = self._eval(node)
        self.scale = max(self.scale, abs(value))
        return value

    def _eval(self, node):
        kind = node[0]
        fn = {
            name: getattr(mpmath, name)
            for name in ("sin", "cos", "tan", "exp", "sinh", "cosh", "tanh", "asin", "acos", "atan")
        }
        fn["abs"] = abs
        if kind == "num":
            return mpmath.mpf(node[1])
        if kind == "name":
            return self.values[node[1]]
        if kind == "const":
            return mpmath.pi if node[1] == "pi" else mpmath.e
        if kind == "neg":
            return -self(node[1])
        if kind == "pos":
            return self(node[1])
        if kind == "add":
            return self(node[1]) + self(node[2])
        if kind == "sub":
            return self(node[1]) - self(node[2])
        if kind == "mul":
            return self(node[1]) * self(node[2])
        if kind == "div":
            return self(node[1]) / (self(node[2]) ** 2 + mpmath.mpf(node[3]))
        if kind == "pow":
            return self(node[1]) ** node[2]
        if kind == "root":
            return (self(node[1]) ** 2 + mpmath.mpf(node[2])) ** ROOT_EXPONENTS[node[3]]
        if kind == "sqrt":
            return mpmath.sqrt(self(node[1]) ** 2 + mpmath.mpf(node[2]))
        if kind == "log":
            return mpmath.log(self(node[1]) ** 2 + mpmath.mpf(node[2]))
        if kind == "func":
            return fn[node[1]](self(node[2]))
        if kind == "bounded":
            return fn[node[1]](fn[node[2]](self(node[3])))
        return fn[node[1]](mpmath.tanh(self(node[2])))


points = st.lists(
    st.fixed_dictionaries(
        {n: st.floats(-4, 4, allow_nan=False, allow_infinity=False) for n in NAMES}
    ),
    min_size=1,
    max_size=3,
)


@settings(FUZZ, max_examples=200)  # each example parses and lambdifies: keep the file fast
@given(trees(), points)
def test_grammar_expressions_parse_and_evaluate_like_the_reference(tree_weight, values_list):
    tree, weight = tree_weight
    assert weight <= MAX_INT_EXPONENT
    text = render(tree)
    parsed = parse_expression(text, VARIABLES, PARAMS, where=WHERE)
    assert parsed.free_symbols <= SYMBOLS
    ordered = [sympy.Symbol(n, real=True) for n in NAMES]
    evaluate = sympy.lambdify(ordered, parsed, modules="mpmath")
    with mpmath.workdps(50):
        for values in values_list:
            env = {n: mpmath.mpf(x) for n, x in values.items()}
            reference = Reference(env)
            expected = reference(tree)
            if not mpmath.isfinite(expected):
                continue
            got = mpmath.mpmathify(evaluate(*(env[n] for n in NAMES)))
            if isinstance(got, mpmath.mpc):
                assert abs(got.imag) <= 1e-30 * (1 + reference.scale), (text, got)
                got = got.real
            # SymPy folds Float constants in double precision; allow rounding
            # relative to the largest intermediate value (and the sqrt-type
            # loss of acos/asin next to +-1).
            tolerance = 1e-8 * (1 + reference.scale)
            assert abs(got - expected) <= tolerance, (text, values, got, expected)


def test_grammar_reaches_the_limits():
    # The generator is useful only if it covers the parser's rules, not just
    # small expressions: check a deterministic sample for depth and weight.
    deepest = heaviest = 0

    @settings(derandomize=True, max_examples=100, deadline=None)
    @given(trees())
    def collect(tree_weight):
        nonlocal deepest, heaviest
        tree, weight = tree_weight
        text = render(tree)
        depth = max_depth = 0
        for ch in text:
            depth += ch == "("
            depth -= ch == ")"
            max_depth = max(max_depth, depth)
        deepest = max(deepest, max_depth)
        heaviest = max(heaviest, weight)

    collect()
    assert heaviest >= 8
    assert 6 <= deepest <= MAX_DEPTH


# ---------------------------------------------------------------------------
# 3. Huge and deep inputs
# ---------------------------------------------------------------------------

HOSTILE = [
    "(" * 10000 + "t" + ")" * 10000,
    "t+" * 5000 + "t",
    "9**9**9**9",
    "9**9**9",
    "(" * 999 + "u" + ")" * 999,
    "[" * 1500,
    "-" * 1999 + "u",
    "u**" * 600 + "u",
    "9**" * 600 + "9",
    "sin(" * 41 + "u" + ")" * 41,
    "((u**16)**16)**16",
    "((9**16)**16)**16",
    "exp(exp(exp(exp(exp(100.0)))))",
    "cosh(" * 8 + "1e300" + ")" * 8,
    "1" * 1999,
    "1e" + "9" * 1990,
    "(a+b+c+u+v)**16*(a+b+c+u+v+1)**16",
    "*".join(["(a+b+c+u+v)"] * 60),
    "+".join(["u"] * 999),
    "u*" * 999 + "u",
    "lambda:" * 280 + "0",
    "not " * 495 + "u",
]


@pytest.mark.parametrize("text", HOSTILE, ids=lambda s: f"{s[:12]!r}x{len(s)}")
def test_huge_or_deep_inputs_are_rejected_quickly(text):
    start = time.perf_counter()
    with pytest.raises(SpecError) as info:
        parse_expression(text, VARIABLES, PARAMS, where=WHERE)
    elapsed = time.perf_counter() - start
    assert elapsed < 1.0, elapsed
    assert str(info.value).startswith(WHERE + ": ")


def test_one_level_below_the_limits_still_parses_quickly():
    start = time.perf_counter()
    text = "sin(" * (MAX_DEPTH - 1) + "u" + ")" * (MAX_DEPTH - 1)
    parsed = parse_expression(text, VARIABLES, PARAMS, where=WHERE)
    assert math.isclose(
        float(parsed.subs(sympy.Symbol("u", real=True), 0.5)),
        _nested_sin(0.5, MAX_DEPTH - 1),
        rel_tol=1e-12,
    )
    assert time.perf_counter() - start < 1.0


def _nested_sin(x: float, n: int) -> float:
    for _ in range(n):
        x = math.sin(x)
    return x
