"""Local objectives as polynomials in the points: moments once, evaluations free of k.

Where every residual ``r_l(x; q) = q.n - xi - g_l(q.t(n); theta_l)`` is a
polynomial in the point q (every built-in family is: lines, parabolas, planes,
paraboloids, and custom polynomial expressions), so is each per-point term of
the two objectives of the local stage:

* product (3): ``phi = w prod_l r_l^2``, of degree ``D = 2 sum_l deg r_l``;
* refit: ``sum_l w_l r_l^2``, the component l of degree ``2 deg r_l``.

Expanding phi in the monomials ``q^alpha`` of the point,

    f(x) = sum_i phi(x; q_i, w_i) = sum_alpha c_alpha(x) M_alpha,
    M_alpha = sum_i w_i q_i^alpha,

separates the points from the variables: the moments M are summed over the
points once per solve (the points and weights of a solve do not change), and
f, its gradient and its exact Hessian then cost the same for a ball of 50
points as for one of 5,000. This is what makes the Newton iterations of
:mod:`mmcsa_sym.local.newton` cheap: two planes have 35 moments of degree 4,
whose derivative kernel is about 1/30 of the work of summing the per-point
kernels over k = 200 points.

Rounding: f is a sum of terms ``c_alpha M_alpha`` that cancel near a good fit,
so its absolute error is about eps times ``sum_alpha |c_alpha M_alpha|``, not
eps |f| as for a sum of nonnegative per-point terms. The kernels return that
sum (the *rounding scale*) beside f, and the Newton method uses it wherever it
compares values of f. The points are normalised (|q| <= 1 in a ball), so the
monomials stay O(1) whatever the units of the data.

This module builds the symbolic expansion only (CasADi SX); compilation and
evaluation live in :mod:`mmcsa_sym.local.kernels`.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb

import casadi as ca
import sympy

from mmcsa_sym.symbolic import LENGTH, SymbolicModel, frame_vectors, sympy_to_casadi

__all__ = ["MAX_COST", "MAX_MOMENTS", "MomentDefs", "moment_functions", "residual_polynomials"]

#: Objectives with more moments than this keep the per-point kernels only.
MAX_MOMENTS = 200
#: Nor do objectives whose derivative kernel from the moments exceeds this many
#: instructions. The expansion's Hessian grows much faster than the moments: two
#: paraboloids (165 moments) need 51,000 instructions, which gcc takes 35 s to compile
#: at -O2 (four parabolas: 103,000, 150 s), against 2,600 for two planes (2 s).
MAX_COST = 15_000

Monomial = tuple[int, ...]
Poly = dict[Monomial, ca.SX]


def _mul(a: Poly, b: Poly) -> Poly:
    out: Poly = {}
    for ea, ca_ in a.items():
        for eb, cb in b.items():
            e = tuple(i + j for i, j in zip(ea, eb, strict=True))
            term = ca_ * cb
            out[e] = out[e] + term if e in out else term
    return out


def _axpy(a: Poly, b: Poly, scale: float) -> Poly:
    """a + scale * b."""
    out = dict(a)
    for e, v in b.items():
        out[e] = out[e] + scale * v if e in out else scale * v
    return out


def residual_polynomials(model: SymbolicModel, x, length) -> list[Poly] | None:
    """Each residual r_l as a polynomial in the point q, coefficients in x; None if not one.

    Parameters
    ----------
    model : SymbolicModel
    x : (n_var,) casadi.SX
        The variables (n, xi, theta).
    length : casadi.SX
        The normalising length L (custom families may keep it).

    Returns
    -------
    list of dict or None
        One ``{exponents (d,): coefficient}`` per component, or None where a
        graph is not a polynomial in the tangent coordinates.
    """
    d = model.dim
    n = x[:d]
    unit = [tuple(int(i == k) for i in range(d)) for k in range(d)]
    zero = (0,) * d
    height: Poly = {unit[k]: n[k] for k in range(d)}
    coords = [{unit[k]: t[k] for k in range(d)} for t in frame_vectors(n, module=ca)]
    mapping = {LENGTH: length}
    for sl, ps in zip(model.param_slices, model.params, strict=True):
        for j, p in enumerate(ps):
            mapping[p] = x[sl.start + j]
    out = []
    for g in model.graphs:
        try:
            poly = sympy.Poly(g, *model.coords)
        except sympy.PolynomialError:
            return None
        if any(c.has(*model.coords) for c in poly.coeffs()):
            return None
        graph: Poly = {}
        for exps, coef in poly.terms():
            if coef == 0:
                continue
            value = sympy_to_casadi(coef, mapping) if coef.free_symbols else float(coef)
            term: Poly = {zero: ca.SX(value)}
            for c, power in zip(coords, exps, strict=True):
                for _ in range(power):
                    term = _mul(term, c)
            graph = _axpy(graph, term, 1.0)
        r = _axpy(height, {zero: x[d]}, -1.0)
        out.append(_axpy(r, graph, -1.0))
    return out


def _degree(p: Poly) -> int:
    return max((sum(e) for e in p), default=0)


@dataclass(frozen=True)
class MomentDefs:
    """The moment kernels of one objective.

    Attributes
    ----------
    acc : casadi.Function
        ``(q (d,), w (n_weights,)) -> (n_moments,)``: one point's weighted monomials.
    value : casadi.Function
        ``(x, L, M) -> (f, rounding scale)``.
    derivatives : casadi.Function
        ``(x, L, M) -> (f, gradient (n_var,), upper-triangle Hessian at (rows, cols),
        rounding scale)``.
    n_moments : int
    point_cost : int
        Instructions of the per-point derivative kernel that this replaces, per point.
    """

    acc: ca.Function
    value: ca.Function
    derivatives: ca.Function
    n_moments: int
    point_cost: int

    @property
    def cost(self) -> int:
        """Instructions of one derivative evaluation from the moments."""
        return self.derivatives.n_instructions()

    def pays(self, points: int) -> bool:
        """Whether the moments beat the per-point kernels for a model of this many points."""
        return self.cost < self.point_cost * points


def _monomials(d: int, degree: int) -> list[Monomial]:
    """Exponents of total degree <= degree in d variables, in graded order."""
    out: list[Monomial] = []
    for total in range(degree + 1):
        for cut in _compositions(total, d):
            out.append(cut)
    return out


def _compositions(total: int, parts: int) -> list[Monomial]:
    if parts == 1:
        return [(total,)]
    return [
        (k, *rest) for k in range(total, -1, -1) for rest in _compositions(total - k, parts - 1)
    ]


def _monomial_values(q, exps: list[Monomial]) -> dict[Monomial, ca.SX]:
    """q^alpha for every alpha of exps and its divisors, each one product from a smaller one."""
    d = q.shape[0]
    vals: dict[Monomial, ca.SX] = {(0,) * d: ca.SX(1.0)}
    for e in sorted(exps, key=sum):
        if e in vals:
            continue
        k = next(i for i, p in enumerate(e) if p > 0)
        prev = tuple(p - (i == k) for i, p in enumerate(e))
        if prev not in vals:
            vals.update(_monomial_values(q, [prev]))
        vals[e] = vals[prev] * q[k]
    return vals


def moment_functions(
    name: str,
    model: SymbolicModel,
    objective: str,
    rows,
    cols,
    point_cost: int,
    max_moments: int = MAX_MOMENTS,
    max_cost: int = MAX_COST,
) -> MomentDefs | None:
    """The moment kernels of ``objective`` ("product" or "refit"), or None where there are none.

    None where a residual is not a polynomial in q, or where the objective has
    more than ``max_moments`` moments or a derivative kernel of more than
    ``max_cost`` instructions. ``rows``, ``cols`` give the Hessian entries to
    return, those of the per-point derivative kernel.
    """
    nv, d, s = model.n_variables, model.dim, model.s
    x = ca.SX.sym("x", nv)
    length = ca.SX.sym("L")
    polys = residual_polynomials(model, x, length)
    if polys is None:
        return None
    # blocks: (weight column, expansion of that column's terms)
    if objective == "product":
        total: Poly = {(0,) * d: ca.SX(1.0)}
        for r in polys:
            total = _mul(total, _mul(r, r))
        blocks = [(0, total)]
        n_weights = 1
    else:
        blocks = [(j, _mul(r, r)) for j, r in enumerate(polys)]
        n_weights = s
    n_moments = sum(comb(_degree(p) + d, d) for _, p in blocks)
    if n_moments > max_moments:
        return None
    q = ca.SX.sym("q", d)
    w = ca.SX.sym("w", n_weights)
    layout = [(j, e) for j, p in blocks for e in _monomials(d, _degree(p))]
    mono = _monomial_values(q, [e for _, e in layout])
    acc = ca.Function(f"{name}_macc", [q, w], [ca.vertcat(*[w[j] * mono[e] for j, e in layout])])
    moments = ca.SX.sym("M", len(layout))
    index = {key: i for i, key in enumerate(layout)}
    terms = [coef * moments[index[j, e]] for j, p in blocks for e, coef in p.items()]
    f = ca.sum1(ca.vertcat(*terms)) if terms else ca.SX(0.0)
    rounding = ca.sum1(ca.fabs(ca.vertcat(*terms))) if terms else ca.SX(0.0)
    opts = {"cse": True}
    value = ca.Function(f"{name}_mf", [x, length, moments], [f, rounding], opts)
    if value.n_instructions() * nv > 2 * max_cost:  # the Hessian costs about 5-20 f's
        return None
    hess, grad = ca.hessian(f, x)
    full = [hess[int(r), int(c)] for r, c in zip(rows, cols, strict=True)]
    if ca.triu(hess).nnz() > len(full):
        # an entry the per-point kernels hold structurally zero: their layout cannot hold it
        known = {(int(r), int(c)) for r, c in zip(rows, cols, strict=True)}
        r_all, c_all = ca.triu(hess).sparsity().get_triplet()
        if any((r, c) not in known for r, c in zip(r_all, c_all, strict=True)):
            return None
    deriv = ca.Function(
        f"{name}_mfgh",
        [x, length, moments],
        [ca.densify(ca.SX(o)) for o in (f, grad, ca.vertcat(*full), rounding)],
        opts,
    )
    if deriv.n_instructions() > max_cost:
        return None
    return MomentDefs(acc, value, deriv, len(layout), point_cost)
