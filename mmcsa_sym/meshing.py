"""A triangle mesh (or ordered polyline) of every sheet, for walls of any shape.

Method
------
1. The *middle surface* of the wall is the zero set of an implicit function
   f(Q) = (Q − X_i)·n_i − m_i(t), blended over the reference points near Q as in moving least
   squares (:class:`~mmcsa_sym.jets.SheetJets`), where m_i is the mean of the sheets' jets at
   X_i. The normals are oriented consistently over the cloud, so f has one sign on each side of
   the wall, for open patches, closed shells and walls that fold over alike.
2. f is sampled on a regular grid of spacing h (the vertex spacing), only at the nodes near the
   data, and contoured by marching cubes (scikit-image, Lewiner's topologically consistent
   variant) with a mask that keeps the cubes within a distance τ of an input point. The mask is
   what trims an open wall at its border and keeps holes in the data open; a closed shell stays
   closed. The grid is processed in blocks (so memory follows the wall's area, not its bounding
   box), and the blocks' meshes are welded on their shared faces.
3. Every sheet is the middle mesh moved along the blended normal by the sheet's blended offset,
   so all sheets share one connectivity, no face joins two sides of the wall, and every vertex
   gets the sheet's normal, the thickness to the next sheet and its standard error.

In 2-D the same implicit function is contoured by marching squares
(:func:`skimage.measure.find_contours`), which returns ordered polylines, closed where the
curve closes.

Why this and not a point-cloud mesher: ball pivoting or Poisson reconstruction (Open3D, MIT,
about 400 MB installed; pymeshlab, GPL-3) mesh the *points*, so on a mixed cloud they join the
two sides or mesh the noise, and Poisson closes open walls unless trimmed by density. Meshing
the reference points' own graph gives one vertex per reference point, far coarser than half a
wall thickness, and its triangulation is not guaranteed manifold. The implicit function here
already exists (it is the method's own local models), marching cubes guarantees a manifold,
closed-where-closed mesh, and scikit-image (BSD-3, about 55 MB with its dependencies) is small.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from mmcsa_sym.jets import SheetJets
from mmcsa_sym.parallel import map_each, n_threads

__all__ = [
    "MAX_CELLS",
    "MiddleMesh",
    "boundary_loops",
    "edge_counts",
    "euler_characteristic",
    "grid_spacing",
    "large_components",
    "mesh_middle",
    "middle_jets",
]

# Largest number of grid cells along the cloud's longest side.
MAX_CELLS = 4096
# Cubes per block side: small blocks follow the wall closely, so few nodes far from it are
# enumerated.
_BLOCK = 16
# Nodes whose nearest-reference estimate of f is within this many grid spacings get the full
# blend. A cube that the surface crosses has its corners within √3·h of it, and the nearest
# reference's own jet is within about h of the blend, so 3h keeps every such corner.
_NEAR = 3.0
# Cubes per side of the sub-blocks that are tested as a whole before their nodes are.
_SUB = 4
# Components of the contour with fewer faces than this share of the largest are dropped: they
# are slivers where the mask cuts the zero set of f just beyond the data.
_MIN_COMPONENT_SHARE = 0.01


@dataclass(frozen=True)
class MiddleMesh:
    """The middle surface (or curve) of the wall.

    Attributes
    ----------
    vertices : (p, d) float
    faces : (f, 3) int, or (e, 2) int segments in 2-D
    closed : tuple of bool
        2-D: one flag per polyline piece (``pieces``); 3-D: empty.
    pieces : tuple of (start, stop)
        2-D: vertex ranges of the ordered polylines; 3-D: empty.
    """

    vertices: np.ndarray
    faces: np.ndarray
    closed: tuple = ()
    pieces: tuple = ()


def middle_jets(jets: SheetJets) -> SheetJets:
    """One jet per reference point for the middle of the wall: the mean of its sheets' jets.

    Where a sheet is missing at a reference point the mean runs over the sheets present, and the
    constant term is the reference point's own height (0), since reference points lie on the
    middle surface.
    """
    valid = jets.valid
    have = valid.any(axis=1)
    coef = np.where(valid[:, :, None], jets.coef, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        coef /= valid.sum(axis=1)[:, None]
    full = valid.all(axis=1)
    coef[~full, 0] = 0.0
    coef[~have] = np.nan
    cov = np.zeros((*coef.shape, coef.shape[1]))
    return SheetJets(references=jets.references, normals=jets.normals, basis=jets.basis,
                     coef=coef[:, None, :], cov=cov[:, None], sigma=np.zeros((len(coef), 1)),
                     count=jets.count.sum(axis=1, keepdims=True), radius=jets.radius,
                     k=jets.k)


def _implicit(mid: SheetJets, nodes: np.ndarray) -> np.ndarray:
    """f at the nodes: signed height above the middle surface (NaN where no jet is near)."""
    return -mid.blend(nodes, full=False)["offset"][:, 0]


def grid_spacing(points: np.ndarray, spacing: float) -> float:
    """The grid spacing actually used: ``spacing``, but never finer than the extent of the
    cloud over ``MAX_CELLS`` (a degenerate wall thickness would otherwise ask for a grid of
    astronomical size), and the extent over 8 where no spacing can be derived."""
    extent = float(np.max(np.ptp(points, axis=0))) if len(points) else 0.0
    if not (np.isfinite(spacing) and spacing > 0):
        return extent / 8 if extent > 0 else 1.0
    return max(float(spacing), extent / MAX_CELLS)


def _grid(points: np.ndarray, h: float, pad: float) -> tuple[np.ndarray, np.ndarray]:
    lo = points.min(axis=0) - pad
    hi = points.max(axis=0) + pad
    shape = np.ceil((hi - lo) / h).astype(int) + 1
    return lo, shape


def mesh_middle(
    jets: SheetJets,
    points: np.ndarray,
    spacing: float,
    *,
    tau: float,
    tree: cKDTree | None = None,
) -> MiddleMesh:
    """Contour the middle surface (3-D) or curve (2-D) of the wall.

    Parameters
    ----------
    jets : SheetJets
        The sheets' local models (oriented normals).
    points : (n, d) float
        The input points: the mesh stays within ``tau`` of them.
    spacing : float
        Grid spacing h, about the vertex spacing of the result.
    tau : float
        Largest distance from a grid cube to the nearest input point.
    tree : cKDTree, optional
        Tree of ``points``.

    Returns
    -------
    MiddleMesh
    """
    points = np.asarray(points, dtype=float)
    d = points.shape[1]
    empty = MiddleMesh(np.zeros((0, d)), np.zeros((0, 3 if d == 3 else 2), dtype=np.int64))
    mid = middle_jets(jets)
    h = float(spacing)
    if np.count_nonzero(mid.valid[:, 0]) < 1 or not (np.isfinite(h) and h > 0):
        return empty
    tree = cKDTree(points) if tree is None else tree
    lo, shape = _grid(points, h, tau + h)
    if d == 2:
        return _contour_2d(mid, tree, lo, shape, h, tau)
    return _contour_3d(mid, tree, lo, shape, h, tau)


def _nearest_estimate(mid: SheetJets, tree: cKDTree, ok: np.ndarray, nodes: np.ndarray):
    """f at the nodes from the nearest reference point's middle jet alone (cheap)."""
    _, i = tree.query(nodes)
    i = ok[i]
    rel = nodes - mid.references[i]
    t = np.einsum("nqd,nd->nq", mid.basis[i], rel)
    from mmcsa_sym.jets import jet_features

    p = mid.coef.shape[2]
    q = t.shape[1]
    degree = {1: 0, 1 + q: 1}.get(p, 2)
    a = np.einsum("np,np->n", jet_features(t, degree), mid.coef[i, 0])
    return np.einsum("nd,nd->n", rel, mid.normals[i]) - a


def _contour_3d(mid, tree, lo, shape, h, tau) -> MiddleMesh:
    from skimage.measure import marching_cubes

    B = _BLOCK
    nblocks = np.ceil((shape - 1) / B).astype(int)
    corners = np.stack(np.meshgrid(*[np.arange(nb) for nb in nblocks], indexing="ij"),
                       axis=-1).reshape(-1, 3)
    centers = lo + (corners * B + B / 2) * h
    half_diag = np.sqrt(3) * B * h / 2
    near_block, _ = tree.query(centers, distance_upper_bound=half_diag + tau + 2 * h,
                               workers=n_threads())
    ok = np.flatnonzero(mid.valid[:, 0])
    ref_tree = cKDTree(mid.references[ok])
    far = 10.0 * h
    active = corners[np.isfinite(near_block)]

    def block(corner: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The vertices (world) and faces (numbered in the block) of one grid block."""
        start = corner * B
        size = np.minimum(B + 1, shape - start)
        if np.any(size < 2):
            return None
        idx = np.stack(np.meshgrid(*[np.arange(s) for s in size], indexing="ij"), axis=-1)
        nodes = lo + (start + idx.reshape(-1, 3)) * h
        # Sub-blocks of S³ cubes whose centre is far from the surface hold no node near it.
        S = _SUB
        sub = idx.reshape(-1, 3) // S
        sub = np.minimum(sub, (size - 2) // S)  # the last node layer joins the last sub-block
        n_sub = (size - 2) // S + 1
        sub_id = np.ravel_multi_index(sub.T, n_sub)
        sub_idx = np.stack(np.meshgrid(*[np.arange(k) for k in n_sub], indexing="ij"),
                           axis=-1).reshape(-1, 3)
        sub_centre = lo + (start + sub_idx * S + S / 2) * h
        reach = (_NEAR + np.sqrt(3) * S / 2 + 1.0) * h
        keep_sub = np.abs(_nearest_estimate(mid, ref_tree, ok, sub_centre)) < reach
        cand = keep_sub[sub_id]
        if not cand.any():
            return None
        f1 = np.full(len(nodes), far)
        f1[cand] = _nearest_estimate(mid, ref_tree, ok, nodes[cand])
        near = cand & (np.abs(f1) < _NEAR * h)
        if not near.any():
            return None
        dist, _ = tree.query(nodes[near], distance_upper_bound=tau, workers=n_threads())
        vol = np.where(f1 < 0, -far, far)
        fn = _implicit(mid, nodes[near])
        vol[near] = np.where(np.isfinite(fn), fn, far)
        mask = np.zeros(len(nodes), dtype=bool)
        mask[near] = np.isfinite(dist) & np.isfinite(fn)
        vol = vol.reshape(size)
        mask = mask.reshape(size)
        if not mask.any() or not (vol[mask].min() < 0 < vol[mask].max()):
            return None
        try:
            v, f, _, _ = marching_cubes(vol, 0.0, spacing=(h, h, h), mask=mask,
                                        allow_degenerate=False)
        except (ValueError, RuntimeError):
            return None
        if len(f) == 0:
            return None
        return v + lo + start * h, f

    # The blocks are shared out to the fit's workers and joined in their order.
    mid._prepared  # built once here, not by every worker  # noqa: B018
    verts, faces, n_verts = [], [], 0
    for got in map_each(block, active):
        if got is None:
            continue
        v, f = got
        verts.append(v)
        faces.append(f + n_verts)
        n_verts += len(v)
    if not faces:
        return MiddleMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    # Weld the blocks: vertices on shared block faces are the same edge crossings.
    key = np.round((V - lo) / h * 4096).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    V = V[first]
    F = inverse.reshape(-1)[F]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    V, F = _drop_slivers(V, F)
    return MiddleMesh(V, F.astype(np.int64))


def large_components(F: np.ndarray, n: int) -> np.ndarray:
    """(f,) bool: the faces (f, 3) of the components, over n vertices, with at least
    ``_MIN_COMPONENT_SHARE`` of the largest component's faces."""
    rows = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    cols = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    face_comp = comp[F[:, 0]]
    sizes = np.bincount(face_comp)
    return sizes[face_comp] >= max(1, _MIN_COMPONENT_SHARE * sizes.max())


def _drop_slivers(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop small components and unused vertices."""
    if len(F) == 0:
        return V[:0], F
    n = len(V)
    F = F[large_components(F, n)]
    used = np.zeros(n, dtype=bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    return V[used], remap[F]


def _contour_2d(mid, tree, lo, shape, h, tau) -> MiddleMesh:
    from skimage.measure import find_contours

    idx = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1)
    nodes = lo + idx.reshape(-1, 2) * h
    dist, _ = tree.query(nodes, distance_upper_bound=tau + 2 * np.sqrt(2) * h,
                         workers=n_threads())
    vol = np.full(len(nodes), np.nan)
    ev = np.isfinite(dist)
    vol[ev] = _implicit(mid, nodes[ev])
    mask = (dist <= tau) & np.isfinite(vol)
    vol = np.where(np.isfinite(vol), vol, 1.0).reshape(shape)
    contours = find_contours(vol, 0.0, mask=mask.reshape(shape))
    verts, segs, closed, pieces = [], [], [], []
    n0 = 0
    longest = max((len(c) for c in contours), default=0)
    for c in contours:
        if len(c) < max(3, _MIN_COMPONENT_SHARE * longest):
            continue
        is_closed = bool(np.allclose(c[0], c[-1]))
        if is_closed:
            c = c[:-1]
        p = lo + c * h
        k = len(p)
        e = np.column_stack([np.arange(k - 1), np.arange(1, k)]) + n0
        if is_closed:
            e = np.vstack([e, [n0 + k - 1, n0]])
        verts.append(p)
        segs.append(e)
        closed.append(is_closed)
        pieces.append((n0, n0 + k))
        n0 += k
    if not verts:
        return MiddleMesh(np.zeros((0, 2)), np.zeros((0, 2), dtype=np.int64))
    return MiddleMesh(np.concatenate(verts), np.concatenate(segs).astype(np.int64),
                      tuple(closed), tuple(pieces))


# ----------------------------------------------------------------------------- mesh checks
def edge_counts(faces: np.ndarray) -> np.ndarray:
    """(e,) number of faces on every undirected edge of a triangle mesh."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return counts


def euler_characteristic(vertices: np.ndarray, faces: np.ndarray) -> int:
    """V − E + F of a triangle mesh (unused vertices not counted)."""
    used = np.unique(faces)
    return int(len(used) - len(edge_counts(faces)) + len(faces))


def boundary_loops(faces: np.ndarray) -> int:
    """Number of closed loops formed by the boundary edges (edges of one face)."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    b = uniq[counts == 1]
    if len(b) == 0:
        return 0
    nodes, inv = np.unique(b, return_inverse=True)
    inv = inv.reshape(-1, 2)
    g = coo_matrix((np.ones(len(inv)), (inv[:, 0], inv[:, 1])), shape=(len(nodes),) * 2)
    n, _ = connected_components(g, directed=False)
    return int(n)
