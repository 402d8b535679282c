"""Geometry that every stage shares: tangent frames, weighted PCA, graph fits.

- :func:`frame_vectors`: the paper's tangent vectors u(n), v(n) (Sect. 3.3), in NumPy or CasADi;
- :func:`tangent_basis`: orthonormal tangent bases of many unit normals;
- :func:`weighted_pca`, :func:`weighted_plane`: principal axes of weighted point sets;
- :func:`frame_with_normal`, :func:`normal_rotation`: a rotation that takes a normal to e_d;
- :func:`canonical_sign`: a sign for direction vectors fixed by their components alone;
- :func:`quadratic_design`, :func:`fit_graphs`: batched least-squares graphs h = g(t).

Functions on arrays only; nothing here knows a model, a neighbourhood or a file.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "canonical_sign",
    "fit_graphs",
    "frame_vectors",
    "frame_with_normal",
    "normal_rotation",
    "quadratic_design",
    "tangent_basis",
    "weighted_pca",
    "weighted_plane",
]


# -- tangent frames ---------------------------------------------------------------------------


def frame_vectors(n, module=np):
    """Tangent vectors of the local frame at unit normal ``n``.

    2-D: t(n) = (-n2, n1). 3-D: the paper's u(n), v(n) (Sect. 3.3), singular
    at n3 = -1 only; callers rotate the data so that n stays near e3.

    Parameters
    ----------
    n : (d,) array or CasADi column
    module : numpy or casadi
        Supplies ``vertcat``/``array`` so the same formula serves both.

    Returns
    -------
    list of (d,) vectors
    """
    if module is np:
        n = np.asarray(n, dtype=float)
        d = n.shape[0]
        cat = np.array
    else:
        d = n.shape[0]
        cat = lambda items: module.vertcat(*items)  # noqa: E731
    if d == 2:
        return [cat([-n[1], n[0]])]
    if d != 3:
        raise ValueError(f"frame_vectors: expected d = 2 or 3, got {d}")
    den = 1 + n[2]
    u = cat([n[0] * n[0] / den - 1, n[0] * n[1] / den, n[0]])
    v = cat([n[0] * n[1] / den, n[1] * n[1] / den - 1, n[1]])
    return [u, v]


def tangent_basis(normals: np.ndarray) -> np.ndarray:
    """Orthonormal bases of the tangent spaces of unit normals.

    Unlike :func:`frame_vectors`, regular for every normal.

    Parameters
    ----------
    normals : (m, d) float
        Unit normals, d = 2 or 3.

    Returns
    -------
    basis : (m, d - 1, d) float
        ``basis[i]`` holds d − 1 orthonormal rows perpendicular to ``normals[i]``; in 3-D the
        frame (t1, t2, n) is right-handed.
    """
    normals = np.asarray(normals, dtype=float)
    m, d = normals.shape
    if d == 2:
        return np.stack([-normals[:, 1], normals[:, 0]], axis=1)[:, None, :]
    if d != 3:
        raise ValueError(f"tangent_basis: normals must be 2-D or 3-D, got d={d}")
    # Cross with the coordinate axis least aligned with n, so the result never degenerates.
    helper = np.zeros_like(normals)
    helper[np.arange(m), np.argmin(np.abs(normals), axis=1)] = 1.0
    t1 = np.cross(normals, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normals, t1)
    return np.stack([t1, t2], axis=1)


def canonical_sign(vectors: np.ndarray) -> np.ndarray:
    """Flip (..., d) unit vectors so that their largest-magnitude component is positive.

    Only a deterministic sign; orienting normals consistently over a cloud is
    :func:`mmcsa_sym.sheets.orient_normals`.
    """
    big = np.take_along_axis(vectors, np.abs(vectors).argmax(axis=-1)[..., None], axis=-1)
    return vectors * np.where(big < 0, -1.0, 1.0)


# -- principal axes ---------------------------------------------------------------------------


def weighted_pca(q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted principal axes of point sets, batched over leading axes.

    Parameters
    ----------
    q : (..., k, d) float
        Points.
    w : (..., k) float or bool, non-negative
        Weights (normalised here), e.g. a mask of the valid rows of a padded
        array. A set whose weights are all zero is weighted uniformly.

    Returns
    -------
    centroid : (..., d) float
    variances : (..., d) float
        Weighted variances along the axes, ascending.
    axes : (..., d, d) float
        Unit principal directions as rows, in the order of ``variances``
        (the last is the direction of largest spread).
    """
    q = np.asarray(q, dtype=float)
    w = np.asarray(w, dtype=float)
    wsum = w.sum(axis=-1, keepdims=True)
    wn = np.where(wsum > 0, w / np.where(wsum > 0, wsum, 1.0), 1.0 / q.shape[-2])
    centroid = (wn[..., None, :] @ q)[..., 0, :]
    dq = q - centroid[..., None, :]
    cov = np.swapaxes(dq * wn[..., None], -1, -2) @ dq
    variances, vecs = np.linalg.eigh(cov)
    return centroid, variances, np.swapaxes(vecs, -1, -2)


def weighted_plane(q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted PCA of one neighbourhood, normal last.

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
    centroid, _, axes = weighted_pca(q, w)
    return centroid, axes[::-1].copy()


def frame_with_normal(axes: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Orthonormal rows with ``normal`` last; the tangents follow ``axes`` (Gram-Schmidt).

    Parameters
    ----------
    axes : (d, d) or (m, d, d) float
        Candidate directions, most wanted first (e.g. from :func:`weighted_plane`); a stack of
        m frames at once.
    normal : (d,) or (m, d) float
        Need not be of unit length.

    Returns
    -------
    (d, d) or (m, d, d) float
    """
    axes = np.asarray(axes, dtype=np.float64)
    normal = np.asarray(normal, dtype=np.float64)
    if axes.ndim == 2:
        return frame_with_normal(axes[None], normal[None])[0]
    m, d, _ = axes.shape
    nrm = normal / np.linalg.norm(normal, axis=1)[:, None]
    tang = np.zeros((m, d - 1, d))
    count = np.zeros(m, dtype=np.int64)
    for i in range(d):
        a = axes[:, i].copy()
        for t in range(d - 1):
            has = count > t
            a -= np.where(has, np.einsum("md,md->m", a, tang[:, t]), 0.0)[:, None] * tang[:, t]
        a -= np.einsum("md,md->m", a, nrm)[:, None] * nrm
        size = np.linalg.norm(a, axis=1)
        # A candidate (nearly) in the span of the rows so far is skipped.
        ok = (size > 1e-8) & (count < d - 1)
        rows = np.flatnonzero(ok)
        tang[rows, count[rows]] = a[rows] / size[rows, None]
        count[rows] += 1
    return np.concatenate([tang, nrm[:, None, :]], axis=1)


def normal_rotation(axes: np.ndarray, centroid: np.ndarray | None = None) -> np.ndarray:
    """Rotation whose last row is the normal ``±axes[-1]``, det +1.

    Parameters
    ----------
    axes : (d, d) float
        Orthonormal rows, normal last (see :func:`weighted_plane`).
    centroid : (d,) float, optional
        Weighted centroid of the neighbourhood relative to X. The normal is
        signed so that X lies on its positive side of the centroid: a choice
        made by the data alone, so that a rigid motion of the neighbourhood
        moves the whole solve with it.

    Returns
    -------
    (d, d) float
    """
    rot = axes.copy()
    normal = rot[-1]
    key = -float(centroid @ normal) if centroid is not None else 0.0
    if abs(key) <= 1e-12:  # q is normalised to the unit ball, so this is relative
        # X sits on the centroid's plane: fall back to a fixed convention.
        key = normal[np.argmax(np.abs(normal))]
    if key < 0:
        rot[-1] = -normal
    if np.linalg.det(rot) < 0:
        rot[0] = -rot[0]
    return rot


# -- graphs h = g(t) --------------------------------------------------------------------------


def quadratic_design(t: np.ndarray) -> np.ndarray:
    """Columns 1, t_j, t_j t_l (j <= l) of a quadratic in t.

    Parameters
    ----------
    t : (m, k, p) float
        Tangent coordinates of k points in each of m sets.

    Returns
    -------
    (m, k, 1 + p + p (p + 1) / 2) float
    """
    cols = [np.ones(t.shape[:2])]
    p = t.shape[2]
    cols += [t[..., j] for j in range(p)]
    cols += [t[..., j] * t[..., l] for j in range(p) for l in range(j, p)]
    return np.stack(cols, axis=-1)


def fit_graphs(design: np.ndarray, h: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Batched least squares h ≈ design @ coef over the rows ``use``.

    Parameters
    ----------
    design : (m, k, p) float
        Design matrices, e.g. :func:`quadratic_design` (first column constant).
    h : (m, k, c) float
        Heights (c = codimension).
    use : (m, k) bool

    Returns
    -------
    coef : (m, p, c) float
        A tiny ridge (1e-9 of the trace) keeps near-singular sets finite. Sets
        with fewer than 2 p rows get the mean of h (coefficients beyond the
        constant are 0).
    """
    m, _, n_terms = design.shape
    codim = h.shape[2]
    a = design * use[..., None]
    at = np.swapaxes(a, 1, 2)
    gram = at @ a
    rhs = at @ (h * use[..., None])
    count = use.sum(axis=1)
    enough = count >= 2 * n_terms
    ridge = 1e-9 * np.maximum(np.trace(gram, axis1=1, axis2=2), 1e-300)
    gram = gram + ridge[:, None, None] * np.eye(n_terms)
    coef = np.zeros((m, n_terms, codim))
    if enough.any():
        coef[enough] = np.linalg.solve(gram[enough], rhs[enough])
    few = ~enough
    if few.any():
        coef[few, 0, :] = (h[few] * use[few][..., None]).sum(axis=1) / np.maximum(
            count[few], 1
        )[:, None]
    return coef
