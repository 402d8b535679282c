"""An atlas of B-spline patches for a sheet of any shape (closed, tubular, folded over).

A sheet that is a height field over its best-fit plane is one patch, exactly as
:func:`mmcsa_sym.fitting.fit_surface` fits it today (normals within 80° of the plane normal). Any
other sheet is cut into overlapping charts on its triangle mesh, each a height field over its own
plane, and :func:`~mmcsa_sym.fitting.fit_surface` fits every chart (same smoothing rule).

Chart tilt bound (45°)
    FITPACK minimises squared *height* residuals with the smoothing factor s = p·σ̂², σ̂² one noise
    variance for the whole chart. Noise σ across the sheet is σ / cos θ in height where the sheet
    is tilted by θ from the plane, so a single s is right for every point of the chart only if
    cos θ varies little over it. Bounding the height-noise variance ratio 1 / cos² θ by 2 gives
    θ ≤ 45°; it also keeps the plane spacing of the samples at least 1/√2 of their spacing on
    the sheet, so the knots stay evenly loaded, and far inside the 80° at which
    :func:`fitting._check_height_field` calls a sheet folded.

Charts
    Region growing on the mesh graph: the first seed is the vertex nearest the centroid, every
    later one the uncovered vertex farthest (along the mesh) from all chart cores. A core is the
    connected set around its seed whose normals are within θ_c of the core's mean normal (three
    mean-shift rounds); the chart adds the vertices within ``overlap`` mesh spacings of the core
    whose normals are still within 45°. θ_c = 45° − Δ, Δ the turn of the normal across the overlap
    band at the 95th percentile of the sheet's curvature (between 2° and 22.5°), so the band fits
    inside the bound. The cores cover every vertex; the bands are where neighbours overlap.
    A chart that still fails the height-field test is grown again with 0.7 θ_c.

Fitting a chart
    :func:`~mmcsa_sym.fitting.fit_surface` over the chart's plane (its mean normal), on the
    targets nearest the chart's vertices and those one spacing beyond it, so the spline is not
    left free at the edge of the part that is used; knots no closer than two mesh spacings
    (further apart where the spline would leave the chart's vertices, :func:`_fit_following`).
    The patch is used only where it stands for the chart (:func:`_chart_support`).
    Tie-breaks go to the lowest vertex index, so a rigid motion of the sheet gives the same atlas.

Reported figures (each :class:`SurfacePatch`)
    ``tilt`` (largest angle of a chart normal to the plane normal), ``target_deviation`` and
    ``mesh_deviation`` (largest distance of the chart's target points and mesh vertices to the
    patch), and ``overlap_gap``: the largest distance from a patch, at the mesh vertices it shares
    with a neighbour, to that neighbour.

Curves (:func:`fit_curve_atlas`) are one arc-length B-spline along the ordered polyline,
periodic where it closes, with the smoothing rule of :func:`mmcsa_sym.fitting.fit_curve`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from scipy.interpolate import NdBSpline
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from mmcsa_sym.errors import InputError
from mmcsa_sym.fitting import (
    BSplineCurve,
    BSplineSurface,
    SheetFitError,
    _curve_scatter,
    _fit_parametric,
    _polyline_position,
    fit_surface,
)

__all__ = [
    "CHART_TILT_DEG",
    "CurvePatch",
    "SurfacePatch",
    "atlas_distance",
    "atlas_project",
    "fit_curve_atlas",
    "fit_sheet_atlas",
    "fit_surface_atlas",
    "sheet_patches",
]

# Largest angle between a chart's normals and its plane normal (see the module docstring).
CHART_TILT_DEG = 45.0
# Width of the band shared by neighbouring charts, in mesh spacings.
_OVERLAP = 2.0
# Mean-shift rounds that centre a chart's normal on its core.
_ROUNDS = 3


@dataclass(frozen=True, eq=False)
class SurfacePatch:
    """One B-spline patch of a sheet: a height field over its own plane.

    Attributes
    ----------
    surface : BSplineSurface
        The spline; ``surface.frame[2]`` points the way of the sheet's oriented normals.
    vertices : (c,) int
        Mesh vertices of the chart (core and overlap band).
    core : (k,) int
        Mesh vertices this chart is responsible for; the cores of a sheet cover every vertex.
    tilt : float
        Largest angle, in degrees, between a chart normal and ``surface.frame[2]``.
    target_deviation : float
        Largest distance of the chart's target points to the patch (NaN without targets).
    mesh_deviation : float
        Largest distance of the chart's mesh vertices to the patch.
    overlap_gap : float
        Largest distance from this patch to a neighbouring one on the vertices they share
        (NaN for a patch with no neighbour).
    """

    surface: BSplineSurface
    vertices: np.ndarray
    core: np.ndarray
    tilt: float
    target_deviation: float
    mesh_deviation: float
    overlap_gap: float = float("nan")

    kind = "surface"

    @cached_property
    def _nodes(self) -> tuple[cKDTree, float]:
        return _node_sample(self.surface)

    @property
    def size(self) -> float:
        """Diagonal of the box of the patch's plane coordinates (the patch size)."""
        b = self.surface.bounds
        return float(np.hypot(b[1] - b[0], b[3] - b[2]))

    def evaluate(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Points at normalised parameters u, v (q,) in [0, 1], (q, 3)."""
        return self.surface(u, v)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Closest points (q, 3) on the supported part of the patch.

        Gauss-Newton from the nearest supported grid node; a foot that walks off the supported
        part (where the spline only extrapolates) falls back to that node.
        """
        points = _as_points(points, 3)
        s = self.surface
        a, b = s._foot(points, 4)
        feet = s._world(a, b)
        g = s.support.shape[0]
        box = s.bounds
        i = np.clip(np.rint((a - box[0]) / max(box[1] - box[0], 1e-300) * (g - 1)), 0, g - 1)
        j = np.clip(np.rint((b - box[2]) / max(box[3] - box[2], 1e-300) * (g - 1)), 0, g - 1)
        off = ~s.support[i.astype(int), j.astype(int)]
        if off.any():
            uv, tree = s._dense
            node = uv[tree.query(points[off])[1]]
            feet[off] = s(node[:, 0], node[:, 1])
        return feet

    def distance(self, points: np.ndarray, signed: bool = False) -> np.ndarray:
        """Distance (q,) of points (q, 3) to the patch; signed: positive along the normal."""
        points = _as_points(points, 3)
        gap = points - self.project(points)
        d = np.linalg.norm(gap, axis=1)
        return d * np.where(gap @ self.surface.frame[2] < 0, -1.0, 1.0) if signed else d


@dataclass(frozen=True, eq=False)
class CurvePatch:
    """An arc-length B-spline curve of a sheet that is a curve.

    Attributes
    ----------
    curve : BSplineCurve
        The spline, parameter u in [0, 1] proportional to arc length along the polyline.
    target_deviation, mesh_deviation : float
        Largest distance of the target points (NaN without) and of the polyline vertices.
    """

    curve: BSplineCurve
    target_deviation: float
    mesh_deviation: float

    kind = "curve"

    @cached_property
    def _nodes(self) -> tuple[cKDTree, float]:
        return _node_sample(self.curve)

    @property
    def closed(self) -> bool:
        """Periodic curve."""
        return self.curve.closed

    @property
    def size(self) -> float:
        """Diagonal of the bounding box of the control points."""
        return float(np.linalg.norm(np.ptp(self.curve.spline.c, axis=0)))

    def evaluate(self, u: np.ndarray) -> np.ndarray:
        """Points at parameters u (q,) in [0, 1], (q, d)."""
        return self.curve(u)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Closest points (q, d) on the curve."""
        return self.curve(self.curve.project(_as_points(points, self.curve.dim)))

    def distance(self, points: np.ndarray, signed: bool = False) -> np.ndarray:
        """Distance (q,) of points (q, d) to the curve; signed (plane curves only): positive on
        the left of the direction of travel."""
        points = _as_points(points, self.curve.dim)
        u = self.curve.project(points)
        gap = points - self.curve(u)
        d = np.linalg.norm(gap, axis=1)
        if not signed or self.curve.dim != 2:
            return d
        tangent = self.curve.spline.derivative(1)(np.mod(u, 1.0) if self.closed else u)
        side = tangent[:, 0] * gap[:, 1] - tangent[:, 1] * gap[:, 0]
        return d * np.where(side < 0, -1.0, 1.0)


# --------------------------------------------------------------------------------------------
# Surfaces
# --------------------------------------------------------------------------------------------


def fit_surface_atlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    *,
    targets: np.ndarray | None = None,
    smoothing: float | None = None,
    degree: int = 3,
    max_tilt: float = CHART_TILT_DEG,
    overlap: float = _OVERLAP,
    partial: bool = False,
) -> list[SurfacePatch] | tuple[list[SurfacePatch], np.ndarray, int | None]:
    """Cover a triangulated sheet with overlapping height-field B-spline patches.

    Parameters
    ----------
    vertices : (p, 3) float
        Mesh vertices of the sheet.
    faces : (f, 3) int
        Triangles (vertex indices).
    normals : (p, 3) float
        Oriented unit normals at the vertices.
    targets : (m, 3) float, optional
        The sheet's target points; each chart is fitted to the targets nearest its vertices
        (to its vertices when it has too few of them, or without targets).
    smoothing : float, optional
        FITPACK smoothing factor per patch; default: the rule of :mod:`mmcsa_sym.fitting`.
    degree : int
        Spline degree.
    max_tilt : float
        Largest angle in degrees between a chart normal and its plane normal.
    overlap : float
        Width of the band neighbouring charts share, in mesh spacings.
    partial : bool
        Where no chart around a vertex carries a spline, leave that chart's core on no patch
        and go on, instead of raising (a scanned sheet with a crumpled corner keeps its
        patches elsewhere).

    Returns
    -------
    list of SurfacePatch
        One patch when the whole sheet is a height field, else one per chart.
    uncovered : (p,) bool
        Only with ``partial``: the vertices on no patch.
    failed_at : int or None
        Only with ``partial``: the first vertex around which no chart carried a spline.

    Raises
    ------
    InputError
        Arrays of the wrong shape, or not finite.
    SheetFitError
        A chart too small to carry a spline of this degree (with ``partial``: no chart at
        all).
    """
    vertices, faces, normals, targets = _check_mesh(vertices, faces, normals, targets)
    fit_pts = targets if targets is not None and len(targets) else vertices
    owner = cKDTree(vertices).query(targets)[1] if targets is not None else None

    # A height field stays one patch: today's fit, turned to face the way the sheet's normals do.
    centre = vertices.mean(axis=0)
    whole = np.arange(len(vertices))
    try:
        surface = fit_surface(fit_pts, smoothing=smoothing, degree=degree)
    except SheetFitError as err:
        if "folds over" not in str(err):
            raise
    else:
        if normals.sum(axis=0) @ surface.frame[2] < 0:
            surface = _turned_over(surface)
        one = [_patch(surface, whole, whole, vertices, normals, targets, owner)]
        return (one, np.zeros(len(vertices), dtype=bool), None) if partial else one

    graph = _mesh_graph(vertices, faces)
    spacing = float(np.median(graph.data))
    band = overlap * spacing
    # Normal turn across the band, at the 95th percentile of the curvature along mesh edges.
    e = graph.tocoo()
    turn = np.arccos(np.clip(np.einsum("ij,ij->i", normals[e.row], normals[e.col]), -1, 1))
    kappa = np.percentile(turn / np.maximum(e.data, np.finfo(float).tiny), 95)
    margin = np.clip(np.degrees(kappa * band), 2.0, max_tilt / 2)

    covered = np.zeros(len(vertices), dtype=bool)
    uncovered = np.zeros(len(vertices), dtype=bool)
    failed_at: int | None = None
    far = np.full(len(vertices), np.inf)
    charts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    seed = _first_max(-np.linalg.norm(vertices - centre, axis=1))
    while True:
        core_deg, reach = max_tilt - margin, band
        core, chart, normal = _grow(graph, normals, seed, core_deg, max_tilt, reach)
        for _ in range(6):
            try:
                surface = _fit_chart(chart, normal, vertices, fit_pts, owner, smoothing, degree,
                                     graph, normals, kappa)
                break
            except SheetFitError as err:
                if "distinct points" in str(err):
                    # A small leftover between cores (a few vertices on a coarse mesh): its
                    # chart takes a wider band around the core, the normals still within
                    # the bound, until it carries a spline.
                    reach *= 2.0
                elif "folds over" in str(err):
                    core_deg = 0.7 * np.degrees(np.arccos(_core_cos(normals, core, normal)))
                elif partial:
                    surface = None
                    break
                else:
                    raise
                core, chart, normal = _grow(graph, normals, seed, core_deg, max_tilt, reach)
        else:
            surface = None
        if surface is not None and not surface.support.any():
            surface = None  # a spline supported nowhere on its own chart carries nothing
        if surface is not None:
            charts.append((core, chart, surface))
        elif partial:
            failed_at = seed if failed_at is None else failed_at
            uncovered[core] = True
        else:
            raise SheetFitError(_no_chart(seed))
        covered[core] = True
        if covered.all():
            break
        far = np.minimum(far, dijkstra(graph, indices=core, min_only=True))
        # A part of the mesh not connected to any core starts its own chart.
        far_uncovered = np.where(covered, -1.0, far)
        seed = _first_max(far_uncovered)

    if not charts:
        raise SheetFitError(_no_chart(failed_at))
    patches = [_patch(s, ch, co, vertices, normals, targets, owner) for co, ch, s in charts]
    patches = _overlap_gaps(patches, vertices)
    # A chart of another core may still reach into a failed core: its vertices are on a patch.
    for p in patches:
        uncovered[p.vertices] = False
    return (patches, uncovered, failed_at) if partial else patches


def _no_chart(vertex: int | None) -> str:
    return (f"no chart around mesh vertex {vertex} carries a spline: it folds over even when "
            "small, or stays too small")


def _first_max(score: np.ndarray) -> int:
    """Index of the largest score, near-ties (1e-9 relative) going to the lowest index.

    Mesh-graph distances on a regular mesh tie exactly; rounding after a rigid motion must not
    pick another seed.
    """
    finite = score[np.isfinite(score)]
    if np.isposinf(score).any():
        return int(np.flatnonzero(np.isposinf(score))[0])
    scale = max(np.abs(finite).max(), np.finfo(float).tiny)
    return int(np.flatnonzero(score >= score.max() - 1e-9 * scale)[0])


def _turned_over(surface: BSplineSurface) -> BSplineSurface:
    """The same surface with the opposite normal: (e_u, e_v, n) -> (e_v, e_u, -n), h -> -hᵀ."""
    f, b = surface.frame, surface.bounds
    sp = surface.spline
    spline = NdBSpline(sp.t[::-1], -np.asarray(sp.c).T, sp.k[::-1])
    return BSplineSurface(origin=surface.origin, frame=np.stack([f[1], f[0], -f[2]]),
                          bounds=b[[2, 3, 0, 1]], spline=spline, support=surface.support.T)


def _grow(graph: csr_matrix, normals: np.ndarray, seed: int, core_deg: float, max_deg: float,
          band: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Core, chart (core + band) and plane normal of the chart around ``seed``."""
    cos_core = np.cos(np.radians(core_deg))
    normal = normals[seed]
    core = np.array([seed])
    for _ in range(_ROUNDS):
        comp = _component(graph, normals @ normal >= cos_core, seed)
        if comp.size == 0:
            break
        core = comp
        mean = normals[core].sum(axis=0)
        normal = mean / np.linalg.norm(mean)
    reach = dijkstra(graph, indices=core, min_only=True, limit=band)
    ok = np.isfinite(reach) & (normals @ normal >= np.cos(np.radians(max_deg)))
    ok[core] = True
    chart = _component(graph, ok, seed)
    return core, chart, normal


def _core_cos(normals: np.ndarray, core: np.ndarray, normal: np.ndarray) -> float:
    return float(np.clip((normals[core] @ normal).min(), -1.0, 1.0))


def _component(graph: csr_matrix, mask: np.ndarray, seed: int) -> np.ndarray:
    """Vertices of the connected component of ``seed`` in the subgraph on ``mask``."""
    if not mask[seed]:
        return np.array([], dtype=int)
    idx = np.flatnonzero(mask)
    sub = graph[idx][:, idx]
    _, label = connected_components(sub, directed=False)
    return idx[label == label[np.searchsorted(idx, seed)]]


def _fit_chart(chart: np.ndarray, normal: np.ndarray, vertices: np.ndarray,
               fit_pts: np.ndarray, owner: np.ndarray | None, smoothing: float | None,
               degree: int, graph: csr_matrix, normals: np.ndarray,
               kappa: float) -> BSplineSurface:
    sub = graph[chart][:, chart].tocoo()
    if sub.nnz == 0:
        raise SheetFitError(f"the chart of {len(chart)} mesh vertices has no edge")
    graph_edges = np.c_[sub.row, sub.col]
    spacing = float(np.median(np.linalg.norm(vertices[chart][sub.row]
                                             - vertices[chart][sub.col], axis=1)))
    # The spline is fitted one spacing beyond the chart (where the normals still pass the
    # height-field test), so it is not left free at the edge of the part that is used: this is
    # what makes neighbours agree on their overlap.
    reach = dijkstra(graph, indices=chart, min_only=True, limit=1.01 * spacing)
    wider = np.flatnonzero(np.isfinite(reach) & (normals @ normal > np.cos(np.radians(60.0))))
    wider = np.union1d(wider, chart)
    pts = vertices[wider]
    if owner is not None:
        mine = np.isin(owner, wider)
        if mine.sum() >= 2 * (degree + 1) ** 2:
            pts = fit_pts[mine]
    surface, heights = _fit_following(pts, vertices[chart], spacing, smoothing, degree, normal)
    if not np.isfinite(np.asarray(surface.spline.c)).all():
        raise SheetFitError(f"the spline of the chart of {len(chart)} mesh vertices is not finite")
    # FITPACK can return a spline that follows nothing (seen on a test sphere shell: heights
    # of 600 at the chart's own vertices, on a shell 0.6 across, and support nodes 7e4 away;
    # the support test, whose tolerance grows with the RMS height, kept them all).
    off = float(np.median(np.abs(heights)))
    if not off <= spacing:
        raise SheetFitError(f"the spline of the chart of {len(chart)} mesh vertices does not "
                            f"follow them (median offset {off:.3g}, {spacing:.3g} apart): too "
                            "few distinct points")
    return replace(surface, support=_chart_support(surface, vertices[chart], normals[chart],
                                                   graph_edges, kappa))


#: Largest offset of a chart's vertices from its spline along the chart's plane normal, in mesh
#: spacings, before the knots are spread out (:func:`_fit_following`).
CHART_DEVIATION = 0.5


def _fit_following(pts: np.ndarray, chart_pts: np.ndarray, spacing: float,
                   smoothing: float | None, degree: int,
                   normal: np.ndarray) -> tuple[BSplineSurface, np.ndarray]:  # fmt: skip
    """:func:`~mmcsa_sym.fitting.fit_surface` of a chart, knots two mesh spacings apart at
    the closest; where the spline then leaves the chart's own vertices by more than
    :data:`CHART_DEVIATION` spacings, again with knots 1.5x and 2.25x as far apart, keeping the
    spline nearest the vertices. Returns it and the vertices' offsets from it.

    The offsets are the heights over the chart's plane (the distance is at most that, and a
    height costs one spline evaluation where a distance needs a foot-point search). FITPACK's
    knot placement can leave a knot interval at the chart's edge that its smoothing lets
    ripple: on a test sphere shell 21 spacings off at 8 of a chart's 1060 vertices with knots
    2 spacings apart, 0.09 and 0.02 with 2.5 and 3."""
    best, heights, worst = None, None, np.inf
    for factor in (2.0, 3.0, 4.5):
        try:
            surface = fit_surface(pts, smoothing=smoothing, degree=degree, normal=normal,
                                  knot_spacing=factor * spacing)  # fmt: skip
        except SheetFitError:
            if best is None:
                raise  # the first fit's error is the chart's (callers act on its message)
            break
        h = surface.height(chart_pts)
        dev = float(np.max(np.abs(h)))
        dev = dev if np.isfinite(dev) else np.inf  # a spline that is not finite is the worst
        if best is None or dev < worst:
            best, heights, worst = surface, h, dev
        if worst <= CHART_DEVIATION * spacing:
            break
    return best, heights


def _chart_support(surface: BSplineSurface, pts: np.ndarray, normals: np.ndarray,
                   edges: np.ndarray, kappa: float) -> np.ndarray:
    """Grid nodes (g, g) over the patch's box where the patch stands for the chart.

    g puts about five nodes on every ``reach`` (below), between 24 and 120 per side.

    A node must lie on the chart's footprint in the plane: every point of a triangle is within
    0.6 of its longest edge of a vertex (the circumradius of an equilateral one is 0.577 of it),
    so nodes that near a chart vertex cover the projected triangles and overhang the chart's edge
    by little more than half a spacing. And the patch there must stay near that vertex: within
    twice ``reach`` of it in space, and off its tangent plane by no more than a twentieth of the
    spacing (three times the patch's RMS offset from the mesh on noisy sheets) plus twice the
    sagitta κ d²/2, κ the sheet's 95th-percentile curvature and d the distance in the plane (a
    slope of 45° at most doubles it). This
    drops the few nodes at a chart's edge where a near-interpolating spline ripples.
    """
    ab = surface.plane_coordinates(pts)
    length = np.linalg.norm(pts[edges[:, 0]] - pts[edges[:, 1]], axis=1)
    reach = 0.6 * np.percentile(np.linalg.norm(ab[edges[:, 0]] - ab[edges[:, 1]], axis=1), 95)
    b = surface.bounds
    g = int(np.clip(5.0 * max(b[1] - b[0], b[3] - b[2]) / reach, 24, 120))
    a_, b_ = np.meshgrid(np.linspace(b[0], b[1], g), np.linspace(b[2], b[3], g), indexing="ij")
    d, near = cKDTree(ab).query(np.c_[a_.ravel(), b_.ravel()], distance_upper_bound=reach)
    keep = np.isfinite(d)
    node = surface._world(a_.ravel()[keep], b_.ravel()[keep])
    v = near[keep]
    offset = np.abs(np.einsum("ij,ij->i", node - pts[v], normals[v]))
    rms = np.sqrt(np.mean(surface.height(pts) ** 2))
    dist = np.linalg.norm(node - pts[v], axis=1)
    tol = max(0.05 * np.median(length), 3.0 * rms) + kappa * d[keep] ** 2
    # Within 45° of the plane, a node d away in the plane is at most √2·d away on the sheet.
    keep[np.flatnonzero(keep)[(offset > tol) | (dist > 2.0 * reach + tol)]] = False
    return keep.reshape(g, g)


def _patch(surface: BSplineSurface, chart: np.ndarray, core: np.ndarray, vertices: np.ndarray,
           normals: np.ndarray, targets: np.ndarray | None,
           owner: np.ndarray | None) -> SurfacePatch:
    n = surface.frame[2]
    tilt = float(np.degrees(np.arccos(np.clip((normals[chart] @ n).min(), -1.0, 1.0))))
    if targets is not None and len(targets):
        mine = targets[np.isin(owner, chart)]
        dev_t = float(surface.distance(mine).max()) if len(mine) else float("nan")
    else:
        dev_t = float("nan")
    return SurfacePatch(surface=surface, vertices=chart, core=core, tilt=tilt,
                        target_deviation=dev_t,
                        mesh_deviation=float(surface.distance(vertices[chart]).max()))


def _overlap_gaps(patches: list[SurfacePatch], vertices: np.ndarray) -> list[SurfacePatch]:
    """Largest distance between neighbouring patches at the mesh vertices they share."""
    n = len(patches)
    member = np.zeros((n, len(vertices)), dtype=bool)
    for i, p in enumerate(patches):
        member[i, p.vertices] = True
    # Feet of every chart vertex on its own patch, measured against every neighbour at once.
    feet = [p.project(vertices[p.vertices]) for p in patches]
    gaps = np.full(n, np.nan)
    for j, b in enumerate(patches):
        pts, who = [], []
        for i, a in enumerate(patches):
            shared = member[j, a.vertices] if i != j else None
            if shared is not None and shared.any():
                pts.append(feet[i][shared])
                who.append(np.full(shared.sum(), i))
        if not pts:
            continue
        d = b.distance(np.concatenate(pts))
        who = np.concatenate(who)
        worst = np.zeros(n)
        np.maximum.at(worst, who, d)
        for i in np.unique(who):
            gaps[i] = np.fmax(gaps[i], worst[i])
            gaps[j] = np.fmax(gaps[j], worst[i])
    return [replace(p, overlap_gap=float(g)) for p, g in zip(patches, gaps, strict=True)]


def _mesh_graph(vertices: np.ndarray, faces: np.ndarray) -> csr_matrix:
    """Symmetric edge-length graph (p, p) of a triangle mesh."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]),
                    axis=1)
    edges = np.unique(edges, axis=0)
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    # A zero-length edge (duplicate vertex) must still join its ends.
    length = np.maximum(length, 1e-12 * max(np.ptp(vertices, axis=0).max(), 1e-300))
    p = len(vertices)
    g = coo_matrix((length, (edges[:, 0], edges[:, 1])), shape=(p, p)).tocsr()
    return g.maximum(g.T).tocsr()


def _check_mesh(vertices, faces, normals, targets):
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces)
    n = np.asarray(normals, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(f"vertices: expected a (p, 3) array, got shape {v.shape}")
    if n.shape != v.shape:
        raise InputError(f"normals: expected shape {v.shape} like the vertices, got {n.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise InputError(f"faces: expected a non-empty (f, 3) integer array, got {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(f"faces: vertex indices must lie in [0, {len(v)})")
    if not (np.isfinite(v).all() and np.isfinite(n).all()):
        raise InputError("vertices and normals must be finite")
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), np.finfo(float).tiny)
    t = None
    if targets is not None:
        t = np.asarray(targets, dtype=float)
        if t.ndim != 2 or t.shape[1] != 3:
            raise InputError(f"targets: expected an (m, 3) array, got shape {t.shape}")
        t = t[np.isfinite(t).all(axis=1)]
    return v, f.astype(np.intp), n, t


# --------------------------------------------------------------------------------------------
# Curves
# --------------------------------------------------------------------------------------------


def fit_curve_atlas(
    polyline: np.ndarray,
    closed: bool,
    *,
    targets: np.ndarray | None = None,
    smoothing: float | None = None,
    degree: int = 3,
) -> list[CurvePatch]:
    """Arc-length B-spline of an ordered polyline, periodic where it closes.

    Parameters
    ----------
    polyline : (p, d) float
        Ordered vertices of the sheet (d = 2 or 3); a closed one does not repeat its first vertex.
    closed : bool
        The polyline closes.
    targets : (m, d) float, optional
        Target points to fit instead of the vertices; each is placed at the arc-length position of
        its projection onto the polyline.
    smoothing : float, optional
        FITPACK smoothing factor; default: the rule of :func:`mmcsa_sym.fitting.fit_curve`.
    degree : int
        Spline degree.

    Returns
    -------
    list of CurvePatch
        One patch.
    """
    line = np.asarray(polyline, dtype=float)
    if line.ndim != 2 or line.shape[1] not in (2, 3) or not np.isfinite(line).all():
        raise InputError(f"polyline: expected a finite (p, 2) or (p, 3) array, got {line.shape}")
    if len(line) < degree + 1:
        raise SheetFitError(f"a degree-{degree} curve needs at least {degree + 1} vertices, "
                            f"got {len(line)}")
    loop = np.vstack([line, line[:1]]) if closed else line
    total = float(np.linalg.norm(np.diff(loop, axis=0), axis=1).sum())
    x = line
    if targets is not None:
        t = np.asarray(targets, dtype=float)
        if t.ndim != 2 or t.shape[1] != line.shape[1]:
            raise InputError(f"targets: expected an (m, {line.shape[1]}) array, got {t.shape}")
        t = t[np.isfinite(t).all(axis=1)]
        if len(t) >= 2 * (degree + 1):
            x = t
    pos = _polyline_position(loop, x)
    if closed:
        pos = np.mod(pos, total)
    order = np.argsort(pos, kind="stable")
    x, pos = x[order], pos[order]
    # Distinct, increasing parameters in [0, 1) (closed) or [0, 1].
    step = np.maximum(np.diff(pos), 1e-6 * total)
    u = np.r_[0.0, np.cumsum(step)] + pos[0]
    if closed:
        u = u / max(total, u[-1] + 1e-6 * total)
    else:
        u = (u - u[0]) / (u[-1] - u[0])
    s = len(x) * _curve_scatter(x, u, closed) if smoothing is None else float(smoothing)
    if closed:
        # The periodic fit starts at u = 0: shift so the first point sits there.
        u0 = u[0]
        u = u - u0
        curve = BSplineCurve(_fit_parametric(np.vstack([x, x[:1]]), np.r_[u, 1.0], s, degree,
                                             True), closed=True)
    else:
        curve = BSplineCurve(_fit_parametric(x, u, s, degree, False), closed=False)
    dev_t = float(curve.distance(x).max()) if x is not line else float("nan")
    return [CurvePatch(curve=curve, target_deviation=dev_t,
                       mesh_deviation=float(curve.distance(line).max()))]


# --------------------------------------------------------------------------------------------
# Across patches
# --------------------------------------------------------------------------------------------


def atlas_distance(patches: list, points: np.ndarray, signed: bool = False) -> np.ndarray:
    """Distance (q,) of points (q, d) to the nearest patch of a sheet.

    Signed: the sign is the one the nearest patch gives (positive along the sheet's normal).
    """
    points = np.asarray(points, dtype=float)
    feet, best = _nearest_feet(patches, points)
    if not signed:
        return np.linalg.norm(points - feet, axis=1)
    d = np.empty(len(points))
    for i, p in enumerate(patches):
        mine = best == i
        if mine.any():
            d[mine] = p.distance(points[mine], signed=True)
    return d


def atlas_project(patches: list, points: np.ndarray) -> np.ndarray:
    """Closest points (q, d) on the nearest patch of a sheet."""
    return _nearest_feet(patches, np.asarray(points, dtype=float))[0]


def _nearest_feet(patches: list, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Feet (q, d) of the points on their nearest patch, and that patch's index (q,).

    A point is projected only onto the patches that can be nearest. The distance u_i to the
    nearest node of patch i's dense sample bounds its distance to the patch from above, and
    u_i − δ_i from below (δ_i the largest gap between neighbouring nodes, more than any point of
    the patch is from a node): patch i can be skipped where u_i − δ_i exceeds the smallest u.
    Projection starts at that nearest node, so the winner is never among the skipped ones. On a
    sphere's 18 patches this projects each point onto 2–3 of them instead of all 18.
    """
    if not patches:
        raise InputError("the sheet has no patches")
    q = len(points)
    if len(patches) == 1:
        return patches[0].project(points), np.zeros(q, dtype=int)
    samples = [p._nodes for p in patches]
    # The smallest u first, on all the nodes at once; then each patch's own tree only counts
    # its nodes within u + δ_i, which a k-d tree prunes fast (an unbounded query of a point
    # across the sphere from a patch visits most of its nodes).
    nearest = cKDTree(np.concatenate([t.data for t, _ in samples])).query(points)[0]
    candidate = np.zeros((len(patches), q), dtype=bool)
    for i, (tree, slack) in enumerate(samples):
        r = nearest + slack * (1 + 1e-9)
        candidate[i] = tree.query_ball_point(points, r, return_length=True) > 0
    feet = np.full(points.shape, np.nan)
    best = np.zeros(q, dtype=int)
    best_d = np.full(q, np.inf)
    for i, p in enumerate(patches):
        idx = np.flatnonzero(candidate[i])
        if not idx.size:
            continue
        f = p.project(points[idx])
        d = np.linalg.norm(f - points[idx], axis=1)
        better = d < best_d[idx]  # ties keep the lower patch index, as argmin does
        sel = idx[better]
        feet[sel], best[sel], best_d[sel] = f[better], i, d[better]
    return feet, best


def _node_sample(spline: BSplineSurface | BSplineCurve) -> tuple[cKDTree, float]:
    """Tree of a patch spline's dense sample (where projection starts) and its largest node
    gap; cached per patch (``_nodes``), as the sample itself is per spline."""
    tree = spline._dense[1]
    if tree.n < 2:
        return tree, np.inf
    # A surface node's gap to its nearest neighbour is one cell side; a point of a cell is
    # within a half diagonal (0.71 of a side) of a corner, so the largest nearest-neighbour gap
    # is a safe bound (the same on a curve's sample).
    return tree, float(tree.query(tree.data, k=2)[0][:, 1].max())


def _as_points(points: np.ndarray, d: int) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim == 1:
        pts = pts[None]
    if pts.ndim != 2 or pts.shape[1] != d:
        raise InputError(f"points: expected a (q, {d}) array, got shape {pts.shape}")
    return pts


def fit_sheet_atlas(sheet: object, *, smoothing: float | None = None,
                    degree: int = 3) -> tuple[list, str | None]:
    """The B-spline patches of a sheet object (``kind``, ``mesh``, ``targets``; see
    :mod:`mmcsa_sym.sheet`), for its ``patches``.

    Returns
    -------
    patches : list of SurfacePatch or CurvePatch
        Empty when the sheet cannot carry a spline. A surface sheet keeps the patches of the
        parts that can, where some cannot.
    error : str or None
        Why not, or which share of the mesh is on no patch, in one line (the run goes on).
    """
    mesh = sheet.mesh
    targets = getattr(sheet, "targets", None)
    try:
        if sheet.kind == "curve":
            order = _polyline_order(mesh.faces, len(mesh.vertices))
            return fit_curve_atlas(mesh.vertices[order], bool(mesh.closed), targets=targets,
                                   smoothing=smoothing, degree=degree), None
        patches, uncovered, failed_at = fit_surface_atlas(
            mesh.vertices, mesh.faces, mesh.normals, targets=targets, smoothing=smoothing,
            degree=degree, partial=True)
        if not uncovered.any():
            return patches, None
        return patches, (f"{uncovered.sum()} of {len(uncovered)} mesh vertices "
                         f"({uncovered.mean():.1%}) are on no patch: {_no_chart(failed_at)}")
    except SheetFitError as err:
        return [], str(err)


def _polyline_order(segments: np.ndarray, p: int) -> np.ndarray:
    """Vertex order along a polyline given by its segments (e, 2): from an end (or vertex
    ``segments[0, 0]`` of a closed one), following each segment once."""
    seg = np.asarray(segments, dtype=int).reshape(-1, 2)
    if len(seg) == 0:
        return np.arange(p)
    if np.array_equal(seg[:, 1], seg[:, 0] + 1) or (
            np.array_equal(seg[:-1, 1], seg[:-1, 0] + 1) and seg[-1, 1] == seg[0, 0]):
        # Already in order (the documented layout): vertices seg[0, 0], ..., one after another.
        first = seg[0, 0]
        n = len(seg) + (0 if seg[-1, 1] == seg[0, 0] else 1)
        return first + np.arange(n)
    nbrs: dict[int, list[int]] = {}
    for a, b in seg:
        nbrs.setdefault(int(a), []).append(int(b))
        nbrs.setdefault(int(b), []).append(int(a))
    ends = [v for v, nb in nbrs.items() if len(nb) == 1]
    start = min(ends) if ends else int(seg[0, 0])
    order, prev, cur = [start], -1, start
    while True:
        nxt = [v for v in nbrs[cur] if v != prev]
        if not nxt or nxt[0] == start:
            break
        prev, cur = cur, nxt[0]
        order.append(cur)
    return np.asarray(order)


def sheet_patches(sheet: object) -> list:
    """The B-spline patches of one entry of ``MMCSA.sheets_``.

    A sheet object carries them in ``patches``; a bare height-field spline
    (:class:`~mmcsa_sym.fitting.BSplineSurface`) or curve is one patch; a sheet that could not be
    fitted (an exception) has none.
    """
    if isinstance(sheet, BaseException) or sheet is None:
        return []
    if hasattr(sheet, "patches"):
        # A height-field sheet keeps its one bare spline; wrap it like the rest.
        return [q for p in sheet.patches for q in sheet_patches(p)]
    if isinstance(sheet, SurfacePatch | CurvePatch):
        return [sheet]
    empty = np.array([], dtype=int)
    if isinstance(sheet, BSplineSurface):
        return [SurfacePatch(surface=sheet, vertices=empty, core=empty, tilt=float("nan"),
                             target_deviation=float("nan"), mesh_deviation=float("nan"))]
    if isinstance(sheet, BSplineCurve):
        return [CurvePatch(curve=sheet, target_deviation=float("nan"),
                           mesh_deviation=float("nan"))]
    raise InputError(f"not a sheet: {type(sheet).__name__}")
