"""Whitelist parser for the custom-family expressions of model specs.

A spec may declare its own family, for example ``expr = "a*t**2/2 + b*t + c"``
with ``params = ["a", "b", "c"]``. Spec files are user input and may come from
anywhere, so the text is never given to ``eval``, ``exec``, ``compile``,
``sympy.sympify`` or ``parse_expr``. It is parsed with ``ast.parse(text,
mode="eval")``, which builds a syntax tree and runs nothing, and the tree is
walked with an explicit whitelist. Every node becomes a SymPy object built by
hand from :class:`sympy.Symbol`, :class:`sympy.Integer`, :class:`sympy.Float`,
``+ - * / **``, unary ``-``/``+`` and the functions in
:data:`ALLOWED_FUNCTIONS`. Anything else raises :class:`~mmcsa_sym.errors.SpecError`.

Resource limits
---------------
The later stages differentiate the expression, substitute numbers into it and
compile it for CasADi. The parser makes sure that none of this, and not the
parsing itself, can be made to hang or to exhaust memory:

* :data:`MAX_LENGTH` characters, checked before anything else.
* :data:`MAX_DEPTH` levels of bracket nesting, checked on the raw text before
  ``ast.parse`` (CPython's parser recurses on nested brackets), and
  :data:`MAX_DEPTH` levels of nesting in the tree itself. A chain of ``+``/``-``
  or of ``*``/``/`` counts as one level, as SymPy flattens it, so long sums
  are limited by the node count only. The walk recurses at most this deep.
* :data:`MAX_NODES` expression nodes.
* Every numeric exponent, and every constant exponent, satisfies
  ``|p| <= MAX_INT_EXPONENT``, also after SymPy merges powers (``(t**4)**8``
  is ``t**32`` and is rejected). Powers of numbers are therefore computed from
  bounded inputs only; ``9**9**9`` fails on ``9**387420489`` without computing it.
* Expanding the expression (as model code does for polynomial families)
  multiplies out at most :data:`MAX_EXPANDED_TERMS` terms, so that
  ``(a+b+c+d+t)**16*(a+b+c+t+1)**16`` cannot stall the loading of a model.
* Every number, literal or folded by SymPy, satisfies ``|x| <= MAX_MAGNITUDE``
  (numerator and denominator for rationals). Division by zero, infinities and
  complex constants (``sqrt(-1)``) are rejected.

SymPy folds constants as the tree is built (``evaluate=True``), but only after
the inputs of each node are known to be bounded, and each node's result is
checked at once. So the amount of arithmetic at any node is bounded, and a
too-large number is caught at the node that makes it.
"""

from __future__ import annotations

import ast
import keyword
import math
import re
import warnings
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType

import sympy

from mmcsa_sym.errors import SpecError

__all__ = [
    "ALLOWED_CONSTANTS",
    "ALLOWED_FUNCTIONS",
    "MAX_DEPTH",
    "MAX_EXPANDED_TERMS",
    "MAX_INT_EXPONENT",
    "MAX_LENGTH",
    "MAX_MAGNITUDE",
    "MAX_NODES",
    "expression_to_string",
    "parse_expression",
]

#: Functions that may be called, each with exactly one argument.
ALLOWED_FUNCTIONS: Mapping[str, Callable[..., sympy.Expr]] = MappingProxyType(
    {
        "sin": sympy.sin,
        "cos": sympy.cos,
        "tan": sympy.tan,
        "exp": sympy.exp,
        "log": sympy.log,
        "sqrt": sympy.sqrt,
        "sinh": sympy.sinh,
        "cosh": sympy.cosh,
        "tanh": sympy.tanh,
        "asin": sympy.asin,
        "acos": sympy.acos,
        "atan": sympy.atan,
        "abs": sympy.Abs,
    }
)

#: Named constants. A declared variable or parameter of the same name wins:
#: the built-in paraboloid has a parameter called ``e``.
ALLOWED_CONSTANTS: Mapping[str, sympy.Expr] = MappingProxyType({"pi": sympy.pi, "e": sympy.E})

#: A local model is a line of text in a TOML file; a paraboloid takes about 50
#: characters. 2000 leaves room for long hand-written models and keeps the
#: worst case of every later stage small.
MAX_LENGTH = 2000
#: Nesting depth of brackets and of the tree (sums and products count once).
#: Real models need fewer than 10 levels; 40 keeps the recursion of the parser,
#: of this walk and of SymPy's own tree algorithms far from Python's limit.
MAX_DEPTH = 40
#: Expression nodes (names, numbers, operations, calls). The paraboloid has
#: about 30. 400 bounds the size of the derivatives taken later.
MAX_NODES = 400
#: Largest |p| of a numeric exponent, also after powers are merged. Local
#: models are low-order polynomials; degree 16 is far beyond any use, and with
#: numbers bounded by MAX_MAGNITUDE it bounds every power computed here to
#: 16 * 1000 bits.
MAX_INT_EXPONENT = 16
#: Largest magnitude of a number. The model is evaluated in double precision
#: (max 1.8e308); 1e300 leaves a margin for products in the compiled code.
MAX_MAGNITUDE = 1e300

#: Upper bound on the number of terms ``sympy.expand`` would multiply out
#: (before like terms are collected). Model code expands polynomial families;
#: ``(a+b+c+d+t)**12`` gives 1820 terms and takes about 0.9 s to expand, and
#: the cost grows faster than the count. 1000 keeps an expansion to about half
#: a second, while real models stay below 200.
MAX_EXPANDED_TERMS = 1000

_MAX_INT = 10**300  # MAX_MAGNITUDE as an exact integer
_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_NEWLINE_RE = re.compile(r"\r\n|\r|\n")
_NON_FINITE = (sympy.S.ComplexInfinity, sympy.S.Infinity, sympy.S.NegativeInfinity, sympy.S.NaN)
_SHOW = 40  # characters of an offending token shown in a message

_BINOP_TEXT = {
    ast.Add: "+",
    ast.Sub: "-",
    ast.Mult: "*",
    ast.Div: "/",
    ast.Pow: "**",
    ast.FloorDiv: "//",
    ast.Mod: "%",
    ast.MatMult: "@",
    ast.LShift: "<<",
    ast.RShift: ">>",
    ast.BitOr: "|",
    ast.BitXor: "^",
    ast.BitAnd: "&",
}
_BINOP_REJECT = {
    ast.FloorDiv: "floor division '//' is not allowed (use '/')",
    ast.Mod: "modulo '%' is not allowed",
    ast.MatMult: "matrix multiplication '@' is not allowed",
    ast.LShift: "bit shift '<<' is not allowed",
    ast.RShift: "bit shift '>>' is not allowed",
    ast.BitOr: "bitwise operator '|' is not allowed",
    ast.BitXor: "bitwise operator '^' is not allowed (use '**' for powers)",
    ast.BitAnd: "bitwise operator '&' is not allowed",
}
_CMPOP_TEXT = {
    ast.Eq: "==",
    ast.NotEq: "!=",
    ast.Lt: "<",
    ast.LtE: "<=",
    ast.Gt: ">",
    ast.GtE: ">=",
    ast.Is: "is",
    ast.IsNot: "is not",
    ast.In: "in",
    ast.NotIn: "not in",
}
# Node types rejected as a whole, with the phrase used in the message.
_NODE_REJECT = {
    ast.Lambda: "lambda",
    ast.IfExp: "conditional expression 'if ... else'",
    ast.NamedExpr: "assignment expression ':='",
    ast.ListComp: "list comprehension",
    ast.SetComp: "set comprehension",
    ast.DictComp: "dict comprehension",
    ast.GeneratorExp: "generator expression",
    ast.Subscript: "subscript '[...]'",
    ast.Slice: "slice",
    ast.Starred: "star expression '*'",
    ast.Tuple: "tuple (stray ',')",
    ast.List: "list '[...]'",
    ast.Set: "set '{...}'",
    ast.Dict: "dict '{...}'",
    ast.JoinedStr: "f-string",
    ast.FormattedValue: "f-string",
    ast.Await: "'await'",
    ast.Yield: "'yield'",
    ast.YieldFrom: "'yield from'",
}


def _show(token: str) -> str:
    """Quote a piece of user text for a one-line message, shortened."""
    if len(token) > _SHOW:
        token = token[:_SHOW] + "..."
    return repr(token)


class _Source:
    """Map positions in the parsed body back to the user's text.

    Leading whitespace is stripped before parsing (``ast.parse`` would call it
    an indentation error, while TOML multi-line strings often start with it),
    so positions are shifted back here.
    """

    def __init__(self, text: str, where: str) -> None:
        self.where = where
        stripped = text.lstrip(" \t\f\r\n")
        lead = text[: len(text) - len(stripped)]
        self.body = stripped
        self.lines = _NEWLINE_RE.split(stripped)
        lead_lines = _NEWLINE_RE.split(lead)
        self.line_shift = len(lead_lines) - 1
        self.col_shift = len(lead_lines[-1])
        self.multiline = _NEWLINE_RE.search(text.strip()) is not None or self.line_shift > 0

    def where_char(self, lineno: int, col: int) -> str:
        """Location text for a 1-based line and 0-based character column of the body."""
        if lineno == 1:
            col += self.col_shift
        lineno += self.line_shift
        if self.multiline:
            return f" at line {lineno}, column {col + 1}"
        return f" at column {col + 1}"

    def char_col(self, lineno: int, col_bytes: int) -> int:
        """Character column of an AST position (AST columns count UTF-8 bytes)."""
        if 1 <= lineno <= len(self.lines):
            line = self.lines[lineno - 1]
            return len(line.encode("utf-8")[:col_bytes].decode("utf-8", errors="ignore"))
        return col_bytes

    def where_node(self, node: ast.AST | None) -> str:
        if node is None or not hasattr(node, "lineno"):
            return ""
        return self.where_char(node.lineno, self.char_col(node.lineno, node.col_offset))

    def where_between(self, left: ast.AST, right: ast.AST, token: str) -> str:
        """Location of an operator ``token`` written between two operands."""
        try:
            start = self._offset(left.end_lineno, left.end_col_offset)
            stop = self._offset(right.lineno, right.col_offset)
        except (AttributeError, TypeError):
            return self.where_node(left)
        found = self.body.find(token, start, stop)
        if found < 0:
            return self.where_node(left)
        before = self.body[:found]
        lines = _NEWLINE_RE.split(before)
        return self.where_char(len(lines), len(lines[-1]))

    def where_after(self, node: ast.AST, token: str) -> str:
        """Location of ``token`` written after ``node``, e.g. an attribute name."""
        try:
            start = self._offset(node.end_lineno, node.end_col_offset)
        except (AttributeError, TypeError):
            return self.where_node(node)
        found = self.body.find(token, start)
        if found < 0:
            return self.where_node(node)
        lines = _NEWLINE_RE.split(self.body[:found])
        return self.where_char(len(lines), len(lines[-1]))

    def _offset(self, lineno: int, col_bytes: int) -> int:
        """Character offset in the body of an AST position."""
        offset = 0
        rest = self.body
        for _ in range(lineno - 1):
            match = _NEWLINE_RE.search(rest)
            offset += match.end()
            rest = rest[match.end() :]
        return offset + self.char_col(lineno, col_bytes)

    def error(self, what: str, location: str = "") -> SpecError:
        return SpecError(f"{self.where}: {what}{location}")


def parse_expression(
    text: str,
    variables: Sequence[str],
    params: Sequence[str],
    *,
    where: str = "expr",
) -> sympy.Expr:
    """Parse an untrusted expression into a SymPy expression.

    Parameters
    ----------
    text : str
        The expression, e.g. ``"a*t**2/2 + b*t + c"``. Python syntax restricted
        to numbers, the declared names, ``pi``, ``e``, ``+ - * / **``, unary
        ``-``/``+``, brackets and calls of :data:`ALLOWED_FUNCTIONS`.
    variables : sequence of str
        Local coordinates, ``["t"]`` for curves, ``["u", "v"]`` for surfaces.
    params : sequence of str
        Declared parameter names.
    where : str
        Prefix of every error message, naming the file and key at fault, e.g.
        ``"models/foo.toml: component[2].expr"``.

    Returns
    -------
    sympy.Expr
        Expression whose free symbols are a subset of
        ``sympy.Symbol(name, real=True)`` for the names in ``variables`` and
        ``params``; the same call by a caller gives the same symbols.

    Raises
    ------
    SpecError
        For any text that is not a valid expression, or that breaks one of the
        limits of this module (see the module docstring). The message is one
        line, starts with ``where`` and gives the column when it is known.
    """
    if not isinstance(where, str):
        where = str(where)
    symbols = _declared_symbols(variables, params, where)
    if not isinstance(text, str):
        raise SpecError(f"{where}: expected the expression as a string, got {type(text).__name__}")
    if len(text) > MAX_LENGTH:
        raise SpecError(
            f"{where}: expression is {len(text)} characters long (at most {MAX_LENGTH} allowed)"
        )
    if not text.strip():
        raise SpecError(f"{where}: empty expression")
    source = _Source(text, where)
    _check_brackets(source)
    tree = _parse(source)
    _prescan(tree, source)
    builder = _Builder(source, symbols)
    try:
        result = builder.build(tree.body, 1)
        _final_check(result, symbols, source)
    except SpecError:
        raise
    except Exception as exc:  # a safety net: see _Builder._apply
        raise source.error(f"cannot evaluate (SymPy raised {type(exc).__name__})") from None
    return result


def expression_to_string(expr: sympy.Basic) -> str:
    """Display form of a parsed expression (SymPy's ``sstr``), e.g. ``a*t**2/2 + b*t + c``."""
    return sympy.sstr(expr)


def _declared_symbols(
    variables: Sequence[str], params: Sequence[str], where: str
) -> dict[str, sympy.Symbol]:
    """Check the declared names and create their symbols, variables first."""
    symbols: dict[str, sympy.Symbol] = {}
    kinds: dict[str, str] = {}
    for kind, names in (("variable", variables), ("param", params)):
        if isinstance(names, str) or not isinstance(names, Sequence):
            raise SpecError(f"{where}: {kind}s must be a list of names, got {type(names).__name__}")
        for name in names:
            if not isinstance(name, str):
                raise SpecError(f"{where}: {kind} name {name!r} is not a string")
            if not _NAME_RE.match(name) or keyword.iskeyword(name):
                raise SpecError(
                    f"{where}: {kind} name {_show(name)} is not a valid name "
                    "(letters, digits and '_', not a Python keyword)"
                )
            if name.startswith("__"):
                raise SpecError(f"{where}: {kind} name {_show(name)} may not start with '__'")
            if name in ALLOWED_FUNCTIONS:
                raise SpecError(f"{where}: {kind} name {name!r} clashes with the function {name}()")
            if name in kinds:
                if kinds[name] == kind:
                    raise SpecError(f"{where}: {kind} {name!r} is declared twice")
                raise SpecError(f"{where}: {name!r} is declared both as a variable and as a param")
            kinds[name] = kind
            symbols[name] = sympy.Symbol(name, real=True)
    return symbols


def _check_brackets(source: _Source) -> None:
    """Reject deep bracket nesting before CPython's recursive parser sees it."""
    depth = 0
    lineno, col = 1, 0
    body = source.body
    i = 0
    while i < len(body):
        ch = body[i]
        if ch in "([{":
            depth += 1
            if depth > MAX_DEPTH:
                raise source.error(
                    f"brackets nested deeper than {MAX_DEPTH} levels",
                    source.where_char(lineno, col),
                )
        elif ch in ")]}":
            depth -= 1
        if ch == "\r" and body.startswith("\r\n", i):
            i += 1
        if ch in "\r\n":
            lineno, col = lineno + 1, 0
        else:
            col += 1
        i += 1


def _parse(source: _Source) -> ast.Expression:
    try:
        # Parsing only builds a tree; warnings (e.g. invalid escapes in a
        # string literal, which is rejected anyway) must not leak to the user.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tree = ast.parse(source.body, mode="eval")
    except SyntaxError as exc:
        msg = " ".join(str(exc.msg).split())
        location = ""
        if exc.lineno is not None and exc.offset is not None:
            if exc.offset >= 1:
                location = source.where_char(exc.lineno, exc.offset - 1)
            else:  # CPython's offset 0: the input ended too early, as in "a*t +"
                location = " at the end of the expression"
        raise source.error(f"syntax error ({msg})", location) from None
    except (ValueError, RecursionError, MemoryError) as exc:
        # ValueError: null bytes on Python < 3.12; the others: deep nesting.
        raise source.error(f"syntax error ({type(exc).__name__})") from None
    return tree


def _prescan(tree: ast.Expression, source: _Source) -> None:
    """Count nodes and look for double-underscore names anywhere in the tree.

    ``ast.walk`` is iterative, so this is safe on any tree the parser returns.
    """
    count = 0
    dunders: list[tuple[tuple[int, int], str, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.expr):
            count += 1
            if count > MAX_NODES:
                raise source.error(f"expression has more than {MAX_NODES} nodes")
        name = None
        if isinstance(node, ast.Name):
            name = node.id
        elif isinstance(node, ast.Attribute):
            name = node.attr
        elif isinstance(node, ast.keyword | ast.arg):
            name = node.arg
        if name is None or not name.startswith("__"):
            continue
        if isinstance(node, ast.Attribute):
            # The node starts where its object starts; the name follows the object.
            position = (node.value.end_lineno or 0, node.value.end_col_offset or 0)
            location = source.where_after(node.value, name)
        else:
            position = (getattr(node, "lineno", 0), getattr(node, "col_offset", 0))
            location = source.where_node(node)
        dunders.append((position, name, location))
    if dunders:
        # Report the leftmost one, as a reader would find it.
        _, name, location = min(dunders, key=lambda item: item[0])
        raise source.error(
            f"forbidden name {_show(name)} (names starting with '__' are never allowed)",
            location,
        )


def _is_constant(expr: sympy.Basic) -> bool:
    return not expr.free_symbols


class _Builder:
    """Recursive walk of a checked tree, building SymPy objects by hand."""

    def __init__(self, source: _Source, symbols: dict[str, sympy.Symbol]) -> None:
        self.source = source
        self.symbols = symbols

    def error(self, what: str, node: ast.AST | None) -> SpecError:
        return self.source.error(what, self.source.where_node(node))

    def build(self, node: ast.AST, depth: int) -> sympy.Expr:
        if depth > MAX_DEPTH:
            raise self.error(f"expression nested deeper than {MAX_DEPTH} levels", node)
        if isinstance(node, ast.BinOp):
            if isinstance(node.op, ast.Add | ast.Sub):
                return self._sum(node, depth)
            if isinstance(node.op, ast.Mult | ast.Div):
                return self._product(node, depth)
            if isinstance(node.op, ast.Pow):
                return self._power(node, depth)
            what = _BINOP_REJECT.get(type(node.op), f"operator {type(node.op).__name__}")
            token = _BINOP_TEXT.get(type(node.op), "")
            raise self.source.error(what, self.source.where_between(node.left, node.right, token))
        if isinstance(node, ast.UnaryOp):
            return self._unary(node, depth)
        if isinstance(node, ast.Name):
            return self._name(node)
        if isinstance(node, ast.Constant):
            return self._constant(node)
        if isinstance(node, ast.Call):
            return self._call(node, depth)
        raise self._reject(node)

    def _reject(self, node: ast.AST) -> SpecError:
        if isinstance(node, ast.Attribute):
            return self.source.error(
                f"attribute access '.{node.attr}' is not allowed",
                self.source.where_after(node.value, "."),
            )
        if isinstance(node, ast.Compare):
            token = _CMPOP_TEXT.get(type(node.ops[0]), "?")
            location = self.source.where_between(node.left, node.comparators[0], token)
            return self.source.error(f"comparison {token!r} is not allowed", location)
        if isinstance(node, ast.BoolOp):
            token = "and" if isinstance(node.op, ast.And) else "or"
            location = self.source.where_between(node.values[0], node.values[1], token)
            return self.source.error(f"boolean operator {token!r} is not allowed", location)
        what = _NODE_REJECT.get(type(node), f"syntax {type(node).__name__}")
        return self.error(f"{what} is not allowed", node)

    # -- leaves ---------------------------------------------------------
    def _name(self, node: ast.Name) -> sympy.Expr:
        name = node.id
        if name in self.symbols:
            return self.symbols[name]
        if name in ALLOWED_CONSTANTS:
            return ALLOWED_CONSTANTS[name]
        if name in ALLOWED_FUNCTIONS:
            raise self.error(f"function {name!r} used without a call, write {name}(...)", node)
        allowed = list(self.symbols) + [c for c in ALLOWED_CONSTANTS if c not in self.symbols]
        raise self.source.error(
            f"unknown name {_show(name)}",
            f"{self.source.where_node(node)} (allowed: {', '.join(allowed)})",
        )

    def _constant(self, node: ast.Constant) -> sympy.Expr:
        value = node.value
        if isinstance(value, bool) or value is None or value is Ellipsis:
            raise self.error(f"constant {value!r} is not allowed", node)
        if isinstance(value, str):
            raise self.error("string literal is not allowed", node)
        if isinstance(value, bytes):
            raise self.error("bytes literal is not allowed", node)
        if isinstance(value, complex):
            raise self.error(f"complex literal {value!r} is not allowed", node)
        segment = ast.get_source_segment(self.source.body, node) or repr(value)
        if isinstance(value, int):
            if abs(value) > _MAX_INT:
                raise self.error(
                    f"number {_show(segment)} is too large (|x| <= {MAX_MAGNITUDE:g})", node
                )
            return sympy.Integer(value)
        if isinstance(value, float):
            if not abs(value) <= MAX_MAGNITUDE:  # also catches inf from 1e400
                raise self.error(
                    f"number {_show(segment)} is too large (|x| <= {MAX_MAGNITUDE:g})", node
                )
            mantissa = segment.lower().split("e")[0]
            if value == 0.0 and re.search("[1-9]", mantissa):
                raise self.error(f"number {_show(segment)} is too small (underflows to 0)", node)
            return sympy.Float(value)
        raise self.error(f"constant of type {type(value).__name__} is not allowed", node)

    # -- operations -----------------------------------------------------
    def _sum(self, node: ast.BinOp, depth: int) -> sympy.Expr:
        # A chain a + b - c is nested to the left in the tree; walk it
        # iteratively so that long sums do not recurse, and count it as one level.
        chain = []
        cur: ast.AST = node
        while isinstance(cur, ast.BinOp) and isinstance(cur.op, ast.Add | ast.Sub):
            chain.append(cur)
            cur = cur.left
        terms = [self.build(cur, depth + 1)]
        for link in reversed(chain):
            term = self.build(link.right, depth + 1)
            terms.append(
                term
                if isinstance(link.op, ast.Add)
                else self._apply(sympy.Mul, (sympy.S.NegativeOne, term), link)
            )
        return self._apply(sympy.Add, terms, node)

    def _product(self, node: ast.BinOp, depth: int) -> sympy.Expr:
        chain = []
        cur: ast.AST = node
        while isinstance(cur, ast.BinOp) and isinstance(cur.op, ast.Mult | ast.Div):
            chain.append(cur)
            cur = cur.left
        factors = [self.build(cur, depth + 1)]
        for link in reversed(chain):
            factor = self.build(link.right, depth + 1)
            if isinstance(link.op, ast.Div):
                if factor.is_zero:
                    raise self.source.error(
                        "division by zero", self.source.where_between(link.left, link.right, "/")
                    )
                factor = self._apply(sympy.Pow, (factor, sympy.S.NegativeOne), link)
            factors.append(factor)
        return self._apply(sympy.Mul, factors, node)

    def _power(self, node: ast.BinOp, depth: int) -> sympy.Expr:
        base = self.build(node.left, depth + 1)
        exponent = self.build(node.right, depth + 1)
        self._check_exponent(exponent, node)
        return self._apply(sympy.Pow, (base, exponent), node)

    def _check_exponent(self, exponent: sympy.Expr, node: ast.BinOp) -> None:
        """Bound a constant exponent before SymPy computes the power."""
        if not _is_constant(exponent):
            return  # symbolic, e.g. 2**t: nothing is computed now
        value = exponent
        if not value.is_Number:
            # A constant such as 2*pi: its size is all that matters here, and
            # its inputs are bounded, so a 15-digit evaluation is cheap.
            value = exponent.evalf(15)
        location = self.source.where_between(node.left, node.right, "**")
        if not value.is_Number or not value.is_finite:
            raise self.source.error("exponent is not a finite real number", location)
        if abs(value) > MAX_INT_EXPONENT:
            written = ast.get_source_segment(self.source.body, node.right) or ""
            shown = " ".join(written.split())
            computed = sympy.sstr(exponent)
            if computed != shown and not isinstance(node.right, ast.Constant):
                shown = f"{shown} = {computed}" if shown else computed
            raise self.source.error(
                f"exponent {_show(shown)} is too large (|p| <= {MAX_INT_EXPONENT} allowed)",
                location,
            )

    def _unary(self, node: ast.UnaryOp, depth: int) -> sympy.Expr:
        if isinstance(node.op, ast.UAdd):
            return self.build(node.operand, depth + 1)
        if isinstance(node.op, ast.USub):
            operand = self.build(node.operand, depth + 1)
            return self._apply(sympy.Mul, (sympy.S.NegativeOne, operand), node)
        if isinstance(node.op, ast.Not):
            raise self.error("boolean operator 'not' is not allowed", node)
        raise self.error("bitwise operator '~' is not allowed", node)

    def _call(self, node: ast.Call, depth: int) -> sympy.Expr:
        func = node.func
        if not isinstance(func, ast.Name):
            if isinstance(func, ast.Attribute):
                raise self._reject(func)
            raise self.error("only calls of named functions are allowed", node)
        name = func.id
        if name not in ALLOWED_FUNCTIONS:
            allowed = ", ".join(sorted(ALLOWED_FUNCTIONS))
            raise self.error(
                f"call to {_show(name)} is not allowed (allowed functions: {allowed})", node
            )
        if node.keywords:
            keyword_node = node.keywords[0]
            if keyword_node.arg is None:
                raise self.error(f"'**' argument in call to {name}() is not allowed", keyword_node)
            raise self.error(
                f"keyword argument {keyword_node.arg!r} in call to {name}() is not allowed",
                keyword_node,
            )
        for arg in node.args:
            if isinstance(arg, ast.Starred):
                raise self.error(f"'*' argument in call to {name}() is not allowed", arg)
        if len(node.args) != 1:
            raise self.error(f"{name}() takes 1 argument, got {len(node.args)}", node)
        argument = self.build(node.args[0], depth + 1)
        return self._apply(ALLOWED_FUNCTIONS[name], (argument,), node)

    # -- checks ---------------------------------------------------------
    def _apply(self, op: Callable[..., sympy.Expr], args, node: ast.AST) -> sympy.Expr:
        """Apply a SymPy constructor to checked arguments and check the result."""
        try:
            result = op(*args)
            if result.is_number and not all(a.is_Number for a in args):
                result = _checked_folding(op, args, result)
            _check_value(result, lambda what: self.error(what, node), deep=False)
        except SpecError:
            raise
        except Exception as exc:
            # SymPy's automatic evaluation has its own failure modes on odd
            # constants (e.g. asin(sin(N)) for a 300-digit N raises from
            # inside its cache); user input must still give a SpecError.
            raise self.error(f"cannot evaluate (SymPy raised {type(exc).__name__})", node) from None
        return result


def _checked_folding(op: Callable[..., sympy.Expr], args, result: sympy.Expr) -> sympy.Expr:
    """``result`` where SymPy's automatic evaluation of a constant kept its value, else the call
    left unevaluated.

    SymPy's rewrites of constants are not always exact: it evaluates sin(acos(tanh(10))) to 0,
    where the value is 9.08e-5 (1 − tanh(10)² is lost in its simplification). A constant costs
    two evaluations at 30 digits to check.
    """
    exact = op(*args, evaluate=False)
    a, b = exact.evalf(30), result.evalf(30)
    # Only a finite real value that moved is a lost value; a singular point (zoo, a complex
    # value) is SymPy's exact answer, which the checks after this reject.
    if not (a.is_real and b.is_real and a.is_finite and b.is_finite):
        return result
    scale = max(abs(float(a)), abs(float(b)), 1e-300)
    return result if abs(float(a - b)) <= 1e-20 * scale else exact


def _check_value(expr: sympy.Basic, fail: Callable[[str], SpecError], *, deep: bool) -> None:
    """Reject non-finite, complex, too large numbers and too large powers.

    With ``deep=False`` only the top two levels are looked at: SymPy puts the
    numbers and merged powers it creates when combining checked operands there
    (a Mul's coefficient, an Add's constant term or a term's coefficient, a
    Pow's exponent), so checking every node this way catches them where they
    are made. ``deep=True`` walks the whole final expression.
    """
    if deep:
        nodes = sympy.preorder_traversal(expr)
    else:
        nodes = [expr]
        for arg in expr.args:
            nodes.append(arg)
            nodes.extend(arg.args)
    for sub in nodes:
        if sub in _NON_FINITE:
            raise fail("division by zero or infinite value")
        if sub.is_Number:
            if not _number_ok(sub):
                raise fail(
                    f"number {_show(sympy.sstr(sub))} is too large (|x| <= {MAX_MAGNITUDE:g})"
                )
        elif sub.is_Pow and sub.exp.is_Number and abs(sub.exp) > MAX_INT_EXPONENT:
            raise fail(
                f"power {_show(sympy.sstr(sub))} has an exponent beyond |p| <= {MAX_INT_EXPONENT}"
            )
        elif sub is sympy.S.ImaginaryUnit:
            raise fail("complex value (the expression must be real)")
    if _is_constant(expr) and not expr.is_Number:
        real = expr.is_extended_real
        if real is None:
            # SymPy cannot decide; the inputs are bounded, so evaluate.
            real = not expr.evalf(15).has(sympy.S.ImaginaryUnit)
        if not real:
            raise fail("complex value (the expression must be real)")


def _number_ok(number: sympy.Number) -> bool:
    if number.is_Rational:
        return abs(number.p) <= _MAX_INT and number.q <= _MAX_INT
    if number.is_Float:
        return bool(abs(number) <= MAX_MAGNITUDE)
    return False


def _final_check(expr: sympy.Expr, symbols: dict[str, sympy.Symbol], source: _Source) -> None:
    _check_value(expr, source.error, deep=True)
    if _expansion_size(expr, {}) > MAX_EXPANDED_TERMS:
        raise source.error(
            f"expression would expand to more than {MAX_EXPANDED_TERMS} terms "
            "(a high power or a product of long sums)"
        )
    if not isinstance(expr, sympy.Expr):
        raise source.error("not an arithmetic expression")
    extra = expr.free_symbols - set(symbols.values())
    if extra:  # cannot happen: every symbol comes from `symbols`
        raise source.error(f"unexpected symbols {sorted(map(str, extra))}")


def _expansion_size(expr: sympy.Basic, memo: dict[sympy.Basic, int]) -> int:
    """Upper bound on the terms ``sympy.expand(expr)`` multiplies out, capped.

    A sum has the terms of its summands, a product the product of theirs, and
    a power ``x**n`` of a sum of m terms the C(m+n-1, n) monomials of degree
    n (n = the integer part of the exponent). Anything else (a function) is one term, but
    ``expand`` also works inside it, so its arguments are bounded as well. The
    tree depth is bounded by MAX_DEPTH, so the recursion is too.
    """
    cap = MAX_EXPANDED_TERMS + 1
    if expr in memo:
        return memo[expr]
    if not expr.args:
        size = 1
    elif expr.is_Add:
        size = min(cap, sum(_expansion_size(arg, memo) for arg in expr.args))
    elif expr.is_Mul:
        size = 1
        for arg in expr.args:
            size = min(cap, size * _expansion_size(arg, memo))
    elif expr.is_Pow and expr.exp.is_Number:
        # expand multiplies out |p| // 1 factors: (a+b)**(5/2) becomes
        # (a**2 + 2*a*b + b**2)*sqrt(a+b), and denominators are expanded too.
        terms = _expansion_size(expr.base, memo)
        power = int(abs(expr.exp))
        size = 1 if terms == 1 else min(cap, math.comb(terms + power - 1, power))
    else:
        inner = max(_expansion_size(arg, memo) for arg in expr.args)
        size = cap if inner >= cap else 1
    memo[expr] = size
    return size
