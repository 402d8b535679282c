"""Initial guesses for the local problem (paper Sect. 4) and the local frame rotation.

Two schemes:

``"paper"``
    As in Sect. 4: n0 from a weighted plane fit, xi0 and the slopes from the
    WLS problem (13), curvatures 0, and the offset of the other component(s)
    from the uppermost point along n0 (the lowest with ``side=-1``). For s > 2
    the paper gives no rule; the offsets are spread evenly between the anchor
    and that point.
``"cluster"`` (default)
    n0, xi0 and the slopes as above; then the heights above the WLS plane are
    split into s groups by 1-D weighted k-means, and each component is fitted
    by weighted least squares to its group. It starts every component on its
    own sheet, which matters for s > 2 where "uppermost point" says nothing
    about the middle sheets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sympy

from mmcsa_sym.geometry import frame_vectors, frame_with_normal, normal_rotation, weighted_plane
from mmcsa_sym.symbolic import SymbolicModel

__all__ = [
    "INIT_SCHEMES",
    "InitialGuess",
    "initial_guess",
    "initial_guesses",
    "nearest_column",
    "normal_rotation",
    "weighted_plane",
]

INIT_SCHEMES = ("cluster", "paper")


def nearest_column(a: np.ndarray) -> np.ndarray:
    """np.argmin(np.abs(a), axis=-1) column by column: the same indices (the first of ties,
    the first NaN), 3-5x faster for the few columns (sheets) of the local stage.

    Parameters
    ----------
    a : (..., s) float

    Returns
    -------
    (...) int
    """
    best = np.abs(a[..., 0])
    idx = np.zeros(best.shape, dtype=np.int64)
    for c in range(1, a.shape[-1]):
        col = np.abs(a[..., c])
        better = (col < best) | (np.isnan(col) & ~np.isnan(best))
        idx[better] = c
        best = np.where(better, col, best)
    return idx


@dataclass(frozen=True)
class InitialGuess:
    """Starting point of one local solve.

    Attributes
    ----------
    rotation : (d, d) float
        Orthogonal, det +1; maps n0 to e_d. The NLP works on ``q @ rotation.T``.
    x0 : (n_variables,) float
        Decision variables in the rotated, normalised frame (n = e_d).
    """

    rotation: np.ndarray
    x0: np.ndarray


def _graph_values(
    model: SymbolicModel, comp: int, coords: np.ndarray, theta: np.ndarray, length: float
) -> np.ndarray:
    """(k,) values of component ``comp``'s graph at (k, nc) tangent coordinates."""
    # CasADi evaluates a 1-by-nc input repeated horizontally for all points at once.
    out = model._graph_functions[comp](coords.reshape(1, -1), theta, length)[0]
    return np.asarray(out).ravel()


def _fit_component(
    model: SymbolicModel,
    comp: int,
    coords: np.ndarray,
    target: np.ndarray,
    w: np.ndarray,
    length: float,
    ridge: float = 1e-8,
) -> np.ndarray:
    """Parameters of component ``comp`` that best fit ``target`` at ``coords`` (Gauss-Newton).

    Exact in one step for families linear in their parameters (all built-ins).
    """
    fn = model._graph_functions[comp]
    p = len(model.params[comp])
    theta = np.zeros(p)
    if p == 0:
        return theta
    sw = np.sqrt(w)
    for _ in range(8):
        # CasADi evaluates a 1-by-nc input repeated horizontally for all points at once.
        val, jac = fn(coords.reshape(1, -1), theta, length)
        val = np.asarray(val).ravel()
        jac = np.asarray(jac).reshape(len(coords), p)
        a = jac * sw[:, None]
        b = (target - val) * sw
        step = np.linalg.solve(a.T @ a + ridge * np.eye(p), a.T @ b)
        theta = theta + step
        if np.max(np.abs(step)) < 1e-12:
            break
    return theta


def _cluster_start(
    model: SymbolicModel,
    order: np.ndarray,
    qr: np.ndarray,
    design: np.ndarray,
    heights: np.ndarray,
    members: list[np.ndarray],
    w: np.ndarray,
    length: float,
) -> tuple[np.ndarray, float]:
    """Start with component j on cluster order[j]; returns (x0, objective at x0)."""
    d = model.dim
    anchor = model.spec.anchor
    e_d = np.eye(d)[-1]
    sw = np.sqrt(w)
    # The anchored component passes through o_x with normal n, so n0 and xi0
    # come from a plane fitted to the anchor's own cluster, not to the whole
    # neighbourhood; the components are then fitted in that frame.
    m = members[order[anchor]]
    (xi_c, *slopes_c), *_ = np.linalg.lstsq(design[m] * sw[m, None], heights[m] * sw[m], rcond=None)
    n_init = e_d - np.asarray(slopes_c) @ np.array(frame_vectors(e_d))
    norm = np.linalg.norm(n_init)
    x0 = np.zeros(model.n_variables)
    x0[:d] = n_init / norm
    x0[d] = xi_c / norm
    h_new = qr @ x0[:d] - x0[d]
    c_new = np.column_stack([qr @ t for t in frame_vectors(x0[:d])])
    product = np.ones(len(qr))
    for j, sl in enumerate(model.param_slices):
        m = members[order[j]]
        x0[sl] = _fit_component(model, j, c_new[m], h_new[m], w[m], length)
        product *= (h_new - _graph_values(model, j, c_new, x0[sl], length)) ** 2
    return x0, float(w @ product)


def _candidate_orders(
    model: SymbolicModel,
    coords: np.ndarray,
    heights: np.ndarray,
    members: list[np.ndarray],
    w: np.ndarray,
    length: float,
) -> list[np.ndarray]:
    """Assignments of components to clusters worth trying as starts.

    One family: the identity (all assignments are equivalent). Mixed families,
    s <= 4: every distinct assignment (:func:`_distinct_orders`). Larger s:
    the least-residual assignment.
    """
    s = model.s
    if len({c.expr for c in model.spec.components}) == 1:
        return [np.arange(s)]
    if s <= 4:
        return _distinct_orders(model)
    return [_assign_components(model, coords, heights, members, w, length)]


def _distinct_orders(model: SymbolicModel) -> list[np.ndarray]:
    """The assignments of clusters to components (order[j]: the cluster of component j) that
    can give different starts.

    Free components of one family are interchangeable (the objective is symmetric in them):
    one order per way of giving the clusters to the anchor and to the families, the first of
    each kind in the order of ``itertools.permutations`` (4 of 24 for a paraboloid and three
    planes).
    """
    from itertools import permutations

    s, anchor = model.s, model.spec.anchor
    expr = [c.expr for c in model.spec.components]
    same = [(j, k) for j in range(s) for k in range(j + 1, s)
            if anchor not in (j, k) and expr[j] == expr[k]]  # fmt: skip
    return [np.array(p) for p in permutations(range(s)) if all(p[j] < p[k] for j, k in same)]


def _assign_components(
    model: SymbolicModel,
    coords: np.ndarray,
    heights: np.ndarray,
    members: list[np.ndarray],
    w: np.ndarray,
    length: float,
) -> np.ndarray:
    """Cluster of each component: the assignment with the least total fitting residual.

    With mixed families (a line and a parabola) it matters which component
    starts on which sheet: the anchored line cannot follow a curved sheet. Each
    cluster is first detrended by its own weighted plane, since every component
    can take any offset and tilt (the anchored one through n and xi).

    Returns
    -------
    (s,) int  the cluster of each component
    """
    from scipy.optimize import linear_sum_assignment

    s = model.s
    design = np.column_stack([np.ones(len(coords)), coords])
    cost = np.zeros((s, s))
    for c in range(s):
        m = members[c]
        sw = np.sqrt(w[m])
        sol, *_ = np.linalg.lstsq(design[m] * sw[:, None], heights[m] * sw, rcond=None)
        target = heights[m] - design[m] @ sol
        for j in range(s):
            theta = _fit_component(model, j, coords[m], target, w[m], length)
            val = _graph_values(model, j, coords[m], theta, length)
            cost[j, c] = np.sum(w[m] * (target - val) ** 2)
    # Near-ties resolve towards declaration order.
    _, cols = linear_sum_assignment(cost - 1e-15 * np.eye(s))
    return cols


def initial_guess(
    model: SymbolicModel,
    q: np.ndarray,
    w: np.ndarray,
    *,
    scheme: str = "cluster",
    side: int = 1,
    length: float = 1.0,
    normal: np.ndarray | None = None,
) -> InitialGuess:
    """Initial guess of Sect. 4 for one neighbourhood.

    Parameters
    ----------
    model : SymbolicModel
    q : (k, d) float
        Normalised neighbour coordinates, (P_i - X) / L, already in the model's
        dimension (space curves projected).
    w : (k,) float
        Weights of the objective.
    scheme : {"cluster", "paper"}
    side : {1, -1}
        Which end of the neighbourhood along n0 the anchored component starts
        from; the second start of the fallback chain flips it.
    length : float
        L, for custom families that keep world units.
    normal : (d,) float, optional
        n0 from a wider view of the cloud than B_x. At the border of a cloud
        B_x is a half ball, whose plane fit can be ruled by the border rather
        than by the wall; a normal estimated at a larger scale is not.

    Returns
    -------
    InitialGuess
    """
    if scheme not in INIT_SCHEMES:
        raise ValueError(f"init: unknown scheme {scheme!r} (one of {', '.join(INIT_SCHEMES)})")
    d = model.dim
    centroid, axes = weighted_plane(q, w)
    if normal is not None:
        axes = frame_with_normal(axes, np.asarray(normal, dtype=float))
    rot = normal_rotation(axes, centroid)
    qr = q @ rot.T
    e_d = np.zeros(d)
    e_d[-1] = 1.0
    heights = qr[:, -1]
    coords = np.column_stack([qr @ t for t in frame_vectors(e_d)])
    # WLS (13): heights ~ xi0 + slopes . coords
    design = np.column_stack([np.ones(len(q)), coords])
    sw = np.sqrt(w)
    sol, *_ = np.linalg.lstsq(design * sw[:, None], heights * sw, rcond=None)
    xi_lin, slopes = sol[0], sol[1:]
    resid = heights - design @ sol
    s = model.s
    anchor = model.spec.anchor
    x0 = np.zeros(model.n_variables)
    x0[d - 1] = 1.0
    slices = model.param_slices
    others = [j for j in range(s) if j != anchor]
    if scheme == "paper":
        top = resid[np.argmax(side * resid)] if len(resid) else 0.0
        x0[d] = xi_lin
        for rank, j in enumerate(others, start=1):
            offset = top * rank / max(len(others), 1)
            target = offset + coords @ slopes
            x0[slices[j]] = _fit_component(model, j, coords, target, w, length)
    else:
        # The batched k-means and k-planes on one row, so that the two paths agree.
        centres = _kmeans_1d_batch(resid[None], w[None], s)[0]
        assign = np.argmin(np.abs(resid[:, None] - centres[None, :]), axis=1)
        if s > 1:
            assign = _cluster_sheets_batch(design[None], heights[None], w[None], assign[None], s)[0]
        if side < 0:
            # The anchored component (first in declaration order) starts on the
            # other end of the stack.
            assign = s - 1 - assign
        members = []
        for c in range(s):
            member = assign == c
            members.append(member if w[member].sum() > 0 else np.ones(len(q), dtype=bool))
        best = None
        for order in _candidate_orders(model, coords, heights, members, w, length):
            start = _cluster_start(model, order, qr, design, heights, members, w, length)
            if best is None or start[1] < best[1]:
                best = start
        x0 = best[0]
    return InitialGuess(rotation=rot, x0=x0)


# ----------------------------------------------------------------------------- many at once
# The "cluster" guess of m neighbourhoods at once, on zero-padded (m, K, ...) arrays: the
# same steps as :func:`initial_guess`, each vectorised over the neighbourhoods (points of
# zero weight, the padding among them, change nothing). Batched small solves replace
# lstsq, so a guess agrees with :func:`initial_guess` to rounding, not bit for bit.
#
# A row's guess must not depend on its padding or on the other rows of its batch (results
# are identical for any number of workers). Every sum over the points is one running sum in
# point order, which exact zeros at the end do not change: :func:`_ksum`, and the Gram
# matrices of :func:`_gram` (the kernel library's C loop, or :func:`_ksum` by blocks of
# rows), not matrix products, since BLAS blocks a sum over K by K (with numpy 2.4 a row's
# sums changed with its padding). ``tests/test_initial_batch.py`` checks this on random
# paddings and groupings. Where the library is compiled, the split among the sheets and
# the per-sheet least squares of a whole row run in C (``Kernels.linear_split``,
# ``linear_fit``); :func:`_split_rows` and :func:`_fit_order` are their numpy references.


def _ksum(a: np.ndarray) -> np.ndarray:
    """Sum over axis 1 (the points) in point order.

    A running sum, so that neither the padding (exact zeros at the end) nor how
    many neighbourhoods are batched together changes a single bit of a result.
    """
    if a.ndim >= 3 and a[0, 0].size >= 2:
        # Axis 1 is not the innermost: numpy adds its slices one after the other (the
        # pairwise summation, whose grouping depends on the length, is for the inner axis).
        return np.ascontiguousarray(a).sum(axis=1)
    return np.cumsum(a, axis=1)[:, -1]


def _gram(a: np.ndarray, b: np.ndarray, w: np.ndarray, kernels=None,
          block: int = 64) -> np.ndarray:  # fmt: skip
    """Weighted sums of outer products over the points: a (m, K, p), b (m, K, q), w (m, K).

    Summed in point order (the C loop of ``kernels`` where compiled, else :func:`_ksum` over
    blocks of rows; both give the same bits): :func:`numpy.matmul` hands the sum over K to
    BLAS, whose blocking depends on K, so a row's guess would change with the padding of its
    chunk, and a fit with its number of workers.

    Returns
    -------
    (m, p, q) float
        ``sum_k w[:, k] * a[:, k, :, None] * b[:, k, None, :]``.
    """
    fast = None if kernels is None else kernels.gram(a, b, w)
    if fast is not None:
        return fast
    if a.size == 0 or b.size == 0:
        return np.zeros((a.shape[0], a.shape[2], b.shape[2]))
    aw = a * w[:, :, None]
    return np.concatenate([_ksum(aw[i : i + block, :, :, None] * b[i : i + block, :, None, :])
                           for i in range(0, len(a), block)])  # fmt: skip


def _contract(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b[j].T`` for every row j: a (m, K, d), b (m, e, d) -> (m, K, e), terms in order.

    For the products with one column (see above); the others are :func:`numpy.matmul`.
    """
    out = a[:, :, None, 0] * b[:, None, :, 0]
    for i in range(1, a.shape[2]):
        out = out + a[:, :, None, i] * b[:, None, :, i]
    return out


def _wls_batch(design: np.ndarray, y: np.ndarray, w: np.ndarray, ridge: float = 0.0,
               augmented: np.ndarray | None = None, kernels=None) -> np.ndarray:  # fmt: skip
    """Weighted least squares of m problems: design (m, K, p), y (m, K), w (m, K) -> (m, p).

    ``augmented`` is ``[design, y]`` (m, K, p + 1) where the caller has it already;
    ``kernels`` sums the normal equations in C (:func:`_gram`).
    """
    p = design.shape[-1]
    # y as one more column of the right factor: one product gives the normal equations.
    if augmented is None:
        augmented = np.concatenate([design, y[:, :, None]], axis=2)
    g = _gram(design, augmented, w, kernels)
    a, b = g[:, :, :p], g[:, :, p]
    if ridge:
        a = a + ridge * np.eye(p)
    try:
        return np.linalg.solve(a, b[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        # Some problem is singular: it gets the least-norm solution, as lstsq gives, and
        # every other row the solve it would get alone (LAPACK solves the stack matrix by
        # matrix), so that no row depends on the others of its batch.
        return np.stack([_solve_or_lstsq(ai, bi) for ai, bi in zip(a, b, strict=True)])


def _solve_or_lstsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(a[None], b[None, :, None])[0, :, 0]
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(a, b, rcond=None)[0]


#: Lloyd steps of the 1-D k-means and rounds of the k-planes refinement, at most.
KMEANS_ITER = 50
KPLANES_ITER = 20


def _kmeans_1d_batch(values, w, s: int, n_iter: int = KMEANS_ITER) -> np.ndarray:
    """Weighted 1-D k-means (Lloyd, quantile start) of m rows: values, w (m, K) -> (m, s).

    Returns sorted centres. On sorted values every cluster is an interval, so each Lloyd
    step is a count per boundary (values at or below the midpoint of two centres go to the
    lower one, as the nearest-centre rule with ties to the first) and differences of prefix
    sums; a row stops when its intervals no longer change.
    """
    m, size = values.shape
    wsum = _ksum(w)
    if s == 1:
        mean = _ksum(w * values) / np.where(wsum > 0, wsum, 1.0)
        return np.where(wsum > 0, mean, 0.0)[:, None]
    # Zero weights (the padding) sort last: they move no real point's cumulative weight.
    key = np.where(w > 0, values, np.inf)
    order = np.argsort(key, axis=1, kind="stable")
    key = np.take_along_axis(key, order, axis=1)
    vs = np.take_along_axis(values, order, axis=1)
    ws = np.take_along_axis(w, order, axis=1)
    zero = np.zeros((m, 1))
    cum_w = np.concatenate([zero, np.cumsum(ws, axis=1)], axis=1)  # (m, K + 1)
    # The sorted weights mask the sorted values (a zero weight inside a row, not only the
    # padding at its end, must not hide a real point's value).
    cum_wv = np.concatenate([zero, np.cumsum(ws * np.where(ws > 0, vs, 0.0), axis=1)], axis=1)
    cw = cum_w[:, 1:] / np.where(cum_w[:, -1:] > 0, cum_w[:, -1:], 1.0)
    # np.interp((j + 0.5) / s, cw, vs) of every row.
    t = (np.arange(s) + 0.5) / s
    hi = np.minimum(np.sum(cw[:, :, None] < t[None, None, :], axis=1), size - 1)  # (m, s)
    lo = np.maximum(hi - 1, 0)
    c_lo, c_hi = np.take_along_axis(cw, lo, 1), np.take_along_axis(cw, hi, 1)
    v_lo, v_hi = np.take_along_axis(vs, lo, 1), np.take_along_axis(vs, hi, 1)
    gap = c_hi - c_lo
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(gap > 0, (t[None, :] - c_lo) / gap, 1.0)
    centres = np.sort(np.where(hi == 0, v_hi, v_lo + np.clip(frac, 0.0, 1.0) * (v_hi - v_lo)), 1)
    n_real = np.count_nonzero(w > 0, axis=1)[:, None]
    edges = np.full((m, s + 1), -1, dtype=np.int64)
    rows = np.arange(m)
    for _ in range(n_iter):
        if rows.size == 0:
            break
        c = centres[rows]
        mids = 0.5 * (c[:, :-1] + c[:, 1:])
        cut = np.sum(key[rows, :, None] <= mids[:, None, :], axis=1)  # (r, s - 1)
        e = np.concatenate([np.zeros((len(rows), 1), dtype=np.int64), cut, n_real[rows]], 1)
        moved = np.any(e != edges[rows], axis=1)
        edges[rows] = e
        rows, e, c = rows[moved], e[moved], c[moved]
        tot = np.diff(np.take_along_axis(cum_w[rows], e, 1), axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.diff(np.take_along_axis(cum_wv[rows], e, 1), axis=1) / tot
        centres[rows] = np.sort(np.where(tot > 0, mean, c), axis=1)
    return centres


def _cluster_sheets_batch(design, heights, w, init, s: int,
                          n_iter: int = KPLANES_ITER) -> np.ndarray:  # fmt: skip
    """k-planes of m rows: (m, K) int assignments, clusters ordered by height at the origin.

    Sheets tilted against each other overlap when projected on one normal, so points
    are reassigned to the nearest of s weighted plane fits until the assignment is
    stable. A row with a cluster too small to fit keeps ``init`` (the 1-D split).

    Parameters
    ----------
    design : (m, K, 1 + nc) float   [1, tangent coordinates]
    heights : (m, K) float
    w : (m, K) float
    init : (m, K) int              initial cluster of each point (0..s-1)
    """
    m, _, p = design.shape
    assign = init.copy()
    coef = np.zeros((m, s, p))
    small = np.zeros(m, dtype=bool)
    augmented = np.concatenate([design, heights[:, :, None]], axis=2)
    # The rows still iterating, gathered once per round (not once per cluster).
    rows = np.arange(m)
    aug_r, w_r = augmented, w
    for _ in range(n_iter):
        if rows.size == 0:
            break
        a = assign[rows]
        member = a[:, :, None] == np.arange(s)  # (r, K, s)
        too_small = np.any(np.sum(member & (w_r[:, :, None] > 0), axis=1) < p, axis=1)
        small[rows[too_small]] = True
        if np.any(too_small):
            keep = ~too_small
            rows, a, member = rows[keep], a[keep], member[keep]
            aug_r, w_r = aug_r[keep], w_r[keep]
        if rows.size == 0:
            break
        design_r, heights_r = np.ascontiguousarray(aug_r[:, :, :p]), aug_r[:, :, p]
        for c in range(s):
            coef[rows, c] = _wls_batch(design_r, heights_r, w_r * member[:, :, c],
                                       augmented=aug_r)  # fmt: skip
        fit = np.matmul(design_r, coef[rows].transpose(0, 2, 1))  # (r, K, s)
        new = np.argmin(np.abs(heights_r[:, :, None] - fit), axis=2)
        same = np.all((new == a) | (w_r == 0), axis=1)
        assign[rows[~same]] = new[~same]
        rows, aug_r, w_r = rows[~same], aug_r[~same], w_r[~same]
    rank = np.empty((m, s), dtype=np.int64)
    np.put_along_axis(rank, np.argsort(coef[:, :, 0], axis=1, kind="stable"),
                      np.broadcast_to(np.arange(s), (m, s)), axis=1)  # fmt: skip
    out = np.take_along_axis(rank, assign, axis=1)
    out[small] = init[small]
    return out


_LINEAR: dict[str, bool] = {}


def linear_in_parameters(model: SymbolicModel) -> bool:
    """Whether every component's graph is linear in its parameters (all built-in families)."""
    key = model.spec.digest
    if key not in _LINEAR:
        _LINEAR[key] = all(
            sympy.diff(g, a, b) == 0
            for g, ps in zip(model.graphs, model.params, strict=True)
            for a in ps
            for b in ps
        )
    return _LINEAR[key]


def initial_guesses(
    model: SymbolicModel,
    q: np.ndarray,
    w: np.ndarray,
    *,
    side: int = 1,
    length: np.ndarray,
    normals: np.ndarray | None = None,
    kernels,
    ridge: float = 1e-8,
) -> tuple[np.ndarray, np.ndarray]:
    """The "cluster" guess of :func:`initial_guess` for m neighbourhoods at once.

    The per-family least squares run on the model's kernels: for a family linear in its
    parameters (:func:`linear_in_parameters`, required) the graph is
    g(c) = g(c; 0) + J(c) theta, with J from the graph kernel (``Kernels.linear_fit``, in C)
    or as differences of residuals at theta = 0 and theta = e_k (:func:`_fit_order`, the
    numpy reference); the objective of each start is the kernels' own.

    Parameters
    ----------
    model : SymbolicModel
    q : (m, K, d) float
        Normalised neighbour coordinates, zero-padded.
    w : (m, K) float
        Weights (0 on the padding).
    side : {1, -1}
    length : (m,) float
    normals : (m, d) float, optional
        Normal hints; rows of NaN have none.
    kernels : mmcsa_sym.local.kernels.Kernels
        The model's kernels (residuals and objective (3) summed in C).
    ridge : float
        Tikhonov term of each least-squares fit, as :func:`_fit_component`.

    Returns
    -------
    rotation : (m, d, d) float
    x0 : (m, n_variables) float
    """
    m, size, d = q.shape
    s = model.s
    fused = None if kernels is None else kernels.centred_cov(q, w)
    if fused is not None:
        centroid, cov = fused
    else:
        wsum = _ksum(w)
        wn = w / np.where(wsum > 0, wsum, 1.0)[:, None]
        centroid = _ksum(wn[:, :, None] * q)
        dq = q - centroid[:, None, :]
        cov = _gram(dq, dq, wn, kernels)
    _, vecs = np.linalg.eigh(cov)
    axes = vecs[:, :, ::-1].transpose(0, 2, 1).copy()
    if normals is not None:
        has = np.all(np.isfinite(normals), axis=1)
        if np.any(has):
            axes[has] = frame_with_normal(axes[has], normals[has])
    rot = axes
    normal = rot[:, -1]
    key = -np.einsum("md,md->m", centroid, normal)
    tie = np.abs(key) <= 1e-12
    key[tie] = normal[tie, np.argmax(np.abs(normal[tie]), axis=1)] if np.any(tie) else key[tie]
    rot[key < 0, -1] *= -1.0
    rot[np.linalg.det(rot) < 0, 0] *= -1.0
    e_d = np.eye(d)[-1]
    frame_e = np.array(frame_vectors(e_d))  # (nc, d)
    # The split among the sheets runs row by row in the kernel library where it is compiled:
    # the same algorithms in one pass over each row, not numpy passes over (m, K, ...) arrays.
    split = None if s == 1 else kernels.linear_split(q, w, rot, frame_e, s, KMEANS_ITER,
                                                     KPLANES_ITER)  # fmt: skip
    if split is None:
        qr, design, assign = _split_rows(q, w, rot, frame_e, s, kernels)
    else:
        qr, design, assign, redo = split
        for j in np.flatnonzero(redo):  # a singular fit: numpy's least-norm one, row alone
            one = _split_rows(q[j : j + 1], w[j : j + 1], rot[j : j + 1], frame_e, s, kernels)
            qr[j], design[j], assign[j] = (a[0] for a in one)
    heights = qr[:, :, -1]
    if side < 0:
        assign = s - 1 - assign
    best_x = np.zeros((m, model.n_variables))
    best_f = np.full(m, np.inf)
    families = len({c.expr for c in model.spec.components})
    if families == 1:
        orders = [np.arange(s)]
    elif s <= 4:
        orders = _distinct_orders(model)
    else:
        raise NotImplementedError("initial_guesses: mixed families with s > 4")
    members = None
    lo = np.arange(m, dtype=np.int64) * size
    for order in orders:
        # The least squares run row by row in the kernel library where it is compiled (one
        # pass over each row's points, the Jacobian from the graph kernel).
        fast = kernels.linear_fit(design, qr, w, assign, order, frame_e, length, ridge,
                                  RIDGE_ITER)  # fmt: skip
        if fast is None or fast[1].any():
            if members is None:
                members = assign[:, :, None] == np.arange(s)  # (m, K, s)
                empty = _ksum(members * w[:, :, None]) <= 0
                members = members | empty[:, None, :]
        if fast is None:
            x0 = _fit_order(model, design, heights, qr, w, members, order, frame_e, length,
                            kernels, ridge)  # fmt: skip
        else:
            x0, redo = fast
            for j in np.flatnonzero(redo):  # a singular fit: numpy's, row alone
                sl = slice(j, j + 1)
                x0[j] = _fit_order(model, design[sl], heights[sl], qr[sl], w[sl], members[sl],
                                   order, frame_e, length[sl], kernels, ridge)[0]  # fmt: skip
        f = kernels.value(lo, lo + size, x0, qr.reshape(m * size, d), w.reshape(-1), length)
        better = f < best_f
        best_x[better] = x0[better]
        best_f[better] = f[better]
    return rot, best_x


def _split_rows(q, w, rot, frame_e, s: int, kernels=None):
    """The split of m rows' points among s sheets (numpy; the C loops of ``kernels`` inside).

    The plane fit of all weighted points in the frame ``rot``, the 1-D k-means of its
    residuals, each point to its nearest centre, then the k-planes refinement.

    Parameters
    ----------
    q : (m, K, d) float
    w : (m, K) float
    rot : (m, d, d) float
    frame_e : (d - 1, d) float
    s : int

    Returns
    -------
    qr : (m, K, d) float
    design : (m, K, d) float
        [1, tangent coordinates].
    assign : (m, K) int
        Sheet of each point, ordered by height at the origin.
    """
    m, size, _ = q.shape
    qr = np.matmul(q, rot.transpose(0, 2, 1))
    heights = qr[:, :, -1]
    coords = np.matmul(qr, frame_e.T)
    design = np.concatenate([np.ones((m, size, 1)), coords], axis=2)
    if s == 1:
        return qr, design, np.zeros((m, size), dtype=np.int64)
    sol = _wls_batch(design, heights, w, kernels=kernels)
    resid = heights - _contract(design, sol[:, None, :])[:, :, 0]
    values = np.where(w > 0, resid, 0.0)
    centres = None if kernels is None else kernels.kmeans_1d(values, w, s, KMEANS_ITER)
    if centres is None:
        centres = _kmeans_1d_batch(values, w, s, KMEANS_ITER)
    assign = nearest_column(resid[:, :, None] - centres[:, None, :])
    fast = None if kernels is None else kernels.kplanes(design, heights, w, assign, s,
                                                        KPLANES_ITER)  # fmt: skip
    if fast is None:
        return qr, design, _cluster_sheets_batch(design, heights, w, assign, s, KPLANES_ITER)
    clusters, singular = fast
    # One row at a time: numpy's fit turns to lstsq for every row of a call once one is
    # singular, which would make a row's clusters depend on its batch.
    for j in np.flatnonzero(singular):
        clusters[j] = _cluster_sheets_batch(design[j : j + 1], heights[j : j + 1],
                                            w[j : j + 1], assign[j : j + 1], s,
                                            KPLANES_ITER)[0]  # fmt: skip
    return qr, design, clusters


#: Gauss-Newton steps of each per-family least-squares fit of the batched guess, at most.
RIDGE_ITER = 8


def _fit_order(model, design, heights, qr, w, members, order, frame_e, length, kernels,
               ridge: float) -> np.ndarray:  # fmt: skip
    """x0 (m, n_variables) of one assignment of clusters to sheets (numpy passes).

    Sheet l fits the points ``members[:, :, order[l]]``: the anchored sheet's plane fit gives
    n and xi, then each sheet's graph g(c; theta) = g(c; 0) + J(c) theta is fitted to its
    points, J's columns being differences of residuals at theta = 0 and theta = e_k.
    """
    m, size, d = qr.shape
    e_d = np.eye(d)[-1]
    m_a = members[:, :, order[model.spec.anchor]]
    sol_c = _wls_batch(design, heights, w * m_a, kernels=kernels)
    n_init = e_d[None, :] - _contract(sol_c[:, None, 1:], frame_e.T[None])[:, 0]
    norm = np.linalg.norm(n_init, axis=1)
    x0 = np.zeros((m, model.n_variables))
    x0[:, :d] = n_init / norm[:, None]
    x0[:, d] = sol_c[:, 0] / norm
    r0 = _residuals_padded(kernels, x0, qr, length)  # (m, K, s) at theta = 0
    jac = [np.zeros((m, size, sl.stop - sl.start)) for sl in model.param_slices]
    for k in range(max((sl.stop - sl.start for sl in model.param_slices), default=0)):
        xk = x0.copy()
        for sl in model.param_slices:
            if sl.start + k < sl.stop:
                xk[:, sl.start + k] = 1.0
        rk = _residuals_padded(kernels, xk, qr, length)
        for j, sl in enumerate(model.param_slices):
            if sl.start + k < sl.stop:
                jac[j][:, :, k] = r0[:, :, j] - rk[:, :, j]  # g(e_k) - g(0)
    for j, sl in enumerate(model.param_slices):
        p = sl.stop - sl.start
        if p == 0:
            continue
        # The fit of g(c; theta) to the heights h - xi0: J theta ~ r at theta = 0.
        g = _gram(jac[j], np.concatenate([jac[j], r0[:, :, j, None]], axis=2),
                  w * members[:, :, order[j]], kernels)  # fmt: skip
        a, b = g[:, :, :p] + ridge * np.eye(p), g[:, :, p]
        x0[:, sl] = _ridge_solve(a, b, ridge, RIDGE_ITER)
    return x0


def _ridge_solve(a: np.ndarray, b: np.ndarray, ridge: float,
                 n_iter: int = RIDGE_ITER) -> np.ndarray:  # fmt: skip
    """Solve (a - ridge I) theta = b, a (m, p, p) including the ridge, by refinement.

    The Gauss-Newton steps of :func:`_fit_component` from theta = 0: the first is
    ridge-regularised, the next ones remove the ridge's bias.
    """
    p = a.shape[-1]
    plain = a - ridge * np.eye(p)
    theta = np.zeros(b.shape)
    rows = np.arange(len(b))
    for _ in range(n_iter):
        rhs = b[rows] - _contract(theta[rows, None, :], plain[rows])[:, 0]
        step = np.linalg.solve(a[rows], rhs[:, :, None])[:, :, 0]
        theta[rows] += step
        rows = rows[np.max(np.abs(step), axis=1) >= 1e-12]  # each row stops on its own
        if rows.size == 0:
            break
    return theta


def _residuals_padded(kernels, x, qr, length) -> np.ndarray:
    """Residuals (m, K, s) of every padded point of every row (the kernels' C loop)."""
    m, size, d = qr.shape
    lo = np.arange(m, dtype=np.int64) * size
    r = kernels.residuals(lo, lo + size, x, qr.reshape(m * size, d), length)
    return r.reshape(m, size, -1)
