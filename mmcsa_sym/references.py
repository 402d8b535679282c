"""Reference points X_j: spread evenly over the cloud and pulled onto its middle.

The paper (Sect. 4) samples a principal surface (or curve) of the cloud. Here the same goal is
reached in two steps:

1. **Even spread.** Greedy Poisson-disk sampling at ``spacing``: candidates are one point per
   voxel of edge spacing / 4 (the point nearest to its voxel's mean), taken in a seeded random
   order; a candidate is kept if no kept one lies within ``spacing``. No two kept points are
   closer than ``spacing`` and every point of the cloud is within (1 + √d / 4) · spacing of one
   (its voxel's candidate is within a voxel diagonal). The candidates depend on the set of points,
   not their order.
2. **Pull onto the middle.** A few iterations of a local projection along the normal: in the ball
   of radius 2.5 × thickness around X, a local graph (plane or quadratic, the one with the smaller
   residual width, see :mod:`mmcsa_sym.neighbourhoods`) is fitted over the normal cylinder through
   X, and X moves along the local normal to the graph's value at X. A plain weighted mean along
   the normal would be biased inwards on a curved wall by about κ r² / 4 (0.1 d on the paper's
   sphere), the quadratic is not. Only the normal component moves, so the even spacing stays.
   Both sheets of a wall enter the cylinder in equal measure, so the fit is their middle.

Default spacing: 0.7 × the neighbourhood radius (2.5 × thickness, never less than the radius
holding ``min_k`` points) for surfaces, half of it for curves. Spacing = radius would make
consecutive neighbourhoods overlap by half and put every input point inside at least one B_x;
the sheet meshes blend the local models of several references at every vertex, which needs
more overlap (see ``SURFACE_SPACING_FACTOR``). On the paper's plane test (d = 0.02 over
[−0.5, 0.5]², 22.5 % noise) it gives about 200 reference points.
A wall very thin for its size would get very many; the default spacing is then grown to keep at
most ``max_references`` (5000) of them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.errors import InputError
from mmcsa_sym.neighbourhoods import (
    CURVATURE_MIN_POINTS_PER_TERM,
    DEFAULT_SCALE_FACTOR,
    BallSampler,
    check_dim_manifold,
    check_points,
    fit_balls,
    global_thickness,
    k_nearest_distance,
    tree_for,
)
from mmcsa_sym.parallel import n_threads

__all__ = ["auto_references", "poisson_disk"]

PULL_SAMPLE_POINTS = 2048  # points per ball used by the projection (sampled above that)
PULL_POINTS = 1024  # the projection ball holds about this many points ...
PULL_RADIUS_CAP = 4.0  # ... unless that takes more than 4 neighbourhood radii (surfaces)
# A curve reaches PULL_POINTS only over a long arc, along which a quadratic stops holding (a
# helix of radius 1 seen over 4 radii bends by a third of a turn), so its ball stays smaller.
PULL_RADIUS_CAP_CURVE = 1.5
# ... and not beyond PULL_TURN radii of curvature (1/κ, κ the largest principal curvature of
# a fit on the neighbourhood ball): a circle of radius R is a graph over its tangent only
# within R of the tangent point, where it turns vertical.
PULL_TURN = 1.0
CURVE_SPACING_FACTOR = 0.5  # default spacing of curve references, in neighbourhood radii
# Default spacing of surface references, in neighbourhood radii. The sheet meshes blend the
# local models of the references around every vertex (mmcsa_sym.jets); at one radius apart the
# balls barely overlap and a vertex halfway between two references is at the edge of both. On
# a sheet bent at 5 wall thicknesses (3x uneven density, noise 0.15 d) the sparse side's mesh
# came within 0.28 sigma (median) of the truth at 1.0, 0.16 sigma at 0.7, for 2.3x the
# references, and the labels from 99.8 % to 99.96 %.
SURFACE_SPACING_FACTOR = 0.7
VOXELS_PER_SPACING = 4  # candidate voxel edge = spacing / 4
DEFAULT_MAX_REFERENCES = 5000


def poisson_disk(points: Any, spacing: float, *, seed: int = 0) -> np.ndarray:
    """Indices of an evenly spread subset of ``points`` (greedy Poisson-disk sampling).

    Parameters
    ----------
    points : (n, d) float
    spacing : float
        Minimum distance between two chosen points; every point is within
        (1 + √d / 4) · ``spacing`` of a chosen one.
    seed : int
        Seed of the visiting order of the candidates.

    Returns
    -------
    index : (m,) int
        Indices into ``points``, in lexicographic order of the candidates' voxels.
    """
    pts = check_points(points)
    spacing = float(spacing)
    if not (np.isfinite(spacing) and spacing > 0):
        raise InputError(f"spacing: expected a positive number, got {spacing!r}")
    # One candidate per voxel: the point nearest to the voxel's mean, ties broken by the
    # coordinates, so the candidates do not depend on the order of the points.
    cell = VOXELS_PER_SPACING / spacing
    ijk = np.floor((pts - pts.min(axis=0)) * cell).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    if float(np.prod(dims.astype(float))) >= 2.0**62:
        raise InputError(f"spacing: {spacing!r} is too small for the extent of the cloud")
    keys = np.ravel_multi_index(tuple(ijk.T), tuple(dims))
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    n_cells = len(counts)
    means = np.stack(
        [np.bincount(inverse, weights=pts[:, j], minlength=n_cells) for j in range(pts.shape[1])],
        axis=1,
    ) / counts[:, None]
    # In voxel units, rounded: the two points of a two-point voxel are equally far from their
    # mean, and rounding alone would pick one (another one for a translated or scaled copy of
    # the cloud). Equal distances go to the coordinates instead.
    dist = np.round(np.linalg.norm(pts - means[inverse], axis=1) * cell, 9)
    # The first of every voxel in the order (voxel, distance, coordinates): the points at their
    # voxel's least distance (about one per voxel), sorted. A sort of all the points by those
    # five keys gives the same, at the cost of five sorts of every point.
    least = np.full(n_cells, np.inf)
    np.minimum.at(least, inverse, dist)
    at_least = np.flatnonzero(dist == least[inverse])
    order = at_least[np.lexsort((*pts[at_least].T[::-1], inverse[at_least]))]
    first = np.ones(len(order), dtype=bool)
    first[1:] = inverse[order[1:]] != inverse[order[:-1]]
    cand = order[first]  # one per voxel, voxels in lexicographic order (np.unique's order)

    rng = np.random.default_rng(seed)
    visit = rng.permutation(len(cand))
    ctree = cKDTree(pts[cand])
    removed = np.zeros(len(cand), dtype=bool)
    kept = []
    for i in visit:
        if removed[i]:
            continue
        kept.append(i)
        removed[ctree.query_ball_point(pts[cand[i]], spacing)] = True
    return cand[np.sort(np.asarray(kept, dtype=np.intp))]


def auto_references(
    points: Any,
    *,
    spacing: float | None = None,
    thickness: float | None = None,
    dim_manifold: int | None = None,
    tree: cKDTree | None = None,
    n_iter: int = 5,
    seed: int = 0,
    radius_factor: float = DEFAULT_SCALE_FACTOR,
    min_k: int | None = None,
    max_references: int | None = DEFAULT_MAX_REFERENCES,
) -> np.ndarray:
    """Reference points spread evenly over the cloud and lying on its middle surface or curve.

    Parameters
    ----------
    points : (n, d) float
        The cloud, d = 2 or 3.
    spacing : float, optional
        Distance between neighbouring reference points; default the neighbourhood radius
        (see the module notes).
    thickness : float, optional
        Thickness of the wall; default :func:`~mmcsa_sym.neighbourhoods.global_thickness`.
    dim_manifold : {1, 2}, optional
        1 for curves (plane or space), 2 for surfaces; default ``d - 1``.
    tree : cKDTree, optional
        Tree of ``points``, reused if given.
    n_iter : int
        Projection iterations (0: the reference points are data points).
    seed : int
        Seed of the sampling order and of the subsample that large balls are read from.
    radius_factor : float
        Radius of the projection ball / thickness.
    min_k : int, optional
        The projection ball holds at least this many points; default ``8 (d + 1)``, as
        :func:`~mmcsa_sym.neighbourhoods.find_neighbourhoods`.
    max_references : int, optional
        With the default spacing only: if it would give more reference points than this (a wall
        very thin for its size), the spacing grows until it does not. Every reference point costs
        one local solve. ``None``: no limit. An explicit ``spacing`` is always used as given.

    Returns
    -------
    references : (m, d) float
    """
    pts = check_points(points)
    d = pts.shape[1]
    dm = check_dim_manifold(d, dim_manifold)
    tree = tree_for(pts, tree)
    if isinstance(n_iter, bool) or not isinstance(n_iter, int | np.integer) or n_iter < 0:
        raise InputError(f"n_iter: expected a non-negative integer, got {n_iter!r}")
    if not (np.isfinite(radius_factor) and radius_factor > 0):
        raise InputError(f"radius_factor: expected a positive number, got {radius_factor!r}")
    min_k = 8 * (d + 1) if min_k is None else int(min_k)
    if min_k < 1:
        raise InputError(f"min_k: expected a positive integer, got {min_k!r}")
    k = min(min_k, len(pts))
    if thickness is None:
        thickness = global_thickness(pts, tree=tree, dim_manifold=dm, seed=seed)
    thickness = float(thickness)
    if not (np.isfinite(thickness) and thickness >= 0):
        raise InputError(f"thickness: expected a non-negative number, got {thickness!r}")
    radius = radius_factor * thickness
    if max_references is not None and (
        isinstance(max_references, bool)
        or not isinstance(max_references, int | np.integer)
        or max_references < 1
    ):
        raise InputError(f"max_references: expected a positive integer, got {max_references!r}")
    if spacing is None:
        rng = np.random.default_rng(seed)
        probe = pts[rng.choice(len(pts), size=min(len(pts), 256), replace=False)]
        spacing = max(radius, float(np.median(k_nearest_distance(tree, probe, k))))
        if dm == 1:
            # A curve needs few reference points anyway (their count grows as 1/spacing),
            # and labels between references follow the bending sheets better at half the
            # spacing: on the paper's sine and B-spline pairs, 98 % instead of 93 %.
            spacing *= CURVE_SPACING_FACTOR
        else:
            spacing *= SURFACE_SPACING_FACTOR
        if spacing <= 0:
            raise InputError("points: all points coincide, no spacing can be derived")
        chosen = poisson_disk(pts, spacing, seed=seed)
        # The count of a Poisson-disk sample scales as spacing^-dim_manifold.
        while max_references is not None and len(chosen) > max_references:
            spacing *= 1.02 * (len(chosen) / max_references) ** (1.0 / dm)
            chosen = poisson_disk(pts, spacing, seed=seed)
    else:
        spacing = float(spacing)
        if not (np.isfinite(spacing) and spacing > 0):
            raise InputError(f"spacing: expected a positive number, got {spacing!r}")
        chosen = poisson_disk(pts, spacing, seed=seed)

    refs = pts[chosen].copy()
    if n_iter == 0 or len(pts) < 2:
        return refs
    sampler = BallSampler(pts, tree, dim_manifold=dm, n_sample=PULL_SAMPLE_POINTS, seed=seed)
    k0 = min(16, len(pts))
    # Enough points that the height of the fit is precise (about 0.03 d for PULL_POINTS), but no
    # more than PULL_RADIUS_CAP neighbourhood radii, where a quadratic still holds. The radii are
    # set once: the reference points move by about half a wall thickness.
    r_nb = np.maximum(radius, k_nearest_distance(tree, refs, k))
    cap = PULL_RADIUS_CAP if dm == 2 else PULL_RADIUS_CAP_CURVE
    r = np.clip(k_nearest_distance(tree, refs, PULL_POINTS), r_nb, cap * r_nb)
    r_k0 = k_nearest_distance(tree, refs, k0)
    # ... and no more than the wall's radius of curvature, judged by a first fit on the
    # neighbourhood's own ball: a ball of several radii around a tube of a few wall
    # thicknesses holds its whole cross-section, and its quadratic pulls the reference points
    # towards the axis (a tube of radius 5 d: 51 % of the points on the right side, 99 % now).
    # The ball holds enough points for a curvature to be trusted (CURVATURE_MIN_POINTS_PER_TERM
    # per term of the quadratic); with fewer, _local_fit reports none and nothing would bound r.
    n_terms = 1 + dm + dm * (dm + 1) // 2
    r_kappa = np.maximum(r_nb, k_nearest_distance(
        tree, refs, min(CURVATURE_MIN_POINTS_PER_TERM * n_terms, len(pts))))
    kappa = fit_balls(sampler, refs, np.minimum(r_kappa, r), r_k0, k0).curvature
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.fmin(r, np.fmax(r_nb, PULL_TURN / kappa))  # a NaN curvature leaves r as it is
    start = refs.copy()
    for _ in range(n_iter):
        fit = fit_balls(sampler, refs, r, r_k0, k0)
        step = np.einsum("mc,mcd->md", fit.offset, fit.normals)
        refs += step
        # Converged: the first step does nearly all (on a flat wall, exactly all) of the work.
        if np.sqrt(np.mean(np.sum(step**2, axis=1))) < 1e-3 * spacing:
            break
    # A data point of the wall lies within half a slab of its middle, and the middle within
    # half a slab of its nearest data points. A pull further than a slab that ends further
    # than half a slab from every data point followed a wrong normal: the frame ball (twice
    # the pull ball) held a whole narrow cross-section, whose PCA has no normal. Seen on a
    # tube of 3 wall thicknesses: a quarter of the reference points pulled off the wall, some
    # onto its axis, where their balls join both sides of the tube. Such a point stays where
    # it was, a data point. (A stray point chosen as a reference moves further than a slab
    # too, but onto the wall: it is kept there.)
    astray = ((np.linalg.norm(refs - start, axis=1) > thickness)
              & (tree.query(refs, workers=n_threads())[0] > thickness / 2))
    refs[astray] = start[astray]
    return refs
