"""Batched local solves: one vectorised Newton method for many reference points.

``solver="batch"`` solves the local models of many reference points together.
Each local problem

    min f(x) = sum_i phi(x; q_i, w_i)   s.t.  c(x) = n.n - 1 = 0

has a single constraint, so an SQP step with the exact Hessian of the
Lagrangian is a Newton step on the sphere: with the least-squares multiplier
lambda = -(n . grad_n f) / 2, the step solves the KKT system in the tangent
space of n.n = 1 (the reduced Hessian Z^T (H + 2 lambda I_n) Z), and the
iterate returns to the sphere by normalising n (a retraction). Per-point
kernels with their exact Hessians (:mod:`mmcsa_sym.compiled`) are summed for
all models by one C call; the small dense linear algebra is batched numpy.

Globalisation: where the reduced Hessian is not positive definite it is
shifted by delta I, with delta chosen from IPOPT's own trial sequence for its
inertia correction (so that both methods tend to take the same steps), which
makes every step a descent direction; an Armijo backtracking line search on f
along the retraction accepts it. Convergence is IPOPT's test at ``tol``
1e-12: the scaled dual infeasibility max|grad f + lambda grad c| / s_d and
the constraint violation |c| are both below tol; one more Newton step then
sharpens x in flat directions. A converged point must also be a strict local
minimum (positive definite reduced Hessian).

Anything the batch cannot vouch for (no convergence in ``max_iter``
iterations, a failed line search, a saddle, a failed check of
:meth:`LocalSolver._result`) is returned as None, and the caller solves that
reference point with IPOPT. Initial guesses, the assignment refit and the
results are those of :meth:`mmcsa_sym.solver.LocalSolver.solve`.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mmcsa_sym.compiled import Kernels, model_kernels
from mmcsa_sym.initial import InitialGuess
from mmcsa_sym.solver import STATUS_MESSAGES, LocalResult, LocalSolver

__all__ = ["DEFAULT_TOL", "MAX_ITER", "NewtonResult", "newton_sphere", "solve_batch"]

#: IPOPT's ``tol`` of :data:`mmcsa_sym.solver.DEFAULT_IPOPT_OPTIONS`.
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
        Converged to a strict local minimum within tol.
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
    eye_n = np.eye(d)
    for it in range(max_iter + 1):
        if active.size == 0:
            break
        xa = x[active]
        f, g, h = kernels.derivatives(lo[active], hi[active], xa, q, w, length[active], objective)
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
        pd = _positive_definite(reduced)
        step_r = np.empty_like(grad_r)
        if np.any(pd):
            step_r[pd] = -np.linalg.solve(reduced[pd], grad_r[pd][:, :, None])[:, :, 0]
        bad = np.flatnonzero(~pd)
        if bad.size:
            evals, evecs = np.linalg.eigh(reduced[bad])
            floor = np.maximum(_EIG_FLOOR * np.max(np.abs(evals), axis=1), 1e-300)
            pd[bad] = evals[:, 0] > floor
            ids_bad = active[bad]
            shift = _inertia_shift(evals[:, 0], floor, delta_last[ids_bad])
            delta_last[ids_bad] = np.where(shift > 0, shift, delta_last[ids_bad])  # as IPOPT
            coef = (evecs.transpose(0, 2, 1) @ grad_r[bad][:, :, None])[:, :, 0]
            coef /= evals + shift[:, None]
            step_r[bad] = -(evecs @ coef[:, :, None])[:, :, 0]
        # Status at the current point; revised after every accepted step.
        converged[active] = kkt & pd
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
            ft = kernels.value(lo[ids], hi[ids], trial, q, w, length[ids], objective)
            better = np.isfinite(ft) & (ft <= f[last] + _ROUNDING * _EPS * np.abs(f[last]))
            x[ids[better]] = trial[better]
            fun[ids[better]] = ft[better]
            nit[ids[better]] += 1
        go = finite & ~(kkt & (pd | small)) & (it < max_iter)
        if not np.any(go):
            break
        slope = np.einsum("mi,mi->m", g[go], step[go])  # < 0: a descent direction
        ids = active[go]
        x_new, ok = _line_search(
            kernels, lo[ids], hi[ids], q, w, length[ids], x[ids], f[go], slope, step[go], d,
            objective,
        )  # fmt: skip
        x[ids[ok]] = x_new[ok]
        nit[ids[ok]] += 1
        # A failed line search ends a model: converged if it passed the test here.
        active = ids[ok]
    return NewtonResult(x=x, fun=fun, nit=nit, converged=converged, error=error)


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


def _line_search(kernels, lo, hi, q, w, length, x, f, slope, step, d, objective):
    """Armijo backtracking along the retraction; returns (new x, accepted)."""
    m = len(x)
    alpha = np.ones(m)
    out = x.copy()
    accepted = np.zeros(m, dtype=bool)
    pending = np.arange(m)
    for _ in range(_MAX_BACKTRACKS):
        trial = x[pending] + alpha[pending, None] * step[pending]
        trial[:, :d] /= np.linalg.norm(trial[:, :d], axis=1)[:, None]
        ft = kernels.value(lo[pending], hi[pending], trial, q, w, length[pending], objective)
        # Near the optimum the predicted decrease falls below the rounding error
        # of f, and comparing values of f says nothing: allow that much slack.
        noise = _ROUNDING * _EPS * np.abs(f[pending])
        bound = f[pending] + _ARMIJO * alpha[pending] * slope[pending] + noise
        good = np.isfinite(ft) & (ft <= bound)
        out[pending[good]] = trial[good]
        accepted[pending[good]] = True
        pending = pending[~good]
        if pending.size == 0:
            break
        alpha[pending] *= 0.5
    return out, accepted


@dataclass
class _Prepared:
    """What LocalSolver.solve hands to solve_normalised for one reference point."""

    index: int  # position in the caller's list
    q: np.ndarray  # (k, d) normalised, not rotated
    w: np.ndarray
    length: float
    guess: InitialGuess
    origin: np.ndarray
    basis: np.ndarray | None


class _Capture:
    """Stands in for LocalSolver.solve_normalised.

    :meth:`LocalSolver.solve` runs unchanged (normalisation, the checks that
    end a solve early, the initial guess, the normal-hint check); only the
    solve itself is replaced: the first pass records its inputs, the second
    returns the batch's result.
    """

    def __init__(self, local: LocalSolver) -> None:
        self.local = local
        self.seen: dict | None = None
        self.result: LocalResult | None = None

    def __call__(self, q, w, length, guess, *, origin, basis=None) -> LocalResult:
        if self.result is not None:
            return self.result
        self.seen = {"q": q, "w": w, "length": length, "guess": guess, "origin": origin,
                     "basis": basis}  # fmt: skip
        return self.local._failure(3, origin, basis, "batched")


def solve_batch(
    local: LocalSolver,
    references: np.ndarray,
    neighbours: Sequence[np.ndarray],
    weights: Sequence[np.ndarray],
    *,
    scales: Sequence[float] | None = None,
    side: int = 1,
    normal_hints: np.ndarray | None = None,
    init: str | None = None,
    kernels: Kernels | None = None,
    tol: float = DEFAULT_TOL,
    max_iter: int = MAX_ITER,
    block: int = 256,
) -> list[LocalResult | None]:
    """Solve the local models of many reference points with the batched Newton method.

    Each reference point goes through :meth:`LocalSolver.solve` as with IPOPT
    (same normalisation, checks, initial guess and normal-hint check); only the
    numerical solve is batched.

    Parameters
    ----------
    local : LocalSolver
        Supplies the model, the initialisation scheme, ``refine`` and the results.
    references : (m, D) float
    neighbours : sequence of m (k_i, D) float
    weights : sequence of m (k_i,) float
    scales : (m,) float, optional
        L of each neighbourhood (default: its radius), as in :meth:`LocalSolver.solve`.
    side : {1, -1}
    normal_hints : (m, D) float, optional
    init : {"cluster", "paper"}, optional
    kernels : Kernels, optional
        Default: the model's, compiled when ``local.compiled``.
    tol, max_iter : see :func:`newton_sphere`
    block : int
        Reference points per vectorised solve (bounds the memory).

    Returns
    -------
    list of LocalResult or None
        One per reference point; None where the batch does not vouch for a
        solution and the caller must run :meth:`LocalSolver.solve` (also where
        that ends early, e.g. too few neighbours). Every returned result is a
        success.
    """
    if kernels is None:
        kernels = model_kernels(local.model, compiled=local.compiled)
    m = len(references)
    out: list[LocalResult | None] = [None] * m
    probe = copy.copy(local)  # its solve_normalised is swapped; ``local`` stays untouched
    for start in range(0, m, block):
        items = range(start, min(m, start + block))

        def run(i: int, capture: _Capture, guess: InitialGuess | None = None) -> LocalResult:
            probe.solve_normalised = capture
            return probe.solve(
                references[i], neighbours[i], weights[i],
                scale=None if scales is None else scales[i], guess=guess, init=init,
                side=side, normal_hint=None if normal_hints is None else normal_hints[i],
            )  # fmt: skip

        prepared = []
        for i in items:
            capture = _Capture(local)
            try:
                run(i, capture)
            except Exception:
                # Left to the caller's IPOPT path, which reports it for this
                # reference point alone.
                continue
            if capture.seen is not None:  # else LocalSolver.solve ended early
                prepared.append(_Prepared(index=i, **capture.seen))
        solved = _solve_prepared(local, kernels, prepared, tol, max_iter)
        for item, res in zip(prepared, solved, strict=True):
            if res is None:
                continue
            capture = _Capture(local)
            capture.result = res
            final = run(item.index, capture, guess=item.guess)
            out[item.index] = final if final.success else None
    return out


def _solve_prepared(local, kernels, prepared, tol, max_iter) -> list[LocalResult | None]:
    if not prepared:
        return []
    counts = np.array([len(p.q) for p in prepared], dtype=np.int64)
    hi = np.cumsum(counts)
    lo = hi - counts
    q = np.concatenate([p.q @ p.guess.rotation.T for p in prepared])
    w = np.concatenate([p.w for p in prepared])
    length = np.array([p.length for p in prepared])
    x0 = np.stack([np.asarray(p.guess.x0, dtype=float) for p in prepared])
    prod = newton_sphere(kernels, lo, hi, q, w, length, x0, tol=tol, max_iter=max_iter)
    x, nit, ok = prod.x, prod.nit.copy(), prod.converged.copy()
    if local.refine and local.model.s > 1:
        x, extra, ok = _refine(local, kernels, lo, hi, q, w, length, x, ok, tol, max_iter)
        nit += extra
    results: list[LocalResult | None] = []
    # LocalSolver._result builds every result; only the offsets g_l(0) it
    # needs are evaluated for all models at once (the same CasADi function).
    offsets = _ModelWithOffsets(local.model, x, length)
    builder = copy.copy(local)
    builder.model = offsets
    for j, p in enumerate(prepared):
        if not ok[j]:
            results.append(None)
            continue
        offsets.row = j
        res = builder._result(
            x[j], float(prod.fun[j]), int(nit[j]), 0, STATUS_MESSAGES[0], p.length,
            p.guess.rotation, p.origin, p.basis,
        )  # fmt: skip
        results.append(res if res.success else None)
    return results


class _ModelWithOffsets:
    """A SymbolicModel whose ``target_offsets`` were evaluated for m solutions at once.

    One mapped call of the model's offsets function replaces m calls of it
    (each costs about as much as a Newton iteration of the batch in call
    overhead); every other attribute is the model's.
    """

    def __init__(self, model, x: np.ndarray, length: np.ndarray) -> None:
        self._model = model
        self.row = 0
        self._x = x
        self._length = length
        fn = model._offsets.map(len(x))
        self._table = np.asarray(fn(x.T, length[None, :])).reshape(model.s, len(x)).T

    def target_offsets(self, x: np.ndarray, length: float = 1.0) -> np.ndarray:
        j = self.row
        if np.array_equal(x, self._x[j]) and length == self._length[j]:
            return self._table[j].copy()
        return self._model.target_offsets(x, length)  # not one of the batch's solutions

    def __getattr__(self, name: str):
        return getattr(self._model, name)


def _refine(local, kernels, lo, hi, q, w, length, x, ok, tol, max_iter):
    """LocalSolver._refine for all models: refit each component to its nearest points.

    A model whose refit the batch cannot solve is marked not ok (IPOPT redoes it).
    """
    s = local.model.s
    x = x.copy()
    ok = ok.copy()
    extra = np.zeros(len(lo), dtype=np.int64)
    previous = np.full(len(q), -1, dtype=np.int64)
    active = np.flatnonzero(ok)
    owner_all = np.repeat(np.arange(len(lo)), hi - lo)
    for rnd in range(local.refine):
        if active.size == 0:
            break
        r = kernels.residuals(lo[active], hi[active], x[active], q, length[active])
        rows = np.concatenate([np.arange(lo[j], hi[j]) for j in active])
        assign = np.argmin(np.abs(r), axis=1)
        if rnd > 0:
            changed = np.zeros(len(lo), dtype=bool)
            np.logical_or.at(changed, owner_all[rows], assign != previous[rows])
            active = active[changed[active]]
            keep = changed[owner_all[rows]]
            rows, assign = rows[keep], assign[keep]
            if active.size == 0:
                break
        wz = np.zeros((len(q), s))
        wz[rows, assign] = w[rows]
        res = newton_sphere(
            kernels, lo[active], hi[active], q, wz, length[active], x[active],
            objective="refit", tol=tol, max_iter=max_iter,
        )  # fmt: skip
        extra[active] += res.nit
        failed = active[~res.converged]
        ok[failed] = False  # IPOPT solves these again from the start
        good = res.converged
        x[active[good]] = res.x[good]
        previous[rows] = assign
        active = active[good]
    return x, extra, ok
