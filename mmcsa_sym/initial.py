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

from mmcsa_sym.geometry import frame_vectors, frame_with_normal, normal_rotation, weighted_plane
from mmcsa_sym.symbolic import SymbolicModel

__all__ = ["INIT_SCHEMES", "InitialGuess", "initial_guess", "normal_rotation", "weighted_plane"]

INIT_SCHEMES = ("cluster", "paper")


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


def _weighted_kmeans_1d(values: np.ndarray, w: np.ndarray, s: int, n_iter: int = 50) -> np.ndarray:
    """Sorted centres of s weighted clusters of scalars (Lloyd, quantile start)."""
    if s == 1:
        return np.array([np.average(values, weights=w)]) if w.sum() > 0 else np.zeros(1)
    order = np.argsort(values, kind="stable")
    cw = np.cumsum(w[order])
    cw = cw / cw[-1] if cw[-1] > 0 else np.linspace(0, 1, len(values))
    centres = np.interp((np.arange(s) + 0.5) / s, cw, values[order])
    for _ in range(n_iter):
        assign = np.argmin(np.abs(values[:, None] - centres[None, :]), axis=1)
        new = centres.copy()
        for j in range(s):
            m = assign == j
            if w[m].sum() > 0:
                new[j] = np.average(values[m], weights=w[m])
        if np.allclose(new, centres, rtol=0, atol=1e-14):
            break
        centres = new
    return np.sort(centres)


def _cluster_sheets(
    design: np.ndarray, heights: np.ndarray, w: np.ndarray, init: np.ndarray, n_iter: int = 20
) -> np.ndarray:
    """Refine a 1-D clustering into one of s tilted lines/planes (k-planes).

    Sheets tilted against each other overlap when projected on one normal,
    so points are reassigned to the nearest of s weighted plane fits until the
    assignment is stable.

    Parameters
    ----------
    design : (k, 1 + nc) float   [1, tangent coordinates]
    heights : (k,) float
    w : (k,) float
    init : (k,) int              initial cluster of each point (0..s-1)

    Returns
    -------
    (k,) int   final cluster of each point; clusters ordered by height at the origin
    """
    assign = init.copy()
    s = int(init.max()) + 1
    sw = np.sqrt(w)
    coef = np.zeros((s, design.shape[1]))
    for _ in range(n_iter):
        for c in range(s):
            m = assign == c
            if np.count_nonzero(w[m] > 0) < design.shape[1]:
                return init  # a cluster too small to fit: keep the 1-D split
            coef[c], *_ = np.linalg.lstsq(design[m] * sw[m, None], heights[m] * sw[m], rcond=None)
        new = np.argmin(np.abs(heights[:, None] - design @ coef.T), axis=1)
        if np.array_equal(new, assign):
            break
        assign = new
    rank = np.empty(s, dtype=int)
    rank[np.argsort(coef[:, 0], kind="stable")] = np.arange(s)
    return rank[assign]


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
    s <= 4: every permutation (at most 24 cheap evaluations). Larger s: the
    least-residual assignment.
    """
    s = model.s
    if len({c.expr for c in model.spec.components}) == 1:
        return [np.arange(s)]
    if s <= 4:
        from itertools import permutations

        return [np.array(p) for p in permutations(range(s))]
    return [_assign_components(model, coords, heights, members, w, length)]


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
        centres = _weighted_kmeans_1d(resid, w, s)
        assign = np.argmin(np.abs(resid[:, None] - centres[None, :]), axis=1)
        if s > 1:
            assign = _cluster_sheets(design, heights, w, assign)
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
