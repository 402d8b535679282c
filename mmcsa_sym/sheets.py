"""From per-reference target points to consistent sheets and point labels.

Every reference point X_i carries a unit normal n_i and s target points T_ij on its normal line,
one per sheet. The local solver gives each n_i an arbitrary sign and its own component order,
so before the target points can be joined into sheets the normals must agree over the cloud
(:func:`orient_normals`) and the targets must be sorted along them (:func:`order_sheets`).
:func:`label_points` then tells which sheet each input point lies on.

Global sign rule of :func:`orient_normals` (the sheet numbering)
----------------------------------------------------------------
Within one connected component of the reference k-NN graph the signs are propagated along a
minimum spanning tree (Hoppe et al., 1992), which fixes the normals up to one common sign. Sheets
are then numbered along the normal, sheet 0 lowest, so that common sign decides which side is
sheet 0. It is chosen as follows:

1. *Curved or closed wall*: the divergence of the normal field (twice the mean curvature) is
   estimated at every reference point from its neighbours' normals. If its mean, times the RMS
   distance of the component's references from their centroid, is at least ``0.1`` in magnitude,
   the normals are made to diverge (mean divergence > 0): they point away from the centre of
   curvature, and sheet 0 is the inner, concave side, the one facing the centre of curvature
   (the inside of a sphere shell or a tube, the inside of a bowl).
2. *Flat wall* (or one with no inside, such as a saddle, whose mean curvature averages out):
   with a the principal axis of least variance of the points (the cloud's, where given, else
   the references'), signed so that the points' third central moment along a is positive, the
   normals get a positive mean component along a and sheet 0 is the lower side along a. Both
   the axis and its sign move with the points under a rigid motion, so the numbering does not
   change. A cloud symmetric to round-off (third moment 0), or flat to round-off (its spread
   along a below 1e-9 of its size), falls back to the coordinate axis where the mean normal is
   largest, positive.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from mmcsa_sym.geometry import tangent_basis
from mmcsa_sym.parallel import map_blocks

__all__ = [
    "collapsed_sheets",
    "label_points",
    "label_sheets",
    "normal_divergence",
    "order_sheets",
    "orient_normals",
    "sheet_identities",
    "tangent_basis",
    "valid_references",
]

# |mean divergence of n| × rms‖X − c‖ above which a component counts as curved (sign rule 1).
# A sphere gives 2, a tube of radius R and length L about L/(√12 R) + ..., a plane or a
# symmetric saddle about 0.
_DECISIVE_CURVATURE = 0.1


def valid_references(normals: np.ndarray, targets: np.ndarray | None = None) -> np.ndarray:
    """Rows whose normal (and, if given, every target point) is finite.

    Parameters
    ----------
    normals : (m, d) float
    targets : (m, s, d) float, optional

    Returns
    -------
    valid : (m,) bool
    """
    ok = np.isfinite(normals).all(axis=1)
    if targets is not None:
        ok &= np.isfinite(targets).all(axis=(1, 2))
    return ok


def orient_normals(
    references: np.ndarray,
    normals: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    k: int = 8,
    points: np.ndarray | None = None,
    wall: float | None = None,
) -> np.ndarray:
    """Flip normals so that their signs agree over the cloud.

    Signs are propagated breadth-first along a minimum spanning tree of the k-NN graph of the
    references, with edge cost 1 − |a_ij| (plus a tiny distance term that breaks ties between
    parallel normals); a child is flipped when a_child,parent < 0. The agreement a_ij is
    n_i·n_j (Hoppe et al.), except across the wall: where the chord c = X_j − X_i reaches
    further than ``wall`` along both normals (|n_i·c| and |n_j·c| > wall), a_ij compares n_j
    with n_i reflected across the plane bisecting the chord, (n_i − 2 (n_i·e) e)·n_j with
    e = c/‖c‖. The reflection maps any circle or sphere through both points onto itself, so
    a_ij = 1 for two outward normals of one at any angle between them; n_i·n_j reads the far
    side of a narrow tube, whose normal is antiparallel, as flipped. Within the wall (two
    reference points stacked across it, the chord along both normals) n_i·n_j is right and the
    reflection wrong, hence the gate. Every connected component is oriented on its own and
    then given one global sign by the rule in the module docstring.

    Parameters
    ----------
    references : (m, d) float
        Reference points.
    normals : (m, d) float
        Unit normals of arbitrary sign; NaN rows are invalid.
    valid : (m,) bool, optional
        Rows to use; rows with a non-finite normal or reference are always excluded.
    k : int
        Number of neighbours per reference in the graph.
    points : (n, d) float, optional
        The cloud, for the flat-wall rule (a one-component wall only; else the references).
    wall : float, optional
        Width of the wall the references lie in (the estimator passes the slab width); pairs
        further apart than that along both normals are compared by the reflection. ``None``:
        n_i·n_j everywhere.

    Returns
    -------
    oriented : (m, d) float
        The normals with consistent signs; invalid rows are NaN.
    """
    references = np.asarray(references, dtype=float)
    normals = np.asarray(normals, dtype=float)
    if references.shape != normals.shape or references.ndim != 2:
        raise ValueError(
            f"orient_normals: references {references.shape} and normals {normals.shape} "
            "must both be (m, d)"
        )
    ok = np.isfinite(normals).all(axis=1) & np.isfinite(references).all(axis=1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    out = np.full_like(normals, np.nan)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out
    X = references[idx]
    N = normals[idx] / np.linalg.norm(normals[idx], axis=1, keepdims=True)
    mv = len(idx)

    sign = np.ones(mv)
    if mv > 1:
        kq = min(k, mv - 1) + 1
        dist, nb = cKDTree(X).query(X, k=kq)
        rows = np.repeat(np.arange(mv), kq - 1)
        cols = nb[:, 1:].ravel()
        dist = dist[:, 1:].ravel()
        scale = max(np.median(dist), np.finfo(float).tiny)
        agree = _agreement(N[rows], N[cols], X[cols] - X[rows], wall)
        cost = 1.0 - np.abs(agree)
        # The distance term only orders parallel normals (nearest first); the floor keeps zero-cost
        # edges, which csgraph would treat as missing.
        cost = np.maximum(cost, 0.0) + 1e-6 * dist / scale + 1e-12
        graph = coo_matrix((cost, (rows, cols)), shape=(mv, mv)).tocsr()
        graph = graph.maximum(graph.T)
        tree = minimum_spanning_tree(graph)
        tree = tree + tree.T
        n_comp, comp = connected_components(tree, directed=False)
        for c in range(n_comp):
            root = int(np.flatnonzero(comp == c)[0])
            order, pred = breadth_first_order(tree, root, directed=False, return_predecessors=True)
            children = order[1:]
            parents = pred[children]
            flip = _agreement(N[children], N[parents], X[children] - X[parents], wall) < 0
            # Parents come before children in BFS order, so one pass settles every sign.
            s = sign.tolist()
            for child, parent, f in zip(children.tolist(), parents.tolist(),
                                        flip.tolist(), strict=True):
                s[child] = -s[parent] if f else s[parent]
            sign = np.asarray(s)
    else:
        comp = np.zeros(1, dtype=int)
        n_comp = 1
    N *= sign[:, None]

    cloud = points if (points is not None and n_comp == 1) else None
    for c in range(n_comp):
        members = comp == c
        N[members] *= _global_sign(X[members], N[members], cloud, k)
    out[idx] = N
    return out


def _agreement(n_i: np.ndarray, n_j: np.ndarray, chord: np.ndarray,
               wall: float | None) -> np.ndarray:
    """(k,) float: the sign agreement of :func:`orient_normals` for rows of unit normals and
    chords X_j − X_i."""
    dot = np.einsum("ij,ij->i", n_i, n_j)
    if wall is None:
        return dot
    a = np.einsum("ij,ij->i", n_i, chord)
    b = np.einsum("ij,ij->i", n_j, chord)
    across = (np.abs(a) > wall) & (np.abs(b) > wall)
    length2 = np.maximum(np.einsum("ij,ij->i", chord, chord), np.finfo(float).tiny)
    return np.where(across, dot - 2 * a * b / length2, dot)


def normal_divergence(X: np.ndarray, N: np.ndarray, k: int = 8) -> np.ndarray:
    """Divergence of a consistently oriented normal field at every point (2 H in 3-D).

    The tangent part of N_j − N_i over the k nearest neighbours j of X_i is fitted as a linear
    map S of the tangent offsets (the shape operator); its trace is the divergence.

    Parameters
    ----------
    X : (m, d) float
    N : (m, d) float
        Consistently oriented unit normals.

    Returns
    -------
    (m,) float
        NaN where there are too few neighbours.
    """
    m, d = X.shape
    q = d - 1
    out = np.full(m, np.nan)
    kk = min(k, m - 1)
    if kk < q:
        return out
    _, nb = cKDTree(X).query(X, k=kk + 1)
    nb = nb[:, 1:]
    B = tangent_basis(N)
    T = np.einsum("iqd,ikd->ikq", B, X[nb] - X[:, None, :])
    Y = np.einsum("iqd,ikd->ikq", B, N[nb] - N[:, None, :])
    TT = np.einsum("ikp,ikq->ipq", T, T)
    TY = np.einsum("ikp,ikq->ipq", T, Y)
    scale = np.maximum(np.einsum("ipp->i", TT), np.finfo(float).tiny)
    S = np.linalg.solve(TT + 1e-12 * scale[:, None, None] * np.eye(q), TY)
    return np.einsum("ipp->i", S)


def _global_sign(X: np.ndarray, N: np.ndarray, points: np.ndarray | None = None,
                 k: int = 8) -> float:
    """+1 or −1: the sign rule of the module docstring for one consistently oriented component."""
    rel = X - X.mean(axis=0)
    rms = np.sqrt(np.mean(np.einsum("ij,ij->i", rel, rel)))
    if rms > 0 and len(X) > X.shape[1]:
        div = normal_divergence(X, N, k)
        curvature = np.nanmean(div) * rms if np.isfinite(div).any() else 0.0
        if abs(curvature) >= _DECISIVE_CURVATURE:
            return 1.0 if curvature > 0 else -1.0
    cloud = X if points is None else np.asarray(points, dtype=float)
    cloud = cloud[np.isfinite(cloud).all(axis=1)]
    centred = cloud - cloud.mean(axis=0)
    if len(cloud) > cloud.shape[1]:
        _, vec = np.linalg.eigh(centred.T @ centred)
        axis = vec[:, 0]
        along = centred @ axis
        m3 = np.mean(along**3)
        spread = np.mean(along**2)
        scale = spread**1.5
        # A cloud flat to round-off has no third moment: ``along`` is then rounding noise of
        # the eigenvector, whose m3 against its own scale is random (and changes with LAPACK).
        flat = spread <= (1e-9**2) * np.mean(np.einsum("ij,ij->i", centred, centred))
        if not flat and abs(m3) > 1e-9 * scale:
            axis = axis if m3 > 0 else -axis
            return 1.0 if N.mean(axis=0) @ axis >= 0 else -1.0
    mean = N.mean(axis=0)
    a = int(np.argmax(np.abs(mean)))
    return -1.0 if mean[a] < 0 else 1.0


def collapsed_sheets(
    references: np.ndarray,
    normals: np.ndarray,
    targets: np.ndarray,
    slab: np.ndarray,
    *,
    k: int = 6,
    ratio: float = 0.25,
) -> np.ndarray:
    """Reference points whose sheets collapsed onto each other where their neighbours' do not.

    Where one side of the wall is thinly scanned in a ball (a corner of the scan, a sparse
    side), the product objective has a minimum with two sheets on the dense side: every point
    of the dense side is then near a sheet, and the few of the other side pay little. Its
    targets are a few hundredths of the wall apart, its labels put dense-side points on the
    other sheet, and a mesh built on them crosses the wall. Such a reference point is told
    apart from a wall that really thins or merges by its neighbours and by its own slab (the
    width of its ball's points across the wall: the wall plus about 3.3 σ, whatever the model
    made of them). It is collapsed where

    * its smallest gap between adjacent sheets is below ``ratio`` times the median smallest
      gap g of its ``k`` nearest valid reference points (a wall thinning linearly by 2x across
      a ball changes g by a few per cent between neighbours, far from the factor 4);
    * g is a wall, not noise: at least half the neighbours' median slab width W per gap (a
      merged wall has g ≈ 0);
    * its own slab still holds that wall: it is at least W − g/2 wide (W − g is the noise
      part). Where the wall merges, the models next to the last resolved ones have a slab of
      noise only, and are left alone.

    Parameters
    ----------
    references : (m, d) float
    normals : (m, d) float
        NaN rows are invalid.
    targets : (m, s, d) float
    slab : (m,) float
        Slab width at every reference point (:attr:`Neighbourhoods.thickness`).
    k : int
    ratio : float

    Returns
    -------
    (m,) bool
    """
    m, s = targets.shape[:2]
    out = np.zeros(m, dtype=bool)
    ok = valid_references(normals, targets)
    if s < 2 or np.count_nonzero(ok) <= k:
        return out
    h = np.einsum("msd,md->ms", targets - references[:, None, :], np.nan_to_num(normals))
    gap = np.full(m, np.nan)
    gap[ok] = np.diff(np.sort(h[ok], axis=1), axis=1).min(axis=1)
    idx = np.flatnonzero(ok)
    _, nb = cKDTree(references[idx]).query(references[idx], k=k + 1)
    around = np.median(gap[idx][nb[:, 1:]], axis=1)  # itself excluded
    width = np.median(slab[idx][nb[:, 1:]], axis=1)
    wall = (around >= 0.5 * width / (s - 1)) & (slab[idx] >= width - 0.5 * around)
    out[idx] = wall & (gap[idx] < ratio * around)
    return out


def order_sheets(targets: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sort the targets of every reference along its normal, so sheet 0 is lowest everywhere.

    Parameters
    ----------
    targets : (m, s, d) float
        Target points T_ij on the normal line of reference i.
    normals : (m, d) float
        Consistently oriented unit normals (see :func:`orient_normals`).

    Returns
    -------
    targets_sorted : (m, s, d) float
        ``targets_sorted[i, j]`` is the j-th lowest target of reference i along n_i. A row with a
        non-finite normal or any non-finite target is all NaN: with one sheet missing the
        others cannot be assigned a sheet index reliably.
    order : (m, s) int
        ``targets_sorted[i] == targets[i, order[i]]`` on valid rows; the identity on NaN rows.
    """
    targets = np.asarray(targets, dtype=float)
    normals = np.asarray(normals, dtype=float)
    if targets.ndim != 3 or normals.shape != (targets.shape[0], targets.shape[2]):
        raise ValueError(
            f"order_sheets: targets {targets.shape} must be (m, s, d) and normals "
            f"{normals.shape} (m, d)"
        )
    s = targets.shape[1]
    ok = valid_references(normals, targets)
    height = np.einsum("isd,id->is", np.where(ok[:, None, None], targets, 0.0),
                       np.where(ok[:, None], normals, 0.0))
    order = np.argsort(height, axis=1, kind="stable")
    order[~ok] = np.arange(s)
    out = np.take_along_axis(targets, order[:, :, None], axis=1)
    out[~ok] = np.nan
    return out, order


def sheet_identities(
    references: np.ndarray,
    normals: np.ndarray,
    targets: np.ndarray,
    n_sheets: np.ndarray | None = None,
    *,
    k: int = 4,
) -> np.ndarray:
    """Ordered targets with one sheet index per sheet over the whole cloud, whatever s_i.

    The one ordering path of fixed models and ``model="auto"``. The base number of sheets b
    is the most frequent s_i among the valid rows (ties: the smaller). A row with s_i = b is
    sorted along its normal (:func:`order_sheets`): sheet 0 lowest. A row with another s_i
    keeps the indices of the base sheets it shares by position along its normal: the heights
    of the base sheets on its normal line are predicted from its ``k`` nearest base rows (the
    median over them of where the row's normal line meets the plane through T_j normal to
    the base row's normal), and its own sorted sheets are matched to them by the
    order-preserving assignment of least total height difference (sheets do not cross, so
    the order along the normal is kept; ties go to the lower indices). With s_i < b the base
    sheets left over are NaN in the row (where a two-sheet wall merges into one, the merged
    sheet continues the nearer side); with s_i > b the extra sheets get the indices b, b + 1,
    ... in their order along the normal (a local third layer is sheet b wherever it appears).
    With every s_i equal this is :func:`order_sheets`, bit for bit.

    Parameters
    ----------
    references : (m, d) float
    normals : (m, d) float
        Consistently oriented unit normals (NaN rows invalid).
    targets : (m, S, d) float
        Row i holds its s_i targets first (any order), NaN after.
    n_sheets : (m,) int, optional
        s_i; default S everywhere.
    k : int
        Base rows that predict the base sheets' heights at another row.

    Returns
    -------
    (m, S', d) float
        S' = b + the largest number of extra sheets; rows with a NaN among their first s_i
        targets or a NaN normal are all NaN.
    """
    targets = np.asarray(targets, dtype=float)
    normals = np.asarray(normals, dtype=float)
    m, top, d = targets.shape
    if n_sheets is None:
        return order_sheets(targets, normals)[0]
    n_sheets = np.minimum(np.asarray(n_sheets, dtype=np.int64), top)
    ordered = np.full_like(targets, np.nan)
    valid = np.isfinite(normals).all(axis=1)
    for s in np.unique(n_sheets):
        rows = np.flatnonzero(n_sheets == s)
        ordered[rows, :s] = order_sheets(targets[rows, :s], normals[rows])[0]
        valid[rows] &= np.isfinite(ordered[rows, :s]).all(axis=(1, 2))
    if valid.any():
        counts = np.bincount(n_sheets[valid])
        base = int(np.argmax(counts))
    else:
        base = int(n_sheets.max(initial=1))
    if np.all(n_sheets[valid] == base):
        return ordered[:, :base] if valid.any() else ordered
    extra = int(max(0, (n_sheets[valid] - base).max(initial=0)))
    out = np.full((m, base + extra, d), np.nan)
    is_base = valid & (n_sheets == base)
    out[is_base, :base] = ordered[is_base, :base]
    rows = np.flatnonzero(valid & (n_sheets != base))
    base_rows = np.flatnonzero(is_base)
    if rows.size == 0 or base_rows.size == 0:
        for i in rows:  # no base row to match: in order from sheet 0
            out[i, : n_sheets[i]] = ordered[i, : n_sheets[i]]
        return out
    kk = min(k, base_rows.size)
    _, nb = cKDTree(references[base_rows]).query(references[rows], k=kk)
    nb = base_rows[np.asarray(nb).reshape(len(rows), kk)]
    # Heights of the base sheets on each row's normal line: where the line X_i + t n_i meets
    # the tangent plane of the base row's sheet (through its target, normal to its normal),
    # so that a row whose normal is tilted does not see a lateral offset as a height.
    nn = normals[nb]  # (r, k, d)
    along = np.einsum("rksd,rkd->rks", out[nb, :base] - references[rows, None, None, :], nn)
    cos = np.einsum("rkd,rd->rk", nn, normals[rows])
    pred = np.median(along / cos[:, :, None], axis=1)
    for a, i in enumerate(rows):
        s = int(n_sheets[i])
        own = (ordered[i, :s] - references[i]) @ normals[i]
        if s < base:  # which base sheets the row has
            pick = min(itertools.combinations(range(base), s),
                       key=lambda c: float(np.sum(np.abs(own - pred[a, list(c)]))))
            out[i, list(pick)] = ordered[i, :s]
        else:  # which of the row's sheets are the base ones
            pick = min(itertools.combinations(range(s), base),
                       key=lambda c: float(np.sum(np.abs(own[list(c)] - pred[a]))))
            rest = [j for j in range(s) if j not in pick]
            out[i, :base] = ordered[i, list(pick)]
            out[i, base: base + len(rest)] = ordered[i, rest]
    return out


def label_sheets(
    points: np.ndarray,
    references: np.ndarray,
    normals: np.ndarray,
    targets: np.ndarray,
    **label_opts,
) -> np.ndarray:
    """Labels on targets whose rows may lack some sheets (:func:`sheet_identities`).

    The rows are grouped by the sheets they have; every group labels the points with
    :func:`label_points` on its own sheets, and every point takes the label (a sheet index
    of the whole cloud) of the group whose nearest valid reference point is nearest to it.
    With every row having every sheet this is :func:`label_points`.

    Parameters
    ----------
    points : (n, d) float
    references : (m, d) float
    normals : (m, d) float
    targets : (m, S, d) float
        NaN in the sheets a row lacks.
    **label_opts
        Passed to :func:`label_points`.

    Returns
    -------
    labels : (n,) int
        Sheet index, -1 where undecided.
    """
    targets = np.asarray(targets, dtype=float)
    have = np.isfinite(targets).all(axis=2) & np.isfinite(normals).all(axis=1)[:, None]
    patterns = np.unique(have[have.any(axis=1)], axis=0)
    if len(patterns) <= 1:
        return label_points(points, references, normals, targets, **label_opts)
    n = len(points)
    labels = np.full(n, -1, dtype=int)
    best = np.full(n, np.inf)
    for pattern in patterns:
        rows = np.flatnonzero((have == pattern).all(axis=1))
        sheets = np.flatnonzero(pattern)
        lab = label_points(points, references[rows], normals[rows],
                           targets[rows][:, sheets], **label_opts)  # fmt: skip
        dist, _ = cKDTree(references[rows]).query(points)
        nearer = dist < best
        labels[nearer] = np.where(lab[nearer] >= 0, sheets[np.maximum(lab[nearer], 0)], -1)
        best[nearer] = dist[nearer]
    return labels


def label_points(
    points: np.ndarray,
    references: np.ndarray,
    normals: np.ndarray,
    targets: np.ndarray,
    *,
    k: int = 4,
    margin: float = 0.02,
    max_distance: float | None = None,
    curvature: bool = True,
    tree: cKDTree | None = None,
    chunk: int = 1 << 14,
) -> np.ndarray:
    """Index of the sheet every point lies on, −1 where undecided.

    For each point P and each of its k nearest valid references i, the height of P above sheet j
    is h_ij = (P − T_ij)·n_i − f_ij(t), where t are P's coordinates in the tangent space of n_i and
    f_ij is a quadratic (a·t + tᵀQt/2) fitted to the targets of sheet j at the neighbouring
    references; it corrects the tangent-plane height for the sheet's slope and curvature away from
    the reference (``curvature=False`` uses f_ij = 0). The |h_ij| are blended over the k references
    with inverse-distance weights and P gets the sheet of the smallest blend.

    Parameters
    ----------
    points : (n, d) float
        Points to label.
    references : (m, d) float
    normals : (m, d) float
        Consistently oriented unit normals; NaN rows are skipped.
    targets : (m, s, d) float
        Ordered targets (see :func:`order_sheets`); rows with any NaN are skipped.
    k : int
        Number of references blended per point.
    margin : float
        A point is undecided (−1) when the two smallest blended distances D1 ≤ D2 satisfy
        D2 − D1 < margin·D2, i.e. it lies about midway between two sheets.
    max_distance : float, optional
        A point whose nearest valid reference is farther is undecided (−1). The default is
        3·(median nearest-neighbour spacing of the references) + 3·(median largest offset of a
        target from its reference), which covers a point cloud about as thick as the sheets'
        spread plus its noise.
    curvature : bool
        Apply the second-order correction f_ij. Needs at least 3·(number of coefficients)
        valid references; otherwise it is skipped.
    tree : cKDTree, optional
        A tree over the valid references ``references[valid_references(normals, targets)]`` (in
        that order), to reuse one already built; built when None.
    chunk : int
        Points processed at a time, one block of the workers each (bounds the memory used;
        blocks this small keep their temporaries in cache, which two workers sharing the
        memory bus need).

    Returns
    -------
    labels : (n,) int
        Sheet index in 0..s−1, or −1.
    """
    points = np.asarray(points, dtype=float)
    references = np.asarray(references, dtype=float)
    normals = np.asarray(normals, dtype=float)
    targets = np.asarray(targets, dtype=float)
    if targets.ndim != 3 or references.shape != normals.shape or \
            targets.shape[0] != len(references) or targets.shape[2] != references.shape[1]:
        raise ValueError(
            f"label_points: references {references.shape}, normals {normals.shape} and targets "
            f"{targets.shape} must be (m, d), (m, d) and (m, s, d)"
        )
    if points.ndim != 2 or points.shape[1] != references.shape[1]:
        raise ValueError(
            f"label_points: points {points.shape} must be (n, {references.shape[1]})"
        )
    n = len(points)
    labels = np.full(n, -1, dtype=int)
    ok = valid_references(normals, targets) & np.isfinite(references).all(axis=1)
    X, N, T = references[ok], normals[ok], targets[ok]
    mv, s, d = T.shape
    if mv == 0 or n == 0:
        return labels
    if tree is None:
        tree = cKDTree(X)
    elif tree.n != mv:
        raise ValueError(
            f"label_points: tree holds {tree.n} points but there are {mv} valid references; "
            "build it on references[valid_references(normals, targets)]"
        )
    if max_distance is None:
        spacing = np.median(tree.query(X, k=2)[0][:, 1]) if mv > 1 else 0.0
        offset = np.median(np.abs(np.einsum("isd,id->is", T - X[:, None, :], N)).max(axis=1))
        max_distance = 3.0 * spacing + 3.0 * offset
        if max_distance <= 0:
            max_distance = np.inf
    k = min(k, mv)

    basis = tangent_basis(N) if d > 1 else np.zeros((mv, 0, d))
    level = np.einsum("isd,id->is", T, N)  # T_ij·n_i
    coef = _sheet_jets(tree, X, N, T, basis) if curvature else None

    def block(sl: slice) -> np.ndarray:
        P = points[sl]
        finite = np.isfinite(P).all(axis=1)
        P = np.where(finite[:, None], P, X[0])  # placeholder rows, labelled −1 below
        dist, nb = tree.query(P, k=k)
        if k == 1:
            dist, nb = dist[:, None], nb[:, None]
        h = np.einsum("cd,ckd->ck", P, N[nb])[:, :, None] - level[nb]  # (c, k, s)
        if coef is not None:
            t = np.einsum("ckqd,ckd->ckq", basis[nb], P[:, None, :] - X[nb])
            h -= np.einsum("ckp,cksp->cks", _jet_features(t), coef[nb])
        w = 1.0 / np.maximum(dist, 1e-12 * max(max_distance, 1e-300))
        blend = np.einsum("ck,cks->cs", w, np.abs(h)) / w.sum(axis=1, keepdims=True)
        lab = np.argmin(blend, axis=1)
        if s > 1:
            two = np.partition(blend, 1, axis=1)[:, :2]
            lab[two[:, 1] - two[:, 0] < margin * two[:, 1]] = -1
        lab[(dist[:, 0] > max_distance) | ~finite] = -1
        return lab

    return np.concatenate([labels[:0], *map_blocks(block, n, chunk)])


def _jet_features(t: np.ndarray) -> np.ndarray:
    """Monomials of f(t) = a·t + tᵀQt/2: (..., q) tangent coordinates -> (..., p) features."""
    if t.shape[-1] == 1:
        u = t[..., 0]
        return np.stack([u, u * u / 2], axis=-1)
    u, v = t[..., 0], t[..., 1]
    return np.stack([u, v, u * u / 2, u * v, v * v / 2], axis=-1)


def _sheet_jets(tree: cKDTree, X: np.ndarray, N: np.ndarray, T: np.ndarray,
                basis: np.ndarray) -> np.ndarray | None:
    """Least-squares jets of every sheet at every reference, (m, s, p), or None if too few.

    The jet of sheet j at reference i expresses the targets T_i'j of the neighbouring references i'
    as heights over the tangent plane through T_ij: (T_i'j − T_ij)·n_i ≈ f_ij(t_i'j).
    """
    mv, _, d = T.shape
    p = 2 if d == 2 else 5
    kn = 3 * p
    if mv < kn + 1:
        return None
    _, nb = tree.query(X, k=kn + 1)
    nb = nb[:, 1:]
    rel = T[nb] - T[:, None, :, :]  # (m, kn, s, d)
    height = np.einsum("iksd,id->iks", rel, N)
    t = np.einsum("iqd,iksd->iksq", basis, rel)
    A = _jet_features(t)  # (m, kn, s, p)
    A = np.moveaxis(A, 2, 1)  # (m, s, kn, p)
    y = np.moveaxis(height, 2, 1)[..., None]  # (m, s, kn, 1)
    # Scale columns so pinv's cut-off is relative to the data, not to the units.
    col = np.sqrt(np.mean(A * A, axis=2, keepdims=True))
    col = np.where(col > 0, col, 1.0)
    sol = np.linalg.pinv(A / col, rcond=1e-8) @ y
    return sol[..., 0] / col[:, :, 0, :]
