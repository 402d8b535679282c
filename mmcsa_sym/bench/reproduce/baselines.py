"""Baselines for the Fig. 19 comparison: boundary approximation and a per-ball 2-cluster split.

Both work on the same balls B_x as MMSA (same reference points, same radii) and return target
points on the normal line of every reference, ordered along a consistently oriented normal, so
that they are scored and fitted exactly like the MMSA targets.

``boundary_targets``
    The two outer envelopes of the cloud (the paper's Fig. 1a, "boundary approximation similar
    to [29]"): the heights of the ball's points along a local PCA normal, measured from the plane
    through the ball's centroid, and their ``quantile`` and ``1 - quantile`` quantiles (a robust
    minimum and maximum) as the lower and upper targets. The normal is the PCA normal of the
    ball of twice the radius: the PCA of one two-sheet ball tilts by the lateral offset of the
    two sheets' samples, and a tilted plane would count the ball's rim as thickness.
``cluster_targets``
    What a practitioner tries first: split the heights along the local PCA normal into s groups
    by 1-D k-means, fit a plane (a line for plane curves) to each group by least squares, and
    take its intersection with the normal line as the target.

MPA, the third method of Fig. 19, is the estimator with the built-in ``mpa-surface`` model.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.errors import InputError
from mmcsa_sym.sheets import order_sheets, orient_normals

__all__ = ["BOUNDARY_QUANTILE", "boundary_targets", "cluster_targets", "kmeans_1d"]

#: Quantile of the heights taken as the envelope: 1 % of the ball's points may lie beyond it.
BOUNDARY_QUANTILE = 0.01


def _balls(
    points: np.ndarray, references: np.ndarray, radius: float | np.ndarray
) -> list[np.ndarray]:
    pts = np.asarray(points, dtype=float)
    refs = np.asarray(references, dtype=float)
    if pts.ndim != 2 or refs.ndim != 2 or refs.shape[1] != pts.shape[1]:
        raise InputError(
            f"references: expected an (m, {pts.shape[1]}) array like points, got {refs.shape}"
        )
    radii = np.broadcast_to(np.asarray(radius, dtype=float), (len(refs),))
    if not np.all(np.isfinite(radii) & (radii > 0)):
        raise InputError("radius: expected finite positive radii")
    tree = cKDTree(pts)
    return [np.asarray(tree.query_ball_point(x, r), dtype=int) for x, r in zip(refs, radii,
                                                                              strict=True)]


def _frame(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA of centred-at-X points q (k, d): (normal (d,), tangents (d-1, d), centroid (d,))."""
    c = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - c, full_matrices=False)
    return vt[-1], vt[:-1], c


def _finish(
    references: np.ndarray, normals: np.ndarray, targets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    normals = orient_normals(references, normals)
    targets, _ = order_sheets(targets, normals)
    return targets, normals


def kmeans_1d(h: np.ndarray, k: int, *, max_iter: int = 100) -> np.ndarray:
    """Lloyd's k-means on a line, started at the (j + 1/2)/k quantiles; deterministic.

    Parameters
    ----------
    h : (p,) float
    k : int

    Returns
    -------
    labels : (p,) int
        Group of every value, groups numbered by increasing centre.
    """
    h = np.asarray(h, dtype=float)
    centres = np.quantile(h, (np.arange(k) + 0.5) / k)
    labels = np.zeros(len(h), dtype=int)
    for it in range(max_iter):
        # On a line the nearest centre is found from the midpoints between sorted centres.
        new = np.searchsorted(0.5 * (centres[1:] + centres[:-1]), h)
        if it and np.array_equal(new, labels):
            break
        labels = new
        for j in range(k):
            if np.any(labels == j):
                centres[j] = h[labels == j].mean()
        centres = np.sort(centres)
    return labels


def boundary_targets(
    points: np.ndarray,
    references: np.ndarray,
    radius: float | np.ndarray,
    *,
    quantile: float = BOUNDARY_QUANTILE,
) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper envelope of the cloud on the normal line of every reference point.

    Parameters
    ----------
    points : (n, d) float
    references : (m, d) float
    radius : float or (m,) float
        Radius of every ball.
    quantile : float
        The envelopes are the ``quantile`` and ``1 - quantile`` quantiles of the heights.

    Returns
    -------
    targets : (m, 2, d) float
        Ordered along ``normals`` (sheet 0 lowest); NaN where a ball holds fewer than d + 1 points.
    normals : (m, d) float
        Consistently oriented local PCA normals.
    """
    if not 0.0 <= quantile < 0.5:
        raise InputError(f"quantile: expected a number in [0, 0.5), got {quantile!r}")
    pts = np.asarray(points, dtype=float)
    refs = np.asarray(references, dtype=float)
    d = pts.shape[1]
    targets = np.full((len(refs), 2, d), np.nan)
    normals = np.full((len(refs), d), np.nan)
    wide = _balls(pts, refs, 2.0 * np.asarray(radius, dtype=float))
    for i, idx in enumerate(_balls(pts, refs, radius)):
        if len(idx) <= d:
            continue
        q = pts[idx] - refs[i]
        n, _, _ = _frame(pts[wide[i]] - refs[i])
        c = q.mean(axis=0)
        h = (q - c) @ n
        lo, hi = np.quantile(h, [quantile, 1.0 - quantile])
        base = c @ n
        targets[i, 0] = refs[i] + (base + lo) * n
        targets[i, 1] = refs[i] + (base + hi) * n
        normals[i] = n
    return _finish(refs, normals, targets)


def cluster_targets(
    points: np.ndarray,
    references: np.ndarray,
    radius: float | np.ndarray,
    *,
    n_sheets: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Per ball: 1-D k-means of the heights along the PCA normal, then a plane fit per group.

    Parameters
    ----------
    points : (n, d) float
        Plane curves (d = 2, a line per group) or surfaces (d = 3, a plane per group).
    references : (m, d) float
    radius : float or (m,) float
    n_sheets : int
        Number of groups s.

    Returns
    -------
    targets : (m, s, d) float
        Where the plane of group j meets the normal line of the reference, ordered along
        ``normals``; NaN where a group holds fewer than d points.
    normals : (m, d) float
        Consistently oriented local PCA normals.
    """
    if not (isinstance(n_sheets, int) and n_sheets >= 1):
        raise InputError(f"n_sheets: expected a positive integer, got {n_sheets!r}")
    pts = np.asarray(points, dtype=float)
    refs = np.asarray(references, dtype=float)
    d = pts.shape[1]
    targets = np.full((len(refs), n_sheets, d), np.nan)
    normals = np.full((len(refs), d), np.nan)
    for i, idx in enumerate(_balls(pts, refs, radius)):
        if len(idx) < n_sheets * d:
            continue
        q = pts[idx] - refs[i]
        n, tang, _ = _frame(q)
        h = q @ n
        t = q @ tang.T
        groups = kmeans_1d(h, n_sheets)
        row = np.full((n_sheets, d), np.nan)
        for j in range(n_sheets):
            m = groups == j
            if np.count_nonzero(m) < d:
                break
            # h = c + a . t by least squares; c is the height where the plane meets the normal.
            design = np.column_stack([np.ones(np.count_nonzero(m)), t[m]])
            coef, *_ = np.linalg.lstsq(design, h[m], rcond=None)
            row[j] = refs[i] + coef[0] * n
        else:
            targets[i] = row
            normals[i] = n
    return _finish(refs, normals, targets)
