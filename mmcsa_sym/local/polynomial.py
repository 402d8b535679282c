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
whose derivative kernel (1,500 instructions) is about 1/50 of the work of
summing the per-point kernels over k = 200 points (374 instructions per point);
two paraboloids have 165 moments of degree 8 and a kernel of 16,000 instructions
against 1,104 per point. For objective (3) the derivatives are not those of the
expanded polynomial (51,000 instructions for two paraboloids) but go through the
coefficients of the residuals (see :func:`_product_derivatives`).

Rounding: f is a sum of terms ``c_alpha M_alpha`` that cancel near a good fit,
so its absolute error is about eps times ``sum_alpha |c_alpha M_alpha|``, not
eps |f| as for a sum of nonnegative per-point terms. The kernels return an
estimate of that sum (the *rounding scale*) beside f, and the Newton method uses
it, times a safety factor of 1e3, wherever it compares values of f: for (3), F
of |rho| and |M| (a bound, 1-4x the sum); for the refit, the sum itself, whose
coefficients c_alpha carry some cancellation of their own that the factor absorbs.
The points are normalised (|q| <= 1 in a ball), so the monomials stay O(1)
whatever the units of the data.

This module builds the symbolic expansion only (CasADi SX); compilation and
evaluation live in :mod:`mmcsa_sym.local.kernels`.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb

import casadi as ca
import numpy as np
import sympy

from mmcsa_sym.symbolic import LENGTH, SymbolicModel, frame_vectors, sympy_to_casadi

__all__ = ["MAX_COST", "MAX_MOMENTS", "MomentDefs", "moment_functions", "residual_polynomials"]

#: Objectives with more moments than this keep the per-point kernels only.
MAX_MOMENTS = 200
#: Nor do objectives whose derivative kernel from the moments exceeds this many
#: instructions (gcc's time grows with it: 11 s at -O2 for two paraboloids' 16,000,
#: 2.6 s for two planes' 1,500). Four parabolas need 53,000 and keep the per-point kernels.
MAX_COST = 20_000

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


def _shift(a: Monomial, b: Monomial) -> Monomial:
    return tuple(i + j for i, j in zip(a, b, strict=True))


def _total(items) -> ca.SX:
    items = list(items)
    return ca.sum1(ca.vertcat(*items)) if items else ca.SX(0.0)


def _product_derivatives(polys: list[Poly], moment, x):
    """f, its gradient and Hessian in x, and a rounding scale, of objective (3) from moments.

    Differentiating the expanded polynomial costs about n_var times the expansion, which
    for two paraboloids is 51,000 instructions. The objective is instead written through
    the coefficient vectors rho_l of the residuals r_l (polynomials in q):
    ``F(rho) = <M, prod_l rho_l * rho_l>`` (``*`` the product of polynomials), quadratic in
    each rho_l. With the correlations ``(M . Q)[b] = sum_g M[b + g] Q[g]`` and
    ``Q_l = prod_{m != l} rho_m * rho_m``:

        dF/drho_l[a] = 2 sum_a' rho_l[a'] C_l[a + a'],      C_l = M . Q_l,
        d2F/drho_l[a] drho_l[b] = 2 C_l[a + b],
        d2F/drho_l[a] drho_m[b] = 4 sum_a',b' rho_l[a'] rho_m[b'] E_lm[a + a' + b + b'],
                                                             E_lm = M . Q_lm  (l != m),

    and F = (1/2) rho_0 . dF/drho_0. The chain rule through rho(x) then gives
    ``H = J^T (d2F) J + sum_k dF/drho_k hess rho_k``. The rounding scale is F of |rho|, |M|,
    which bounds the sum of the absolute terms of the expansion.

    ``moment(e)`` gives the moment (an SX) of the monomial with exponents e.
    """
    s = len(polys)
    d = len(next(iter(polys[0])))
    supports = [sorted(p) for p in polys]
    syms = [ca.SX.sym(f"rho{j}", len(e)) for j, e in enumerate(supports)]
    rho = [{e: syms[j][i] for i, e in enumerate(supports[j])} for j in range(s)]

    def squares(coefs):
        return [_mul(c, c) for c in coefs]

    def product(parts, skip):
        out: Poly = {(0,) * d: ca.SX(1.0)}
        for j, part in enumerate(parts):
            if j not in skip:
                out = _mul(out, part)
        return out

    def correlate(q_poly: Poly, betas, mom) -> dict[Monomial, ca.SX]:
        return {b: _total(mom(_shift(b, g)) * c for g, c in q_poly.items()) for b in betas}

    sq = squares(rho)
    pairs = [{_shift(a, b) for a in supports[j] for b in supports[j]} for j in range(s)]
    n_rho = sum(len(e) for e in supports)
    start = np.cumsum([0] + [len(e) for e in supports])
    grad = [None] * n_rho
    hess = ca.SX(n_rho, n_rho)
    corr = [correlate(product(sq, {j}), pairs[j], moment) for j in range(s)]
    for j in range(s):
        for i, a in enumerate(supports[j]):
            grad[start[j] + i] = 2.0 * _total(rho[j][a2] * corr[j][_shift(a, a2)]
                                              for a2 in supports[j])  # fmt: skip
            for k, b in enumerate(supports[j]):
                hess[start[j] + i, start[j] + k] = 2.0 * corr[j][_shift(a, b)]
    for j in range(s):
        for m in range(j + 1, s):
            needed = {_shift(p, _shift(b, b2)) for p in pairs[j] for b in supports[m]
                      for b2 in supports[m]}  # fmt: skip
            e_jm = correlate(product(sq, {j, m}), needed, moment)
            # G[p, b] = sum_b' rho_m[b'] E[p + b + b'] for p = a + a'
            g_jm = {(p, b): _total(rho[m][b2] * e_jm[_shift(p, _shift(b, b2))]
                                   for b2 in supports[m])
                    for p in pairs[j] for b in supports[m]}  # fmt: skip
            for i, a in enumerate(supports[j]):
                for k, b in enumerate(supports[m]):
                    v = 4.0 * _total(rho[j][a2] * g_jm[_shift(a, a2), b] for a2 in supports[j])
                    hess[start[j] + i, start[m] + k] = v
                    hess[start[m] + k, start[j] + i] = v
    grad_f = ca.vertcat(*grad)
    f = 0.5 * ca.dot(syms[0], grad_f[start[0] : start[1]])
    # rounding scale: F of the absolute values
    abs_rho = [{e: ca.fabs(v) for e, v in c.items()} for c in rho]
    abs_corr = correlate(product(squares(abs_rho), {0}), pairs[0],
                         lambda e: ca.fabs(moment(e)))  # fmt: skip
    rounding = _total(abs_rho[0][a] * abs_rho[0][b] * abs_corr[_shift(a, b)]
                      for a in supports[0] for b in supports[0])  # fmt: skip
    # chain rule through the coefficients rho(x)
    rho_x = ca.vertcat(*[polys[j][e] for j in range(s) for e in supports[j]])
    all_syms = ca.vertcat(*syms)
    jac = ca.jacobian(rho_x, x)
    lam = ca.SX.sym("lam", n_rho)
    hess_rho = ca.hessian(ca.dot(lam, rho_x), x)[0]
    hess_x = ca.mtimes([jac.T, hess, jac]) + ca.substitute(hess_rho, lam, grad_f)
    grad_x = ca.mtimes(jac.T, grad_f)
    out = ca.substitute([f, grad_x, hess_x, rounding], [all_syms], [rho_x])
    return out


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
    # The moments: one block of degree 2 sum_l deg r_l for (3), one of degree 2 deg r_l per
    # component (its own weight column) for the refit.
    if objective == "product":
        degrees = [2 * sum(_degree(r) for r in polys)]
        n_weights = 1
    else:
        degrees = [2 * _degree(r) for r in polys]
        n_weights = s
    if sum(comb(g + d, d) for g in degrees) > max_moments:
        return None
    q = ca.SX.sym("q", d)
    w = ca.SX.sym("w", n_weights)
    layout = [(j, e) for j, g in enumerate(degrees) for e in _monomials(d, g)]
    mono = _monomial_values(q, [e for _, e in layout])
    acc = ca.Function(f"{name}_macc", [q, w], [ca.vertcat(*[w[j] * mono[e] for j, e in layout])])
    moments = ca.SX.sym("M", len(layout))
    index = {key: i for i, key in enumerate(layout)}
    opts = {"cse": True}
    if objective == "product":
        f, grad, hess, rounding = _product_derivatives(
            polys, lambda e: moments[index[0, e]], x
        )
    else:
        # The refit is a sum of squares: its expansion is small, and AD of it too.
        terms = [coef * moments[index[j, e]] for j, r in enumerate(polys)
                 for e, coef in _mul(r, r).items()]  # fmt: skip
        f = ca.sum1(ca.vertcat(*terms))
        rounding = ca.sum1(ca.fabs(ca.vertcat(*terms)))
        hess, grad = ca.hessian(f, x)
    value = ca.Function(f"{name}_mf", [x, length, moments], [f, rounding], opts)
    full = [hess[int(r), int(c)] for r, c in zip(rows, cols, strict=True)]
    # An entry the per-point kernels hold structurally zero: their layout cannot hold it.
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
