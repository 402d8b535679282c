"""The local solver: one IPOPT NLP per (model, padded neighbourhood size), reused.

A neighbourhood of k points is padded with zero-weight points up to a bucket
size K (see :func:`padded_size`), so one compiled solver serves every
reference point whose k falls in that bucket. The solver is built the first
time a (model, K) pair is needed and kept in a process-wide cache.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from mmcsa_sym.initial import InitialGuess, initial_guess, weighted_plane
from mmcsa_sym.spec import ModelSpec
from mmcsa_sym.symbolic import SymbolicModel, build_model

__all__ = [
    "STATUS_MESSAGES",
    "LocalResult",
    "LocalSolver",
    "padded_size",
]

#: Status codes of :class:`LocalResult`, SciPy style.
STATUS_MESSAGES: dict[int, str] = {
    0: "converged",
    1: "converged to an acceptable level",
    2: "maximum number of iterations reached",
    3: "IPOPT failed",
    4: "a target point lies outside the neighbourhood",
    5: "too few neighbours for the model's unknowns",
    6: "non-finite result",
    7: "degenerate neighbourhood",
    8: "the normal turned away from the surface normal",
    9: "the local solve raised an error",
    10: "too few points on a sheet for its free parameters",
}
SUCCESS_STATUSES = frozenset({0, 1})

_IPOPT_STATUS = {
    "Solve_Succeeded": 0,
    "Solved_To_Acceptable_Level": 1,
    "Maximum_Iterations_Exceeded": 2,
}

#: A solved normal more than this angle (degrees) away from a given normal
#: hint has fitted something other than the wall (e.g. the border of the cloud).
MAX_NORMAL_TURN = 60.0

#: Residuals (normalised by L) closer than this to a point's smallest residual are ties:
#: the point counts for each of those sheets in the per-sheet check of status 10.
TIE_TOLERANCE = 1e-9

#: A surface neighbourhood whose weighted spread across its main direction is below this
#: fraction of the spread along it lies on a line: every plane through the line fits it, so the
#: normal is undetermined (status 7). Rounding leaves about 1e-16; a patch of a wall is near 1.
MIN_SURFACE_SPREAD = 1e-6

#: Targets farther than this from X, in units of the neighbourhood radius, are
#: not supported by the data: the local model has wandered off.
MAX_TARGET_DISTANCE = 1.5

DEFAULT_IPOPT_OPTIONS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-12,
    "ipopt.acceptable_tol": 1e-8,
    "ipopt.max_iter": 200,
    "ipopt.hessian_approximation": "exact",
}

_BUCKETS = (16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024, 1536, 2048)


def _spreads(q: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted standard deviations (d,) of q (k, d) along its principal directions, descending."""
    centroid = w @ q / w.sum()
    dq = q - centroid
    return np.sqrt(np.maximum(np.linalg.eigvalsh((dq * w[:, None]).T @ dq)[::-1], 0.0))


def padded_size(k: int) -> int:
    """Bucket size K >= k used to pad a neighbourhood of k points.

    Buckets grow geometrically (factor 1.5) so at most a third of a padded
    problem is zero-weight padding while few solvers need compiling.
    """
    for b in _BUCKETS:
        if k <= b:
            return b
    return int(2 ** np.ceil(np.log2(k)))


@dataclass(frozen=True)
class LocalResult:
    """Result of one local MMC/SA solve (SciPy-style fields first).

    Attributes
    ----------
    x : (n_variables,) float
        Solution in the solver's rotated, normalised frame.
    success : bool
    status : int
        Key of :data:`STATUS_MESSAGES`.
    message : str
    nit : int
        IPOPT iterations.
    fun : float
        Objective (3) at the solution (normalised units).
    normal : (D,) float
        Unit normal n in world coordinates (sign as solved, not yet oriented).
    xi : float
        Signed distance from X to o_x along n (world units).
    origin : (D,) float
        o_x = X + xi n.
    offsets : (s,) float
        g_l(0) in world units: T_l = o_x + offsets[l] n.
    targets : (s, D) float
        Target points, in component order.
    params : dict
        Component parameters in world units (local tangent frame).
    """

    x: np.ndarray
    success: bool
    status: int
    message: str
    nit: int
    fun: float
    normal: np.ndarray
    xi: float
    origin: np.ndarray
    offsets: np.ndarray
    targets: np.ndarray
    params: Mapping[str, float] = field(default_factory=dict)


_SOLVERS: dict[tuple, ca.Function] = {}
_SOLVERS_LOCK = threading.Lock()


def _options_key(options: Mapping[str, Any]) -> str:
    return json.dumps(options, sort_keys=True, default=str)


class LocalSolver:
    """IPOPT solver of one model's local problem, reused across reference points.

    Parameters
    ----------
    model : ModelSpec, SymbolicModel or str
        The model (a spec, its symbolic form, a built-in name or a path).
    nlpsol_opts : dict, optional
        Passed through to ``casadi.nlpsol`` on top of
        :data:`DEFAULT_IPOPT_OPTIONS` (e.g. ``{"ipopt.max_iter": 500}``).
    init : {"cluster", "paper"}
        Default initialisation scheme, see :mod:`mmcsa_sym.initial`.
    refine : int
        Rounds of assignment refit after the product solve (0: the paper's
        method as is). See :meth:`_refine`.
    compiled : bool or None
        Evaluate the NLP with compiled kernels (:mod:`mmcsa_sym.compiled`).
        None (default): when a C compiler works; ``MMCSA_SYM_NO_COMPILE=1``
        disables it.
    """

    def __init__(
        self,
        model: ModelSpec | SymbolicModel | str,
        *,
        nlpsol_opts: Mapping[str, Any] | None = None,
        init: str = "cluster",
        refine: int = 0,
        compiled: bool | None = None,
    ) -> None:
        from mmcsa_sym.compiled import compile_enabled

        self.model = model if isinstance(model, SymbolicModel) else build_model(model)
        self.options = {**DEFAULT_IPOPT_OPTIONS, **(nlpsol_opts or {})}
        self.init = init
        self.refine = int(refine)
        self.compiled = compile_enabled(compiled)

    # -- building --------------------------------------------------------------

    def problem(self, size: int) -> dict[str, ca.SX]:
        """The NLP of a padded neighbourhood of ``size`` points, as CasADi SX.

        The parameter vector is ``p = [vec(q) (column-major, size x d), w (size), L]``.
        """
        d = self.model.dim
        x = ca.SX.sym("x", self.model.n_variables)
        q = ca.SX.sym("q", size, d)
        w = ca.SX.sym("w", size)
        length = ca.SX.sym("L")
        f, g, _ = self.model.objective(x, q, w, length)
        p = ca.vertcat(ca.vec(q), w, length)
        return {"x": x, "p": p, "f": f, "g": g}

    def nlp(self, size: int) -> ca.Function:
        """The (cached) IPOPT solver for padded size ``size``."""
        key = (self.model.spec.digest, size, _options_key(self.options), self.compiled)
        with _SOLVERS_LOCK:
            solver = _SOLVERS.get(key)
            if solver is None:
                if self.compiled:
                    from mmcsa_sym.compiled import compiled_nlpsol

                    # None when no compiler works (warned once): interpreted below.
                    solver = compiled_nlpsol(self.model, size, self.options)
                if solver is None:
                    solver = ca.nlpsol(
                        f"mmcsa_{size}", "ipopt", self.problem(size), dict(self.options)
                    )
                _SOLVERS[key] = solver
        return solver

    # -- solving ---------------------------------------------------------------

    def prepare(
        self,
        reference: np.ndarray,
        neighbours: np.ndarray,
        weights: np.ndarray,
        scale: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray | None]:
        """Normalised local coordinates of a neighbourhood.

        Returns
        -------
        q : (k, d) float       (P_i - X') / L, projected for space curves
        w : (k,) float         weights normalised to sum 1
        length : float         L
        origin : (D,) float    X' (X, or its projection for space curves)
        basis : (d, D) float or None   rows span the projection plane (space curves)
        """
        x_ref = np.asarray(reference, dtype=float)
        pts = np.asarray(neighbours, dtype=float)
        w = np.asarray(weights, dtype=float)
        rel = pts - x_ref
        length = (
            float(scale)
            if scale is not None
            else float(np.max(np.linalg.norm(rel, axis=1), initial=0.0))
        )
        wsum = w.sum()
        w = w / wsum if wsum > 0 else w
        basis = None
        origin = x_ref
        if pts.shape[1] == 3 and self.model.dim == 2:
            # Space curve (Sect. 4): project onto the local plane through the
            # weighted centroid, spanned by the two main directions.
            centroid, axes = weighted_plane(rel, w)
            normal = axes[-1]
            basis = axes[:2]
            origin = x_ref + (centroid @ normal) * normal
            rel = (pts - origin) @ basis.T
        q = rel / length if length > 0 else rel
        return q, w, length, origin, basis

    def solve(
        self,
        reference: np.ndarray,
        neighbours: np.ndarray,
        weights: np.ndarray,
        *,
        scale: float | None = None,
        guess: InitialGuess | None = None,
        init: str | None = None,
        side: int = 1,
        normal_hint: np.ndarray | None = None,
    ) -> LocalResult:
        """Solve the local MMC/SA model of one reference point.

        Parameters
        ----------
        reference : (D,) float
            The reference point X.
        neighbours : (k, D) float
            The points of B_x.
        weights : (k,) float
            Their weights (normalised here; zeros allowed).
        scale : float, optional
            L, the length the neighbourhood is normalised by. Default: the
            largest distance from X to a neighbour (the radius of B_x).
        guess : InitialGuess, optional
            Overrides the initial guess of Sect. 4.
        init : {"cluster", "paper"}, optional
            Initialisation scheme (default: the solver's).
        side : {1, -1}
            Starting side of the anchored component (see :func:`initial_guess`).
        normal_hint : (D,) float, optional
            The surface normal at X estimated at a larger scale: the initial
            normal, and a check on the solved one (status 8 if it turned by
            more than :data:`MAX_NORMAL_TURN`). Ignored for space curves.

        Returns
        -------
        LocalResult
        """
        q, w, length, origin, basis = self.prepare(reference, neighbours, weights, scale)
        if basis is not None:
            normal_hint = None
        model = self.model
        k_eff = int(np.count_nonzero(w > 0))
        if k_eff < model.n_variables:
            return self._failure(
                5, origin, basis, f"{k_eff} weighted neighbours for {model.n_variables} unknowns"
            )
        if not (length > 0) or not np.all(np.isfinite(q)):
            return self._failure(7, origin, basis, "all neighbours coincide with X")
        spread = _spreads(q, w)
        if not spread[0] > 0:
            return self._failure(7, origin, basis, "the weighted neighbours coincide")
        if model.dim == 3 and spread[1] < MIN_SURFACE_SPREAD * spread[0]:
            return self._failure(7, origin, basis, "the weighted neighbours are collinear")
        if guess is None:
            guess = initial_guess(
                model, q, w, scheme=init or self.init, side=side, length=length, normal=normal_hint
            )
        res = self.solve_normalised(q, w, length, guess, origin=origin, basis=basis)
        if res.success:
            short = self._thin_sheets(q @ guess.rotation.T, w, length, res.x)
            if short:
                res = replace(
                    res, success=False, status=10, message=f"{STATUS_MESSAGES[10]}: {short}"
                )
        if res.success and normal_hint is not None:
            cos = abs(res.normal @ normal_hint) / np.linalg.norm(normal_hint)
            if cos < np.cos(np.radians(MAX_NORMAL_TURN)):
                res = replace(res, success=False, status=8, message=STATUS_MESSAGES[8])
        return res

    def solve_normalised(
        self,
        q: np.ndarray,
        w: np.ndarray,
        length: float,
        guess: InitialGuess,
        *,
        origin: np.ndarray,
        basis: np.ndarray | None = None,
    ) -> LocalResult:
        """Solve a neighbourhood already in normalised coordinates (see :meth:`prepare`)."""
        k, d = q.shape
        size = padded_size(k)
        qr = np.zeros((size, d))
        qr[:k] = q @ guess.rotation.T
        wp = np.zeros(size)
        wp[:k] = w
        p = np.concatenate([qr.ravel(order="F"), wp, [length]])
        solver = self.nlp(size)
        out = solver(x0=guess.x0, p=p, lbg=0.0, ubg=0.0)
        stats = solver.stats()
        x = np.asarray(out["x"]).ravel()
        nit = int(stats.get("iter_count", -1))
        status = _IPOPT_STATUS.get(stats.get("return_status", ""), 3)
        message = STATUS_MESSAGES[status]
        if status == 3:
            message = f"IPOPT failed: {stats.get('return_status', 'unknown')}"
        elif status in SUCCESS_STATUSES and self.refine and self.model.s > 1:
            x, extra = self._refine(x, p, size)
            nit += extra
        return self._result(
            x, float(out["f"]), nit, status, message, length, guess.rotation, origin, basis
        )

    # -- refinement ------------------------------------------------------------

    def sheet_parameters(self) -> np.ndarray:
        """(s,) int: free parameters of each sheet.

        The anchored sheet owns the normal (d - 1 degrees of freedom) and the
        offset xi besides its own parameters; every other sheet only its own.
        """
        own = np.array([len(ps) for ps in self.model.params], dtype=np.int64)
        own[0] += self.model.dim
        return own

    def _thin_sheets(self, q: np.ndarray, w: np.ndarray, length: float, x: np.ndarray) -> str:
        """Why a solution is underdetermined ("" if it is not).

        Each weighted neighbour belongs to its nearest sheet (smallest
        residual); a sheet with fewer points than free parameters fits them
        whatever they are, so it says nothing about a wall (20 points of two
        planes split 2/18 "succeeded" before this check).
        """
        if self.model.s < 2:
            return ""
        k = len(q)
        size = padded_size(k)
        qp = np.zeros((size, q.shape[1]))
        qp[:k] = q
        wp = np.zeros(size)
        wp[:k] = w
        p = np.concatenate([qp.ravel(order="F"), wp, [length]])
        r = np.abs(np.asarray(self.residual_function(size)(x, p))[:k][w > 0])
        # A point as near to two sheets (coincident sheets: a single wall) counts for both.
        near = r <= r.min(axis=1, keepdims=True) + TIE_TOLERANCE
        counts = near.sum(axis=0)
        need = self.sheet_parameters()
        thin = [
            f"sheet {j} has {counts[j]} points for {need[j]} parameters"
            for j in range(self.model.s)
            if counts[j] < need[j]
        ]
        return "; ".join(thin)

    def residual_function(self, size: int) -> ca.Function:
        """(x, p) -> (size, s) residuals h_i - xi - g_l(c_i) of every point to every component."""
        key = (self.model.spec.digest, size, "residuals")
        with _SOLVERS_LOCK:
            fn = _SOLVERS.get(key)
            if fn is None:
                prob = self.problem(size)
                d = self.model.dim
                q = ca.reshape(prob["p"][: size * d], size, d)
                w = prob["p"][size * d : size * (d + 1)]
                _, _, res = self.model.objective(prob["x"], q, w, prob["p"][-1])
                fn = ca.Function("residuals", [prob["x"], prob["p"]], [ca.horzcat(*res)])
                _SOLVERS[key] = fn
        return fn

    def refit_problem(self, size: int) -> dict[str, ca.SX]:
        """The assignment refit of :meth:`_refine` as CasADi SX.

        min sum_l sum_i w_i z_il r_il^2  s.t. n.n = 1, with the assignment z
        (size x s, column-major) appended to the parameters of :meth:`problem`.
        """
        d, s = self.model.dim, self.model.s
        x = ca.SX.sym("x", self.model.n_variables)
        q = ca.SX.sym("q", size, d)
        w = ca.SX.sym("w", size)
        length = ca.SX.sym("L")
        z = ca.SX.sym("z", size, s)
        _, g, res = self.model.objective(x, q, w, length)
        f = sum(ca.dot(w * z[:, j], r * r) for j, r in enumerate(res))
        p = ca.vertcat(ca.vec(q), w, length, ca.vec(z))
        return {"x": x, "p": p, "f": f, "g": g}

    def refit_nlp(self, size: int) -> ca.Function:
        """The (cached) IPOPT solver of :meth:`refit_problem`."""
        key = (self.model.spec.digest, size, _options_key(self.options), "refit")
        with _SOLVERS_LOCK:
            solver = _SOLVERS.get(key)
            if solver is None:
                solver = ca.nlpsol(
                    f"mmcsa_refit_{size}", "ipopt", self.refit_problem(size), dict(self.options)
                )
                _SOLVERS[key] = solver
        return solver

    def _refine(self, x: np.ndarray, p: np.ndarray, size: int) -> tuple[np.ndarray, int]:
        """Refit every component to the points nearest to it (hard-assignment EM).

        The product objective (3) is biased under noise: for two Gaussian
        sheets at +-d/2 with noise sigma its optimum sits at
        +-sqrt(d^2/4 + sigma^2), 0.048 d too far out at sigma = 0.225 d. Starting
        from the product solution, each point is assigned to its nearest
        component and each component is refitted by weighted least squares to
        its own points (same variables, same constraint), until the assignment
        is stable. The truncation bias left is about 0.002 d at sigma = 0.225 d.

        Returns
        -------
        x : refined solution (the input when a refit fails)
        nit : IPOPT iterations spent
        """
        residuals = self.residual_function(size)
        solver = self.refit_nlp(size)
        s = self.model.s
        nit = 0
        previous = None
        for _ in range(self.refine):
            r = np.asarray(residuals(x, p))
            assign = np.argmin(np.abs(r), axis=1)
            if previous is not None and np.array_equal(assign, previous):
                break
            z = np.zeros((size, s))
            z[np.arange(size), assign] = 1.0
            out = solver(x0=x, p=np.concatenate([p, z.ravel(order="F")]), lbg=0.0, ubg=0.0)
            stats = solver.stats()
            nit += int(stats.get("iter_count", 0))
            if _IPOPT_STATUS.get(stats.get("return_status", ""), 3) not in SUCCESS_STATUSES:
                break
            x = np.asarray(out["x"]).ravel()
            previous = assign
        return x, nit

    def _result(
        self,
        x: np.ndarray,
        fun: float,
        nit: int,
        status: int,
        message: str,
        length: float,
        rotation: np.ndarray,
        origin: np.ndarray,
        basis: np.ndarray | None,
    ) -> LocalResult:
        model = self.model
        d = model.dim
        n_rot = x[:d] / np.linalg.norm(x[:d])
        n_local = rotation.T @ n_rot
        xi = float(x[d]) * length
        offsets = model.target_offsets(x, length) * length
        targets_local = (xi + offsets)[:, None] * n_local[None, :]
        if basis is not None:
            normal = n_local @ basis
            targets = origin + targets_local @ basis
        else:
            normal = n_local
            targets = origin + targets_local
        if not (np.all(np.isfinite(targets)) and np.isfinite(fun)):
            status, message = 6, STATUS_MESSAGES[6]
        elif (
            status in SUCCESS_STATUSES
            and np.max(np.abs(xi + offsets)) > MAX_TARGET_DISTANCE * length
        ):
            status, message = 4, STATUS_MESSAGES[4]
        return LocalResult(
            x=x,
            success=status in SUCCESS_STATUSES,
            status=status,
            message=message,
            nit=nit,
            fun=fun,
            normal=normal,
            xi=xi,
            origin=origin + xi * normal,
            offsets=offsets,
            targets=targets,
            params=model.world_parameters(x, length),
        )

    def _failure(
        self, status: int, origin: np.ndarray, basis: np.ndarray | None, detail: str
    ) -> LocalResult:
        dim = origin.shape[0]
        nan = np.full(dim, np.nan)
        return LocalResult(
            x=np.full(self.model.n_variables, np.nan),
            success=False,
            status=status,
            message=f"{STATUS_MESSAGES[status]}: {detail}",
            nit=0,
            fun=np.nan,
            normal=nan,
            xi=np.nan,
            origin=nan,
            offsets=np.full(self.model.s, np.nan),
            targets=np.full((self.model.s, dim), np.nan),
            params={},
        )
