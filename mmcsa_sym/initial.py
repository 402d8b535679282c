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

from mmcsa_sym.symbolic import SymbolicModel, frame_vectors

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


def weighted_plane(q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted PCA of a neighbourhood.

    Parameters
    ----------
    q : (k, d) float
    w : (k,) float, non-negative

    Returns
    -------
    centroid : (d,) float
    axes : (d, d) float
        Rows are the principal directions by decreasing variance; the last
        row is the plane (hyperplane) normal.
    """
    wsum = w.sum()
    wn = w / wsum if wsum > 0 else np.full_like(w, 1.0 / len(w))
    centroid = wn @ q
    dq = q - centroid
    cov = (dq * wn[:, None]).T @ dq
    _, vecs = np.linalg.eigh(cov)
    return centroid, vecs[:, ::-1].T.copy()


def normal_rotation(axes: np.ndarray) -> np.ndarray:
    """Rotation whose last row is the normal ``axes[-1]``, det +1.

    Parameters
    ----------
    axes : (d, d) float  orthonormal rows, normal last
    """
    rot = axes.copy()
    # A deterministic sign for the normal: its largest component positive, so
    # that the same neighbourhood always yields the same frame.
    normal = rot[-1]
    if normal[np.argmax(np.abs(normal))] < 0:
        rot[-1] = -normal
    if np.linalg.det(rot) < 0:
        rot[0] = -rot[0]
    return rot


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


def _fit_component(model: SymbolicModel, comp: int, coords: np.ndarray, target: np.ndarray,
                   w: np.ndarray, length: float, ridge: float = 1e-8) -> np.ndarray:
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


def initial_guess(model: SymbolicModel, q: np.ndarray, w: np.ndarray, *, scheme: str = "cluster",
                  side: int = 1, length: float = 1.0) -> InitialGuess:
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

    Returns
    -------
    InitialGuess
    """
    if scheme not in INIT_SCHEMES:
        raise ValueError(f"init: unknown scheme {scheme!r} (one of {', '.join(INIT_SCHEMES)})")
    d = model.dim
    _, axes = weighted_plane(q, w)
    rot = normal_rotation(axes)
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
        if side < 0:
            centres = centres[::-1]
        base = xi_lin + centres[0]
        x0[d] = base
        assign = np.argmin(np.abs(resid[:, None] - centres[None, :]), axis=1)
        for rank, j in enumerate([anchor, *others]):
            member = assign == rank
            if member.sum() == 0 or w[member].sum() <= 0:
                member = np.ones(len(q), dtype=bool)
            target = heights[member] - base
            x0[slices[j]] = _fit_component(model, j, coords[member], target, w[member], length)
    return InitialGuess(rotation=rot, x0=x0)
