"""From a model spec to a symbolic local problem: SymPy for the families, CasADi for the NLP.

The local problem of a reference point X with neighbours P_1..P_k is the paper's
product objective (3), written as in (6), (8), (10) and (12) for any number s of
components and any mix of families:

    min  f(n, xi, theta) = sum_i w_i prod_l (q_i.n - xi - g_l(c_i; theta_l))^2
    s.t. n.n = 1

with q_i = (P_i - X) / L, c_i the tangent coordinates q_i.t(n) (curves) or
(q_i.u(n), q_i.v(n)) (surfaces), and w_i the weights. L is the length used to
normalise the neighbourhood (its radius); it keeps the objective O(1) whatever
the units of the data. For polynomial families the normalisation is exact: each
parameter is rescaled by its length dimension and L cancels from the model. For
other custom families L stays an NLP parameter so that the expression keeps the
meaning it has in world units.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from functools import cached_property

import casadi as ca
import numpy as np
import sympy

from mmcsa_sym.errors import SpecError
from mmcsa_sym.geometry import frame_vectors
from mmcsa_sym.spec import ModelSpec, load_model

__all__ = [
    "SymbolicModel",
    "build_model",
    "frame_vectors",
    "sympy_to_casadi",
]

LENGTH = sympy.Symbol("L", positive=True)


# ---------------------------------------------------------------------------
# SymPy -> CasADi
# ---------------------------------------------------------------------------

_CASADI_FUNCTIONS = {
    sympy.sin: ca.sin,
    sympy.cos: ca.cos,
    sympy.tan: ca.tan,
    sympy.exp: ca.exp,
    sympy.log: ca.log,
    sympy.sinh: ca.sinh,
    sympy.cosh: ca.cosh,
    sympy.tanh: ca.tanh,
    sympy.asin: ca.asin,
    sympy.acos: ca.acos,
    sympy.atan: ca.atan,
    sympy.Abs: ca.fabs,
}


def sympy_to_casadi(expr: sympy.Expr, symbols: Mapping[sympy.Symbol, object]):
    """Convert a SymPy expression to a CasADi expression.

    Parameters
    ----------
    expr : sympy.Expr
    symbols : mapping
        Each free symbol of ``expr`` to a CasADi SX/MX (scalar or column
        vector: operations are elementwise, scalars broadcast).

    Raises
    ------
    SpecError
        For a node that has no exact CasADi counterpart (rather than
        producing a wrong result).
    """
    memo: dict[sympy.Basic, object] = {}

    def conv(e: sympy.Basic):
        if e in memo:
            return memo[e]
        if isinstance(e, sympy.Symbol):
            if e not in symbols:
                raise SpecError(f"cannot convert to CasADi: symbol '{e}' has no value")
            out = symbols[e]
        elif e.is_Integer or e.is_Rational or e.is_Float:
            out = float(e)
        elif e is sympy.pi:
            out = float(np.pi)
        elif e is sympy.E:
            out = float(np.e)
        elif isinstance(e, sympy.Add):
            args = [conv(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = out + a
        elif isinstance(e, sympy.Mul):
            args = [conv(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = out * a
        elif isinstance(e, sympy.Pow):
            base, exp = e.args
            b = conv(base)
            if exp.is_Integer:
                k = int(exp)
                # Integer powers as products/constpow keep exact derivatives at 0
                # (ca.power(x, y) differentiates through log(x)).
                out = ca.constpow(b, k) if k >= 0 else 1.0 / ca.constpow(b, -k)
            elif exp == sympy.Rational(1, 2):
                out = ca.sqrt(b)
            else:
                out = ca.power(b, conv(exp))
        elif isinstance(e, sympy.Function) and type(e) in _CASADI_FUNCTIONS:
            (arg,) = e.args
            out = _CASADI_FUNCTIONS[type(e)](conv(arg))
        else:
            raise SpecError(
                f"cannot convert to CasADi: unsupported expression '{e}' ({type(e).__name__})"
            )
        memo[e] = out
        return out

    if isinstance(expr, int | float):
        return float(expr)
    if not isinstance(expr, sympy.Basic):
        # Never sympify here: text must have gone through the whitelist parser.
        raise TypeError(f"sympy_to_casadi: expected a SymPy expression, got {type(expr).__name__}")
    return conv(expr)


# ---------------------------------------------------------------------------
# Symbolic model
# ---------------------------------------------------------------------------


def _anchor(g: sympy.Expr, coords: tuple[sympy.Symbol, ...]) -> sympy.Expr:
    """Subtract g's first-order Taylor polynomial at 0: the graph passes through 0 with slope 0."""
    at0 = {c: 0 for c in coords}
    taylor = g.subs(at0) + sum(sympy.diff(g, c).subs(at0) * c for c in coords)
    return sympy.expand(g - taylor) if g.is_polynomial(*coords) else g - taylor


def _length_exponents(g: sympy.Expr, coords, params) -> dict[sympy.Symbol, int]:
    """Length dimension of each parameter, where g is a polynomial with one parameter per term.

    h = p * t**k has [p] = L**(1-k). Parameters that do not fit that pattern
    get exponent 0 (they keep world units and L stays in the model).
    """
    exponents = {p: 0 for p in params}
    if not params or not g.is_polynomial(*coords):
        return exponents
    poly = sympy.Poly(g, *coords)
    degrees: dict[sympy.Symbol, set[int]] = {p: set() for p in params}
    clean = {p: True for p in params}
    for monom, coeff in poly.terms():
        present = [p for p in params if coeff.has(p)]
        _number, rest = coeff.as_coeff_Mul()
        for p in present:
            degrees[p].add(sum(monom))
            if len(present) != 1 or rest != p:
                clean[p] = False
    for p in params:
        if clean[p] and len(degrees[p]) == 1:
            exponents[p] = 1 - degrees[p].pop()
    return exponents


@dataclass(frozen=True)
class SymbolicModel:
    """The symbolic local problem of a spec (see the module docstring).

    Attributes
    ----------
    spec : ModelSpec
    coords : tuple of sympy.Symbol
        Normalised tangent coordinates (``t`` or ``u, v``).
    graphs : tuple of sympy.Expr
        g_l in normalised coordinates, anchored where the spec says so, with
        parameters renamed ``<name>_<l+1>``.
    offsets : tuple of sympy.Expr
        g_l(0): the offset of target point T_l from o_x along n (normalised).
    params : tuple of tuple of sympy.Symbol
        Decision parameters of each component (those left after anchoring).
    exponents : dict
        Length exponent e of each parameter: world value = L**e * normalised value.
    """

    spec: ModelSpec
    coords: tuple[sympy.Symbol, ...]
    graphs: tuple[sympy.Expr, ...]
    offsets: tuple[sympy.Expr, ...]
    params: tuple[tuple[sympy.Symbol, ...], ...]
    exponents: Mapping[sympy.Symbol, int]

    @property
    def dim(self) -> int:
        """Dimension of the local problem's space (2 for curves, 3 for surfaces)."""
        return self.spec.local_dim

    @property
    def s(self) -> int:
        return self.spec.s

    @property
    def flat_params(self) -> tuple[sympy.Symbol, ...]:
        return tuple(p for ps in self.params for p in ps)

    @property
    def variable_names(self) -> list[str]:
        """Names of the decision variables, in the order of the NLP's x."""
        return [f"n{i + 1}" for i in range(self.dim)] + ["xi"] + [p.name for p in self.flat_params]

    @property
    def n_variables(self) -> int:
        return self.dim + 1 + len(self.flat_params)

    @property
    def param_slices(self) -> list[slice]:
        """Slice of x holding each component's parameters."""
        out, start = [], self.dim + 1
        for ps in self.params:
            out.append(slice(start, start + len(ps)))
            start += len(ps)
        return out

    @property
    def uses_length(self) -> bool:
        """Whether L is left in the normalised model (non-polynomial custom families)."""
        return any(g.has(LENGTH) for g in self.graphs + self.offsets)

    # -- CasADi ----------------------------------------------------------------

    def objective(self, x, q, w, length=1.0):
        """CasADi expression of objective (3) and the unit-normal constraint.

        Parameters
        ----------
        x : SX/MX (n_variables, 1)
        q : SX/MX (K, dim)  normalised neighbour coordinates q_i = (P_i - X)/L
        w : SX/MX (K, 1)    weights (zero for padding)
        length : scalar SX/MX or float

        Returns
        -------
        f, g, residuals : objective, constraint n.n - 1, list of s (K, 1) residuals
        """
        d = self.dim
        n = x[0:d]
        xi = x[d]
        tangents = frame_vectors(n, module=ca)
        heights = ca.mtimes(q, n)
        coord_values = [ca.mtimes(q, t) for t in tangents]
        mapping = dict(zip(self.coords, coord_values, strict=True))
        mapping[LENGTH] = length
        for sl, ps in zip(self.param_slices, self.params, strict=True):
            for j, p in enumerate(ps):
                mapping[p] = x[sl.start + j]
        residuals = []
        product = 1.0
        for g in self.graphs:
            r = heights - xi - sympy_to_casadi(g, mapping)
            residuals.append(r)
            product = product * r * r
        f = ca.dot(w, product)
        return f, ca.dot(n, n) - 1, residuals

    def offsets_function(self) -> ca.Function:
        """CasADi function (x, L) -> (s, 1) offsets g_l(0) (normalised)."""
        x = ca.SX.sym("x", self.n_variables)
        length = ca.SX.sym("L")
        mapping = {LENGTH: length}
        for sl, ps in zip(self.param_slices, self.params, strict=True):
            for j, p in enumerate(ps):
                mapping[p] = x[sl.start + j]
        offs = [sympy_to_casadi(o, mapping) if o.free_symbols else float(o) for o in self.offsets]
        return ca.Function("offsets", [x, length], [ca.vertcat(*offs)])

    @cached_property
    def _offsets(self) -> ca.Function:
        return self.offsets_function()

    @cached_property
    def _graph_functions(self) -> list[ca.Function]:
        return self.graph_functions()

    def target_offsets(self, x: np.ndarray, length: float = 1.0) -> np.ndarray:
        """(s,) normalised offsets of the target points from o_x along n."""
        return np.asarray(self._offsets(x, length)).ravel()

    def graph_functions(self) -> list[ca.Function]:
        """Per component: (coords (K, dim-1), theta_l, L) -> (g (K,1), dg/dtheta (K, p_l))."""
        out = []
        nc = len(self.coords)
        for g, ps in zip(self.graphs, self.params, strict=True):
            c = ca.SX.sym("c", 1, nc)
            th = ca.SX.sym("theta", len(ps))
            length = ca.SX.sym("L")
            mapping = {sym: c[j] for j, sym in enumerate(self.coords)}
            mapping.update({p: th[j] for j, p in enumerate(ps)})
            mapping[LENGTH] = length
            val = sympy_to_casadi(g, mapping) if g.free_symbols else ca.SX(float(g))
            val = ca.SX(val)
            jac = ca.jacobian(val, th) if ps else ca.SX(1, 0)
            out.append(ca.Function("graph", [c, th, length], [val, jac]))
        return out

    def world_parameters(self, x: np.ndarray, length: float) -> dict[str, float]:
        """Component parameters in world units, by name."""
        values = {}
        for j, p in enumerate(self.flat_params):
            values[p.name] = float(x[self.dim + 1 + j]) * length ** self.exponents[p]
        return values


_MODEL_CACHE: dict[str, SymbolicModel] = {}


def build_model(spec: ModelSpec | str) -> SymbolicModel:
    """Build (or fetch from the in-process cache) the symbolic model of a spec.

    Parameters
    ----------
    spec : ModelSpec or str
        A loaded spec, or a built-in name or TOML path.
    """
    spec = load_model(spec)
    key = spec.digest
    if key in _MODEL_CACHE:
        cached = _MODEL_CACHE[key]
        return cached if cached.spec == spec else replace(cached, spec=spec)
    coords = tuple(sympy.Symbol(c, real=True) for c in spec.variables)
    normal_coords = coords  # same names: the normalised frame reuses the symbols
    graphs, offsets, params = [], [], []
    exponents: dict[sympy.Symbol, int] = {}
    for index, comp in enumerate(spec.components):
        g = comp.expression
        if comp.anchored:
            g = _anchor(g, coords)
        declared = [sympy.Symbol(p, real=True) for p in comp.params]
        left = [p for p in declared if g.has(p)]
        rename = {p: sympy.Symbol(f"{p.name}_{index + 1}", real=True) for p in left}
        g = g.xreplace(rename)
        left = [rename[p] for p in left]
        exps = _length_exponents(g, coords, left)
        scaled = {c: LENGTH * c for c in coords}
        scaled.update({p: LENGTH ** exps[p] * p for p in left})
        gn = g.xreplace(scaled) / LENGTH
        # Polynomials expand exactly (and L cancels). Anything else is left as
        # written: sympy.simplify is exponential in the nesting of functions.
        if gn.is_polynomial(*normal_coords):
            gn = sympy.expand(gn)
        offset = gn.subs({c: 0 for c in normal_coords})
        if comp.anchored and offset != 0:
            raise SpecError(
                f"{spec.source}: component[{index}]: anchoring failed (offset {offset} at 0)"
            )
        graphs.append(gn)
        offsets.append(offset)
        params.append(tuple(left))
        exponents.update(exps)
    model = SymbolicModel(
        spec=spec,
        coords=normal_coords,
        graphs=tuple(graphs),
        offsets=tuple(offsets),
        params=tuple(params),
        exponents=exponents,
    )
    _MODEL_CACHE[key] = model
    return model
