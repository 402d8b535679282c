"""The whitelist expression parser: valid models, every rejection, limits, security."""

from __future__ import annotations

import ast
import builtins
import math
import os
import sys
import time

import pytest
import sympy

import mmcsa_sym.expr as expr_module
from mmcsa_sym.errors import SpecError
from mmcsa_sym.expr import (
    ALLOWED_CONSTANTS,
    ALLOWED_FUNCTIONS,
    MAX_DEPTH,
    MAX_EXPANDED_TERMS,
    MAX_INT_EXPONENT,
    MAX_LENGTH,
    MAX_NODES,
    expression_to_string,
    parse_expression,
)

WHERE = "models/foo.toml: component[2].expr"
CURVE = ["t"]
SURFACE = ["u", "v"]


def R(name: str) -> sympy.Symbol:
    """The symbol a caller creates independently of the parser."""
    return sympy.Symbol(name, real=True)


t, u, v = R("t"), R("u"), R("v")
a, b, c, d, e, f = (R(n) for n in "abcdef")


def parse(text, variables=CURVE, params=("a", "b", "c", "d")):
    return parse_expression(text, variables, list(params), where=WHERE)


def rejected(text, variables=CURVE, params=("a", "b", "c", "d")) -> str:
    with pytest.raises(SpecError) as info:
        parse(text, variables, params)
    message = str(info.value)
    assert message.startswith(WHERE + ": ")
    assert "\n" not in message and "\r" not in message
    return message


# ---------------------------------------------------------------------------
# Valid expressions
# ---------------------------------------------------------------------------

FAMILIES = [
    ("b*t + c", CURVE, ["b", "c"], b * t + c),
    ("a*t**2/2 + b*t + c", CURVE, ["a", "b", "c"], a * t**2 / 2 + b * t + c),
    (
        "a*t**2/2 + b*t + c + d*t**3",
        CURVE,
        ["a", "b", "c", "d"],
        a * t**2 / 2 + b * t + c + d * t**3,
    ),
    ("a*u + b*v + c", SURFACE, ["a", "b", "c"], a * u + b * v + c),
    (
        "(a*u**2 + 2*b*u*v + c*v**2)/2 + d*u + e*v + f",
        SURFACE,
        ["a", "b", "c", "d", "e", "f"],
        (a * u**2 + 2 * b * u * v + c * v**2) / 2 + d * u + e * v + f,
    ),
]


@pytest.mark.parametrize(("text", "variables", "params", "expected"), FAMILIES)
def test_family_shapes_parse_to_the_expected_expression(text, variables, params, expected):
    parsed = parse_expression(text, variables, params, where=WHERE)
    assert parsed == expected  # structural: the same SymPy tree
    assert sympy.simplify(parsed - expected) == 0
    assert parsed.free_symbols == expected.free_symbols


def test_symbols_are_real_and_identical_to_the_callers():
    parsed = parse("a*t + b")
    assert parsed.free_symbols == {a, t, b}
    assert all(s.is_real for s in parsed.free_symbols)
    # A symbol without the real assumption is a different symbol.
    assert sympy.Symbol("t") not in parsed.free_symbols
    assert parsed.diff(t) == a


def test_unused_declared_names_are_fine_and_constant_results_allowed():
    assert parse("b*t") == b * t
    assert parse("2") == sympy.Integer(2)


@pytest.mark.parametrize("name", sorted(ALLOWED_FUNCTIONS))
def test_every_allowed_function(name):
    parsed = parse(f"a*{name}(t) + b")
    assert parsed == a * ALLOWED_FUNCTIONS[name](t) + b


def test_function_table_is_the_documented_one():
    assert set(ALLOWED_FUNCTIONS) == {
        "sin", "cos", "tan", "exp", "log", "sqrt", "sinh", "cosh", "tanh",
        "asin", "acos", "atan", "abs",
    }  # fmt: skip
    assert ALLOWED_FUNCTIONS["abs"] is sympy.Abs
    assert parse("abs(t)") == sympy.Abs(t)


def test_constants():
    assert set(ALLOWED_CONSTANTS) == {"pi", "e"}
    assert parse("a*sin(pi*t) + e") == a * sympy.sin(sympy.pi * t) + sympy.E
    assert parse("e**t") == sympy.exp(t)


def test_declared_name_shadows_a_constant():
    # The built-in paraboloid has a parameter called e.
    parsed = parse_expression("e*v + pi", SURFACE, ["e"], where=WHERE)
    assert parsed == e * v + sympy.pi
    assert e in parsed.free_symbols


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("1/2*t", t / 2),  # exact rational, not 0.5
        ("t/3", sympy.Rational(1, 3) * t),
        ("0.5*t", sympy.Float(0.5) * t),
        ("1e-3*t", sympy.Float(1e-3) * t),
        ("2.5e2", sympy.Float(250.0)),
        ("1_000*t", 1000 * t),
        ("0x10*t", 16 * t),
        ("-t**2", -(t**2)),  # ** binds tighter than unary minus
        ("2**-1*t", t / 2),
        ("2**3**2", sympy.Integer(512)),  # right-associative
        ("a/b*c", a * c / b),
        ("a-b-c", a - b - c),
        ("a - -b", a + b),
        ("+t", t),
        ("--t", t),
        ("t**0.5", t ** sympy.Float(0.5)),
        ("t**(1/2)", sympy.sqrt(t)),
        ("2**t", 2**t),
        ("t**t", t**t),
        ("sin(t)**2 + cos(t)**2", sympy.sin(t) ** 2 + sympy.cos(t) ** 2),
        ("sqrt(4)", sympy.Integer(2)),
    ],
)
def test_arithmetic_and_precedence(text, expected):
    parsed = parse(text)
    assert parsed == expected


def test_whitespace_comments_and_multiline_in_brackets():
    assert parse("  a*t +\tb  ") == a * t + b
    assert parse("\n   a*t + b\n") == a * t + b  # as a TOML multi-line string gives it
    assert parse("(a*t +\n b)") == a * t + b
    assert parse("a*t + b  # slope and offset") == a * t + b


def test_limits_are_inclusive():
    assert parse("(" * MAX_DEPTH + "t" + ")" * MAX_DEPTH) == t
    assert parse(f"t**{MAX_INT_EXPONENT}") == t**MAX_INT_EXPONENT
    assert parse(f"t**-{MAX_INT_EXPONENT}") == t**-MAX_INT_EXPONENT
    assert parse(f"2**{MAX_INT_EXPONENT}") == 2**MAX_INT_EXPONENT
    assert parse("(t**4)**4") == t**16
    assert parse("t" + " " * (MAX_LENGTH - 1)) == t
    # A long sum is one level deep; only the node count limits it.
    terms = (MAX_NODES - 1) // 2
    assert parse("+".join(["t"] * terms)) == terms * t
    assert parse("1e300*t") == sympy.Float(1e300) * t
    # 6 + 15 + 28 terms: fine, far below MAX_EXPANDED_TERMS.
    assert parse("(a+b+c+t)**2*(a+b+t)**4") == (a + b + c + t) ** 2 * (a + b + t) ** 4


def test_expression_to_string():
    parsed = parse("a*t**2/2 + b*t + c")
    assert expression_to_string(parsed) == "a*t**2/2 + b*t + c"
    assert parse(expression_to_string(parsed)) == parsed


# ---------------------------------------------------------------------------
# Rejections: each message names the key, the offending token and the column
# ---------------------------------------------------------------------------


def test_unknown_name_message_in_full():
    assert rejected("a*t+x", params=("a", "b", "c")) == (
        f"{WHERE}: unknown name 'x' at column 5 (allowed: t, a, b, c, pi, e)"
    )


def test_unknown_variable_of_the_other_kind():
    # t is not a surface coordinate.
    message = rejected("a*t", SURFACE, ["a"])
    assert "unknown name 't' at column 3" in message
    assert "allowed: u, v, a" in message


@pytest.mark.parametrize(
    ("text", "pieces"),
    [
        # names
        ("sin", ["function 'sin' used without a call", "column 1"]),
        ("__import__", ["forbidden name '__import__'", "column 1"]),
        ("t + __x", ["forbidden name '__x'", "column 5"]),
        ("t.__class__", ["forbidden name '__class__'", "column 3"]),
        ("sin(t, **{'k': 1})", ["'**' argument", "column 8"]),
        # attributes, subscripts, calls
        ("t.real", ["attribute access '.real'", "column 2"]),
        ("t[0]", ["subscript", "column 1"]),
        ("t[0:1]", ["subscript", "column 1"]),
        ("foo(t)", ["call to 'foo' is not allowed", "allowed functions: abs, acos", "column 1"]),
        ("a(t)", ["call to 'a' is not allowed", "column 1"]),
        ("pi(t)", ["call to 'pi' is not allowed", "column 1"]),
        ("sin(t)(t)", ["only calls of named functions", "column 1"]),
        ("sin(x=t)", ["keyword argument 'x' in call to sin()", "column 5"]),
        ("sin(*t)", ["'*' argument in call to sin()", "column 5"]),
        ("sin(**t)", ["'**' argument in call to sin()", "column 5"]),
        ("sin(t, a)", ["sin() takes 1 argument, got 2", "column 1"]),
        ("sin()", ["sin() takes 1 argument, got 0", "column 1"]),
        # other syntax
        ("lambda: 0", ["lambda", "column 1"]),
        ("t + (lambda x: x)(1)", ["only calls of named functions", "column 5"]),
        ("[t for t in a]", ["list comprehension", "column 1"]),
        ("{t for t in a}", ["set comprehension", "column 1"]),
        ("{t: t for t in a}", ["dict comprehension", "column 1"]),
        ("sin(t for t in a)", ["generator expression", "column 4"]),
        ("t < 1", ["comparison '<'", "column 3"]),
        ("a == b", ["comparison '=='", "column 3"]),
        ("t and a", ["boolean operator 'and'", "column 3"]),
        ("t or a", ["boolean operator 'or'", "column 3"]),
        ("not t", ["boolean operator 'not'", "column 1"]),
        ("a if t else b", ["conditional expression 'if ... else'", "column 1"]),
        ("'t'", ["string literal", "column 1"]),
        ("b't'", ["bytes literal", "column 1"]),
        ("f'{t}'", ["f-string", "column 1"]),
        ("True", ["constant True", "column 1"]),
        ("t + False", ["constant False", "column 5"]),
        ("None", ["constant None", "column 1"]),
        ("...", ["constant Ellipsis", "column 1"]),
        ("1j", ["complex literal 1j", "column 1"]),
        ("t + 2.5J", ["complex literal 2.5j", "column 5"]),
        ("(x := t)", ["assignment expression ':='", "column 2"]),
        ("a @ b", ["matrix multiplication '@'", "column 3"]),
        ("t // 2", ["floor division '//'", "column 3"]),
        ("t % 2", ["modulo '%'", "column 3"]),
        ("t ^ 2", ["bitwise operator '^'", "use '**'", "column 3"]),
        ("t & a", ["bitwise operator '&'", "column 3"]),
        ("t | a", ["bitwise operator '|'", "column 3"]),
        ("t << 1", ["bit shift '<<'", "column 3"]),
        ("t >> 1", ["bit shift '>>'", "column 3"]),
        ("~t", ["bitwise operator '~'", "column 1"]),
        ("t, a", ["tuple", "column 1"]),
        ("[t]", ["list", "column 1"]),
        ("{t}", ["set", "column 1"]),
        ("{t: a}", ["dict", "column 1"]),
        ("*t", ["syntax error", "column"]),
        ("await t", ["'await'", "column 1"]),
        ("(yield t)", ["'yield'", "column 2"]),
        # syntax errors report the column of the SyntaxError
        ("a*t +", ["syntax error (invalid syntax) at the end of the expression"]),
        ("a*t $ b", ["syntax error", "column 5"]),
        ("(a*t", ["syntax error", "'(' was never closed", "column 1"]),
        ("a*t)", ["syntax error", "unmatched ')'", "column 4"]),
        ("a*t\n+ b", ["syntax error", "line 2, column 1"]),
        ("t = 1", ["syntax error", "column"]),
        ("import os", ["syntax error", "column 1"]),
        ("t; a", ["syntax error", "column 2"]),
        ("t\x00", ["syntax error", "null bytes"]),
        # values
        ("1/0", ["division by zero", "column 2"]),
        ("t/(a - a)", ["division by zero", "column 2"]),
        ("0**-1", ["division by zero or infinite value", "column 1"]),
        ("log(0)", ["division by zero or infinite value", "column 1"]),
        ("tan(pi/2)", ["division by zero or infinite value", "column 1"]),
        ("sqrt(-1)", ["complex value", "column 1"]),
        ("t + log(-2)", ["complex value", "column 5"]),
        ("(-8)**(1/3)", ["complex value", "column 1"]),
        ("(-2)**0.5*t", ["complex value", "column 1"]),
        ("asin(2)", ["complex value", "column 1"]),
    ],
)
def test_rejections_name_the_token_and_column(text, pieces):
    message = rejected(text)
    for piece in pieces:
        assert piece in message, (piece, message)


def test_column_counts_characters_not_bytes():
    # AST columns are UTF-8 byte offsets; the message counts characters.
    message = rejected("'é' + __x")
    assert "forbidden name '__x'" in message and message.endswith("at column 7")
    # Fullwidth letters are normalised to ASCII by Python's parser (NFKC).
    assert parse("ｔ*a") == t * a
    assert "unknown name 'x' at column 5" in rejected("ｔ + x")
    assert "at column 8" in rejected("'éé' + $")


def test_leading_whitespace_keeps_columns_and_lines_of_the_original_text():
    assert "at column 5" in rejected("    x")
    assert "at line 3, column 3" in rejected("\n\n  x")
    assert "at line 2, column 6" in rejected("(a*t +\n b + x)")


@pytest.mark.parametrize("value", [None, 1, 2.5, b"t", ["t"], sympy.Symbol("t")])
def test_non_string_input(value):
    with pytest.raises(SpecError, match=r"^models/foo.toml: component\[2\].expr: expected"):
        parse_expression(value, CURVE, ["a"], where=WHERE)


@pytest.mark.parametrize("text", ["", " ", "\n\t  \n", "# only a comment"])
def test_empty_or_whitespace_only(text):
    message = rejected(text)
    assert "empty expression" in message or "syntax error" in message


def test_empty_is_reported_as_empty():
    assert rejected("   ") == f"{WHERE}: empty expression"


@pytest.mark.parametrize(
    ("variables", "params", "piece"),
    [
        (["t"], ["t", "a"], "'t' is declared both as a variable and as a param"),
        (["t"], ["a", "a"], "param 'a' is declared twice"),
        (["u", "u"], ["a"], "variable 'u' is declared twice"),
        (["t"], ["1a"], "param name '1a' is not a valid name"),
        (["t"], ["a b"], "param name 'a b' is not a valid name"),
        (["t"], ["lambda"], "param name 'lambda' is not a valid name"),
        (["t"], ["__class__"], "param name '__class__' may not start with '__'"),
        (["t"], ["sin"], "param name 'sin' clashes with the function sin()"),
        (["t"], ["é"], "param name 'é' is not a valid name"),
        (["t"], [3], "param name 3 is not a string"),
        (["t"], "abc", "params must be a list of names, got str"),
        ("t", ["a"], "variables must be a list of names, got str"),
    ],
)
def test_bad_declared_names(variables, params, piece):
    with pytest.raises(SpecError) as info:
        parse_expression("t", variables, params, where=WHERE)
    assert str(info.value).startswith(WHERE + ": ")
    assert piece in str(info.value)


# ---------------------------------------------------------------------------
# Resource limits
# ---------------------------------------------------------------------------


def _forbid_ast_parse(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("ast.parse must not be reached")

    monkeypatch.setattr(expr_module.ast, "parse", refuse)


def test_length_is_checked_before_parsing(monkeypatch):
    _forbid_ast_parse(monkeypatch)
    message = rejected("t+" * MAX_LENGTH + "t")
    assert f"at most {MAX_LENGTH} allowed" in message
    assert f"is {2 * MAX_LENGTH + 1} characters long" in message


def test_bracket_depth_is_checked_before_parsing(monkeypatch):
    _forbid_ast_parse(monkeypatch)
    deep = "(" * (MAX_DEPTH + 1) + "t" + ")" * (MAX_DEPTH + 1)
    message = rejected(deep)
    assert f"brackets nested deeper than {MAX_DEPTH} levels at column {MAX_DEPTH + 1}" in message
    message = rejected("sin(" * 30 + "[" * 11 + "t")
    assert "brackets nested deeper" in message


def test_tree_depth_without_brackets():
    # Unary minus nests in the tree without any bracket.
    message = rejected("-" * (MAX_DEPTH + 5) + "t")
    assert f"nested deeper than {MAX_DEPTH} levels" in message
    message = rejected("t**" * (MAX_DEPTH + 5) + "t")
    assert f"nested deeper than {MAX_DEPTH} levels" in message


def test_node_count():
    message = rejected("+".join(["t"] * MAX_NODES))
    assert f"more than {MAX_NODES} nodes" in message


@pytest.mark.parametrize(
    ("text", "pieces"),
    [
        ("9**9**9", ["exponent '9**9 = 387420489' is too large", "|p| <= 16", "column 2"]),
        ("t**17", ["exponent '17' is too large", "column 2"]),
        ("t**-17", ["exponent '-17' is too large", "column 2"]),
        ("t**16.5", ["exponent '16.5' is too large", "column 2"]),
        ("2**(9**9*pi)", ["exponent '9**9*pi = 387420489*pi' is too large", "column 2"]),
        ("10**300", ["exponent '300' is too large"]),
        ("(t**4)**8", ["power 't**32' has an exponent beyond |p| <= 16", "column 1"]),
        ("t**16*t", ["power 't**17'", "column 1"]),
        ("((2*t)**16)**16", ["power"]),
        ("1e400", ["number '1e400' is too large", "column 1"]),
        ("t + 1e-400", ["number '1e-400' is too small", "column 5"]),
        ("1" + "0" * 301, ["is too large", "column 1"]),
        ("1e300*1e300", ["is too large", "column 1"]),
        ("1/10**16/10**16" + "/10**16" * 18, ["is too large"]),
        ("exp(700.0)", ["number '1.01423205473500e+304' is too large", "column 1"]),
        ("cosh(cosh(cosh(cosh(1e5))))", ["is too large"]),
        ("(a+b+c+d+t)**16", [f"more than {MAX_EXPANDED_TERMS} terms"]),
        ("(a+b+c+d+t)**(31/2)", [f"more than {MAX_EXPANDED_TERMS} terms"]),
        ("sin((a+b+c+d+t)**8*(a+b+c+t)**8)", [f"more than {MAX_EXPANDED_TERMS} terms"]),
    ],
)
def test_numeric_limits(text, pieces):
    start = time.perf_counter()
    message = rejected(text)
    assert time.perf_counter() - start < 1.0
    for piece in pieces:
        assert piece in message, (piece, message)


def test_sympy_failures_on_odd_constants_become_spec_errors():
    # SymPy 1.14 raises an AttributeError from its cache on asin(sin(N)) for
    # a 300-digit N; whatever SymPy does, the caller sees a result or SpecError.
    big = "3" + "7" * 298
    for text in (f"asin(sin({big}))", f"t + acos(cos({big}))"):
        try:
            result = parse(text)
        except SpecError as exc:
            assert str(exc).startswith(WHERE + ": ")
        else:
            assert isinstance(result, sympy.Expr)


# ---------------------------------------------------------------------------
# Security: nothing in the text is ever executed
# ---------------------------------------------------------------------------


def _payloads(sentinel) -> list[str]:
    s = str(sentinel)
    return [
        f"__import__('os').system('touch {s}')",
        "().__class__.__bases__[0].__subclasses__()",
        f"open('{s}', 'w').write('x')",
        "open('/etc/passwd').read()",
        f"exec(\"open('{s}', 'w')\")",
        f"eval(\"open('{s}', 'w')\")",
        f"t + exec(\"open('{s}', 'w')\")",
        "lambda: 0",
        f"(lambda: open('{s}', 'w'))()",
        f"[open('{s}', 'w') for t in [1]]",
        f"sympify(\"open('{s}', 'w')\")",
        f"sin(open('{s}', 'w'))",
        f"t if open('{s}', 'w') else t",
        "getattr(t, 'x')",
        "globals()",
        "__builtins__",
        f"compile(\"open('{s}', 'w')\", 'x', 'exec')",
        "t.__class__.__mro__",
        "sin.__globals__",
        "t + __import__('os')",
    ]


def install_execution_guards(patch: pytest.MonkeyPatch, calls: list[str]) -> None:
    """Make every way of running text, or of sympifying a string, fail loudly.

    Python's import machinery runs module code through the same builtins, and a
    lazy import may happen during parsing; code objects compiled from a real
    file are therefore let through. Anything compiled from a string has a
    file name like '<unknown>' and is refused.
    """

    def from_text(source) -> bool:
        if isinstance(source, str | bytes):
            return True
        return str(getattr(source, "co_filename", "<?>")).startswith("<")

    def guard(name, real):
        def guarded(source, *args, **kwargs):
            if from_text(source):
                calls.append(name)
                raise AssertionError(f"{name} was called on text")
            return real(source, *args, **kwargs)

        return guarded

    def refuse(name):
        def refused(*args, **kwargs):
            calls.append(name)
            raise AssertionError(f"{name} was called")

        return refused

    patch.setattr(builtins, "eval", guard("eval", builtins.eval))
    patch.setattr(builtins, "exec", guard("exec", builtins.exec))
    real_compile = builtins.compile

    def compile_guarded(source, filename, mode, flags=0, *args, **kwargs):
        # ast.parse is compile(..., PyCF_ONLY_AST); imports compile real files.
        if not flags & ast.PyCF_ONLY_AST and not os.path.isfile(os.fsdecode(filename)):
            calls.append("compile")
            raise AssertionError("compile to code was called")
        return real_compile(source, filename, mode, flags, *args, **kwargs)

    patch.setattr(builtins, "compile", compile_guarded)
    patch.setattr(sympy, "sympify", refuse("sympy.sympify"))
    import sympy.parsing.sympy_parser as sympy_parser

    patch.setattr(sympy_parser, "parse_expr", refuse("parse_expr"))
    sympify_module = sys.modules["sympy.core.sympify"]  # the name is shadowed by the function
    real_sympify = sympify_module.sympify

    def sympify_no_strings(obj, *args, **kwargs):
        if isinstance(obj, str):
            calls.append("sympify(str)")
            raise AssertionError("sympify called on a string")
        return real_sympify(obj, *args, **kwargs)

    patch.setattr(sympify_module, "sympify", sympify_no_strings)


@pytest.fixture
def no_execution(monkeypatch):
    calls: list[str] = []
    install_execution_guards(monkeypatch, calls)
    return calls


def test_guards_catch_execution(monkeypatch):
    # Control: the guards do fire on the calls they exist to catch.
    calls: list[str] = []
    install_execution_guards(monkeypatch, calls)
    for run in (
        lambda: builtins.eval("1"),
        lambda: builtins.exec("x = 1"),
        lambda: builtins.compile("1", "<unknown>", "eval"),
        lambda: sympy.sympify("t"),
        lambda: sys.modules["sympy.core.sympify"].sympify("t"),
    ):
        with pytest.raises(AssertionError):
            run()
    assert calls == ["eval", "exec", "compile", "sympy.sympify", "sympify(str)"]


def test_payloads_raise_and_nothing_runs(tmp_path, no_execution):
    sentinel = tmp_path / "pwned"
    for payload in _payloads(sentinel):
        with pytest.raises(SpecError) as info:
            parse_expression(payload, CURVE, ["a"], where=WHERE)
        assert str(info.value).startswith(WHERE + ": ")
        assert not sentinel.exists(), payload
    assert no_execution == []
    # The normal path does not need any of them either.
    assert parse_expression("a*sin(t)**2/2 + 1.5", CURVE, ["a"], where=WHERE) == (
        a * sympy.sin(t) ** 2 / 2 + sympy.Float(1.5)
    )
    assert no_execution == []


def test_the_sentinel_would_catch_an_executed_payload(tmp_path):
    # Control for the test above: the payload does create the file when run.
    sentinel = tmp_path / "pwned"
    payload = f"open('{sentinel}', 'w').write('x')"
    builtins.eval(payload)
    assert sentinel.exists()


def test_payload_names_are_reported():
    assert "forbidden name '__import__'" in rejected("__import__('os').system('ls')")
    assert "call to 'open' is not allowed" in rejected("open('/etc/passwd')")
    assert "attribute access '.read'" in rejected("open('/etc/passwd').read()")
    assert "call to 'exec' is not allowed" in rejected("exec('0')")
    assert "call to 'eval' is not allowed" in rejected("eval('0')")
    assert (
        "forbidden name '__class__' (names starting with '__' are never allowed) at column 4"
        in (rejected("().__class__.__bases__[0].__subclasses__()"))
    )


def test_a_constant_sympy_would_fold_wrongly_keeps_its_value():
    # SymPy evaluates sin(acos(tanh(10))) to 0; the value is sqrt(1 - tanh(10)^2) = 9.08e-5.
    expr = parse_expression("sin(acos(tanh(10)))*t + t", CURVE, ("a",))
    t = sympy.Symbol("t", real=True)
    slope = float(sympy.diff(expr, t).evalf(30))
    assert abs(slope - (1 + 1 / math.cosh(10.0))) < 1e-15
