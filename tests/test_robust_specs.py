"""Bad model specs through the command line, and fuzzed ``expr`` strings (issue 6, part 2).

A spec file is user input. Every bad one must end with exit status 2 and one line naming the
file and the key (and the column in ``expr``), nothing written into ``--out``, and no code in it
ever run. Random ``expr`` strings, embedded verbatim in a generated TOML file, must give a
:class:`SpecError` or a valid model, never another exception, and never execute anything.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import pkgutil
import re
import signal
import time
import tomllib
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import sympy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_expr import install_execution_guards

import mmcsa_sym
from mmcsa_sym.cli import build_parser, main
from mmcsa_sym.errors import SpecError
from mmcsa_sym.spec import ModelSpec, load_model
from mmcsa_sym.symbolic import build_model

# The package's modules are imported lazily, and their dataclasses compile __init__ from text
# when they are: all of them here, before a test installs the guards that refuse any text
# being run (the guards are for what a spec makes the package run, not for its imports).
for _mod in pkgutil.walk_packages(mmcsa_sym.__path__, "mmcsa_sym."):
    with contextlib.suppress(ImportError):  # an optional extra that is not installed
        importlib.import_module(_mod.name)
build_parser()

PREFIX = "mmcsa-sym: error: "
PLANE = 'kind = "surface"\n[[component]]\nfamily = "plane"\n[[component]]\n'


@pytest.fixture
def cloud(tmp_path) -> Path:
    path = tmp_path / "cloud.xyz"
    rng = np.random.default_rng(4)
    np.savetxt(path, rng.normal(size=(60, 3)) * [1.0, 1.0, 0.01])
    return path


def _custom(expr: str, params: str = '["a"]') -> str:
    # A TOML literal string ('''...''') carries the expression verbatim.
    return f"{PLANE}expr = '''{expr}'''\nparams = {params}\n"


SENTINEL = "PWNED-robust-specs"

# (id, spec text, expected message after "<path>: ")
CASES = [
    ("not-toml", 'kind = "surface"\n[[component]\nfamily = "plane"\n',
     "not valid TOML: Expected ']]' at the end of an array declaration (at line 2, column 12)"),
    ("unknown-key", 'kind = "surface"\ncolour = 1\n[[component]]\nfamily = "plane"\n',
     "unknown key 'colour' (allowed: component, description, kind, name)"),
    ("missing-kind", '[[component]]\nfamily = "plane"\n',
     "missing key 'kind' (one of: curve, surface)"),
    ("no-component", 'kind = "surface"\n',
     "no [[component]] table: a model needs at least one component"),
    ("unknown-family", 'kind = "surface"\n[[component]]\nfamily = "cone"\n',
     "component[0].family: unknown family 'cone' (for a surface: plane, paraboloid, "
     "or give 'expr' and 'params')"),
    ("curve-family", 'kind = "surface"\n[[component]]\nfamily = "line"\n',
     "component[0].family: 'line' is a curve family but the model is a surface "
     "(use: plane, paraboloid)"),
    ("two-anchored", PLANE + 'family = "plane"\nanchored = true\n',
     "exactly one component must be anchored (it carries o_x), found component[0], component[1]"),
    ("expr-not-string", PLANE + 'expr = 3\nparams = ["a"]\n',
     "component[1].expr: missing or not a string"),
    ("attribute", _custom("a.real*u"),
     "component[1].expr: attribute access '.real' is not allowed at column 2"),
    ("dunder-import", _custom(f"__import__('os').system('touch {SENTINEL}')"),
     "component[1].expr: forbidden name '__import__' (names starting with '__' are never "
     "allowed) at column 1"),
    ("dunder-class", _custom("a*u.__class__"),
     "component[1].expr: forbidden name '__class__' (names starting with '__' are never "
     "allowed) at column 5"),
    ("call-open", _custom(f"a*open('{SENTINEL}', 'w')"),
     "component[1].expr: call to 'open' is not allowed (allowed functions: abs, acos, asin, "
     "atan, cos, cosh, exp, log, sin, sinh, sqrt, tan, tanh) at column 3"),
    ("lambda", _custom("(lambda: a)()"),
     "component[1].expr: only calls of named functions are allowed at column 1"),
    ("statement", _custom("a*u; import os"),
     "component[1].expr: syntax error (invalid syntax) at column 4"),
    ("f-string", _custom("f'{a}'"), "component[1].expr: f-string is not allowed at column 1"),
    ("undeclared", _custom("a*x"),
     "component[1].expr: unknown name 'x' at column 3 (allowed: u, v, a, pi, e)"),
    ("unused-param", _custom("a*u", '["a", "b"]'),
     "component[1].params: parameter 'b' is declared but not used in expr"),
    ("bad-param-name", _custom("__a*u", '["__a"]'),
     "component[1].params: '__a' is not a valid parameter name"),
    ("too-long", _custom("a*u + " * 400 + "a"),
     "component[1].expr: expression is 2401 characters long (at most 2000 allowed)"),
    ("too-deep", _custom("(" * 60 + "a*u" + ")" * 60),
     "component[1].expr: brackets nested deeper than 40 levels at column 41"),
    ("huge-power", _custom("a*u**(9**9**9)"),
     "component[1].expr: exponent '9**9 = 387420489' is too large (|p| <= 16 allowed) "
     "at column 8"),
    ("huge-number", _custom("a*1e400*u"),
     "component[1].expr: number '1e400' is too large (|x| <= 1e+300) at column 3"),
    ("division-by-zero", _custom("a*u/0"), "component[1].expr: division by zero at column 4"),
    ("complex", _custom("a*sqrt(-1)*u"),
     "component[1].expr: complex value (the expression must be real) at column 3"),
]  # fmt: skip


def _fit(cloud: Path, model: str, out: Path, capsys) -> tuple[int, str]:
    code = main(["fit", str(cloud), "--model", model, "--out", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert captured.out == ""
    return code, captured.err


def _one_line(err: str) -> str:
    assert err.count("\n") == 1 and err.endswith("\n") and "Traceback" not in err, err
    assert err.startswith(PREFIX)
    return err[len(PREFIX) : -1]


@pytest.mark.parametrize(("text", "tail"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_spec_exit_2_names_file_and_key(tmp_path, monkeypatch, cloud, capsys, text, tail):
    monkeypatch.chdir(tmp_path)  # where a payload would drop its file
    calls: list[str] = []
    install_execution_guards(monkeypatch, calls)
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    out = tmp_path / "out"
    code, err = _fit(cloud, str(spec), out, capsys)
    assert code == 2
    assert _one_line(err) == f"{spec}: {tail}"
    assert calls == []
    assert not out.exists() and not (tmp_path / SENTINEL).exists()


def test_spec_file_problems(tmp_path, cloud, capsys):
    out = tmp_path / "out"
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b'kind = "surface"\xff\n')
    folder = tmp_path / "dir.toml"
    folder.mkdir()
    missing = tmp_path / "missing.toml"
    for model, tail in [
        (binary, ": not UTF-8 text (byte 16)"),
        (folder, ": is a directory"),
        (missing, ": no such file"),
    ]:
        code, err = _fit(cloud, str(model), out, capsys)
        assert code == 2 and _one_line(err) == f"{model}{tail}"
    code, err = _fit(cloud, "cone", out, capsys)
    assert code == 2 and _one_line(err).startswith("model 'cone': not a built-in model (built-in: ")
    assert not out.exists()


def test_spec_that_fails_only_when_built(tmp_path, cloud, capsys):
    # sqrt(u) parses, but its first-order Taylor polynomial at 0 (the anchoring) does not exist:
    # refused when the spec is loaded (issue 12; before, by the model builder inside the fit).
    spec = tmp_path / "root.toml"
    spec.write_text("kind = 'surface'\n[[component]]\nexpr = 'a*sqrt(u) + v'\nparams = ['a']\n")
    out = tmp_path / "out"
    code, err = _fit(cloud, str(spec), out, capsys)
    assert code == 2
    assert _one_line(err) == (
        f"{spec}: component[0].expr: not differentiable at u = v = 0 (the anchor point): "
        "d/du is not finite"
    )
    assert not out.exists()


def test_a_valid_custom_spec_runs(tmp_path, capsys):
    # Control: the same CLI path accepts a hand-written custom family (a plane, as expr).
    from mmcsa_sym.bench.datasets import plane_pair

    data = plane_pair(n=300, noise_fraction=0.1, grid=2, seed=5)
    src = tmp_path / "c.npy"
    np.save(src, data.points)
    refs = tmp_path / "r.xyz"
    np.savetxt(refs, data.references)
    spec = tmp_path / "mine.toml"
    spec.write_text(_custom("a*u + b*v + c", '["a", "b", "c"]'))
    out = tmp_path / "out"
    code = main(["fit", str(src), "--model", str(spec), "--out", str(out), "--quiet",
                 "--no-preview", "--references", str(refs)])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    assert (out / "targets.csv").exists()


# --- fuzzing expr through load_model ----------------------------------------------------------


def toml_string(text: str) -> str:
    """``text`` as a TOML basic string: every character survives, control characters escaped."""
    out = ['"']
    for ch in text:
        code = ord(ch)
        if ch in '"\\':
            out.append("\\" + ch)
        elif code < 0x20 or code == 0x7F:
            out.append(f"\\u{code:04X}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


NAMES = ["u", "v", "a", "b", "c"]
SYMBOLS = {sympy.Symbol(n, real=True) for n in NAMES}

# Valid pieces and hostile ones: names that reach builtins or dunders, attribute access, calls,
# strings, statements, comprehension syntax, huge numbers and powers.
TOKENS = [
    *NAMES, "t", "x", "pi", "e", "sin", "cos", "exp", "log", "sqrt", "abs", "atan", "tanh",
    "open", "eval", "exec", "getattr", "globals", "__import__", "__class__", "__builtins__",
    "_", "lambda", "import", "os", "system", "for", "in", "if", "else", "not", "and", "True",
    "None", "0", "1", "2", "16", "17", "0.5", "1e300", "1e400", "9**9**9", "1j", "'sh'", "b'x'",
    "+", "-", "*", "/", "**", "//", "%", "@", "^", "~", "<", "==", ":=", ",", ".", ":", ";",
    "(", ")", "[", "]", "{", "}", " ", "\n", "\t", "#", "\\", "'''", '"', "\x00", "é",
]  # fmt: skip
soup = st.lists(st.sampled_from(TOKENS), max_size=30).map("".join)
# Expressions that mostly parse: operands and operators in alternation.
OPERANDS = [*NAMES, "2", "0.5", "pi", "sin(u)", "exp(a)", "sqrt(b)", "abs(v)", "(a+u)", "u**2"]
OPERATORS = ["+", "-", "*", "/", "**"]
grammar = st.builds(
    lambda pairs, last: "".join(x + op for x, op in pairs) + last,
    st.lists(st.tuples(st.sampled_from(OPERANDS), st.sampled_from(OPERATORS)), max_size=6),
    st.sampled_from(OPERANDS),
)

FUZZ = settings(
    derandomize=True,
    max_examples=120,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)


@contextmanager
def _time_limit(seconds: int):
    """Raise TimeoutError if the block runs longer (SIGALRM, main thread)."""

    def expire(signum, frame):
        raise TimeoutError(f"took more than {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def check_spec_outcome(folder: Path, expr: str) -> None:
    """load_model on a TOML file holding ``expr``: SpecError or a valid, buildable model."""
    # Declare the parameters the text seems to use, so that valid expressions get through.
    params = [p for p in ("a", "b", "c") if re.search(rf"(?<![\w.]){p}(?!\w)", expr)]
    text = f"{PLANE}expr = {toml_string(expr)}\nparams = {json.dumps(params)}\n"
    doc = tomllib.loads(text)
    assert doc["component"][1]["expr"] == expr  # the text reaches the parser unchanged
    path = folder / "fuzz.toml"
    path.write_text(text, encoding="utf-8")
    calls: list[str] = []
    start = time.perf_counter()
    with pytest.MonkeyPatch.context() as patch:
        install_execution_guards(patch, calls)
        try:
            spec = load_model(path)
        except SpecError as exc:
            message = str(exc)
            assert message.startswith(f"{path}: ")
            assert "\n" not in message and "\r" not in message
            spec = None
    assert calls == []
    assert time.perf_counter() - start < 1.0
    if spec is None:
        return
    assert isinstance(spec, ModelSpec) and spec.s == 2
    assert spec.components[1].expression.free_symbols <= SYMBOLS
    # The model builder differentiates and converts the expression: SpecError or a model.
    with _time_limit(10):
        try:
            model = build_model(spec)
        except SpecError as exc:
            assert str(exc).startswith(f"{path}: ") and "\n" not in str(exc)
        else:
            assert model.n_variables >= 4


@FUZZ
@given(st.text(max_size=80))
def test_fuzz_arbitrary_text_in_expr(tmp_path, expr):
    check_spec_outcome(tmp_path, expr)


@FUZZ
@given(soup)
def test_fuzz_hostile_token_soup_in_expr(tmp_path, expr):
    check_spec_outcome(tmp_path, expr)


@settings(FUZZ, max_examples=30)  # every one is built, at 0.05-0.5 s each
@given(grammar)
def test_fuzz_mostly_valid_expressions(tmp_path, expr):
    check_spec_outcome(tmp_path, expr)


def test_fuzz_reaches_valid_models(tmp_path):
    # Control for the fuzz tests above: the checker accepts valid text and builds it.
    for expr in ["a*u**2 + b*v + c", "sin(u)*a + exp(v)", "a", "u*v/(1 + a**2)"]:
        check_spec_outcome(tmp_path, expr)
        assert load_model(tmp_path / "fuzz.toml").components[1].expr == expr


def test_nested_functions_cannot_hang_the_model_builder(tmp_path):
    path = tmp_path / "nested.toml"
    path.write_text(_custom("a*" + "sin(" * 12 + "u" + ")" * 12))
    spec = load_model(path)  # the parser accepts it: depth 13 < 40, 28 nodes < 400

    def expire(signum, frame):
        raise TimeoutError

    # SymPy may catch the first TimeoutError and carry on: the timer fires every 0.5 s after 2 s.
    previous = signal.signal(signal.SIGALRM, expire)
    start = time.perf_counter()
    signal.setitimer(signal.ITIMER_REAL, 2.0, 0.5)
    try:
        build_model(spec)
    except Exception:  # whatever the interrupted SymPy call turned the timeout into
        pass
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert time.perf_counter() - start < 2.0
