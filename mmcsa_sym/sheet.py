"""The sheet object: one side of the wall as a surface (or curve) a user can take away.

Every sheet always has a mesh (a triangle mesh in 3-D, ordered polylines in 2-D) and the
blended local models it was built from, so it can be evaluated anywhere near the wall:
:meth:`Sheet.project`, :meth:`Sheet.distance` and :meth:`Sheet.sample` work for open patches,
closed shells and folded walls alike. Its B-spline ``patches`` are filled where they exist.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mmcsa_sym.jets import SheetJets
from mmcsa_sym.meshing import MiddleMesh, large_components
from mmcsa_sym.parallel import map_each, n_threads

__all__ = ["Sheet", "SheetMesh", "build_sheets", "curve_mesh", "single_patches"]

# A mesh vertex belongs to sheet j where at least this share of the blend weight comes from
# reference points that have sheet j (model="auto" can have fewer sheets in some regions).
_MIN_WEIGHT_SHARE = 0.5

#: Mesh vertices per block of the blends at them (the workers' unit; a blend of a vertex
#: does not depend on the others in its block).
VERTEX_BLOCK = 4096


@dataclass(frozen=True)
class SheetMesh:
    """The mesh of one sheet, in world units.

    Attributes
    ----------
    vertices : (p, d) float
    faces : (f, 3) int triangles (3-D) or (e, 2) int segments (2-D)
    normals : (p, d) float
        Unit normals, oriented from sheet j towards sheet j + 1 (away from the inner side).
    thickness : (p,) float
        Distance to the next sheet along the normal; NaN on the last sheet.
    std : (p,) float
        Standard error of the vertex along its normal.
    thickness_std : (p,) float
        Standard error of ``thickness``.
    pieces : tuple of (start, stop)
        2-D: vertex ranges of the ordered polylines (``closed`` tells which close).
    closed : tuple of bool
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    thickness: np.ndarray
    std: np.ndarray
    thickness_std: np.ndarray
    pieces: tuple = ()
    closed: tuple = ()

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def polylines(self) -> list[tuple[np.ndarray, bool]]:
        """2-D: the ordered pieces as (vertex indices, closed)."""
        return [(np.arange(a, b), c) for (a, b), c in zip(self.pieces, self.closed, strict=True)]


@dataclass
class Sheet:
    """One side of the wall.

    Attributes
    ----------
    index : int
        Sheet number: 0 is the inner (concave) side of a curved or closed wall, or the lower
        side of a flat one (see :mod:`mmcsa_sym.sheets`).
    kind : {"surface", "curve"}
    mesh : SheetMesh
    targets : (m_j, d) float
        The finite target points of this sheet.
    patches : list
        B-spline patches (empty where none could be fitted).
    fit_error : str or None
        Why no B-spline patch could be fitted, if so; with patches, which share of the mesh
        none of them covers.
    """

    index: int
    kind: str
    mesh: SheetMesh
    targets: np.ndarray
    patches: list = field(default_factory=list)
    fit_error: str | None = None
    _jets: SheetJets | None = field(default=None, repr=False)
    _center: np.ndarray | None = field(default=None, repr=False)
    _scale: float = field(default=1.0, repr=False)

    def _blend(self, points: np.ndarray, **kw) -> dict[str, np.ndarray] | None:
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != self.mesh.vertices.shape[1]:
            raise ValueError(f"points must be (q, {self.mesh.vertices.shape[1]}), got {pts.shape}")
        if self._jets is None:
            if len(self.patches) != 1 or not hasattr(self.patches[0], "project"):
                raise ValueError(f"sheet {self.index} has no local models or B-spline to "
                                 "evaluate")
            return None
        # Only this sheet: the others' columns are not read.
        return self._jets.blend((pts - self._center) / self._scale, sheets=[self.index], **kw)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Closest points on the sheet, along the local normal.

        Parameters
        ----------
        points : (q, d) float
            Points near the wall (within about a neighbourhood radius).

        Returns
        -------
        (q, d) float
            NaN where no local model of this sheet is near.
        """
        b = self._blend(points, full=False)
        if b is None:  # a space curve: its B-spline
            curve = self.patches[0]
            return curve(curve.project(np.asarray(points, dtype=float)))
        off = b["offset"][:, self.index] * self._scale
        return np.asarray(points, dtype=float) + off[:, None] * b["normal"]

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of every point to the sheet, positive along the sheet's normal.

        Parameters
        ----------
        points : (q, d) float

        Returns
        -------
        (q,) float
            Unsigned for a space curve (it has no normal side).
        """
        b = self._blend(points, full=False)
        if b is None:
            return self.patches[0].distance(np.asarray(points, dtype=float))
        return -b["offset"][:, self.index] * self._scale

    def normals_at(self, points: np.ndarray) -> np.ndarray:
        """(q, d) unit normal of the sheet near every point (NaN where none is near, and for
        a space curve, which has no normal direction)."""
        b = self._blend(points, std=False)
        if b is None:
            return np.full(np.shape(points), np.nan)
        return b["sheet_normal"][:, self.index]

    def distance_and_normals(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`distance` and :meth:`normals_at` of the same points from one evaluation.

        Returns
        -------
        distance : (q,) float
        normals : (q, d) float
        """
        b = self._blend(points, std=False)
        if b is None:
            pts = np.asarray(points, dtype=float)
            return self.patches[0].distance(pts), np.full(pts.shape, np.nan)
        return -b["offset"][:, self.index] * self._scale, b["sheet_normal"][:, self.index]

    def sample(self, spacing: float | None = None) -> np.ndarray:
        """An even sample of the sheet: its mesh vertices, thinned to ``spacing`` if given.

        Returns
        -------
        (q, d) float
        """
        v = self.mesh.vertices
        if spacing is None or len(v) == 0:
            return v.copy()
        from mmcsa_sym.references import poisson_disk

        return poisson_disk(v, float(spacing))

    def evaluate(self, *args: Any) -> np.ndarray:
        """Evaluate the sheet's single B-spline patch (``patches[0](*args)``)."""
        if len(self.patches) != 1:
            raise ValueError(
                f"sheet {self.index} has {len(self.patches)} B-spline patches; "
                "use project() or patches[i]"
            )
        return self.patches[0](*args)

    # Older code called a sheet like its one B-spline.
    def __call__(self, *args: Any) -> np.ndarray:
        return self.evaluate(*args)


def build_sheets(
    jets: SheetJets,
    middle: MiddleMesh,
    kind: str,
    targets: np.ndarray,
    *,
    center: np.ndarray,
    scale: float,
    points: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    spacing: float = 0.0,
    thickness: tuple[np.ndarray, np.ndarray] | None = None,
) -> list[Sheet]:
    """Move the middle mesh onto every sheet, and trim each to its own points.

    A vertex of sheet j is kept where a point labelled j lies within
    h + 2 g_j + 2 σ_j (h the vertex spacing, g_j the median gap between the points of sheet j,
    σ_j the median residual of its jets): so every sheet ends where its own scan ends, and a hole
    in one side is a hole in that sheet only.

    Parameters
    ----------
    jets : SheetJets
        In the estimator's normalised coordinates.
    middle : MiddleMesh
        In the same coordinates.
    kind : {"surface", "curve"}
    targets : (m, s, d) float
        Ordered target points in world units.
    points : (n, d) float, optional
        Normalised input points; with ``labels``, each sheet is trimmed to them.
    labels : (n,) int, optional
    spacing : float
        Vertex spacing (normalised).
    thickness : ((m, s - 1), (m, s - 1)) float, optional
        Thickness at every reference point and its standard error (normalised); blended to the
        vertices. Default: the difference of the blended sheets.
    center : (d,) float
    scale : float
        World = normalised · scale + center.

    Returns
    -------
    list of Sheet
        One per sheet, in order.
    """
    s = jets.s
    V = middle.vertices
    d = targets.shape[2]
    # A middle mesh has some ten thousand vertices: blocks of a few thousand share them out.
    b = jets.blend(V, chunk=VERTEX_BLOCK) if len(V) else None
    if b is not None and thickness is not None and s > 1:
        from mmcsa_sym.jets import blend_values

        vt = blend_values(jets, V, np.hstack(thickness), chunk=VERTEX_BLOCK)
        v_thick, v_tstd = vt[:, : s - 1], vt[:, s - 1:]

    def sheet_mesh(j: int) -> SheetMesh:
        if b is None:
            return _empty_mesh(d, 3 if d == 3 else 2)
        off = b["offset"][:, j]
        ok = np.isfinite(off) & (b["weight"][:, j] >= _MIN_WEIGHT_SHARE)
        local = V + np.nan_to_num(off)[:, None] * np.nan_to_num(b["normal"])
        ok &= np.isfinite(b["normal"]).all(axis=1)
        if points is not None and labels is not None:
            modelled = ok.copy()
            ok[ok] = _near_own_points(local[ok], b["normal"][ok], points[labels == j],
                                      spacing, float(np.nanmedian(jets.sigma[:, j])))
            ok |= _pinholes(middle, modelled & ~ok, spacing, points[labels == j])
        verts = local * scale + center
        if j + 1 < s and thickness is not None:
            thick, tstd = v_thick[:, j] * scale, v_tstd[:, j] * scale
        elif j + 1 < s:
            thick = (b["offset"][:, j + 1] - off) * scale
            tstd = np.hypot(b["std"][:, j], b["std"][:, j + 1]) * scale
        else:
            thick = np.full(len(V), np.nan)
            tstd = np.full(len(V), np.nan)
        return _submesh(middle, ok, verts, b["sheet_normal"][:, j], thick,
                        b["std"][:, j] * scale, tstd)

    # One sheet per worker: the trims build a tree of each sheet's own points.
    sheets = []
    for j, mesh in enumerate(map_each(sheet_mesh, range(s))):
        tj = targets[:, j]
        sheets.append(Sheet(index=j, kind=kind, mesh=mesh,
                            targets=tj[np.isfinite(tj).all(axis=1)],
                            _jets=jets, _center=np.asarray(center, float), _scale=float(scale)))
    return sheets


def _near_own_points(vertices: np.ndarray, normals: np.ndarray, own: np.ndarray,
                     spacing: float, sigma: float, k: int = 16) -> np.ndarray:
    """Vertices within reach of the sheet's own points and not beyond the edge of their scan.

    Beyond the edge of a scan the points near a vertex all lie to one side of it: the centroid
    of its neighbours within ``reach`` shifts, along the sheet, by more than half the reach
    (for a vertex on the edge of a half disk it is 4/(3π) ≈ 0.42 of it; inside, about the
    reach over the square root of the neighbour count).
    """
    from scipy.spatial import cKDTree

    if len(own) < 2:
        return np.zeros(len(vertices), dtype=bool)
    tree = cKDTree(own)
    sample = own[:: max(1, len(own) // 20000)]
    gap = float(np.median(tree.query(sample, k=2)[0][:, 1]))
    reach = spacing + 2.0 * gap + 2.0 * (sigma if np.isfinite(sigma) else 0.0)
    kk = min(k, len(own))
    dist, idx = tree.query(vertices, k=kk, distance_upper_bound=reach, workers=n_threads())
    if kk == 1:
        dist, idx = dist[:, None], idx[:, None]
    found = np.isfinite(dist)
    near = found.any(axis=1)
    safe = np.where(found, idx, 0)
    cnt = np.maximum(found.sum(axis=1), 1)
    centroid = (own[safe] * found[..., None]).sum(axis=1) / cnt[:, None]
    shift = centroid - vertices
    shift -= np.einsum("vd,vd->v", shift, normals)[:, None] * normals
    inside = np.linalg.norm(shift, axis=1) <= 0.5 * reach
    return near & inside


def curve_mesh(curve: Any, spacing: float, references: np.ndarray, thickness: np.ndarray,
               target_std: np.ndarray, index: int) -> SheetMesh:
    """A B-spline curve sampled at ``spacing`` as an ordered polyline, with the thickness and the
    standard error of the nearest reference point (world units)."""
    from scipy.spatial import cKDTree

    dense = curve.sample(2000)
    length = float(np.sum(np.linalg.norm(np.diff(dense, axis=0), axis=1)))
    q = max(2, int(np.ceil(length / max(spacing, 1e-300))) + 1)
    v = curve.sample(q)
    k = len(v)
    seg = np.column_stack([np.arange(k - 1), np.arange(1, k)])
    if curve.closed:
        seg = np.vstack([seg, [k - 1, 0]])
    ok = np.isfinite(references).all(axis=1)
    _, near = cKDTree(references[ok]).query(v)
    near = np.flatnonzero(ok)[near]
    s = target_std.shape[1]
    thick = thickness[near, index] if index < s - 1 else np.full(k, np.nan)
    tstd = (np.hypot(target_std[near, index], target_std[near, index + 1]) if index < s - 1
            else np.full(k, np.nan))
    return SheetMesh(vertices=v, faces=seg.astype(np.int64), normals=np.full(v.shape, np.nan),
                     thickness=thick, std=target_std[near, index], thickness_std=tstd,
                     pieces=((0, k),), closed=(bool(curve.closed),))


def single_patches(sheets: list[Sheet]) -> list:
    """Each sheet's B-spline where it has exactly one, else a SheetFitError saying why not.

    The form the paper's experiments score: one B-spline curve or surface per sheet.
    """
    from mmcsa_sym.fitting import SheetFitError

    out = []
    for sh in sheets:
        if len(sh.patches) == 1 and sh.fit_error is None:
            out.append(sh.patches[0])
        else:
            out.append(SheetFitError(sh.fit_error or f"sheet {sh.index}: "
                                     f"{len(sh.patches)} B-spline patches"))
    return out


def _pinholes(middle: MiddleMesh, dropped: np.ndarray, spacing: float,
              own: np.ndarray) -> np.ndarray:
    """(p,) bool: dropped vertices that form holes too small to be holes in the scan.

    A random scan leaves gaps of a few point spacings here and there; the per-vertex tests
    drop a few vertices in them. A connected set of dropped vertices that does not reach the
    border of the middle mesh and covers less than a disk of radius 4 g (g the median gap
    between the sheet's points) is such a gap, not a hole in the data, and is kept.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    F = middle.faces
    out = np.zeros(len(dropped), dtype=bool)
    if not dropped.any() or F.shape[1] != 3 or len(own) < 2:
        return out
    gap = float(np.median(cKDTree(own).query(own[:: max(1, len(own) // 20000)], k=2)[0][:, 1]))
    most = np.pi * (4.0 * gap) ** 2 / max(spacing, 1e-300) ** 2
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    keep = dropped[e[:, 0]] & dropped[e[:, 1]]
    n = len(dropped)
    g = coo_matrix((np.ones(keep.sum()), (e[keep, 0], e[keep, 1])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    es = np.sort(e, axis=1)
    uniq, cnt = np.unique(es, axis=0, return_counts=True)
    border = np.zeros(n, dtype=bool)
    border[uniq[cnt == 1].ravel()] = True
    comp = np.where(dropped, comp, -1)
    ids = np.unique(comp[dropped])
    size = np.bincount(comp[dropped], minlength=comp.max() + 1)
    touches = np.bincount(comp[dropped & border], minlength=comp.max() + 1) > 0
    small = ids[(size[ids] <= most) & ~touches[ids]]
    out[np.isin(comp, small) & dropped] = True
    return out


def _empty_mesh(d: int, width: int) -> SheetMesh:
    z = np.zeros(0)
    return SheetMesh(np.zeros((0, d)), np.zeros((0, width), dtype=np.int64), np.zeros((0, d)),
                     z, z, z)


def _submesh(middle: MiddleMesh, ok: np.ndarray, verts, normals, thick, std, tstd) -> SheetMesh:
    F = middle.faces
    d = middle.vertices.shape[1]
    keep_f = ok[F].all(axis=1) if len(F) else np.zeros(0, dtype=bool)
    F = F[keep_f]
    if d == 3 and len(F):
        # The trim to a sheet's own points can leave islands of a few faces beyond its scan's
        # edge: dropped by the middle mesh's own sliver rule (they also carry no spline).
        F = F[large_components(F, len(verts))]
    used = np.zeros(len(verts), dtype=bool)
    used[F.ravel()] = True
    remap = np.cumsum(used) - 1
    pieces, closed = (), ()
    if d == 2:
        # The segments of each polyline piece stay in order; a piece cut by missing vertices
        # splits into open runs.
        pieces_l, closed_l = [], []
        new_index = remap
        for (a, b_), c in zip(middle.pieces, middle.closed, strict=True):
            idx = np.arange(a, b_)
            good = used[idx]
            if good.all() and c:
                pieces_l.append((int(new_index[a]), int(new_index[b_ - 1]) + 1))
                closed_l.append(True)
                continue
            runs = np.flatnonzero(np.diff(np.concatenate([[0], good.astype(int), [0]])))
            for r0, r1 in zip(runs[::2], runs[1::2], strict=True):
                if r1 - r0 >= 2:
                    pieces_l.append((int(new_index[idx[r0]]), int(new_index[idx[r1 - 1]]) + 1))
                    closed_l.append(False)
        pieces, closed = tuple(pieces_l), tuple(closed_l)
    return SheetMesh(
        vertices=verts[used],
        faces=remap[F].astype(np.int64),
        normals=normals[used],
        thickness=thick[used],
        std=std[used],
        thickness_std=tstd[used],
        pieces=pieces,
        closed=closed,
    )
