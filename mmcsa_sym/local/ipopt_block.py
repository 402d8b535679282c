"""IPOPT as a batched backend: one sparse, block-diagonal NLP per chunk of rows.

The m local problems of a :class:`~mmcsa_sym.local.problem.LocalProblem` are
independent, so together they are one NLP in m x n_var variables with m
constraints n_j.n_j = 1, whose Hessian of the Lagrangian is block diagonal.
It is built from the compiled per-point kernels (as
:func:`mmcsa_sym.local.kernels.compiled_nlpsol` builds the NLP of one row):
the kernels of all m x K points are mapped at once and summed per row by a
sparse selection matrix; the exact Hessian is handed to IPOPT with its block
sparsity, and MUMPS factors it. One NLP serves every chunk of the same shape
(rows padded to a bucket size, zero-weight padding).

IPOPT stops when the whole NLP satisfies its tolerance, so one row's trouble
keeps every row iterating, and a failure fails the block: then every row is
:attr:`~mmcsa_sym.local.problem.Status.DEFERRED`, and the stage solves each
with the per-row reference. Registered as ``solver="ipopt-block"``; see
``benchmarks/README.md`` for how it compares with the Newton backend.
"""

from __future__ import annotations

import threading

import casadi as ca
import numpy as np

from mmcsa_sym.local.ipopt import solver_options
from mmcsa_sym.local.kernels import kernel_library, model_kernels, point_kernels
from mmcsa_sym.local.problem import (
    STATUS_MESSAGES,
    LocalProblem,
    ProblemResult,
    Status,
    padded_size,
)
from mmcsa_sym.symbolic import SymbolicModel

__all__ = ["block_nlp", "ipopt_block_backend"]

_NLPS: dict[tuple, ca.Function] = {}
_LOCK = threading.Lock()


def block_nlp(model: SymbolicModel, m: int, size: int, options: dict) -> ca.Function:
    """The (cached) IPOPT solver of m rows of ``size`` points.

    Parameters ``p = [vec(q) (d x m size, point by point), w (m size), L (m)]``,
    variables ``x = vec(X)``, X (n_var x m) one column per row.
    """
    key = (model.spec.digest, m, size, repr(sorted(options.items())))
    with _LOCK:
        solver = _NLPS.get(key)
    if solver is not None:
        return solver
    nv, d = model.n_variables, model.dim
    n = m * size
    obj = point_kernels(model).objectives["product"]
    library, _ = kernel_library(model)
    if library is not None:
        value = ca.external(obj.value.name(), str(library))
        deriv = ca.external(obj.derivatives.name(), str(library))
    else:
        value, deriv = obj.value, obj.derivatives
    owner = np.repeat(np.arange(m), size)
    select = ca.DM(ca.Sparsity.triplet(m, n, owner.tolist(), list(range(n))), 1.0)
    x = ca.MX.sym("x", nv * m)
    p = ca.MX.sym("p", d * n + n + m)
    xm = ca.reshape(x, nv, m)
    xp = ca.mtimes(xm, select)
    q = ca.reshape(p[: d * n], d, n)
    w = p[d * n : d * n + n].T
    lp = ca.mtimes(p[d * n + n :].T, select)
    f = ca.sum2(value.map(n)(xp, q, w, lp))
    g = ca.vec(ca.sum1(xm[:d, :] * xm[:d, :]) - 1.0)
    _, gk, hk = deriv.map(n)(xp, q, w, lp)
    grad = ca.vec(ca.mtimes(gk, select.T))
    # Row j's upper-triangle nonzeros, column-major, come before row j+1's: the
    # order of the block-diagonal matrix's nonzeros.
    rows = np.concatenate([obj.rows + j * nv for j in range(m)]).tolist()
    cols = np.concatenate([obj.cols + j * nv for j in range(m)]).tolist()
    h_f = ca.MX(ca.Sparsity.triplet(nv * m, nv * m, rows, cols), ca.vec(ca.mtimes(hk, select.T)))
    diag = np.concatenate([np.arange(d) + j * nv for j in range(m)]).tolist()
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", m)
    h_g = ca.MX(ca.Sparsity.triplet(nv * m, nv * m, diag, diag),
                ca.vec(ca.repmat(2.0 * lam_g.T, d, 1)))  # fmt: skip
    grad_f = ca.Function("block_grad_f", [x, p], [f, grad], ["x", "p"], ["f", "grad_f_x"])
    hess_lag = ca.Function(
        "block_hess_l", [x, p, lam_f, lam_g], [ca.triu(lam_f * h_f + h_g)],
        ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"],
    )  # fmt: skip
    opts = {**options, "grad_f": grad_f, "hess_lag": hess_lag, "calc_lam_p": False}
    solver = ca.nlpsol(f"mmcsa_block_{m}x{size}", "ipopt", {"x": x, "p": p, "f": f, "g": g}, opts)
    with _LOCK:
        return _NLPS.setdefault(key, solver)


def ipopt_block_backend(problem: LocalProblem) -> ProblemResult:
    """Solve the rows of a product problem as one block-diagonal IPOPT NLP.

    Refit problems, and rows of a block IPOPT did not solve, are deferred to the
    per-row reference.
    """
    model = problem.model
    out = ProblemResult.empty(problem.m, model.n_variables)
    if problem.objective != "product" or problem.m == 0:
        return out
    m, d = problem.m, model.dim
    size = padded_size(int(problem.count.max()))
    q = np.zeros((m, size, d))
    w = np.zeros((m, size))
    q[:, : problem.q.shape[1]] = problem.q[:, :size]
    w[:, : problem.w.shape[1]] = problem.w[:, :size]
    options = solver_options(problem.options.get("nlpsol_opts"))
    solver = block_nlp(model, m, size, options)
    par = np.concatenate([q.reshape(m * size, d).ravel(), w.ravel(), problem.length])
    res = solver(x0=problem.x0.ravel(), p=par, lbg=0.0, ubg=0.0)
    stats = solver.stats()
    if stats.get("return_status") != "Solve_Succeeded":
        return out
    x = np.asarray(res["x"]).reshape(m, model.n_variables)
    lo = np.arange(m, dtype=np.int64) * size
    kern = model_kernels(model, compiled=problem.options.get("compiled"))
    out.x[:] = x
    out.fun[:] = kern.value(lo, lo + size, x, q.reshape(m * size, d), w.ravel(), problem.length)
    out.success[:] = True
    out.status[:] = Status.CONVERGED
    out.message[:] = [STATUS_MESSAGES[Status.CONVERGED]] * m
    out.nit[:] = int(stats.get("iter_count", 0))
    return out
