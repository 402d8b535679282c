"""All local solves of a fit: fallback chain, chunking and parallel workers.

Every reference point is solved independently, so the work is split into
chunks of reference points. A chunk carries only the points its
neighbourhoods need (never the whole cloud), so the same chunks serve
process pools and distributed executors. Results do not depend on how the
work is split: each reference point is solved from the same data with the
same start, whatever the chunk or worker.

The fallback chain of a reference point (Sect. 5.1 of the paper and issue 6):

1. the requested weights (Gauss (4) by default);
2. inverse-square weights 1/|P - X|^2, the paper's remedy;
3. the requested weights again, started with the anchored component on the
   other side of the neighbourhood.

Each step of the chain runs for all the chunk's reference points still
unsolved at once: normalise and check the neighbourhoods, make the initial
guesses, build one :class:`~mmcsa_sym.local.problem.LocalProblem`, hand it to
the backend (:mod:`mmcsa_sym.local.registry`), refit the assignment with the
same backend, and turn solutions into target points. Whatever a backend other
than the reference (IPOPT) does not return as a success is solved again, from
the same start, by the reference.
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from mmcsa_sym.initial import (
    InitialGuess,
    initial_guess,
    initial_guesses,
    linear_in_parameters,
    weighted_plane,
)
from mmcsa_sym.local.ipopt import nlp, nlp_problem, solver_options
from mmcsa_sym.local.kernels import compile_enabled, model_kernels
from mmcsa_sym.local.problem import (
    MAX_NORMAL_TURN,
    MAX_TARGET_DISTANCE,
    MIN_SURFACE_SPREAD,
    STATUS_MESSAGES,
    SUCCESS_STATUSES,
    LocalProblem,
    ProblemResult,
    Status,
    one_line,
)
from mmcsa_sym.local.registry import REFERENCE, Backend, get_backend
from mmcsa_sym.neighbourhoods import (
    RHO_MAX_POINTS,
    TANGENTIAL_WEIGHTS,
    padded_rho,
    padded_weights,
)
from mmcsa_sym.spec import ModelSpec, load_model
from mmcsa_sym.symbolic import SymbolicModel, build_model

__all__ = [
    "Chunk",
    "LocalResult",
    "LocalSolutions",
    "LocalSolver",
    "RowResults",
    "fallback_steps",
    "make_chunks",
    "map_chunks_of",
    "padded_rho_of",
    "padded_weights_of",
    "process_map",
    "solve_chunk",
    "solve_local_models",
    "solve_rows",
]


@dataclass(frozen=True)
class Chunk:
    """The data of a contiguous block of reference points.

    Attributes
    ----------
    start : int
        Index of the first reference point of the chunk.
    references : (c, D) float
    points : (p, D) float
        The union of the chunk's neighbourhoods.
    index : list of (k_i,) int arrays
        Neighbour indices of each reference point into ``points``.
    scale : (c,) float
        Neighbourhood radius of each reference point (the normalising length).
    normals : (c, D) float or None
        Surface normal hints (see :meth:`LocalSolver.solve`).
    rho : (c,) float or None
        ρ of the weights (4) of each neighbourhood, where already known (the candidates of
        ``model="auto"`` share it); None: computed by :func:`solve_chunk`.
    """

    start: int
    references: np.ndarray
    points: np.ndarray
    index: list[np.ndarray]
    scale: np.ndarray
    normals: np.ndarray | None = None
    rho: np.ndarray | None = None

    def padded(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The neighbourhoods of ``rows``, zero-padded: points (r, K, D) and counts (r,)."""
        count = np.array([len(self.index[i]) for i in rows], dtype=np.int64)
        return self.points[_pad([self.index[i] for i in rows], count, ()).astype(np.int64)], count


@dataclass
class LocalSolutions:
    """Results of the local solves of m reference points (component order, not oriented).

    Attributes
    ----------
    normals : (m, D) float
    origins : (m, D) float
        o_x of each reference point.
    targets : (m, s, D) float
        NaN where the local model failed.
    success : (m,) bool
    status : (m,) int
    nit : (m,) int
    fun : (m,) float
    step : (m,) int
        Index into :attr:`steps` of the fallback step that succeeded, -1 if none.
    messages : list of str
        Per reference point: the step that succeeded, or why every step failed.
    steps : list of str
        Names of the fallback steps.
    x : (m, n_var) float
        Solutions in each row's rotated frame (NaN where failed).
    residuals : list of (k_i, s) float arrays, or None
        Residuals of the neighbours to each solved component (normalised units,
        requested weights' step that succeeded); only with ``keep_residuals``.
    timings : dict
        Seconds spent in each part of the stage (summed over chunks and workers):
        "prepare" (weights, normalisation, checks), "guess", "solve", "refit", "targets".
    """

    normals: np.ndarray
    origins: np.ndarray
    targets: np.ndarray
    success: np.ndarray
    status: np.ndarray
    nit: np.ndarray
    fun: np.ndarray
    step: np.ndarray
    messages: list[str]
    steps: list[str] = field(default_factory=list)
    x: np.ndarray | None = None
    residuals: list[np.ndarray] | None = None
    timings: dict = field(default_factory=dict)

    @classmethod
    def concatenate(cls, parts: Sequence[LocalSolutions]) -> LocalSolutions:
        """Join the solutions of consecutive chunks."""
        first = parts[0]
        return cls(
            **{
                name: np.concatenate([getattr(p, name) for p in parts])
                for name in (
                    "normals",
                    "origins",
                    "targets",
                    "success",
                    "status",
                    "nit",
                    "fun",
                    "step",
                    "x",
                )
            },
            messages=[m for p in parts for m in p.messages],
            steps=list(first.steps),
            residuals=None
            if first.residuals is None
            else [r for p in parts for r in p.residuals],
            timings={
                k: sum(p.timings.get(k, 0.0) for p in parts)
                for k in sorted({k for p in parts for k in p.timings})
            },
        )


def fallback_steps(weight: str, fallback: bool = True) -> list[tuple[str, str, int]]:
    """The fallback chain as (name, weight, side) triples."""
    steps = [(weight, weight, 1)]
    if fallback:
        if weight != "inverse-square":
            steps.append(("inverse-square", "inverse-square", 1))
        steps.append((f"{weight}, other side", weight, -1))
    return steps


def make_chunks(
    points: np.ndarray,
    references: np.ndarray,
    index: Sequence[np.ndarray],
    scale: np.ndarray,
    n_chunks: int,
    normals: np.ndarray | None = None,
) -> list[Chunk]:
    """Split the reference points into at most ``n_chunks`` contiguous chunks.

    Parameters
    ----------
    points : (n, D) float
    references : (m, D) float
    index : sequence of m (k_i,) int arrays
        Neighbour indices into ``points``.
    scale : (m,) float
    n_chunks : int
    normals : (m, D) float, optional
    """
    m = len(references)
    bounds = np.linspace(0, m, max(1, min(n_chunks, m)) + 1).round().astype(int)
    chunks = []
    for lo, hi in itertools.pairwise(bounds):
        if hi <= lo:
            continue
        seen = np.zeros(len(points), dtype=bool)
        seen[np.concatenate([index[i] for i in range(lo, hi)])] = True
        used = np.flatnonzero(seen)  # sorted, as np.unique, in O(n) rather than a sort
        remap = np.full(len(points), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        chunks.append(
            Chunk(
                start=int(lo),
                references=references[lo:hi],
                points=points[used],
                index=[remap[index[i]] for i in range(lo, hi)],
                scale=np.asarray(scale[lo:hi], dtype=float),
                normals=None if normals is None else normals[lo:hi],
            )
        )
    return chunks


# ----------------------------------------------------------------------------- one step, many rows


@dataclass(frozen=True)
class LocalResult:
    """Result of one local MMC/SA solve (SciPy-style fields first).

    Attributes
    ----------
    x : (n_variables,) float
        Solution in the solver's rotated, normalised frame.
    success : bool
    status : Status
    message : str
    nit : int
        Solver iterations.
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
    status: Status
    message: str
    nit: int
    fun: float
    normal: np.ndarray
    xi: float
    origin: np.ndarray
    offsets: np.ndarray
    targets: np.ndarray
    params: Mapping[str, float] = field(default_factory=dict)


@dataclass
class RowResults:
    """Results of one step of the chain for m rows (see :func:`solve_rows`).

    Attributes
    ----------
    x : (m, n_var) float
    fun : (m,) float
        Objective (3) at the product solution (before any refit).
    success : (m,) bool
    status : (m,) int
    message : list of str
    nit : (m,) int
    normal, origin : (m, D) float
    xi : (m,) float
    offsets : (m, s) float
    targets : (m, s, D) float
    residuals : list of (k, s) arrays or None, or None
    """

    x: np.ndarray
    fun: np.ndarray
    success: np.ndarray
    status: np.ndarray
    message: list[str]
    nit: np.ndarray
    normal: np.ndarray
    origin: np.ndarray
    xi: np.ndarray
    offsets: np.ndarray
    targets: np.ndarray
    residuals: list | None = None

    @classmethod
    def empty(cls, m: int, model: SymbolicModel, dim: int) -> RowResults:
        """m rows, nothing solved."""
        return cls(
            x=np.full((m, model.n_variables), np.nan),
            fun=np.full(m, np.nan),
            success=np.zeros(m, dtype=bool),
            status=np.full(m, int(Status.DEFERRED), dtype=np.int64),
            message=[STATUS_MESSAGES[Status.DEFERRED]] * m,
            nit=np.zeros(m, dtype=np.int64),
            normal=np.full((m, dim), np.nan),
            origin=np.full((m, dim), np.nan),
            xi=np.full(m, np.nan),
            offsets=np.full((m, model.s), np.nan),
            targets=np.full((m, model.s, dim), np.nan),
        )

    def put(self, rows: np.ndarray, other: RowResults) -> None:
        """Overwrite ``rows`` with the rows of ``other``."""
        for name in ("x", "fun", "success", "status", "nit", "normal", "origin", "xi",
                     "offsets", "targets"):  # fmt: skip
            getattr(self, name)[rows] = getattr(other, name)
        for r, j in zip(rows, range(len(rows)), strict=True):
            self.message[r] = other.message[j]
            if self.residuals is not None and other.residuals is not None:
                self.residuals[r] = other.residuals[j]


def prepare_neighbourhood(
    model: SymbolicModel,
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
    if pts.shape[1] == 3 and model.dim == 2:
        # Space curve (Sect. 4): project onto the local plane through the
        # weighted centroid, spanned by the two main directions.
        centroid, axes = weighted_plane(rel, w)
        normal = axes[-1]
        basis = axes[:2]
        origin = x_ref + (centroid @ normal) * normal
        rel = (pts - origin) @ basis.T
    q = rel / length if length > 0 else rel
    return q, w, length, origin, basis


def _check(model: SymbolicModel, q, w, length) -> tuple[Status, str] | None:
    """Why a prepared neighbourhood cannot be solved, or None (:func:`_checks` of one row)."""
    status, detail = _checks(model, np.asarray(q, dtype=float)[None],
                             np.asarray(w, dtype=float)[None], np.array([float(length)]),
                             np.array([len(q)]))  # fmt: skip
    return None if status[0] < 0 else (Status(status[0]), detail[0])


def _checks(model: SymbolicModel, q, w, length, count,
            compiled: bool | None = False) -> tuple[np.ndarray, list[str]]:  # fmt: skip
    """Why each of m prepared, zero-padded rows cannot be solved.

    Parameters
    ----------
    q : (m, K, d) float
    w : (m, K) float        0 on the padding
    length : (m,) float
    count : (m,) int
    compiled : bool or None
        The second moments in the model's C library (see :func:`model_kernels`).

    Returns
    -------
    status : (m,) int       -1 where the row can be solved, else a :class:`Status`
    detail : list of m str
    """
    m, size, dim = q.shape
    real = np.arange(size)[None, :] < np.asarray(count)[:, None]
    status = np.full(m, -1, dtype=np.int64)
    detail = [""] * m
    k_eff = np.count_nonzero(w > 0, axis=1)
    few = k_eff < model.n_variables
    flat = ~few & ~((length > 0) & np.all(np.isfinite(q), axis=(1, 2)))
    rows = np.flatnonzero(~few & ~flat)
    spread = np.zeros((m, dim))
    if rows.size:
        # Weighted standard deviations along the principal directions, descending.
        qa, wa = (q, w) if rows.size == m else (q[rows], w[rows])  # no chunk-sized copy
        cov = None if compiled is False else \
            model_kernels(model, compiled=compiled).weighted_cov(qa, wa, count[rows])
        if cov is None:
            centroid = np.sum(wa[:, :, None] * qa, axis=1) / np.sum(wa, axis=1)[:, None]
            dq = np.where(real[rows][:, :, None], qa - centroid[:, None, :], 0.0)
            cov = np.matmul((dq * wa[:, :, None]).transpose(0, 2, 1), dq)
        spread[rows] = np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[:, ::-1], 0.0))
    coincide = np.zeros(m, dtype=bool)
    if rows.size:
        # Exactly, not from the spread, whose rounding depends on the summation order (numpy's
        # or the C loop's): every weighted point equal to the first weighted one.
        live = wa > 0
        first = qa[np.arange(len(rows)), np.argmax(live, axis=1)]
        coincide[rows] = np.all((qa == first[:, None, :]) | ~live[:, :, None], axis=(1, 2))
        coincide[rows] |= ~(spread[rows, 0] > 0)
    line = np.zeros(m, dtype=bool)
    if model.dim == 3:
        line[rows] = ~coincide[rows] & (spread[rows, 1] < MIN_SURFACE_SPREAD * spread[rows, 0])
    for j in np.flatnonzero(few):
        status[j] = Status.TOO_FEW_NEIGHBOURS
        detail[j] = f"{k_eff[j]} weighted neighbours for {model.n_variables} unknowns"
    for mask, why in ((flat, "all neighbours coincide with X"),
                      (coincide, "the weighted neighbours coincide"),
                      (line, "the weighted neighbours are collinear")):  # fmt: skip
        for j in np.flatnonzero(mask):
            status[j], detail[j] = Status.DEGENERATE, why
    return status, detail


def _offsets_table(model: SymbolicModel, x: np.ndarray, length: np.ndarray) -> np.ndarray:
    """g_l(0) of m solutions (m, s), normalised units: one mapped call of the model's function."""
    out = np.full((len(x), model.s), np.nan)
    good = np.all(np.isfinite(x), axis=1)
    if np.any(good):
        n = int(good.sum())
        fn = model._offsets.map(n)
        out[good] = np.asarray(fn(x[good].T, length[good][None, :])).reshape(model.s, n).T
    return out


def _call_backend(backend: Backend, problem: LocalProblem) -> ProblemResult:
    """Run a backend; if it raises, run it row by row so that only the failing rows fail."""
    try:
        res = backend(problem)
        if len(res.status) != problem.m:
            raise ValueError(f"the backend returned {len(res.status)} rows for {problem.m}")
        return res
    except Exception as exc:  # one failing model must not stop the run
        if problem.m == 1:
            out = ProblemResult.empty(1, problem.model.n_variables, Status.ERROR)
            out.message[0] = f"{STATUS_MESSAGES[Status.ERROR]}: {one_line(exc)}"
            return out
    out = ProblemResult.empty(problem.m, problem.model.n_variables)
    for j in range(problem.m):
        out.put(np.array([j]), _call_backend(backend, problem.rows(np.array([j]))))
    return out


@dataclass(frozen=True)
class Prepared:
    """The normalised neighbourhoods of r rows, zero-padded to K points.

    Attributes
    ----------
    q : (r, K, d) float       (P_i - X') / L, 0 on the padding
    w : (r, K) float          weights normalised to sum 1, 0 on the padding
    count : (r,) int          points of each row
    length : (r,) float       L
    origin : (r, D) float     X' (X, or its projection for space curves)
    basis : (r, d, D) float or None   rows span the projection plane (space curves)
    weight : str or None      the kind of w (:data:`~mmcsa_sym.neighbourhoods.WEIGHTS`), if known
    rho : (r,) float or None  the ρ of w, if known
    """

    q: np.ndarray
    w: np.ndarray
    count: np.ndarray
    length: np.ndarray
    origin: np.ndarray
    basis: np.ndarray | None
    weight: str | None = None
    rho: np.ndarray | None = None

    def take(self, sel: np.ndarray) -> Prepared:
        """The rows ``sel``, padded to their own largest count."""
        count = self.count[sel]
        size = max(int(count.max(initial=0)), 1)
        basis = None if self.basis is None else self.basis[sel]
        rho = None if self.rho is None else self.rho[sel]
        return Prepared(self.q[sel, :size], self.w[sel, :size], count, self.length[sel],
                        self.origin[sel], basis, self.weight, rho)  # fmt: skip

    def row(self, a: int) -> tuple[np.ndarray, np.ndarray]:
        """(q (k, d), w (k,)) of row a without its padding."""
        k = int(self.count[a])
        return self.q[a, :k], self.w[a, :k]


def _pad(rows: Sequence[np.ndarray], count: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
    """Arrays of shape (count[j], *tail) laid into one zero-padded (m, K, *tail) array."""
    out = np.zeros((len(rows), max(int(count.max(initial=0)), 1), *tail))
    for j, r in enumerate(rows):
        out[j, : count[j]] = r
    return out


def _prepare_padded(model, references, points, weights, count, scales, compiled=None):
    """:func:`prepare_neighbourhood` and :func:`_check` of m rows at once (no projection).

    Returns (Prepared of all m rows, status (m,) int with -1 where the row can be solved,
    details (m,) of the failed checks).
    """
    fused = None if compiled is False else model_kernels(model, compiled=compiled).prepare(
        points, references, weights, count, scales)  # fmt: skip
    if fused is not None:
        q, w, length = fused
    else:
        size = points.shape[1]
        real = np.arange(size)[None, :] < count[:, None]
        rel = np.where(real[:, :, None], points - references[:, None, :], 0.0)
        if scales is None:
            length = np.max(np.sqrt(np.sum(rel * rel, axis=2)), axis=1, initial=0.0)
        else:
            length = np.asarray(scales, dtype=float)
        w = np.where(real, weights, 0.0)
        wsum = np.cumsum(w, axis=1)[:, -1]  # in point order: the padding changes no bit
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where((wsum > 0)[:, None], w / wsum[:, None], w)
            q = np.where((length > 0)[:, None, None], rel / length[:, None, None], rel)
    status, detail = _checks(model, q, w, length, count, compiled)
    prep = Prepared(q=q, w=w, count=count, length=length, origin=np.array(references, float),
                    basis=None)  # fmt: skip
    return prep, status, detail


def _refit(model, backend, problem, x, ok, refine, strict, kernels, tangential=None):
    """Assignment refit (hard-assignment EM) of the rows ``ok``: returns (x, extra nit, ok).

    The product objective (3) is biased under noise: for two Gaussian sheets at
    +-d/2 with noise sigma its optimum sits at +-sqrt(d^2/4 + sigma^2), 0.048 d
    too far out at sigma = 0.225 d. Starting from the product solution, each
    point is assigned to its nearest component and each component is refitted
    by weighted least squares to its own points (same variables, same
    constraint), until the assignment is stable.

    ``tangential`` = (weight name, rho (m,)) weighs the points by their distance
    in the tangent plane of the current normal, which makes the refit unbiased
    (sheets within 0.002 d at sigma = 0.225 d on k = 200 balls of a plane pair).
    The weights of the product solve, of the 3-D distance to X, would favour
    within each sheet the points that noise moved towards the middle and pull
    each refitted sheet inward (0.04 d on those balls); in the product objective
    the same pull happens to cancel most of its outward bias. None keeps the
    product's weights (weights of an unknown kind). Where a refit fails,
    ``strict`` (a backend other than the reference) marks the row not ok, so
    that the reference solves it again; otherwise the row keeps its last x.
    The weights follow the normal of the previous round; a row stops when its
    assignment does.
    """
    x = x.copy()
    ok = ok.copy()
    extra = np.zeros(problem.m, dtype=np.int64)
    size = problem.q.shape[1]
    lo, hi, qf, _ = problem.flat()
    previous = np.full((problem.m, size), -1, dtype=np.int64)
    active = np.flatnonzero(ok)
    for rnd in range(refine):
        if active.size == 0:
            break
        assign = kernels.nearest_sheets(lo[active], hi[active], x[active], qf,
                                        problem.length[active], size)  # fmt: skip
        if rnd > 0:
            changed = np.any(assign != previous[active], axis=1)
            active, assign = active[changed], assign[changed]
            if active.size == 0:
                break
        if tangential is None:
            wa = problem.w[active]
        else:
            normal = x[active, : model.dim]
            normal = normal / np.linalg.norm(normal, axis=1)[:, None]
            wa = padded_weights_of(model, tangential[0], problem.q[active],
                                   np.zeros((len(active), model.dim)), problem.count[active],
                                   tangential[1][active], normals=normal,
                                   scale=problem.length[active],
                                   compiled=problem.options.get("compiled"))  # fmt: skip
        wz = kernels.sheet_weights(assign, wa)  # -1 (the padding): no sheet
        sub = problem.rows(active)
        sub = LocalProblem(model=model, q=sub.q, w=wz, length=sub.length, x0=x[active],
                           count=sub.count, objective="refit", options=problem.options,
                           index=sub.index)  # fmt: skip
        res = _call_backend(backend, sub)
        extra[active] += np.maximum(res.nit, 0)
        good = res.success
        if strict:
            ok[active[~good]] = False
        x[active[good]] = res.x[good]
        previous[active] = assign
        active = active[good]
    return x, extra, ok


#: Residuals (normalised by L) closer than this to a point's smallest residual are ties: the
#: point counts for each of those sheets in the check of :attr:`Status.THIN_SHEET`.
TIE_TOLERANCE = 1e-9


def sheet_parameters(model: SymbolicModel) -> np.ndarray:
    """(s,) int: free parameters of each sheet.

    The anchored sheet owns the normal (d − 1 degrees of freedom) and the offset ξ besides its
    own parameters; every other sheet only its own.
    """
    own = np.array([len(ps) for ps in model.params], dtype=np.int64)
    own[0] += model.dim
    return own


def _thin_sheets(model, kernels, problem, x, rows):
    """(row, why) for the solutions of ``rows`` with a sheet of fewer nearest points than
    free parameters (20 points of two planes split 2/18 "succeeded" before this check)."""
    lo, hi, qf, wf = problem.flat()
    need = sheet_parameters(model)
    # A point as near to two sheets (coincident sheets: a single wall) counts for both.
    counts, has_points = kernels.sheet_counts(lo[rows], hi[rows], x[rows], qf, wf,
                                              problem.length[rows], TIE_TOLERANCE)  # fmt: skip
    out = []
    for a in np.flatnonzero(np.any(counts < need, axis=1) & has_points):
        thin = [f"sheet {i} has {counts[a, i]} points for {need[i]} parameters"
                for i in range(model.s) if counts[a, i] < need[i]]  # fmt: skip
        out.append((rows[a], "; ".join(thin)))
    return out


def padded_rho_of(model: SymbolicModel | ModelSpec | str, points: np.ndarray, count: np.ndarray,
                compiled: bool | None = None) -> np.ndarray:  # fmt: skip
    """:func:`~mmcsa_sym.neighbourhoods.padded_rho` with the O(k^2) sums in the model's C
    library where it is compiled (the same value to rounding; 0.05 ms per ball of 200 points
    against 0.11 ms through SciPy's pdist, most of it the call). Every path of the local
    stage takes rho from here, so that a fixed model and auto's candidates weigh the same
    balls bit for bit."""
    count = np.asarray(count, dtype=np.int64)
    small = count <= RHO_MAX_POINTS  # larger balls take a subsample: padded_rho's rule
    rho = model_kernels(model, compiled=compiled).half_mean_distance(points[small], count[small])
    if rho is None:
        return padded_rho(points, count)
    out = np.empty(len(count))
    out[small] = rho
    if not np.all(small):
        out[~small] = padded_rho(points[~small], count[~small])
    return out


def padded_weights_of(model: SymbolicModel | ModelSpec | str, name: str, points: np.ndarray,
                      centers: np.ndarray, count: np.ndarray, rho: np.ndarray, *,
                      normals: np.ndarray | None = None, scale: np.ndarray | None = None,
                      compiled: bool | None = None) -> np.ndarray:  # fmt: skip
    """:func:`~mmcsa_sym.neighbourhoods.padded_weights` of ``points * scale`` (scale (m,),
    default 1), the Gauss weights in the model's C library where it is compiled (the same
    weights to the last bits of exp; one pass over the balls instead of numpy's nine). Like
    :func:`padded_rho_of`, every weighing of the local stage goes through here."""
    if name == "gauss":
        if rho is None:  # padded_weights' default, from the points as given
            pts = points if scale is None else points * np.asarray(scale, float)[:, None, None]
            rho = padded_rho_of(model, pts, count, compiled)
        w = model_kernels(model, compiled=compiled).gauss_weights(points, centers, count, rho,
                                                                  normals, scale)  # fmt: skip
        if w is not None:
            return w
    if scale is not None:
        points = points * np.asarray(scale, dtype=float)[:, None, None]
    return padded_weights(name, points, centers, count, rho=rho, normals=normals)


def _tick(timings: dict | None, key: str, t0: float) -> float:
    """Add the time since t0 to ``timings[key]``; returns now."""
    now = time.process_time()
    if timings is not None:
        timings[key] = timings.get(key, 0.0) + now - t0
    return now


def _solve_prepared(model, backend, strict, prep, rot, x0, hints, refine, options, keep, index,
                    timings=None):  # fmt: skip
    """Solve prepared rows with one backend; see :func:`solve_rows`."""
    t0 = time.process_time()
    length, origin, basis, counts, w = prep.length, prep.origin, prep.basis, prep.count, prep.w
    m = len(length)
    dim = origin.shape[1]
    out = RowResults.empty(m, model, dim)
    q = np.matmul(prep.q, rot.transpose(0, 2, 1))
    problem = LocalProblem(model=model, q=q, w=w, length=length, x0=x0, count=counts,
                           objective="product", options=options, index=index)  # fmt: skip
    res = _call_backend(backend, problem)
    t0 = _tick(timings, "solve", t0)
    claimed = res.success.copy()
    x = res.x.copy()
    nit = np.maximum(res.nit, 0)
    status = res.status.copy()
    message = list(res.message)
    kernels = None
    if (refine and model.s > 1) or keep:
        kernels = options.get("kernels") or model_kernels(model, compiled=options.get("compiled"))
    if refine and model.s > 1:
        ok = np.isin(status, list(SUCCESS_STATUSES))
        # Weights that have no tangential form keep the product's (no recomputation).
        tangential = None if prep.rho is None or prep.weight not in TANGENTIAL_WEIGHTS \
            else (prep.weight, prep.rho)
        x, extra, still = _refit(model, backend, problem, x, ok, refine, strict, kernels,
                                 tangential)  # fmt: skip
        nit = nit + extra
        lost = ok & ~still
        status[lost] = Status.DEFERRED
        for j in np.flatnonzero(lost):
            message[j] = "the assignment refit was not solved"
        t0 = _tick(timings, "refit", t0)
    solved = np.isin(status, [Status.CONVERGED, Status.ACCEPTABLE, Status.MAX_ITER,
                              Status.SOLVER_FAILED])  # fmt: skip
    # Targets of every row that has an x (also of failures: their normals are reported).
    d = model.dim
    xs = np.where(solved[:, None], x, np.nan)
    n_rot = xs[:, :d] / np.linalg.norm(xs[:, :d], axis=1)[:, None]
    n_local = np.einsum("mji,mj->mi", rot, n_rot)
    xi = xs[:, d] * length
    offsets = _offsets_table(model, xs, length) * length[:, None]
    heights = xi[:, None] + offsets
    local_t = heights[:, :, None] * n_local[:, None, :]
    if basis is not None:
        normal = np.einsum("md,mdD->mD", n_local, basis)
        targets = origin[:, None, :] + np.einsum("msd,mdD->msD", local_t, basis)
    else:
        normal = n_local
        targets = origin[:, None, :] + local_t
    finite = np.all(np.isfinite(targets), axis=(1, 2)) & np.isfinite(res.fun)
    succ = np.isin(status, list(SUCCESS_STATUSES))
    far = np.max(np.abs(heights), axis=1) > MAX_TARGET_DISTANCE * length
    for j in np.flatnonzero(solved):
        if not finite[j]:
            status[j], message[j] = Status.NON_FINITE, STATUS_MESSAGES[Status.NON_FINITE]
        elif succ[j] and far[j]:
            status[j], message[j] = Status.TARGET_OUTSIDE, STATUS_MESSAGES[Status.TARGET_OUTSIDE]
    succ = np.isin(status, list(SUCCESS_STATUSES))
    if hints is not None and basis is None:
        norm = np.linalg.norm(hints, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.abs(np.einsum("md,md->m", normal, hints)) / norm
        turned = succ & (cos < np.cos(np.radians(MAX_NORMAL_TURN)))
        for j in np.flatnonzero(turned):
            status[j], message[j] = Status.NORMAL_TURNED, STATUS_MESSAGES[Status.NORMAL_TURNED]
        succ &= ~turned
    if model.s > 1 and succ.any():
        kernels = kernels or options.get("kernels") or model_kernels(
            model, compiled=options.get("compiled"))
        for j, why in _thin_sheets(model, kernels, problem, x, np.flatnonzero(succ)):
            status[j] = Status.THIN_SHEET
            message[j] = f"{STATUS_MESSAGES[Status.THIN_SHEET]}: {why}"
            succ[j] = False
    for j, st in zip(np.flatnonzero(succ).tolist(), status[succ].tolist(), strict=True):
        message[j] = STATUS_MESSAGES[st]
    out.x[:] = x
    out.fun[:] = res.fun
    out.success[:] = succ
    out.status[:] = status
    out.message[:] = message
    out.nit[:] = nit
    out.normal[solved] = normal[solved]
    out.xi[solved] = xi[solved]
    out.origin[solved] = (origin + xi[:, None] * normal)[solved]
    out.offsets[solved] = offsets[solved]
    out.targets[solved] = targets[solved]
    # What the reference solves again (when ``backend`` is not the reference): the rows
    # deferred, and the solutions claimed that the checks above rejected.
    retry = (status == Status.DEFERRED) | (claimed & ~succ)
    if keep:
        out.residuals = [None] * m
        lo, hi, qf, _ = problem.flat()
        idx = np.flatnonzero(succ)
        if idx.size:
            r = kernels.residuals(lo[idx], hi[idx], x[idx], qf, length[idx])
            bounds = np.concatenate([[0], np.cumsum(counts[idx])])
            for a, j in enumerate(idx):
                out.residuals[j] = r[bounds[a] : bounds[a + 1]]
    _tick(timings, "targets", t0)
    return out, retry


def _guesses(model, prep, hints, given, init, side, options):
    """Initial guesses of prepared rows: (rotations (r, d, d), x0 (r, n_var), failures).

    The "cluster" scheme of a model linear in its parameters runs for all rows at
    once (:func:`mmcsa_sym.initial.initial_guesses`); anything else, row by row.
    ``failures`` maps a row to why its guess raised.
    """
    length, basis = prep.length, prep.basis
    r = len(length)
    d = model.dim
    rot = np.zeros((r, d, d))
    x0 = np.zeros((r, model.n_variables))
    todo = [a for a in range(r) if given[a] is None]
    for a in range(r):
        if given[a] is not None:
            rot[a], x0[a] = given[a].rotation, given[a].x0
    failed: dict[int, str] = {}
    mixed = len({c.expr for c in model.spec.components}) > 1
    if todo and init == "cluster" and linear_in_parameters(model) and not (mixed and model.s > 4):
        sel = np.array(todo)
        sub = prep.take(sel)
        q, w = sub.q, sub.w
        kernels = options.get("kernels") or model_kernels(model, compiled=options.get("compiled"))
        try:
            rot[sel], x0[sel] = initial_guesses(
                model, q, w, side=side, length=length[sel], kernels=kernels,
                normals=None if hints is None or basis is not None else hints[sel],
            )  # fmt: skip
            todo = []
        except Exception:  # row by row below, so that only the failing rows fail
            pass
    for a in todo:
        hint = None if hints is None or basis is not None else hints[a]
        try:
            guess = initial_guess(
                model, *prep.row(a), scheme=init, side=side, length=length[a], normal=hint
            )
            rot[a], x0[a] = guess.rotation, guess.x0
        except Exception as exc:  # one failing model must not stop the run
            failed[a] = one_line(exc)
    return rot, x0, failed


def _prepare(model, references, neighbours, weights, scales, counts, compiled=None):
    """The rows of :func:`solve_rows`, normalised and checked.

    Returns (Prepared of all m rows, status (m,) int with -1 where the row can be
    solved, details (m,) of the failed checks).
    """
    refs = np.asarray(references, dtype=float)
    m, dim = refs.shape
    if dim == model.dim:
        try:
            if counts is None:
                counts = np.array([len(nb) for nb in neighbours], dtype=np.int64)
                neighbours = _pad([np.asarray(nb, dtype=float) for nb in neighbours], counts,
                                  (dim,))  # fmt: skip
                weights = _pad([np.asarray(wj, dtype=float) for wj in weights], counts, ())
            return _prepare_padded(
                model, refs, np.asarray(neighbours, dtype=float),
                np.asarray(weights, dtype=float), np.asarray(counts, dtype=np.int64), scales,
                compiled,
            )  # fmt: skip
        except Exception:  # row by row below, so that only the failing rows fail
            pass
    status = np.full(m, -1, dtype=np.int64)
    detail = [""] * m
    d = model.dim
    qs, ws, lengths, origins, bases = [], [], np.zeros(m), refs.copy(), np.zeros((m, d, dim))
    for j in range(m):
        nb, wj = neighbours[j], weights[j]
        if counts is not None:
            nb, wj = nb[: counts[j]], wj[: counts[j]]
        q, w = np.zeros((0, d)), np.zeros(0)
        try:
            q, w, lengths[j], origins[j], basis = prepare_neighbourhood(
                model, refs[j], nb, wj, None if scales is None else scales[j]
            )
            if basis is not None:
                bases[j] = basis
            why = _check(model, q, w, lengths[j])
            if why is not None:
                status[j], detail[j] = why
        except Exception as exc:  # one failing model must not stop the run
            status[j], detail[j] = Status.ERROR, one_line(exc)
        qs.append(q)
        ws.append(w)
    count = np.array([len(q) for q in qs], dtype=np.int64)
    prep = Prepared(q=_pad(qs, count, (d,)), w=_pad(ws, count, ()), count=count,
                    length=lengths, origin=origins, basis=None if dim == d else bases)  # fmt: skip
    return prep, status, detail


def solve_rows(
    model: SymbolicModel,
    references: np.ndarray,
    neighbours: Sequence[np.ndarray],
    weights: Sequence[np.ndarray],
    *,
    scales: Sequence[float] | None = None,
    normal_hints: np.ndarray | None = None,
    side: int = 1,
    init: str = "cluster",
    refine: int = 0,
    solver: str | Backend = "newton",
    options: Mapping[str, Any] | None = None,
    guesses: Sequence[InitialGuess | None] | None = None,
    keep_residuals: bool = False,
    reference: str | Backend | None = REFERENCE,
    index: np.ndarray | None = None,
    timings: dict | None = None,
    counts: np.ndarray | None = None,
    weight: str | None = None,
    rho: np.ndarray | None = None,
) -> RowResults:
    """One step of the fallback chain for m reference points.

    Parameters
    ----------
    model : SymbolicModel
    references : (m, D) float
    neighbours : sequence of m (k_i, D) float
    weights : sequence of m (k_i,) float
        Weights (normalised here; zeros allowed).
    scales : (m,) float, optional
        L of each neighbourhood; default its radius.
    normal_hints : (m, D) float, optional
        The surface normal at X estimated at a larger scale: the initial
        normal, and a check on the solved one (status 8 if it turned by more
        than :data:`~mmcsa_sym.local.problem.MAX_NORMAL_TURN`). Ignored for
        space curves.
    side : {1, -1}
        Starting side of the anchored component (see :func:`initial_guess`).
    init : {"cluster", "paper"}
    refine : int
        Rounds of assignment refit (0: the paper's method as is).
    solver : str or callable
        A backend (:mod:`mmcsa_sym.local.registry`). Rows it does not solve
        are solved again by the reference backend, from the same start.
    options : dict, optional
        ``problem.options`` (``nlpsol_opts``, ``compiled``, backend options).
    guesses : sequence of InitialGuess or None, optional
        Overrides the initial guess of row j where not None.
    keep_residuals : bool
        Also return the residuals of the solved rows.
    reference : str, callable or None
        The backend that solves again what ``solver`` did not solve (default
        IPOPT); None leaves those rows as they are (tests and benchmarks of a
        backend alone).
    index : (m,) int, optional
        Which reference points the rows are (``LocalProblem.index``).
    timings : dict, optional
        Seconds spent are added to its keys "prepare", "guess", "solve",
        "refit" and "targets" (the stage-by-stage profile of the benchmarks).
    counts : (m,) int, optional
        When given, ``neighbours`` (m, K, D) and ``weights`` (m, K) are zero-padded
        arrays whose row j holds counts[j] points.
    weight : {"gauss", "inverse-square"}, optional
        The kind of ``weights``. "gauss": the assignment refit weighs each point by
        its distance in the tangent plane of the solved normal instead (see
        :func:`_refit`: the 3-D distance biases the refitted sheets inward). None or
        "inverse-square": the refit keeps ``weights``, as it does for space curves.
    rho : (m,) float, optional
        The ρ of ``weights`` (default: recomputed from the neighbours).

    Returns
    -------
    RowResults
    """
    options = dict(options or {})
    name, backend = get_backend(solver)
    m = len(references)
    dim = np.asarray(references).shape[1] if m else model.dim
    out = RowResults.empty(m, model, dim)
    if keep_residuals:
        out.residuals = [None] * m
    if m == 0:
        return out
    t0 = time.process_time()
    use_hints = normal_hints is not None
    prep, status, detail = _prepare(model, references, neighbours, weights, scales, counts,
                                    options.get("compiled"))  # fmt: skip
    if weight is not None and prep.basis is None:
        if rho is None:  # q L is P − X; ρ does not depend on the origin
            rho = padded_rho_of(model, prep.q * prep.length[:, None, None], prep.count,
                              options.get("compiled"))  # fmt: skip
        prep = replace(prep, weight=weight, rho=np.asarray(rho, dtype=float))
    for j in np.flatnonzero(status >= 0):
        out.status[j] = status[j]
        out.message[j] = f"{STATUS_MESSAGES[Status(status[j])]}: {detail[j]}"
    live = np.flatnonzero(status < 0)
    if not live.size:
        return out
    prep = prep.take(live)
    hints = None if not use_hints else np.asarray(normal_hints, dtype=float)[live]
    given = [None] * len(live) if guesses is None else [guesses[j] for j in live]
    t0 = _tick(timings, "prepare", t0)
    rot, x0, failed = _guesses(model, prep, hints, given, init, side, options)
    _tick(timings, "guess", t0)
    if failed:
        for a, why in failed.items():
            out.status[live[a]] = Status.ERROR
            out.message[live[a]] = f"{STATUS_MESSAGES[Status.ERROR]}: {why}"
        keep = np.array([a not in failed for a in range(len(live))])
        if not keep.any():
            return out
        live, rot, x0 = live[keep], rot[keep], x0[keep]
        prep = prep.take(np.flatnonzero(keep))
        hints = None if hints is None else hints[keep]
    rows_index = live if index is None else np.asarray(index)[live]
    args = (hints, refine, options, keep_residuals)
    ref_name, ref_backend = (None, None) if reference is None else get_backend(reference)
    strict = name != ref_name
    first, retry = _solve_prepared(
        model, backend, strict, prep, rot, x0, *args, rows_index, timings
    )
    out.put(live, first)
    if strict and ref_backend is not None:
        # The reference backend solves what the other one did not vouch for.
        again = np.flatnonzero(retry)
        if again.size:
            redo, _ = _solve_prepared(
                model, ref_backend, False, prep.take(again), rot[again], x0[again],
                None if hints is None else hints[again], *args[1:], rows_index[again], timings,
            )  # fmt: skip
            out.put(live[again], redo)
    return out


# ----------------------------------------------------------------------------- one point


class LocalSolver:
    """The local stage for one model, one reference point at a time (tests, benchmarks).

    Parameters
    ----------
    model : ModelSpec, SymbolicModel or str
        The model (a spec, its symbolic form, a built-in name or a path).
    nlpsol_opts : dict, optional
        Passed through to ``casadi.nlpsol`` on top of
        :data:`~mmcsa_sym.local.problem.DEFAULT_IPOPT_OPTIONS`.
    init : {"cluster", "paper"}
    refine : int
        Rounds of assignment refit after the product solve (0: the paper's method as is).
    compiled : bool or None
        Compiled kernels (:mod:`mmcsa_sym.local.kernels`); None: when a C compiler works.
    solver : str or callable
        The backend (default the reference, IPOPT).
    """

    def __init__(
        self,
        model: ModelSpec | SymbolicModel | str,
        *,
        nlpsol_opts: Mapping[str, Any] | None = None,
        init: str = "cluster",
        refine: int = 0,
        compiled: bool | None = None,
        solver: str | Backend = REFERENCE,
    ) -> None:
        self.model = model if isinstance(model, SymbolicModel) else build_model(model)
        self.nlpsol_opts = dict(nlpsol_opts or {})
        self.options = solver_options(nlpsol_opts)
        self.init = init
        self.refine = int(refine)
        self.compiled = compile_enabled(compiled)
        self.solver = solver

    def problem(self, size: int) -> dict:
        """The NLP of a padded neighbourhood of ``size`` points, as CasADi SX."""
        return nlp_problem(self.model, size)

    def nlp(self, size: int):
        """The (cached) IPOPT solver for padded size ``size``."""
        return nlp(self.model, size, self.options, self.compiled)

    def prepare(self, reference, neighbours, weights, scale=None):
        """See :func:`prepare_neighbourhood`."""
        return prepare_neighbourhood(self.model, reference, neighbours, weights, scale)

    def sheet_parameters(self) -> np.ndarray:
        """(s,) int: free parameters of each sheet (see :func:`sheet_parameters`)."""
        return sheet_parameters(self.model)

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
        """Solve the local MMC/SA model of one reference point (see :func:`solve_rows`)."""
        res = solve_rows(
            self.model, np.asarray(reference, dtype=float)[None], [neighbours], [weights],
            scales=None if scale is None else [scale],
            normal_hints=None if normal_hint is None else np.asarray(normal_hint, float)[None],
            side=side, init=init or self.init, refine=self.refine, solver=self.solver,
            options={"nlpsol_opts": self.nlpsol_opts, "compiled": self.compiled},
            guesses=[guess],
        )  # fmt: skip
        x = res.x[0]
        length = (
            float(scale)
            if scale is not None
            else float(np.max(np.linalg.norm(np.asarray(neighbours) - reference, axis=1),
                              initial=0.0))
        )  # fmt: skip
        solved = np.all(np.isfinite(res.targets[0]))
        return LocalResult(
            x=x,
            success=bool(res.success[0]),
            status=Status(int(res.status[0])),
            message=res.message[0],
            nit=int(res.nit[0]),
            fun=float(res.fun[0]),
            normal=res.normal[0],
            xi=float(res.xi[0]),
            origin=res.origin[0],
            offsets=res.offsets[0],
            targets=res.targets[0],
            params=self.model.world_parameters(x, length) if solved else {},
        )


# ----------------------------------------------------------------------------- chunks


def solve_chunk(
    spec: ModelSpec | str,
    chunk: Chunk,
    *,
    weight: str = "gauss",
    init: str = "cluster",
    refine: int = 0,
    fallback: bool = True,
    nlpsol_opts: dict | None = None,
    solver: str | Backend = "newton",
    options: Mapping[str, Any] | None = None,
    keep_residuals: bool = False,
    progress: Callable[[int], None] | None = None,
) -> LocalSolutions:
    """Solve the local models of one chunk (runs in a worker process or in-process).

    Parameters
    ----------
    spec : ModelSpec or str
    chunk : Chunk
    weight : {"gauss", "inverse-square"}
    init : {"cluster", "paper"}
    refine : int
        Rounds of assignment refit after each product solve (0: off).
    fallback : bool
        Run the fallback chain on failure.
    nlpsol_opts : dict, optional
    solver : str or callable
        A backend of :mod:`mmcsa_sym.local.registry` ("newton", alias
        "batch", or "ipopt") or a backend callable.
    options : dict, optional
        Extra backend options (see the backends).
    keep_residuals : bool
        Return the residuals of each solved neighbourhood (model selection).
    progress : callable, optional
        Called with the number of reference points done.
    """
    get_backend(solver)  # an unknown name fails before any work
    spec = load_model(spec)
    model = build_model(spec)
    opts = {"nlpsol_opts": nlpsol_opts, "compiled": None, **(options or {})}
    steps = fallback_steps(weight, fallback)
    c = len(chunk.references)
    dim = chunk.references.shape[1]
    out = _empty(c, spec.s, dim, [name for name, _, _ in steps], model.n_variables)
    if keep_residuals:
        out.residuals = [None] * c
    reasons: list[list[str]] = [[] for _ in range(c)]
    pending = np.arange(c)
    timings = out.timings
    for j, (name, wname, side) in enumerate(steps):
        if pending.size == 0:
            break
        t0 = time.process_time()
        refs = chunk.references[pending]
        nbs, count = chunk.padded(pending)
        if chunk.rho is None:
            rho = padded_rho_of(model, nbs, count, opts.get("compiled"))
        else:
            rho = chunk.rho[pending]
        ws = padded_weights_of(model, wname, nbs, refs, count, rho,
                               compiled=opts.get("compiled"))  # fmt: skip
        _tick(timings, "prepare", t0)
        res = solve_rows(
            model, refs, nbs, ws, counts=count, scales=chunk.scale[pending],
            normal_hints=None if chunk.normals is None else chunk.normals[pending],
            side=side, init=init, refine=refine, solver=solver, options=opts,
            keep_residuals=keep_residuals, index=chunk.start + pending, timings=timings,
            weight=wname, rho=rho,
        )  # fmt: skip
        # Status 5 ends the chain early: no weighting can add the missing neighbours.
        ended = res.success | (res.status == Status.TOO_FEW_NEIGHBOURS)
        record = ended | (j == len(steps) - 1)
        for a in np.flatnonzero(record):
            i = pending[a]
            out.normals[i] = res.normal[a]
            out.origins[i] = res.origin[a]
            out.targets[i] = res.targets[a] if res.success[a] else np.nan
            out.success[i] = res.success[a]
            out.status[i] = res.status[a]
            out.nit[i] = res.nit[a]
            out.fun[i] = res.fun[a]
            if res.success[a]:
                out.x[i] = res.x[a]
                out.step[i] = j
                out.messages[i] = name
                if keep_residuals:
                    out.residuals[i] = res.residuals[a]
        for a in np.flatnonzero(~res.success):
            reasons[pending[a]].append(f"{name}: {res.message[a]}")
        pending = pending[~ended]
    for i in np.flatnonzero(~out.success):
        out.messages[i] = "; ".join(reasons[i])
    if progress is not None:
        progress(c)
    return out


def _empty(m: int, s: int, dim: int, steps: list[str], n_variables: int = 0) -> LocalSolutions:
    return LocalSolutions(
        normals=np.full((m, dim), np.nan),
        origins=np.full((m, dim), np.nan),
        targets=np.full((m, s, dim), np.nan),
        success=np.zeros(m, dtype=bool),
        status=np.full(m, -1, dtype=np.int64),
        nit=np.zeros(m, dtype=np.int64),
        fun=np.full(m, np.nan),
        step=np.full(m, -1, dtype=np.int64),
        messages=[""] * m,
        steps=steps,
        x=np.full((m, n_variables), np.nan),
    )


# ----------------------------------------------------------------------------- the chunk driver


#: Fewer reference points than this are solved in the calling process whatever ``n_jobs``:
#: spawned workers each import CasADi and load the kernel library, about 2 s on this project's
#: 2-core machine (the 1M-point plane pair of benchmarks/bench_end_to_end.py: the local stage
#: of its 249 reference points took 1.0 s in one process and 2.9 s with --workers 2), more
#: than half of what the Newton stage spends on 2,000 models with its IPOPT retries. The
#: environment variable ``MMCSA_SYM_POOL_MIN_MODELS`` overrides it (the tests set 0, so that
#: their small clouds still go through the pool).
POOL_MIN_MODELS = 2048


def pool_min_models() -> int:
    """:data:`POOL_MIN_MODELS`, or ``MMCSA_SYM_POOL_MIN_MODELS`` where that is an integer."""
    try:
        return int(os.environ.get("MMCSA_SYM_POOL_MIN_MODELS", ""))
    except ValueError:
        return POOL_MIN_MODELS


def process_map(n_jobs: int) -> Callable[[Callable, Iterable], Iterable]:
    """``map`` over a pool of ``n_jobs`` spawned worker processes, results in order."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    def run(fn: Callable, args: Iterable) -> Iterable:
        # spawn: CasADi and IPOPT keep native state that is not fork-safe.
        with ProcessPoolExecutor(max_workers=n_jobs, mp_context=mp.get_context("spawn")) as pool:
            yield from pool.map(fn, args)

    return run


def _apply(args: tuple) -> Any:
    fn, chunk, kwargs, count_warnings = args
    if not count_warnings:
        return fn(chunk, **kwargs), None
    from mmcsa_sym import capture

    # The driver counts warnings (mmcsa_sym.capture): so does this worker, for the driver.
    with capture.captured() as counts:
        out = fn(chunk, **kwargs)
    return out, counts


def map_chunks_of(
    fn: Callable[..., Any],
    points: np.ndarray,
    references: np.ndarray,
    index: Sequence[np.ndarray],
    scale: np.ndarray,
    kwargs: Mapping[str, Any],
    *,
    normals: np.ndarray | None = None,
    n_jobs: int = 1,
    map_chunks: Callable | None = None,
    progress: Callable[[int], None] | None = None,
) -> list:
    """``fn(chunk, **kwargs)`` for the chunks of the reference points, in order.

    The one chunk driver of the local stage (fixed models and model selection):
    one chunk in this process when ``n_jobs == 1`` or when there are fewer than
    :data:`POOL_MIN_MODELS` reference points; otherwise several chunks per worker
    (they differ in cost) on :func:`process_map` or on the executor hook
    ``map_chunks(function, iterable_of_args)`` (always used when given). ``fn``
    must be a module-level function (it is pickled by reference). The results do
    not depend on which path runs.
    """
    m = len(references)
    if map_chunks is None and (n_jobs == 1 or m < pool_min_models()):
        chunk = make_chunks(points, references, index, scale, 1, normals)[0]
        return [fn(chunk, progress=progress, **kwargs)]
    n_chunks = max(1, n_jobs) * 4 if map_chunks is None else max(1, min(m, 64))
    chunks = make_chunks(points, references, index, scale, n_chunks, normals)
    mapper = map_chunks if map_chunks is not None else process_map(n_jobs)
    from mmcsa_sym import capture

    # Workers count their warnings only while the driver counts them (the command line does).
    counting = capture.active()
    parts = []
    jobs = [(fn, ch, dict(kwargs), counting) for ch in chunks]
    for (part, counts), chunk in zip(mapper(_apply, jobs), chunks, strict=True):
        capture.merge(counts)
        parts.append(part)
        if progress is not None:
            progress(len(chunk.references))
    return parts


def solve_local_models(
    spec: ModelSpec | str,
    points: np.ndarray,
    references: np.ndarray,
    index: Sequence[np.ndarray],
    scale: np.ndarray,
    *,
    weight: str = "gauss",
    init: str = "cluster",
    refine: int = 0,
    fallback: bool = True,
    nlpsol_opts: dict | None = None,
    solver: str | Backend = "newton",
    n_jobs: int = 1,
    progress: bool = False,
    map_chunks: Callable | None = None,
    normals: np.ndarray | None = None,
    keep_residuals: bool = False,
) -> LocalSolutions:
    """Solve the local model at every reference point.

    Parameters
    ----------
    spec : ModelSpec or str
    points : (n, D) float
    references : (m, D) float
    index : sequence of m (k_i,) int arrays
        Neighbours of each reference point, as indices into ``points``.
    scale : (m,) float
        Radius of each neighbourhood.
    solver : str or callable
        Backend (see :func:`solve_chunk`).
    n_jobs : int
        Worker processes (1: in this process). Results are identical for any value.
    progress : bool
        Show a tqdm progress bar over the reference points.
    map_chunks : callable, optional
        ``map_chunks(function, iterable_of_args) -> iterable of results`` in order;
        an executor hook (e.g. dask). Overrides ``n_jobs``.
    normals : (m, D) float, optional
        Surface normal hints at the reference points.
    keep_residuals : bool
        See :func:`solve_chunk`.

    Returns
    -------
    LocalSolutions
    """
    spec = load_model(spec)
    get_backend(solver)
    kwargs = {
        "spec": spec,
        "weight": weight,
        "init": init,
        "refine": refine,
        "fallback": fallback,
        "nlpsol_opts": nlpsol_opts,
        "solver": solver,
        "keep_residuals": keep_residuals,
    }
    m = len(references)
    if m == 0:
        return _empty(
            0, spec.s, points.shape[1], [n for n, _, _ in fallback_steps(weight, fallback)],
            build_model(spec).n_variables,
        )  # fmt: skip
    bar = _progress_bar(m, progress, "local solves")
    try:
        parts = map_chunks_of(
            _solve_chunk_kw, points, references, index, scale, kwargs, normals=normals,
            n_jobs=n_jobs, map_chunks=map_chunks, progress=bar.update if bar else None,
        )  # fmt: skip
        return parts[0] if len(parts) == 1 else LocalSolutions.concatenate(parts)
    finally:
        if bar:
            bar.close()


def _solve_chunk_kw(chunk: Chunk, *, spec, progress=None, **kwargs) -> LocalSolutions:
    return solve_chunk(spec, chunk, progress=progress, **kwargs)


def _progress_bar(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="model", desc=desc, leave=False)
