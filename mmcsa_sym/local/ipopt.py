"""The IPOPT backend, the reference of the local stage: one reused NLP per padded size.

A row of k points is padded with zero-weight points up to a bucket size K
(:func:`~mmcsa_sym.local.problem.padded_size`), so one IPOPT solver serves
every row whose k falls in that bucket. A solver is built the first time a
(model, K, options) triple is needed and kept in a process-wide cache; with a
working C compiler its function evaluations run on the compiled kernels
(:func:`mmcsa_sym.local.kernels.compiled_nlpsol`).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Mapping
from typing import Any

import casadi as ca
import numpy as np

from mmcsa_sym.local.kernels import compile_enabled, compiled_nlpsol
from mmcsa_sym.local.problem import (
    DEFAULT_IPOPT_OPTIONS,
    STATUS_MESSAGES,
    LocalProblem,
    ProblemResult,
    Status,
    one_line,
    padded_size,
)
from mmcsa_sym.symbolic import SymbolicModel

__all__ = ["ipopt_backend", "nlp", "nlp_problem", "solver_options"]

_IPOPT_STATUS = {
    "Solve_Succeeded": Status.CONVERGED,
    "Solved_To_Acceptable_Level": Status.ACCEPTABLE,
    "Maximum_Iterations_Exceeded": Status.MAX_ITER,
}

_SOLVERS: dict[tuple, ca.Function] = {}
_SOLVERS_LOCK = threading.Lock()


def solver_options(nlpsol_opts: Mapping[str, Any] | None) -> dict[str, Any]:
    """:data:`DEFAULT_IPOPT_OPTIONS` with ``nlpsol_opts`` on top."""
    return {**DEFAULT_IPOPT_OPTIONS, **(nlpsol_opts or {})}


def _options_key(options: Mapping[str, Any]) -> str:
    return json.dumps(options, sort_keys=True, default=str)


def nlp_problem(model: SymbolicModel, size: int, objective: str = "product") -> dict[str, ca.SX]:
    """The NLP of a padded row of ``size`` points, as CasADi SX.

    The parameter vector is ``p = [vec(q) (column-major, size x d), w, L]`` with
    w (size) for "product" and vec(W) (size x s, column-major) for "refit".
    """
    d, s = model.dim, model.s
    x = ca.SX.sym("x", model.n_variables)
    q = ca.SX.sym("q", size, d)
    length = ca.SX.sym("L")
    if objective == "product":
        w = ca.SX.sym("w", size)
        f, g, _ = model.objective(x, q, w, length)
        p = ca.vertcat(ca.vec(q), w, length)
    else:
        wz = ca.SX.sym("wz", size, s)
        _, g, res = model.objective(x, q, ca.SX.ones(size), length)
        f = sum(ca.dot(wz[:, j], r * r) for j, r in enumerate(res))
        p = ca.vertcat(ca.vec(q), ca.vec(wz), length)
    return {"x": x, "p": p, "f": f, "g": g}


def nlp(
    model: SymbolicModel,
    size: int,
    options: Mapping[str, Any],
    compiled: bool | None = None,
    objective: str = "product",
) -> ca.Function:
    """The (cached) IPOPT solver of padded size ``size``."""
    use = compile_enabled(compiled) and objective == "product"
    key = (model.spec.digest, size, _options_key(options), use, objective)
    with _SOLVERS_LOCK:
        solver = _SOLVERS.get(key)
        if solver is None:
            if use:
                # None when no compiler works (warned once): interpreted below.
                solver = compiled_nlpsol(model, size, options)
            if solver is None:
                name = f"mmcsa_{objective}_{size}"
                prob = nlp_problem(model, size, objective)
                solver = ca.nlpsol(name, "ipopt", prob, dict(options))
            _SOLVERS[key] = solver
    return solver


def _solve_row(problem: LocalProblem, j: int, options: dict) -> tuple:
    model = problem.model
    k = int(problem.count[j])
    d = model.dim
    size = padded_size(k)
    qr = np.zeros((size, d))
    qr[:k] = problem.q[j, :k]
    if problem.objective == "product":
        wp = np.zeros(size)
        wp[:k] = problem.w[j, :k]
        wv = wp
    else:
        wp = np.zeros((size, model.s))
        wp[:k] = problem.w[j, :k]
        wv = wp.ravel(order="F")
    p = np.concatenate([qr.ravel(order="F"), wv, [problem.length[j]]])
    solver = nlp(model, size, options, problem.options.get("compiled"), problem.objective)
    out = solver(x0=problem.x0[j], p=p, lbg=0.0, ubg=0.0)
    stats = solver.stats()
    status = _IPOPT_STATUS.get(stats.get("return_status", ""), Status.SOLVER_FAILED)
    message = STATUS_MESSAGES[status]
    if status == Status.SOLVER_FAILED:
        message = f"IPOPT failed: {stats.get('return_status', 'unknown')}"
    nit = int(stats.get("iter_count", -1))
    return np.asarray(out["x"]).ravel(), float(out["f"]), status, message, nit


def ipopt_backend(problem: LocalProblem) -> ProblemResult:
    """Solve every row of ``problem`` with IPOPT (exact Hessian, MUMPS), one row at a time."""
    options = solver_options(problem.options.get("nlpsol_opts"))
    out = ProblemResult.empty(problem.m, problem.model.n_variables)
    for j in range(problem.m):
        try:
            x, fun, status, message, nit = _solve_row(problem, j, options)
        except Exception as exc:  # one failing model must not stop the run
            out.status[j] = Status.ERROR
            out.message[j] = f"{STATUS_MESSAGES[Status.ERROR]}: {one_line(exc)}"
            continue
        out.x[j], out.fun[j], out.status[j], out.nit[j] = x, fun, status, nit
        out.success[j] = status in (Status.CONVERGED, Status.ACCEPTABLE)
        out.message[j] = message
    return out
