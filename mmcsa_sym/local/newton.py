"""Batched local solves: one vectorised Newton method for many reference points.

``solver="batch"`` solves the local models of many reference points together.
Each local problem

    min f(x) = sum_i phi(x; q_i, w_i)   s.t.  c(x) = n.n - 1 = 0

has a single constraint, so an SQP step with the exact Hessian of the
Lagrangian is a Newton step on the sphere: with the least-squares multiplier
lambda = -(n . grad_n f) / 2, the step solves the KKT system in the tangent
space of n.n = 1 (the reduced Hessian Z^T (H + 2 lambda I_n) Z), and the
iterate returns to the sphere by normalising n (a retraction). The objective,
its gradient and exact Hessian come from :meth:`Kernels.bind
<mmcsa_sym.local.kernels.Kernels.bind>`: from moments summed once per solve where
the families are polynomials in the point (:mod:`mmcsa_sym.local.polynomial`), else
per-point kernels summed for all models by one C call; the small dense linear
algebra is batched numpy. Values of f are compared with slack for their rounding
error, which the bound objective reports (eps times the sum of the absolute terms).

Globalisation: where the reduced Hessian is not positive definite it is
shifted by delta I, with delta chosen from IPOPT's own trial sequence for its
inertia correction (so that both methods tend to take the same steps), which
makes every step a descent direction; an Armijo backtracking line search on f
along the retraction accepts it. Convergence is IPOPT's test at ``tol``
1e-12: the scaled dual infeasibility max|grad f + lambda grad c| / s_d and
the constraint violation |c| are both below tol; one more Newton step then
sharpens x in flat directions. A converged point must also meet the
second-order necessary conditions (a positive semidefinite reduced Hessian):
IPOPT's test is first order only, and a saddle is left to it.

Anything the batch cannot vouch for (no convergence in ``max_iter``
iterations, a failed line search, a saddle) is answered with
:attr:`~mmcsa_sym.local.problem.Status.DEFERRED`, and the stage solves that
row with IPOPT.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmcsa_sym.local.kernels import Kernels, model_kernels
from mmcsa_sym.local.problem import STATUS_MESSAGES, LocalProblem, ProblemResult, Status

__all__ = ["DEFAULT_TOL", "MAX_ITER", "NewtonResult", "newton_backend", "newton_sphere"]

#: IPOPT's ``tol`` of :data:`mmcsa_sym.local.problem.DEFAULT_IPOPT_OPTIONS`.
DEFAULT_TOL = 1e-12
#: Newton iterations before a model is handed to IPOPT.
MAX_ITER = 50

_ARMIJO = 1e-4
_MAX_BACKTRACKS = 40
#: Largest change of the normal in one step (radians, tangent length).
_MAX_TURN = 0.5
#: The reduced Hessian counts as positive definite above this fraction of its largest eigenvalue.
_EIG_FLOOR = 1e-12
_EPS = np.finfo(float).eps
#: Steps shorter than this (relative to 1 + |x|) end the iterations past the KKT test.
_STEP_TOL = 1e-12
#: Rounding error of a sum over the points, in units of eps |f|.
_ROUNDING = 1e3


@dataclass
class NewtonResult:
    """Outcome of :func:`newton_sphere` for m models.

    Attributes
    ----------
    x : (m, n_var) float
    fun : (m,) float
        Objective at x.
    nit : (m,) int
        Newton steps taken.
    converged : (m,) bool
        Converged within tol to a point with a positive semidefinite reduced Hessian.
    error : (m,) float
        KKT error (scaled dual infeasibility or constraint violation) at x.
    """

    x: np.ndarray
    fun: np.ndarray
    nit: np.ndarray
    converged: np.ndarray
    error: np.ndarray


def _tangent_basis(n: np.ndarray) -> np.ndarray:
    """(m, d, d-1) orthonormal bases of the planes orthogonal to unit normals n (m, d).

    Householder reflections H = I - 2 v v^T / v.v with v = n + sign(n_d) e_d map
    e_d to -sign(n_d) n, so their other columns span the tangent plane.
    """
    d = n.shape[1]
    sign = np.where(n[:, -1] >= 0, 1.0, -1.0)
    v = n.copy()
    v[:, -1] += sign
    refl = (
        np.eye(d)[None] - 2.0 * v[:, :, None] * v[:, None, :] / np.sum(v * v, axis=1)[:, None, None]
    )
    return refl[:, :, : d - 1]


def newton_sphere(
    kernels: Kernels,
    lo: np.ndarray,
    hi: np.ndarray,
    q: np.ndarray,
    w: np.ndarray,
    length: np.ndarray,
    x0: np.ndarray,
    *,
    objective: str = "product",
    tol: float = DEFAULT_TOL,
    max_iter: int = MAX_ITER,
) -> NewtonResult:
    """Solve m local problems ``min f(x) s.t. n.n = 1`` together.

    Parameters
    ----------
    kernels : Kernels
    lo, hi : (m,) int
        Model j owns the points ``lo[j]:hi[j]`` of q and w.
    q : (N, d) float
        Normalised neighbours in each model's rotated frame.
    w : (N,) or (N, s) float
        Weights (see :class:`Kernels`).
    length : (m,) float
    x0 : (m, n_var) float
        Starts; n = x0[:, :d] is normalised first.
    objective : {"product", "refit"}
    tol : float
        IPOPT's tol: bound on the scaled dual infeasibility and on |n.n - 1|.
    max_iter : int

    Returns
    -------
    NewtonResult
    """
    lo = np.asarray(lo, dtype=np.int64)
    hi = np.asarray(hi, dtype=np.int64)
    length = np.asarray(length, dtype=float)
    m, nv = x0.shape
    d = kernels.dim
    x = np.array(x0, dtype=float)
    x[:, :d] /= np.linalg.norm(x[:, :d], axis=1)[:, None]
    fun = np.full(m, np.nan)
    nit = np.zeros(m, dtype=np.int64)
    converged = np.zeros(m, dtype=bool)
    error = np.full(m, np.inf)
    delta_last = np.zeros(m)
    active = np.arange(m)
    scale = _objective_scale(kernels, lo, hi, q, w, objective)
    bound = kernels.bind(lo, hi, q, w, length, objective)
    eye_n = np.eye(d)
    for it in range(max_iter + 1):
        if active.size == 0:
            break
        xa = x[active]
        f, g, h, rounding = bound.derivatives(active, xa)
        fun[active] = f
        n = xa[:, :d]
        ng = np.einsum("ij,ij->i", n, g[:, :d])
        lam = -0.5 * ng  # least-squares multiplier of grad c = (2n, 0)
        grad_l = g.copy()
        grad_l[:, :d] -= ng[:, None] * n
        s_d = np.maximum(100.0, np.abs(lam) / (nv + 1)) / 100.0  # IPOPT's s_max = 100
        err = np.maximum(np.max(np.abs(grad_l), axis=1) / s_d, np.abs(np.sum(n * n, axis=1) - 1.0))
        hess = kernels.dense_hessian(h, objective)
        hess[:, :d, :d] -= ng[:, None, None] * eye_n  # + 2 lambda I: Hessian of the Lagrangian
        # Null space of grad c: Z = blockdiag(T, I) with T (d, d-1) spanning n's tangent plane.
        tan = _tangent_basis(n)
        tan_t = tan.transpose(0, 2, 1)
        reduced = np.empty((len(active), nv - 1, nv - 1))
        reduced[:, : d - 1, : d - 1] = tan_t @ hess[:, :d, :d] @ tan
        reduced[:, : d - 1, d - 1 :] = tan_t @ hess[:, :d, d:]
        reduced[:, d - 1 :, : d - 1] = reduced[:, : d - 1, d - 1 :].transpose(0, 2, 1)
        reduced[:, d - 1 :, d - 1 :] = hess[:, d:, d:]
        grad_r = np.concatenate([(tan_t @ g[:, :d, None])[:, :, 0], g[:, d:]], axis=1)
        finite = np.isfinite(f) & np.all(np.isfinite(reduced), axis=(1, 2))
        finite &= np.all(np.isfinite(grad_r), axis=1)
        reduced[~finite] = np.eye(nv - 1)
        grad_r[~finite] = 0.0
        kkt = finite & (err <= tol)
        error[active] = np.where(finite, err, np.inf)
        # Newton step in the tangent space. Where the reduced Hessian is not
        # positive definite it is shifted (IPOPT's inertia correction), which
        # makes the step a descent direction.
        fast = kernels.cholesky_solve(reduced, grad_r, _EIG_FLOOR)
        if fast is None:
            pd = _positive_definite(reduced)
            step_r = np.empty_like(grad_r)
            if np.any(pd):
                step_r[pd] = -np.linalg.solve(reduced[pd], grad_r[pd][:, :, None])[:, :, 0]
        else:
            pd, step_r = fast[0], -fast[1]
        second_order = pd.copy()
        bad = np.flatnonzero(~pd)
        if bad.size:
            evals, evecs = np.linalg.eigh(reduced[bad])
            floor = np.maximum(_EIG_FLOOR * np.max(np.abs(evals), axis=1), 1e-300)
            pd[bad] = evals[:, 0] > floor
            second_order[bad] = evals[:, 0] >= -floor
            flat = np.flatnonzero(kkt[bad] & second_order[bad] & ~pd[bad])
            if flat.size:
                ids = active[bad[flat]]
                second_order[bad[flat]] = _rises_along_null_space(
                    bound, ids, xa[bad[flat]], f[bad[flat]], rounding[bad[flat]], scale[ids],
                    tan[bad[flat]], evals[flat], evecs[flat], floor[flat], d,
                )  # fmt: skip
            ids_bad = active[bad]
            shift = _inertia_shift(evals[:, 0], floor, delta_last[ids_bad])
            delta_last[ids_bad] = np.where(shift > 0, shift, delta_last[ids_bad])  # as IPOPT
            coef = (evecs.transpose(0, 2, 1) @ grad_r[bad][:, :, None])[:, :, 0]
            coef /= evals + shift[:, None]
            step_r[bad] = -(evecs @ coef[:, :, None])[:, :, 0]
        # Both objectives are sums of squares (f >= 0): a KKT point where f is zero to the
        # solve's precision is a global minimum whatever its Hessian, which rounding alone
        # makes indefinite there (more sheets than the ball has, on clean data).
        second_order |= kkt & (f <= _ZERO * scale[active])
        # Status at the current point; revised after every accepted step. A KKT point with a
        # semidefinite reduced Hessian meets the second-order necessary conditions, as IPOPT's
        # answers do: the minimisers of a model with more sheets than the ball has (a sheet
        # anywhere among no points, or two that coincide) form a flat valley. Along the
        # Hessian's null space f must not fall either (a degenerate saddle falls at higher
        # order): see _rises_along_null_space.
        converged[active] = kkt & second_order
        step = np.concatenate(
            [(tan @ step_r[:, : d - 1, None])[:, :, 0], step_r[:, d - 1 :]], axis=1
        )
        turn = np.linalg.norm(step[:, :d], axis=1)
        step *= np.minimum(1.0, _MAX_TURN / np.maximum(turn, 1e-300))[:, None]
        # Past the KKT test one more Newton step is taken if it still moves x: in
        # flat directions tol alone leaves x less accurate than the test suggests.
        # At a strict minimum it needs no line search, only a check that f did
        # not grow, and no new derivatives.
        small = np.max(np.abs(step), axis=1) <= _STEP_TOL * (1.0 + np.max(np.abs(xa), axis=1))
        last = kkt & pd & ~small
        if np.any(last):
            ids = active[last]
            trial = x[ids] + step[last]
            trial[:, :d] /= np.linalg.norm(trial[:, :d], axis=1)[:, None]
            ft, _ = bound.value(ids, trial)
            better = np.isfinite(ft) & (ft <= f[last] + _ROUNDING * _EPS * rounding[last])
            x[ids[better]] = trial[better]
            fun[ids[better]] = ft[better]
            nit[ids[better]] += 1
        go = finite & ~(kkt & (second_order | small)) & (it < max_iter)
        if not np.any(go):
            break
        slope = np.einsum("mi,mi->m", g[go], step[go])  # < 0: a descent direction
        ids = active[go]
        x_new, ok = _line_search(bound, ids, x[ids], f[go], rounding[go], slope, step[go], d)
        x[ids[ok]] = x_new[ok]
        nit[ids[ok]] += 1
        # A failed line search ends a model: converged if it passed the test here.
        active = ids[ok]
    return NewtonResult(x=x, fun=fun, nit=nit, converged=converged, error=error)


#: Probe length along a null direction of the reduced Hessian (normalised units).
_NULL_PROBE = 1e-3
#: Objective values below this fraction of their scale are zero (see _rises_along_null_space).
_ZERO = 1e-10


def _objective_scale(kernels, lo, hi, q, w, objective) -> np.ndarray:
    """(m,) float: the scale of f, the weighted sum of |q|^(2 s) (of |q|^2 for the refit):
    what the product of s squared residuals is for sheets through X (|q| <= 1 in a ball)."""
    power = kernels.model.s if objective == "product" else 1
    fast = kernels.power_sums(lo, hi, q, w, power)
    if fast is not None:
        return fast
    ws = w if w.ndim == 1 else w.sum(axis=1)
    sq = np.einsum("ij,ij->i", q, q)
    terms = ws * (sq if power == 1 else sq**power)
    csum = np.concatenate([[0.0], np.cumsum(terms)])
    return csum[hi] - csum[lo]


def _rises_along_null_space(bound, ids, x, f, rounding, scale, tan, evals, evecs, floor,
                            d) -> np.ndarray:  # fmt: skip
    """(r,) bool: f at x ± t v is not below f(x) for every null direction v of the reduced
    Hessian (|eigenvalue| <= floor), t = :data:`_NULL_PROBE`.

    At a KKT point with a semidefinite reduced Hessian the second-order conditions cannot tell
    a valley of minimisers from a degenerate saddle, where f falls at third or fourth order
    along a null direction; two probes per direction tell them apart. Both objectives are
    sums of squares (f >= 0), so a fall below :data:`_ZERO` times f's scale is no fall: f is
    then at its global minimum to the solve's precision (more sheets than the ball has, on
    clean data: f ~ 1e-30 of its scale).
    """
    ok = np.ones(len(x), dtype=bool)
    tol = np.maximum(_ROUNDING * _EPS * rounding, _ZERO * scale)
    for k in range(evals.shape[1]):
        rows = np.flatnonzero(ok & (np.abs(evals[:, k]) <= floor))
        if rows.size == 0:
            continue
        v = evecs[rows, :, k]
        full = np.concatenate([(tan[rows] @ v[:, : d - 1, None])[:, :, 0], v[:, d - 1 :]], axis=1)
        for sign in (1.0, -1.0):
            trial = x[rows] + sign * _NULL_PROBE * full
            trial[:, :d] /= np.linalg.norm(trial[:, :d], axis=1)[:, None]
            ft, _ = bound.value(ids[rows], trial)
            ok[rows[~(ft >= f[rows] - tol[rows])]] = False
    return ok


def _positive_definite(a: np.ndarray) -> np.ndarray:
    """Which of the symmetric matrices a (m, k, k) are positive definite with a margin.

    A Cholesky factorisation vectorised over the matrices, in which every pivot
    must exceed :data:`_EIG_FLOOR` times the largest diagonal entry: nearly
    singular matrices fail too, and go the way of indefinite ones.
    """
    m, k, _ = a.shape
    low = np.zeros_like(a)
    ok = np.ones(m, dtype=bool)
    margin = _EIG_FLOOR * np.max(np.abs(np.diagonal(a, axis1=1, axis2=2)), axis=1)
    # A row that overflows (a wild iterate of a failing solve) gets a non-finite pivot and
    # fails the test, as it should; the overflow itself is no news for the user.
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(k):
            row = low[:, j, :j]
            pivot = a[:, j, j] - np.einsum("mi,mi->m", row, row)
            ok &= pivot > np.maximum(margin, 1e-300)
            root = np.sqrt(np.where(ok, pivot, 1.0))
            low[:, j, j] = root
            if j + 1 < k:
                below = a[:, j + 1 :, j] - (low[:, j + 1 :, :j] @ row[:, :, None])[:, :, 0]
                low[:, j + 1 :, j] = below / root[:, None]
    return ok


def _inertia_shift(lowest: np.ndarray, floor: np.ndarray, last: np.ndarray) -> np.ndarray:
    """IPOPT's inertia correction: the first delta of its trial sequence making H + delta I PD.

    delta = 0 if the reduced Hessian is positive definite; otherwise trials start at
    1e-4 (or a third of the last delta) and grow by 100 (or 8) until lowest + delta > 0.
    """
    bad = lowest <= floor
    start = np.where(last > 0, np.maximum(1e-20, last / 3.0), 1e-4)
    grow = np.where(last > 0, 8.0, 100.0)
    need = np.maximum(floor - lowest, 0.0)
    # smallest j >= 0 with start * grow**j > need
    j = np.ceil(np.log(np.maximum(need, 1e-300) / start) / np.log(grow) + 1e-12)
    j = np.where(start > need, 0.0, np.maximum(j, 0.0))
    delta = start * grow**j
    return np.where(bad, delta, 0.0)


def _line_search(bound, ids, x, f, rounding, slope, step, d):
    """Armijo backtracking along the retraction for the models ``ids`` of ``bound``; returns
    (new x, accepted). ``rounding`` is the rounding scale of f (see BoundObjective)."""
    m = len(x)
    alpha = np.ones(m)
    out = x.copy()
    accepted = np.zeros(m, dtype=bool)
    pending = np.arange(m)
    for _ in range(_MAX_BACKTRACKS):
        trial = x[pending] + alpha[pending, None] * step[pending]
        trial[:, :d] /= np.linalg.norm(trial[:, :d], axis=1)[:, None]
        ft, _ = bound.value(ids[pending], trial)
        # Near the optimum the predicted decrease falls below the rounding error
        # of f, and comparing values of f says nothing: allow that much slack.
        noise = _ROUNDING * _EPS * rounding[pending]
        ceiling = f[pending] + _ARMIJO * alpha[pending] * slope[pending] + noise
        good = np.isfinite(ft) & (ft <= ceiling)
        out[pending[good]] = trial[good]
        accepted[pending[good]] = True
        pending = pending[~good]
        if pending.size == 0:
            break
        alpha[pending] *= 0.5
    return out, accepted


def newton_backend(problem: LocalProblem) -> ProblemResult:
    """Solve every row of ``problem`` with the batched Newton method.

    Options read from ``problem.options``: ``"compiled"`` (kernels), ``"tol"``
    (default :data:`DEFAULT_TOL`), ``"max_iter"`` (default :data:`MAX_ITER`),
    ``"block"`` (rows per vectorised solve, bounds the memory; default 256).
    A row that does not converge to a point with a positive semidefinite reduced
    Hessian is :attr:`Status.DEFERRED`.
    """
    opts = problem.options
    kernels = opts.get("kernels") or model_kernels(problem.model, compiled=opts.get("compiled"))
    tol = float(opts.get("tol", DEFAULT_TOL))
    max_iter = int(opts.get("max_iter", MAX_ITER))
    block = int(opts.get("block", 256))
    out = ProblemResult.empty(problem.m, problem.model.n_variables)
    for start in range(0, problem.m, block):
        rows = np.arange(start, min(problem.m, start + block))
        sub = problem if len(rows) == problem.m else problem.rows(rows)  # no copy of one block
        lo, hi, q, w = sub.flat()
        res = newton_sphere(
            kernels, lo, hi, q, w, sub.length, sub.x0,
            objective=sub.objective, tol=tol, max_iter=max_iter,
        )  # fmt: skip
        ok = res.converged
        out.x[rows] = res.x
        out.fun[rows] = res.fun
        out.nit[rows] = res.nit
        out.success[rows] = ok
        out.status[rows] = np.where(ok, int(Status.CONVERGED), int(Status.DEFERRED))
        words = (STATUS_MESSAGES[Status.DEFERRED], STATUS_MESSAGES[Status.CONVERGED])
        for r, good in zip(rows.tolist(), ok.tolist(), strict=True):
            out.message[r] = words[good]
    return out
