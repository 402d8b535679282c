"""B-spline curves and surfaces through the target points of each sheet.

Curves (plane curves, d = 2, and space curves, d = 3)
    The points are put in order along the curve (k-NN graph -> minimum spanning tree -> its
    longest path; every point is then projected onto a lightly smoothed copy of that path),
    parameterised by chord length on [0, 1] and fitted with
    :func:`scipy.interpolate.make_splprep` (FITPACK's ``splprep`` before SciPy 1.15). A curve whose
    ends are no farther apart than 1.5 times the longest step between consecutive ordered points
    or the sum of the ends' 3rd-nearest-neighbour distances (and than a fifth of its length) is
    closed and gets a periodic spline.

Surfaces (d = 3)
    A sheet is a height field h(u, v) over its best-fit (PCA) plane, fitted with FITPACK's smoothing
    bivariate spline (:func:`scipy.interpolate.bisplrep`) and evaluated as a
    :class:`scipy.interpolate.NdBSpline`. A sheet that folds over the plane (a closed surface, or
    one whose normal turns by more than 80° from the plane normal) raises :class:`SheetFitError`.

Smoothing rule
    With ``smoothing=None`` the FITPACK smoothing factor is s = p·σ̂², p the number of points and
    σ̂² the mean squared leave-one-out residual of a local polynomial fit, divided by
    1 + leverage so that it estimates the noise variance: for curves a cubic in the curve
    parameter over 9 consecutive points; for surfaces a cubic height over the 20 nearest
    neighbours in the plane (a quadratic over 12 below 40 points). Residuals above 25 times their
    median are clipped first, so a few outliers do not make the spline stiff. These local fits
    follow smooth sheets to high order, so clean data give σ̂ ≈ 0 and a (near-)interpolating
    spline; on a coarsely sampled curved sheet the remaining model error acts as σ̂. A float
    ``smoothing`` is used as s directly.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import numpy as np
from scipy.interpolate import BSpline, NdBSpline, bisplrep, make_interp_spline
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
from scipy.spatial import cKDTree

from mmcsa_sym.errors import FitError, InputError
from mmcsa_sym.parallel import map_each

try:  # SciPy >= 1.15
    from scipy.interpolate import make_splprep
except ImportError:  # pragma: no cover - exercised only on old SciPy
    make_splprep = None

__all__ = [
    "BSplineCurve",
    "BSplineSurface",
    "SheetFitError",
    "fit_curve",
    "fit_sheets",
    "fit_surface",
    "order_curve_points",
]

# A sheet whose normal turns farther than this from its plane normal is not a usable height field.
_MAX_TILT_DEG = 80.0
# Fraction of points allowed to fail a fold test before the sheet is rejected (noise, rim effects).
_FOLD_FRACTION = 0.01
# Curves: ends closer than this many times the longest link of the ordered chain meet.
_CLOSE_GAP = 1.5
# Upper bound on the knots of a curve; more only costs time on dense sheets.
_MAX_CURVE_KNOTS = 400


class SheetFitError(FitError):
    """A sheet cannot be fitted by a B-spline curve or surface; the message says why."""


# --------------------------------------------------------------------------------------------
# Curves
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BSplineCurve:
    """A parametric B-spline curve c(u), u in [0, 1].

    Attributes
    ----------
    spline : scipy.interpolate.BSpline
        Vector-valued spline, ``spline(u)`` is (q, d).
    closed : bool
        Periodic curve; u is then taken modulo 1.
    """

    spline: BSpline
    closed: bool = False

    @property
    def dim(self) -> int:
        """Dimension d of the space the curve lives in."""
        return int(self.spline.c.shape[1])

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """Evaluate: u (q,) -> (q, d) points."""
        u = np.asarray(u, dtype=float)
        u = np.mod(u, 1.0) if self.closed else np.clip(u, 0.0, 1.0)
        return self.spline(u)

    def sample(self, q: int) -> np.ndarray:
        """``q`` points at equally spaced parameters, (q, d); a closed curve omits u = 1."""
        return self(np.linspace(0.0, 1.0, q, endpoint=not self.closed))

    @cached_property
    def _dense(self) -> tuple[np.ndarray, cKDTree]:
        q = max(2000, 20 * len(self.spline.c))
        u = np.linspace(0.0, 1.0, q, endpoint=not self.closed)
        return u, cKDTree(self(u))

    def project(self, points: np.ndarray, iterations: int = 4) -> np.ndarray:
        """Parameter of the nearest curve point: points (p, d) -> u (p,).

        Starts from the nearest of a dense sample and refines by Gauss-Newton steps on
        ‖c(u) − P‖².
        """
        points = np.asarray(points, dtype=float)
        grid, tree = self._dense
        u = grid[tree.query(points)[1]]
        d1 = self.spline.derivative(1)
        for _ in range(iterations):
            uu = np.mod(u, 1.0) if self.closed else u
            r = points - self.spline(uu)
            du = d1(uu)
            step = np.einsum("ij,ij->i", r, du) / np.maximum(np.einsum("ij,ij->i", du, du),
                                                             np.finfo(float).tiny)
            # A step never needs to exceed the sample spacing; this keeps the iteration local.
            span = 2.0 / len(grid)
            u = uu + np.clip(step, -span, span)
            u = np.mod(u, 1.0) if self.closed else np.clip(u, 0.0, 1.0)
        return u

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of points (p, d) to the curve, (p,)."""
        points = np.asarray(points, dtype=float)
        return np.linalg.norm(points - self(self.project(points)), axis=1)


def order_curve_points(
    points: np.ndarray, *, k: int = 10, half: int = 2
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Order unordered samples of a curve along it.

    The longest path (diameter) of the minimum spanning tree of the k-NN graph is the backbone;
    after a moving average over 2·half + 1 of its vertices, every point is projected onto it.

    Parameters
    ----------
    points : (p, d) float
        Samples of one curve, in any order, possibly noisy.
    k : int
        Neighbours per point in the graph.
    half : int
        Half-width of the moving average that smooths the backbone.

    Returns
    -------
    order : (p,) int
        Permutation of the points from one end to the other.
    position : (p,) float
        Arc-length position of ``points[order]`` along the backbone, non-decreasing.
    closed : bool
        The two ends meet (see the module docstring): a closed curve.
    """
    points = np.asarray(points, dtype=float)
    p = len(points)
    if p < 3:
        return np.arange(p), np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0),
                                                                axis=1))], False
    tree = cKDTree(points)
    graph = _knn_graph(points, tree, min(k, p - 1))
    mst = minimum_spanning_tree(graph)
    mst = mst + mst.T
    # Tree diameter by two sweeps: the farthest node from any node is one end of the longest path.
    far = int(np.argmax(dijkstra(mst, indices=0)))
    dist, pred = dijkstra(mst, indices=far, return_predecessors=True)
    node = int(np.argmax(dist))
    path = [node]
    while pred[node] >= 0:
        node = int(pred[node])
        path.append(node)
    order, pos = _order_along(points, points[np.asarray(path)], half)
    ordered = points[order]
    steps = np.linalg.norm(np.diff(ordered, axis=0), axis=1)
    gap = np.linalg.norm(ordered[-1] - ordered[0])
    # Cutting a closed curve open removes one of its shortest links, so the end-to-end gap is no
    # longer than the longest link already in the chain (with random sampling that may be many
    # median spacings), or, in a noisy band whose backbone ends overlap, than the ends' local
    # neighbourhood radii. An open curve's gap is its whole span.
    ends = ordered[[0, -1]]
    reach = tree.query(ends, k=min(4, p))[0][:, -1].sum()
    closed = bool(p >= 8 and gap <= _CLOSE_GAP * max(steps.max(), reach)
                  and steps.sum() > 5.0 * gap)
    return order, pos, closed


def _order_along(points: np.ndarray, path: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """Sort points by their projection onto the smoothed polyline ``path``."""
    pos = _polyline_position(_smooth_polyline(path, half), points)
    order = np.argsort(pos, kind="stable")
    return order, pos[order]


def fit_curve(
    points: np.ndarray,
    *,
    smoothing: float | None = None,
    degree: int = 3,
    closed: bool | None = None,
) -> BSplineCurve:
    """Fit a B-spline curve to unordered samples of one curve.

    The parameter of a point is its arc-length position along the (smoothed) backbone of
    :func:`order_curve_points`, scaled to [0, 1]; on clean data that is the chord length. When
    the scatter across the curve exceeds the spacing along it, the scatter is estimated on every
    2nd, 4th, ... point and the backbone smoothed over as many more points, until a 9-point window
    spans at least 8 σ̂ of arc length, so the order does not zigzag across the band.

    Parameters
    ----------
    points : (p, d) float
        Samples (d = 2 or 3), any order.
    smoothing : float, optional
        FITPACK smoothing factor s (sum of squared residuals allowed). Default: the rule in the
        module docstring.
    degree : int
        Spline degree (3: cubic).
    closed : bool, optional
        Force a closed (periodic) or open curve; detected from the data when None.

    Returns
    -------
    BSplineCurve

    Raises
    ------
    SheetFitError
        Too few points, or points that are not finite.
    """
    pts = _merge_duplicates(_clean_points(points, None, "curve"))
    need = degree + 1
    if len(pts) < need:
        raise SheetFitError(
            f"a degree-{degree} curve needs at least {need} distinct points, got {len(pts)}"
        )
    order, pos, detected = order_curve_points(pts)
    is_closed = detected if closed is None else bool(closed)
    if is_closed and len(pts) < 2 * degree + 2:
        is_closed = False
    x = pts[order]
    u = _unit_parameter(x, pos, is_closed)
    var = _curve_scatter(x, u, is_closed)
    stride = 1
    if var > 0:
        length = pos[-1] - pos[0]
        # The noise estimate is the same on every stride-th point, so thin rather than widen the
        # window: the cost stays flat however dense the band is.
        while len(x) // (2 * stride) >= 20:
            span = np.median(u[8 * stride:] - u[:-8 * stride]) * length
            if span >= 8.0 * np.sqrt(var):
                break
            stride *= 2
            var = _curve_scatter(x[::stride], u[::stride], is_closed)
        if stride > 1:
            sub, pos = _order_along(x, x, 4 * stride)
            x = x[sub]
            u = _unit_parameter(x, pos, is_closed)
            var = _curve_scatter(x[::stride], u[::stride], is_closed)
    s = len(x) * var if smoothing is None else float(smoothing)
    if is_closed:
        x = np.vstack([x, x[:1]])  # the periodic fit takes the first point again at u = 1
    return BSplineCurve(_fit_parametric(x, u if not is_closed else np.r_[u, 1.0], s, degree,
                                        is_closed), closed=is_closed)


def _unit_parameter(x: np.ndarray, pos: np.ndarray, closed: bool) -> np.ndarray:
    """Strictly increasing parameters in [0, 1) (closed) or [0, 1] from backbone positions."""
    step = np.diff(pos)
    total = pos[-1] - pos[0] + (np.linalg.norm(x[-1] - x[0]) if closed else 0.0)
    # Points that project onto the same spot (beyond an end, or on a tie) still need distinct
    # parameters; a millionth of the length keeps them apart without distorting the rest.
    u = np.r_[0.0, np.cumsum(np.maximum(step, 1e-6 * total))]
    total = u[-1] + (total - (pos[-1] - pos[0]) if closed else 0.0)
    return u / total


def _fit_parametric(x: np.ndarray, u: np.ndarray, s: float, k: int, closed: bool) -> BSpline:
    """Spline x(u) through ordered points x (p, d) at parameters u in [0, 1]; axis 0 is u."""
    extrapolate = "periodic" if closed else True
    size = np.ptp(x, axis=0).max()
    if s <= (1e-10 * size) ** 2 * len(x):
        # Clean data: interpolate, which is exact and far cheaper than driving the smoother to 0.
        spl = make_interp_spline(u, x, k=k, bc_type="periodic" if closed else None)
        return BSpline(spl.t, spl.c, k, extrapolate=extrapolate)
    p = len(x)
    nest = max(2 * (k + 1), min(p + k + 1, p // 2 + 2 * (k + 1), _MAX_CURVE_KNOTS))
    if closed:
        nest = max(nest, 2 * (k + 1) + 1)
    with warnings.catch_warnings():
        # "s too small" only means the knot budget was reached: the least-squares spline on those
        # knots is returned, which is what we want for a nearly clean sheet.
        warnings.simplefilter("ignore", RuntimeWarning)
        if make_splprep is not None:
            spl, _ = make_splprep(list(x.T), u=u, s=s, k=k, nest=nest,
                                  bc_type="periodic" if closed else None)
            t, c = spl.t, np.asarray(spl.c)
            if c.shape[0] != len(t) - k - 1:
                c = c.T
        else:  # pragma: no cover - SciPy < 1.15
            from scipy.interpolate import splprep

            (t, c, _), _ = splprep(list(x.T), u=u, s=s, k=k, nest=nest, per=int(closed),
                                   quiet=2)
            c = np.asarray(c).T
    return BSpline(t, c, k, extrapolate=extrapolate)


def _curve_scatter(x: np.ndarray, u: np.ndarray, closed: bool, half: int = 4) -> float:
    """Noise variance per point (summed over coordinates) of ordered curve samples x (p, d)."""
    p = len(x)
    w = 2 * half + 1
    if p < w + 1:
        return 0.0
    offsets = np.arange(-half, half + 1)
    centre = np.arange(p)
    if closed:
        idx = centre[:, None] + offsets[None, :]
        wraps = np.floor_divide(idx, p)
        idx = np.mod(idx, p)
        t = u[idx] + wraps * 1.0
    else:
        start = np.clip(centre - half, 0, p - w)
        idx = start[:, None] + np.arange(w)[None, :]
        t = u[idx]
    local = idx == centre[:, None]
    t = t - u[centre][:, None]
    scale = np.maximum(np.abs(t).max(axis=1, keepdims=True), np.finfo(float).tiny)
    t = t / scale
    A = t[..., None] ** np.arange(4)  # cubic in the chord parameter
    # Leave the centre out: its residual then measures noise, not the fit's flexibility.
    A_fit = np.where(local[..., None], 0.0, A)
    y = np.where(local[..., None], 0.0, x[idx])
    a0 = A[local]  # (p, 4) design row of each centre
    G = np.linalg.pinv(A_fit)  # (p, 4, w)
    coef = G @ y  # (p, 4, d)
    r = x - np.einsum("ij,ijd->id", a0, coef)
    lev = np.einsum("ij,ijk,ik->i", a0, G @ np.swapaxes(G, 1, 2), a0)
    r2 = np.einsum("ij,ij->i", r, r) / (1.0 + lev)
    return _robust_mean(r2)


# --------------------------------------------------------------------------------------------
# Surfaces
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BSplineSurface:
    """A height-field B-spline surface over a plane.

    The world point at normalised parameters (u, v) in [0, 1]² is
    ``origin + a·frame[0] + b·frame[1] + h(a, b)·frame[2]`` with a, b the plane coordinates
    ``bounds[0] + u·(bounds[1] − bounds[0])`` and ``bounds[2] + v·(bounds[3] − bounds[2])``.

    Attributes
    ----------
    origin : (3,) float
        Centroid of the fitted points.
    frame : (3, 3) float
        Right-handed orthonormal rows (e_u, e_v, n); n is the plane normal.
    bounds : (4,) float
        (a_min, a_max, b_min, b_max), the box of the points in plane coordinates.
    spline : scipy.interpolate.NdBSpline
        The height h(a, b).
    support : (g, g) bool
        Nodes of a g x g grid over the box that lie near the data; the spline is extrapolated
        elsewhere (for example in the corners of a disc-shaped sheet) and :meth:`distance`
        ignores those parts.
    """

    origin: np.ndarray
    frame: np.ndarray
    bounds: np.ndarray
    spline: NdBSpline
    support: np.ndarray = field(repr=False)

    def _plane(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        b = self.bounds
        return b[0] + u * (b[1] - b[0]), b[2] + v * (b[3] - b[2])

    def _world(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        h = self.spline(np.stack([a, b], axis=-1))
        return self.origin + a[..., None] * self.frame[0] + b[..., None] * self.frame[1] \
            + h[..., None] * self.frame[2]

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Evaluate at normalised parameters: u, v (q,) in [0, 1] -> (q, 3) world points."""
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        v = np.clip(np.asarray(v, dtype=float), 0.0, 1.0)
        return self._world(*self._plane(u, v))

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed offset along the plane normal of points (p, 3) from the surface, (p,)."""
        q = (np.asarray(points, dtype=float) - self.origin) @ self.frame.T
        return q[:, 2] - self.spline(q[:, :2])

    def sample(self, nu: int, nv: int) -> np.ndarray:
        """Grid of points at equally spaced parameters, (nu, nv, 3)."""
        u, v = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv), indexing="ij")
        return self(u.ravel(), v.ravel()).reshape(nu, nv, 3)

    @cached_property
    def _dense(self) -> tuple[np.ndarray, cKDTree]:
        g = self.support.shape[0]
        u, v = np.meshgrid(np.linspace(0, 1, g), np.linspace(0, 1, g), indexing="ij")
        uv = np.c_[u.ravel(), v.ravel()][self.support.ravel()]
        return uv, cKDTree(self(uv[:, 0], uv[:, 1]))

    def distance(self, points: np.ndarray, iterations: int = 4) -> np.ndarray:
        """Distance of points (p, 3) to the supported part of the surface, (p,).

        Starts from the nearest node of a dense sample and refines the foot point by
        Gauss-Newton steps, staying inside the parameter box.
        """
        points = np.asarray(points, dtype=float)
        return np.linalg.norm(self.nearest(points, iterations) - points, axis=1)

    def nearest(self, points: np.ndarray, iterations: int = 4) -> np.ndarray:
        """Foot points (p, 3) on the supported part of the surface of points (p, 3).

        See :meth:`distance`; ``self.plane_coordinates(nearest)`` gives their (a, b).
        """
        return self._world(*self._foot(np.asarray(points, dtype=float), iterations))

    def plane_coordinates(self, points: np.ndarray) -> np.ndarray:
        """Plane coordinates (a, b) of points (p, 3), (p, 2)."""
        return ((np.asarray(points, dtype=float) - self.origin) @ self.frame[:2].T)

    def _foot(self, points: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray]:
        q = (points - self.origin) @ self.frame.T
        uv, tree = self._dense
        a, b = self._plane(*uv[tree.query(points)[1]].T)
        lo, hi = self.bounds[[0, 2]], self.bounds[[1, 3]]
        for _ in range(iterations):
            ab = np.stack([a, b], axis=-1)
            h = self.spline(ab)
            ha, hb = self.spline(ab, nu=(1, 0)), self.spline(ab, nu=(0, 1))
            # Residual and Jacobian of S(a, b) − P in the plane frame.
            r = np.stack([a - q[:, 0], b - q[:, 1], h - q[:, 2]], axis=-1)
            J = np.stack([np.stack([np.ones_like(ha), np.zeros_like(ha), ha], -1),
                          np.stack([np.zeros_like(hb), np.ones_like(hb), hb], -1)], axis=-1)
            JtJ = np.einsum("pki,pkj->pij", J, J)
            # JᵀJ = I + ∇h∇hᵀ is singular only in floating point, for an enormous or non-finite
            # slope (far outside the data): no step there.
            rhs = np.einsum("pki,pk->pi", J, r)
            det = JtJ[:, 0, 0] * JtJ[:, 1, 1] - JtJ[:, 0, 1] * JtJ[:, 1, 0]
            bad = ~(np.isfinite(det) & np.isfinite(rhs).all(axis=1)
                    & (det > 1e-12 * (JtJ[:, 0, 0] + JtJ[:, 1, 1]) ** 2))
            JtJ[bad] = np.eye(2)
            det[bad] = 1.0
            rhs[bad] = 0.0
            # The 2 x 2 systems by Cramer's rule: a batched LAPACK solve costs 10x more here.
            step = np.stack([JtJ[:, 1, 1] * rhs[:, 0] - JtJ[:, 0, 1] * rhs[:, 1],
                             JtJ[:, 0, 0] * rhs[:, 1] - JtJ[:, 1, 0] * rhs[:, 0]], -1)
            step /= det[:, None]
            ab = np.clip(ab - step, lo, hi)
            a, b = ab[:, 0], ab[:, 1]
        return a, b


def fit_surface(
    points: np.ndarray,
    *,
    smoothing: float | None = None,
    degree: int = 3,
    normal: np.ndarray | None = None,
    knot_spacing: float | None = None,
) -> BSplineSurface:
    """Fit a height-field B-spline surface over the points' best-fit plane.

    Parameters
    ----------
    points : (p, 3) float
        Samples of one sheet, any order.
    smoothing : float, optional
        FITPACK smoothing factor s. Default: the rule in the module docstring.
    degree : int
        Spline degree in both directions (3: bicubic).
    normal : (3,) float, optional
        Plane normal to use instead of the best-fit one, kept with its sign (an atlas chart
        passes the mean of its oriented sheet normals).

    Returns
    -------
    BSplineSurface
        Its plane normal ``frame[2]`` is ``normal`` normalised, or else the best-fit normal with a
        positive coordinate along its largest-magnitude axis.
    knot_spacing : float, optional
        Smallest mean knot spacing FITPACK may reach in the plane. Near-interpolation of clean
        samples otherwise places knots closer than the samples and the spline ripples between
        them; an atlas chart passes twice its mesh spacing.

    Raises
    ------
    SheetFitError
        Too few points, points that are not finite, or a sheet that folds over its plane.
    """
    pts = _merge_duplicates(_clean_points(points, 3, "surface"))
    need = (degree + 1) ** 2
    p = len(pts)
    if p < need:
        raise SheetFitError(
            f"a degree-{degree} surface needs at least {need} distinct points, got {p}"
        )
    origin = pts.mean(axis=0)
    _, sv, vt = np.linalg.svd(pts - origin, full_matrices=False)
    if sv[1] <= 1e-9 * sv[0]:
        raise SheetFitError("the points lie on a line; they do not span a surface")
    if normal is None:
        normal = vt[2] * (-1.0 if vt[2][np.argmax(np.abs(vt[2]))] < 0 else 1.0)
        e_u = vt[0]
    else:
        normal = np.asarray(normal, dtype=float)
        normal = normal / np.linalg.norm(normal)
        flat = pts - origin - np.outer((pts - origin) @ normal, normal)
        e_u = np.linalg.svd(flat, full_matrices=False)[2][0]
        e_u = e_u - (e_u @ normal) * normal
        e_u /= np.linalg.norm(e_u)
        # SVD leaves the sign free; fixing it by the skew of the points keeps the fit equivariant
        # under rigid motions (FITPACK's knots depend on the in-plane axes).
        if np.sum((flat @ e_u) ** 3) < 0:
            e_u = -e_u
    frame = np.stack([e_u, np.cross(normal, e_u), normal])
    q = (pts - origin) @ frame.T
    _check_height_field(pts, q, normal)

    s = p * _surface_scatter(q) if smoothing is None else float(smoothing)
    bounds = np.array([q[:, 0].min(), q[:, 0].max(), q[:, 1].min(), q[:, 1].max()])
    size = np.ptp(q, axis=0).max()
    nest = {}
    if knot_spacing is not None:
        nest = {f"n{ax}est": 2 * (degree + 1) + int((bounds[2 * i + 1] - bounds[2 * i])
                                                    // knot_spacing)
                for i, ax in enumerate("xy")}
    for _ in range(6):
        tck, fp, ier, msg = bisplrep(q[:, 0], q[:, 1], q[:, 2], kx=degree, ky=degree, s=s,
                                     xb=bounds[0], xe=bounds[1], yb=bounds[2], ye=bounds[3],
                                     full_output=1, quiet=1, **nest)
        if ier >= 10:
            raise SheetFitError(f"the surface spline fit failed: {' '.join(str(msg).split())}")
        tx, ty, c, kx, ky = tck
        spline = NdBSpline((tx, ty), np.asarray(c).reshape(len(tx) - kx - 1, len(ty) - ky - 1),
                           (kx, ky))
        # With s near 0 FITPACK can stop on "s too small" (ier 2..5) and, for ier 2, hand back a
        # spline far from its own reported residual; then ask for a little more smoothing.
        if ier <= 1:
            break
        sse = float(np.sum((q[:, 2] - spline(q[:, :2])) ** 2))
        if sse <= 10.0 * max(fp, s) + p * (1e-9 * size) ** 2:
            break
        s = max(100.0 * s, p * (1e-7 * size) ** 2)
    return BSplineSurface(origin=origin, frame=frame, bounds=bounds, spline=spline,
                          support=_support_mask(q[:, :2], bounds))


def _check_height_field(pts: np.ndarray, q: np.ndarray, normal: np.ndarray) -> None:
    """Raise SheetFitError unless the points are a height field over the plane of ``normal``.

    Both tests need neighbourhoods that are flat at the noise scale; a noisy band that is thick
    compared with the spacing is first thinned (a seeded random half at a time) until the median
    ratio of the smallest to the middle singular value of the 12-point neighbourhoods is below 0.3.
    """
    keep = np.random.default_rng(0).permutation(len(pts))
    while True:
        sub = np.sort(keep)
        kk = min(12, len(sub) - 1)
        d3, nb3 = cKDTree(pts[sub]).query(pts[sub], k=kk + 1)
        nbh = pts[sub][nb3]
        _, sv, vts = np.linalg.svd(nbh - nbh.mean(axis=1, keepdims=True), full_matrices=False)
        flat = np.median(sv[:, 2] / np.maximum(sv[:, 1], np.finfo(float).tiny))
        if flat < 0.3 or len(keep) < 128:
            break
        keep = keep[: len(keep) // 2]
    pts, q = pts[sub], q[sub]
    p = len(pts)
    allowed = max(2, int(_FOLD_FRACTION * p))
    spacing = np.median(d3[:, 1])
    # One-to-one: points that are neighbours in the plane must be neighbours in space. With the
    # slope bounded by 80°, ‖ΔX‖ ≤ ‖Δ(u, v)‖/cos 80° < 6‖Δ(u, v)‖.
    duv, nbuv = cKDTree(q[:, :2]).query(q[:, :2], k=min(8, p - 1) + 1)
    dxyz = np.linalg.norm(pts[nbuv] - pts[:, None, :], axis=2)
    limit = 1.0 / np.cos(np.radians(_MAX_TILT_DEG)) * np.maximum(duv, spacing) + spacing
    overlapped = (dxyz > limit).any(axis=1)
    # Tilt: local PCA normals of the 3-D neighbourhoods.
    tilted = np.abs(vts[:, 2, :] @ normal) < np.cos(np.radians(_MAX_TILT_DEG))
    if overlapped.sum() > allowed or tilted.sum() > allowed:
        raise SheetFitError(
            "cannot be parameterised as a height field over its best-fit plane: it folds over "
            "(closed or strongly curved surface)"
        )


def _surface_scatter(q: np.ndarray) -> float:
    """Noise variance of heights q[:, 2] over plane coordinates q[:, :2], from local polynomials.

    Each height is predicted from its nearest neighbours in the plane (20 with a cubic, or 12 with a
    quadratic when there are fewer than 40 points), leaving the point itself out.
    """
    p = len(q)
    if p >= 40:
        k, cubic = 20, True
    elif p >= 14:
        k, cubic = 12, False
    else:
        return 0.0
    _, nb = cKDTree(q[:, :2]).query(q[:, :2], k=k + 1)
    nb = nb[:, 1:]  # leave the point itself out
    rel = q[nb, :2] - q[:, None, :2]
    scale = np.maximum(np.abs(rel).max(axis=(1, 2)), np.finfo(float).tiny)[:, None, None]
    rel = rel / scale
    a, b = rel[..., 0], rel[..., 1]
    cols = [np.ones_like(a), a, b, a * a, a * b, b * b]
    if cubic:
        cols += [a**3, a * a * b, a * b * b, b**3]
    A = np.stack(cols, axis=-1)  # (p, k, n_coef)
    y = q[nb, 2]
    # The prediction at the point itself is the constant term e0ᵀ(AᵀA)⁻¹Aᵀy and its leverage
    # e0ᵀ(AᵀA)⁻¹e0: one small solve per point (normal equations on unit-scaled coordinates are
    # well conditioned) costs a fraction of a pseudo-inverse.
    M = np.einsum("pki,pkj->pij", A, A)
    rhs = np.stack([np.einsum("pki,pk->pi", A, y), np.broadcast_to(np.eye(A.shape[2])[0],
                                                                   (p, A.shape[2]))], axis=-1)
    try:
        x = np.linalg.solve(M, rhs)
        pred, lev = x[:, 0, 0], x[:, 0, 1]
        if not (np.isfinite(pred).all() and np.isfinite(lev).all() and (lev > 0).all()):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:  # degenerate neighbourhoods (collinear points)
        G = np.linalg.pinv(A)  # (p, n_coef, k)
        pred = np.einsum("pk,pk->p", G[:, 0, :], y)
        lev = np.einsum("ik,ik->i", G[:, 0, :], G[:, 0, :])
    r = q[:, 2] - pred
    return _robust_mean(r * r / (1.0 + lev))


def _support_mask(ab: np.ndarray, bounds: np.ndarray, g: int = 120) -> np.ndarray:
    """Grid nodes (g, g) over ``bounds`` within 2 data spacings of some data point."""
    tree = cKDTree(ab)
    spacing = np.median(tree.query(ab, k=2)[0][:, 1])
    a, b = np.meshgrid(np.linspace(bounds[0], bounds[1], g), np.linspace(bounds[2], bounds[3], g),
                       indexing="ij")
    cell = max((bounds[1] - bounds[0]) / (g - 1), (bounds[3] - bounds[2]) / (g - 1))
    near = tree.query(np.c_[a.ravel(), b.ravel()])[0] <= 2.0 * spacing + cell
    return near.reshape(g, g)


# --------------------------------------------------------------------------------------------
# Sheets
# --------------------------------------------------------------------------------------------


def fit_sheets(
    targets: np.ndarray,
    *,
    kind: Literal["curve", "surface"],
    smoothing: float | None = None,
    degree: int = 3,
) -> list[BSplineCurve | BSplineSurface | SheetFitError]:
    """Fit one B-spline per sheet.

    Parameters
    ----------
    targets : (m, s, d) float
        Ordered target points (sheet j is ``targets[:, j]``); NaN rows are left out.
    kind : {"curve", "surface"}
        What a sheet is.
    smoothing : float, optional
        FITPACK smoothing factor for every sheet; default: the rule in the module docstring.
    degree : int
        Spline degree.

    Returns
    -------
    sheets : list of length s
        A :class:`BSplineCurve` or :class:`BSplineSurface` per sheet, or, for a sheet that cannot
        be fitted, the :class:`SheetFitError` saying why (``"sheet 1: ..."``), so one bad sheet
        does not stop the run.
    """
    if kind not in ("curve", "surface"):
        raise InputError(f"kind: expected 'curve' or 'surface', got {kind!r}")
    targets = np.asarray(targets, dtype=float)
    if targets.ndim != 3:
        raise InputError(f"targets: expected an (m, s, d) array, got shape {targets.shape}")
    fit = fit_curve if kind == "curve" else fit_surface

    def one(j: int) -> BSplineCurve | BSplineSurface | SheetFitError:
        pts = targets[:, j]
        pts = pts[np.isfinite(pts).all(axis=1)]
        try:
            return fit(pts, smoothing=smoothing, degree=degree)
        except SheetFitError as err:
            return SheetFitError(f"sheet {j}: {err}")

    # One sheet per worker of the fit (mmcsa_sym.parallel).
    return map_each(one, range(targets.shape[1]))


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _clean_points(points: np.ndarray, d: int | None, what: str) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or (d is not None and pts.shape[1] != d) or pts.shape[1] < 2:
        want = f"(p, {d})" if d is not None else "(p, 2) or (p, 3)"
        raise SheetFitError(f"a {what} needs points of shape {want}, got {pts.shape}")
    if not np.isfinite(pts).all():
        raise SheetFitError(f"{what} points must be finite (drop NaN rows first)")
    return pts


def _merge_duplicates(pts: np.ndarray) -> np.ndarray:
    """Drop points closer than 1e-9·size to an earlier one (they break chord parameters)."""
    if len(pts) < 2:
        return pts
    size = np.ptp(pts, axis=0).max()
    pairs = cKDTree(pts).query_pairs(1e-9 * size if size > 0 else 0.0, output_type="ndarray")
    if len(pairs) == 0:
        return pts
    keep = np.ones(len(pts), dtype=bool)
    keep[pairs.max(axis=1)] = False
    return pts[keep]


def _knn_graph(points: np.ndarray, tree: cKDTree, k: int):
    """Symmetric k-NN distance graph, made connected by joining nearest components."""
    p = len(points)
    dist, nb = tree.query(points, k=k + 1)
    rows = [np.repeat(np.arange(p), k)]
    cols = [nb[:, 1:].ravel()]
    vals = [dist[:, 1:].ravel()]
    floor = 1e-12 * max(np.ptp(points, axis=0).max(), np.finfo(float).tiny)
    while True:
        graph = coo_matrix((np.maximum(np.concatenate(vals), floor),
                            (np.concatenate(rows), np.concatenate(cols))), shape=(p, p)).tocsr()
        graph = graph.maximum(graph.T)
        n_comp, comp = connected_components(graph, directed=False)
        if n_comp == 1:
            return graph
        # Boruvka step: join every component to its nearest point outside it.
        for c in range(n_comp):
            inside = np.flatnonzero(comp == c)
            outside = np.flatnonzero(comp != c)
            d, j = cKDTree(points[outside]).query(points[inside])
            best = int(np.argmin(d))
            rows.append(np.array([inside[best]]))
            cols.append(np.array([outside[j[best]]]))
            vals.append(np.array([d[best]]))


def _smooth_polyline(path: np.ndarray, half: int) -> np.ndarray:
    """Moving average over 2·half + 1 vertices, the window shrinking so the ends stay put."""
    n = len(path)
    if n < 3:
        return path
    csum = np.vstack([np.zeros(path.shape[1]), np.cumsum(path, axis=0)])
    i = np.arange(n)
    h = np.minimum(np.minimum(i, n - 1 - i), half)
    return (csum[i + h + 1] - csum[i - h]) / (2 * h + 1)[:, None]


def _polyline_position(line: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Arc-length position along ``line`` (L, d) of the projection of every point (p, d)."""
    seg = np.diff(line, axis=0)
    length = np.linalg.norm(seg, axis=1)
    cum = np.r_[0.0, np.cumsum(length)]
    _, near = cKDTree(line).query(points)
    best_pos = np.zeros(len(points))
    best_d = np.full(len(points), np.inf)
    for s in (near - 1, near):  # the two segments that meet at the nearest vertex
        ok = (s >= 0) & (s < len(seg))
        s = np.clip(s, 0, len(seg) - 1)
        a, v = line[s], seg[s]
        vv = np.maximum(np.einsum("ij,ij->i", v, v), np.finfo(float).tiny)
        t = np.clip(np.einsum("ij,ij->i", points - a, v) / vv, 0.0, 1.0)
        d = np.linalg.norm(points - (a + t[:, None] * v), axis=1)
        better = ok & (d < best_d)
        best_d[better] = d[better]
        best_pos[better] = cum[s[better]] + t[better] * length[s[better]]
    return best_pos


def _robust_mean(r2: np.ndarray) -> float:
    """Mean of squared residuals after clipping those above 25 times their median."""
    if r2.size == 0:
        return 0.0
    return float(np.mean(np.minimum(r2, 25.0 * np.median(r2))))
