"""Seeded synthetic point clouds for the experiments of the paper (Sect. 5).

Every generator returns a :class:`Dataset`: the mixed, shuffled points, the
true sheet index of every point, suggested reference points on the middle
curve/surface, every protocol parameter, and the exact geometry, so that the
distance of any point (a target point, say) to a true sheet can be measured.

Conventions
-----------
- Sheets are ordered along a stated normal; sheet 0 is the lowest one. For
  graphs z = f(x, y) (or y = f(x)) the unit normal is oriented towards +z
  (+y), for closed shapes and cylinders it points away from the centre/axis.
- An offset sheet is the TRUE offset: base points moved by the offset along
  the unit normal (not a vertical shift).
- Noise is isotropic Gaussian with std ``noise_fraction * offset`` unless a
  generator says otherwise; it is added after the offset.
- ``distance`` measures the distance to the sheet continued smoothly beyond
  the sampled domain (the graph over the whole plane, the curve with its end
  pieces extrapolated, the full helix/cylinder). For points near the sampled
  part this is the distance to the sampled part.
- The default wall thickness of the surface experiments is
  ``PAPER_OFFSET = 0.02``. The paper does not state it; 0.02 matches the
  plane z = 0.02 of Fig. 9 and the size of the Table 1 errors (a plane fitted
  to the sphere of radius 0.9 over a neighbourhood of radius 2.5 x 0.02 is off
  by r^2/(2R) ~ 1e-3, the Table 1 value for the clean sphere).

Example
-------
>>> ds = plane_pair(n=500, seed=1)
>>> ds.points.shape, ds.n_sheets
((1000, 3), 2)
>>> bool(ds.distance(ds.points[ds.side == 1], 1).max() < 0.02)
True
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.interpolate import BSpline
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mmcsa_sym.errors import DataError, InputError

__all__ = [
    "DATASETS",
    "PAPER_NOISE_FRACTION",
    "PAPER_OFFSET",
    "QUADRIC_PAIRS",
    "Dataset",
    "QuadricPair",
    "bspline_curves",
    "cylinder_scan",
    "double_helix",
    "elliptic_paraboloid_pair",
    "four_curves",
    "graph_signed_distance",
    "hyperbolic_paraboloid_pair",
    "merging_wall",
    "offset_surface_pair",
    "parabolic_cylinder_pair",
    "plane_pair",
    "quadric_pair",
    "sine_curves",
    "single_sheet",
    "sphere_pair",
    "sphere_shell",
    "three_layers",
]

PAPER_OFFSET = 0.02
PAPER_NOISE_FRACTION = 0.225
UNIT_SQUARE = ((-0.5, 0.5), (-0.5, 0.5))

Array = np.ndarray


# --------------------------------------------------------------------------- dataset


@dataclass(frozen=True, eq=False)
class Dataset:
    """A synthetic mixed point cloud with its exact geometry.

    Attributes
    ----------
    name : str
        Short name (a key of :data:`DATASETS`).
    points : (n, d) float
        Mixed points, shuffled so that the order does not reveal the side.
    side : (n,) int
        True sheet index of every point (0 is the lowest sheet along the
        normal stated by the generator), -1 for outliers.
    n_sheets : int
        Number of sheets s.
    kind : str
        ``"curve"`` or ``"surface"``.
    offset : float
        Distance between neighbouring sheets (the wall thickness).
    noise : float
        Noise std actually used, in absolute units.
    references : (m, d) float or None
        Suggested reference points on the middle curve/surface.
    params : dict
        Every protocol parameter (counts, offset, noise, seed, domain, ...).
    geometry : object
        Exact sheets; use :meth:`distance` and :meth:`middle_distance`.
    """

    name: str
    points: Array
    side: Array
    n_sheets: int
    kind: str
    offset: float
    noise: float
    references: Array | None
    params: dict[str, Any]
    geometry: Any = field(repr=False)

    def distance(self, points: Array, sheet: int) -> Array:
        """Unsigned Euclidean distance to a true sheet.

        Parameters
        ----------
        points : (m, d) float
        sheet : int
            Sheet index, 0 <= sheet < n_sheets.

        Returns
        -------
        (m,) float
        """
        if not isinstance(sheet, int | np.integer) or not 0 <= sheet < self.n_sheets:
            raise InputError(f"sheet: expected an integer in [0, {self.n_sheets}), got {sheet!r}")
        return self.geometry.distance(_as_points(points, self.points.shape[1]), int(sheet))

    def middle_distance(self, points: Array) -> Array:
        """Unsigned distance to the true middle curve/surface (s == 2 only).

        The middle sheet lies halfway between sheet 0 and sheet 1 (offset d/2
        from sheet 0 along the normal for offset pairs).

        Parameters
        ----------
        points : (m, d) float

        Returns
        -------
        (m,) float
        """
        if self.n_sheets != 2:
            raise InputError(
                f"middle_distance: defined for 2 sheets only, dataset {self.name!r} has "
                f"{self.n_sheets}"
            )
        return self.geometry.center_distance(_as_points(points, self.points.shape[1]))


def _as_points(points: Array, dim: int) -> Array:
    arr = np.asarray(points, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise DataError(f"points: expected an (m, {dim}) array, got shape {arr.shape}")
    return arr


# --------------------------------------------------------------------------- validation


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
        raise InputError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


def _nonneg_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise InputError(f"{name}: expected a non-negative integer, got {value!r}")
    return int(value)


def _positive(name: str, value: Any) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0:
        raise InputError(f"{name}: expected a positive number, got {value!r}")
    return v


def _nonneg(name: str, value: Any) -> float:
    v = float(value)
    if not np.isfinite(v) or v < 0:
        raise InputError(f"{name}: expected a non-negative number, got {value!r}")
    return v


def _interval(name: str, value: Any) -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise InputError(f"{name}: expected an interval (lo, hi) with lo < hi, got {value!r}")
    return lo, hi


# --------------------------------------------------------------------------- shared steps


def _assemble(
    rng: np.random.Generator,
    sheets: list[Array],
    noise_std: float,
    outliers: int = 0,
) -> tuple[Array, Array]:
    """Stack sheets, add noise, add uniform outliers, shuffle."""
    pts = np.concatenate(sheets)
    side = np.concatenate([np.full(len(p), j, dtype=int) for j, p in enumerate(sheets)])
    if noise_std > 0:
        pts = pts + rng.normal(0.0, noise_std, pts.shape)
    if outliers:
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = 0.1 * (hi - lo)
        extra = rng.uniform(lo - pad, hi + pad, (outliers, pts.shape[1]))
        pts = np.concatenate([pts, extra])
        side = np.concatenate([side, np.full(outliers, -1, dtype=int)])
    perm = rng.permutation(len(pts))
    return pts[perm], side[perm]


def _grid_centres(domain: tuple[tuple[float, float], tuple[float, float]], grid: int) -> Array:
    """(grid**2, 2) centres of a grid x grid partition of a rectangle."""
    (x0, x1), (y0, y1) = domain
    gx = x0 + (np.arange(grid) + 0.5) * (x1 - x0) / grid
    gy = y0 + (np.arange(grid) + 0.5) * (y1 - y0) / grid
    u, v = np.meshgrid(gx, gy, indexing="ij")
    return np.column_stack([u.ravel(), v.ravel()])


# --------------------------------------------------------------------------- graphs z = f(x, y)


@dataclass(frozen=True)
class Quadric:
    """The graph z = a x^2 + b y^2 + c (planes, paraboloids, parabolic cylinders)."""

    a: float
    b: float
    c: float

    def f(self, x: Array, y: Array) -> Array:
        return self.a * x * x + self.b * y * y + self.c

    def grad(self, x: Array, y: Array) -> tuple[Array, Array]:
        return 2.0 * self.a * x, 2.0 * self.b * y

    def hess(self, x: Array, y: Array) -> tuple[Array, Array, Array]:
        one = np.ones_like(x)
        return 2.0 * self.a * one, 0.0 * one, 2.0 * self.b * one


@dataclass(frozen=True)
class SphereCap:
    """The upper hemisphere z = sqrt(R^2 - x^2 - y^2), defined for x^2 + y^2 < R^2."""

    radius: float

    def f(self, x: Array, y: Array) -> Array:
        return np.sqrt(self.radius**2 - x * x - y * y)

    def grad(self, x: Array, y: Array) -> tuple[Array, Array]:
        z = self.f(x, y)
        return -x / z, -y / z

    def hess(self, x: Array, y: Array) -> tuple[Array, Array, Array]:
        z = self.f(x, y)
        z3 = z**3
        r2 = self.radius**2
        return -(r2 - y * y) / z3, -x * y / z3, -(r2 - x * x) / z3


@dataclass(frozen=True)
class MergeStep:
    """z = height * w(x): w = 1 for x <= x_start, 0 for x >= x_merge, quintic smoothstep between.

    The quintic 6t^5 - 15t^4 + 10t^3 makes the sheet C^2, so Newton projection
    stays quadratic across the ends of the transition.
    """

    height: float
    x_start: float
    x_merge: float

    def _t(self, x: Array) -> tuple[Array, Array]:
        span = self.x_merge - self.x_start
        raw = (self.x_merge - x) / span
        inside = (raw > 0) & (raw < 1)
        return np.clip(raw, 0.0, 1.0), inside

    def f(self, x: Array, y: Array) -> Array:
        t, _ = self._t(x)
        return self.height * t**3 * (10.0 - 15.0 * t + 6.0 * t * t) + 0.0 * y

    def grad(self, x: Array, y: Array) -> tuple[Array, Array]:
        t, inside = self._t(x)
        dw = 30.0 * t * t * (t - 1.0) ** 2
        span = self.x_merge - self.x_start
        return np.where(inside, -self.height * dw / span, 0.0), 0.0 * y

    def hess(self, x: Array, y: Array) -> tuple[Array, Array, Array]:
        t, inside = self._t(x)
        d2w = 60.0 * t * (2.0 * t - 1.0) * (t - 1.0)
        span = self.x_merge - self.x_start
        zero = 0.0 * x + 0.0 * y
        return np.where(inside, self.height * d2w / span**2, 0.0), zero, zero


def _fd_hessian(
    grad_f: Callable[[Array, Array], tuple[Array, Array]], u: Array, v: Array
) -> tuple[Array, Array, Array]:
    # Central differences of the exact gradient: Newton then converges to the
    # exact foot point (its fixed point only depends on the gradient).
    h = 1e-6 * (1.0 + np.abs(u) + np.abs(v))
    gxp, gyp = grad_f(u + h, v)
    gxm, gym = grad_f(u - h, v)
    hxp, hyp = grad_f(u, v + h)
    hxm, hym = grad_f(u, v - h)
    fxx = (gxp - gxm) / (2 * h)
    fyy = (hyp - hym) / (2 * h)
    fxy = 0.5 * ((gyp - gym) + (hxp - hxm)) / (2 * h)
    return fxx, fxy, fyy


def _graph_foot(
    points: Array,
    f: Callable[[Array, Array], Array],
    grad_f: Callable[[Array, Array], tuple[Array, Array]],
    hess_f: Callable[[Array, Array], tuple[Array, Array, Array]] | None,
    max_iter: int = 50,
) -> tuple[Array, Array]:
    """Foot (u, v) of each point on the graph (u, v, f(u, v)) by vectorised Newton.

    Minimises |(u, v, f) - q|^2 / 2 starting at the point's own (x, y). Where
    the Newton matrix is not positive definite (far from the surface), the
    Gauss-Newton matrix I + grad grad^T is used instead.
    """
    qx, qy, qz = points[:, 0], points[:, 1], points[:, 2]
    u, v = qx.copy(), qy.copy()
    active = np.arange(len(points))
    for _ in range(max_iter):
        if active.size == 0:
            break
        uu, vv = u[active], v[active]
        fx, fy = grad_f(uu, vv)
        fx, fy = np.broadcast_to(fx, uu.shape), np.broadcast_to(fy, uu.shape)
        fxx, fxy, fyy = hess_f(uu, vv) if hess_f is not None else _fd_hessian(grad_f, uu, vv)
        r = f(uu, vv) - qz[active]
        gu = uu - qx[active] + r * fx
        gv = vv - qy[active] + r * fy
        a = 1.0 + fx * fx + r * fxx
        b = fx * fy + r * fxy
        c = 1.0 + fy * fy + r * fyy
        det = a * c - b * b
        bad = (a <= 0) | (det <= 1e-12 * (1.0 + a * c))
        a = np.where(bad, 1.0 + fx * fx, a)
        b = np.where(bad, fx * fy, b)
        c = np.where(bad, 1.0 + fy * fy, c)
        det = a * c - b * b
        du = -(c * gu - b * gv) / det
        dv = -(a * gv - b * gu) / det
        u[active] = uu + du
        v[active] = vv + dv
        step = np.maximum(np.abs(du), np.abs(dv))
        active = active[~(step <= 1e-14 * (1.0 + np.abs(uu) + np.abs(vv)))]
    return u, v


def _graph_normal(grad_f: Callable, u: Array, v: Array) -> Array:
    fx, fy = grad_f(u, v)
    fx, fy = np.broadcast_to(fx, np.shape(u)), np.broadcast_to(fy, np.shape(u))
    n = np.stack([-fx, -fy, np.ones_like(fx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def graph_signed_distance(
    points: Array,
    f: Callable[[Array, Array], Array],
    grad_f: Callable[[Array, Array], tuple[Array, Array]],
    hess_f: Callable[[Array, Array], tuple[Array, Array, Array]] | None = None,
) -> Array:
    """Signed distance of points to the graph z = f(x, y), positive on the +z side.

    The foot point is found by Newton's method started at the point's (x, y),
    so the result is the distance to the nearest point of the graph among
    those reached from there: exact for points within the reach of the
    surface (closer than its smallest radius of curvature).

    Parameters
    ----------
    points : (m, 3) float
    f : callable
        ``f(x, y) -> z`` on arrays.
    grad_f : callable
        ``grad_f(x, y) -> (f_x, f_y)``.
    hess_f : callable, optional
        ``hess_f(x, y) -> (f_xx, f_xy, f_yy)``; central differences of
        ``grad_f`` when omitted.

    Returns
    -------
    (m,) float
    """
    q = _as_points(points, 3)
    u, v = _graph_foot(q, f, grad_f, hess_f)
    foot = np.column_stack([u, v, np.broadcast_to(f(u, v), u.shape)])
    return np.einsum("ij,ij->i", q - foot, _graph_normal(grad_f, u, v))


@dataclass(frozen=True)
class GraphOffsets:
    """Sheets {p + o_j n(p)} for p on a graph z = f(x, y), n the +z unit normal.

    The distance to sheet j is |signed distance to the base - o_j|: offset
    sheets share the normal lines of the base, exact where these lines do
    not cross (offsets and distances below the radii of curvature).
    """

    f: Callable[[Array, Array], Array]
    grad_f: Callable[[Array, Array], tuple[Array, Array]]
    hess_f: Callable[[Array, Array], tuple[Array, Array, Array]] | None
    offsets: tuple[float, ...]
    center: float

    def sheet_points(self, uv: Array, sheet: int) -> Array:
        """(m, 3) points of sheet `sheet` above the base parameters uv (m, 2)."""
        return self._lift(uv, self.offsets[sheet])

    def _lift(self, uv: Array, offset: float) -> Array:
        u, v = uv[:, 0], uv[:, 1]
        base = np.column_stack([u, v, np.broadcast_to(self.f(u, v), u.shape)])
        return base + offset * _graph_normal(self.grad_f, u, v)

    def distance(self, points: Array, sheet: int) -> Array:
        sd = graph_signed_distance(points, self.f, self.grad_f, self.hess_f)
        return np.abs(sd - self.offsets[sheet])

    def center_distance(self, points: Array) -> Array:
        sd = graph_signed_distance(points, self.f, self.grad_f, self.hess_f)
        return np.abs(sd - self.center)


@dataclass(frozen=True)
class GraphSheets:
    """Independent graph sheets z = f_j(x, y), each an object with f/grad/hess."""

    sheets: tuple[Any, ...]
    middle: Any

    def sheet_points(self, uv: Array, sheet: int) -> Array:
        g = self.sheets[sheet]
        return np.column_stack([uv[:, 0], uv[:, 1], g.f(uv[:, 0], uv[:, 1])])

    def distance(self, points: Array, sheet: int) -> Array:
        g = self.sheets[sheet]
        return np.abs(graph_signed_distance(points, g.f, g.grad, g.hess))

    def center_distance(self, points: Array) -> Array:
        g = self.middle
        return np.abs(graph_signed_distance(points, g.f, g.grad, g.hess))


def _sample_graph_sheets(
    rng: np.random.Generator,
    geometry: GraphOffsets,
    n: int,
    domain: tuple[tuple[float, float], tuple[float, float]],
    sampler: Callable[[np.random.Generator, int], Array] | None = None,
) -> list[Array]:
    """n points per sheet, base parameters uniform in the domain unless `sampler` says otherwise."""
    (x0, x1), (y0, y1) = domain
    sheets = []
    for j in range(len(geometry.offsets)):
        if sampler is None:
            uv = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
        else:
            uv = sampler(rng, n)
        sheets.append(geometry.sheet_points(uv, j))
    return sheets


def _offset_graph_dataset(
    name: str,
    geometry: GraphOffsets,
    *,
    n: int,
    offset: float,
    noise_std: float,
    domain: tuple[tuple[float, float], tuple[float, float]],
    grid: int,
    outliers: int,
    seed: int,
    params: dict[str, Any],
    sampler: Callable[[np.random.Generator, int], Array] | None = None,
) -> Dataset:
    rng = np.random.default_rng(seed)
    sheets = _sample_graph_sheets(rng, geometry, n, domain, sampler)
    points, side = _assemble(rng, sheets, noise_std, outliers)
    references = geometry._lift(_grid_centres(domain, grid), geometry.center)
    params = {
        "n_per_sheet": n,
        "offset": offset,
        "noise_std": noise_std,
        "seed": seed,
        "domain": [list(domain[0]), list(domain[1])],
        "sheet_offsets": list(geometry.offsets),
        "normal": "unit normal of the graph, oriented +z; sheet 0 lowest",
        "references": f"{grid}x{grid} grid-cell centres of the domain, on the base moved "
        f"{geometry.center:g} along the normal",
        "outliers": outliers,
        **params,
    }
    return Dataset(
        name=name,
        points=points,
        side=side,
        n_sheets=len(geometry.offsets),
        kind="surface",
        offset=offset,
        noise=noise_std,
        references=references,
        params=params,
        geometry=geometry,
    )


def offset_surface_pair(
    f: Callable[[Array, Array], Array],
    grad_f: Callable[[Array, Array], tuple[Array, Array]],
    hess_f: Callable[[Array, Array], tuple[Array, Array, Array]] | None = None,
    *,
    name: str = "offset-surface-pair",
    n: int = 20000,
    offset: float = PAPER_OFFSET,
    noise_fraction: float = 0.0,
    domain: tuple[tuple[float, float], tuple[float, float]] = UNIT_SQUARE,
    grid: int = 8,
    outliers: int = 0,
    seed: int = 0,
    surface: str = "custom",
) -> Dataset:
    """A graph z = f(x, y) and its true offset surface at distance `offset`.

    Sheet 0 is the graph, sheet 1 the graph moved `offset` along the +z unit
    normal. Each sheet gets `n` points whose base (x, y) are uniform in
    `domain` (independent draws per sheet); Gaussian noise of std
    ``noise_fraction * offset`` is added to every coordinate.

    Parameters
    ----------
    f, grad_f, hess_f : callable
        The graph, its gradient ``(f_x, f_y)`` and optionally its Hessian
        ``(f_xx, f_xy, f_yy)``, all vectorised over arrays. Module-level
        functions keep the dataset picklable.
    name : str, default "offset-surface-pair"
    n : int, default 20000
        Points per sheet.
    offset : float, default 0.02
    noise_fraction : float, default 0.0
    domain : ((x0, x1), (y0, y1)), default [-0.5, 0.5]^2
    grid : int, default 8
        References are the grid x grid cell centres, on the middle surface.
    outliers : int, default 0
        Extra points uniform in the padded bounding box, side -1.
    seed : int, default 0
    surface : str
        Description of f recorded in ``params``.

    Returns
    -------
    Dataset
    """
    n = _positive_int("n", n)
    offset = _positive("offset", offset)
    noise_fraction = _nonneg("noise_fraction", noise_fraction)
    domain = (_interval("domain[0]", domain[0]), _interval("domain[1]", domain[1]))
    grid = _positive_int("grid", grid)
    outliers = _nonneg_int("outliers", outliers)
    geometry = GraphOffsets(f, grad_f, hess_f, (0.0, offset), 0.5 * offset)
    return _offset_graph_dataset(
        name,
        geometry,
        n=n,
        offset=offset,
        noise_std=noise_fraction * offset,
        domain=domain,
        grid=grid,
        outliers=outliers,
        seed=seed,
        params={
            "noise_fraction": noise_fraction,
            "surface": surface,
            "sampling": "base (x, y) uniform in the domain",
        },
    )


@dataclass(frozen=True)
class QuadricPair:
    """One row of :data:`QUADRIC_PAIRS`: a paper figure's graph and its true offset."""

    figures: str
    graph: Quadric | SphereCap
    surface: str


#: The quadric pairs of the paper (Figs. 9-16), by dataset name. Each is a
#: generator ``<name>_pair(n, offset, noise_fraction, *, grid, outliers, seed)``
#: made by :func:`quadric_pair` from its row.
QUADRIC_PAIRS: dict[str, QuadricPair] = {
    "plane": QuadricPair("Figs. 9-10", Quadric(0.0, 0.0, 0.02), "z = 0.02"),
    "sphere": QuadricPair("Figs. 11-12", SphereCap(0.9), "z = sqrt(0.9^2 - x^2 - y^2)"),
    "elliptic-paraboloid": QuadricPair("Figs. 13-14", Quadric(-1.0, -1.0, 0.0), "z = -x^2 - y^2"),
    "hyperbolic-paraboloid": QuadricPair("Figs. 15-16", Quadric(1.0, -1.0, 0.0), "z = x^2 - y^2"),
}


def quadric_pair(
    name: str,
    n: int = 20000,
    offset: float = PAPER_OFFSET,
    noise_fraction: float = 0.0,
    *,
    grid: int = 8,
    outliers: int = 0,
    seed: int = 0,
) -> Dataset:
    """The quadric pair `name` of :data:`QUADRIC_PAIRS`: its graph and the true offset.

    Parameters
    ----------
    name : str
        A key of :data:`QUADRIC_PAIRS`.
    n : int, default 20000
        Points per sheet, (x, y) uniform in [-0.5, 0.5]^2.
    offset : float, default 0.02
    noise_fraction : float, default 0.0
        0 for the clean figures (9, 11, 13, 15), 0.225 for the noisy ones.
    grid : int, default 8
        8 x 8 references = the paper's 64 local models.
    outliers : int, default 0
    seed : int, default 0
    """
    if name not in QUADRIC_PAIRS:
        raise InputError(f"name: expected one of {sorted(QUADRIC_PAIRS)}, got {name!r}")
    row = QUADRIC_PAIRS[name]
    return offset_surface_pair(
        row.graph.f,
        row.graph.grad,
        row.graph.hess,
        name=name,
        surface=row.surface,
        n=n,
        offset=offset,
        noise_fraction=noise_fraction,
        grid=grid,
        outliers=outliers,
        seed=seed,
    )


def _quadric_generator(name: str) -> Callable[..., Dataset]:
    row = QUADRIC_PAIRS[name]

    def generate(
        n: int = 20000,
        offset: float = PAPER_OFFSET,
        noise_fraction: float = 0.0,
        *,
        grid: int = 8,
        outliers: int = 0,
        seed: int = 0,
    ) -> Dataset:
        return quadric_pair(
            name, n, offset, noise_fraction, grid=grid, outliers=outliers, seed=seed
        )

    generate.__name__ = generate.__qualname__ = name.replace("-", "_") + "_pair"
    generate.__doc__ = (
        f"{row.figures}: {row.surface} and its true offset.\n\n"
        "    Parameters are those of :func:`quadric_pair` after `name`.\n"
    )
    return generate


plane_pair = _quadric_generator("plane")
sphere_pair = _quadric_generator("sphere")
elliptic_paraboloid_pair = _quadric_generator("elliptic-paraboloid")
hyperbolic_paraboloid_pair = _quadric_generator("hyperbolic-paraboloid")


@dataclass(frozen=True)
class _NonUniformSampler:
    """Rejection sampler on a rectangle: density ~ ratio^((x - x0)/(x1 - x0)), thinned in a disc."""

    domain: tuple[tuple[float, float], tuple[float, float]]
    density_ratio: float
    sparse_centre: tuple[float, float]
    sparse_radius: float
    sparse_keep: float

    def density(self, uv: Array) -> Array:
        """Relative density in (0, 1] at base parameters uv (m, 2)."""
        (x0, x1), _ = self.domain
        s = (uv[:, 0] - x0) / (x1 - x0)
        dens = self.density_ratio ** (s - 1.0)
        in_disc = np.hypot(uv[:, 0] - self.sparse_centre[0], uv[:, 1] - self.sparse_centre[1])
        return np.where(in_disc < self.sparse_radius, self.sparse_keep * dens, dens)

    def __call__(self, rng: np.random.Generator, n: int) -> Array:
        (x0, x1), (y0, y1) = self.domain
        out: list[Array] = []
        count = 0
        while count < n:
            m = 4 * (n - count) + 64
            uv = np.column_stack([rng.uniform(x0, x1, m), rng.uniform(y0, y1, m)])
            keep = uv[rng.uniform(size=m) < self.density(uv)]
            out.append(keep)
            count += len(keep)
        return np.concatenate(out)[:n]


def parabolic_cylinder_pair(
    n: int = 20000,
    offset: float = PAPER_OFFSET,
    noise_fraction: float = PAPER_NOISE_FRACTION,
    *,
    curvature: float = 1.0,
    density_ratio: float = 10.0,
    sparse_centre: tuple[float, float] = (-0.15, 0.2),
    sparse_radius: float = 0.1,
    sparse_keep: float = 0.1,
    grid: int = 8,
    seed: int = 0,
) -> Dataset:
    """Fig. 17: the parabolic cylinder z = c x^2 and its offset, sampled non-uniformly.

    The base (x, y) density grows by the factor `density_ratio` from
    x = -0.5 to x = 0.5 (exponentially in x) and is thinned to `sparse_keep`
    of that inside the disc of radius `sparse_radius` around `sparse_centre`.
    Both sheets use the same density, each exactly `n` points (rejection
    sampling).

    Parameters
    ----------
    n : int, default 20000
    offset : float, default 0.02
    noise_fraction : float, default 0.225
    curvature : float, default 1.0
        The c of z = c x^2 (smallest radius of curvature 1/(2c)).
    density_ratio : float, default 10
    sparse_centre : (float, float), default (-0.15, 0.2)
    sparse_radius : float, default 0.1
    sparse_keep : float, default 0.1
    grid : int, default 8
    seed : int, default 0
    """
    n = _positive_int("n", n)
    offset = _positive("offset", offset)
    noise_fraction = _nonneg("noise_fraction", noise_fraction)
    curvature = float(curvature)
    density_ratio = _positive("density_ratio", density_ratio)
    if density_ratio < 1:
        raise InputError(f"density_ratio: expected a number >= 1, got {density_ratio!r}")
    sparse_radius = _nonneg("sparse_radius", sparse_radius)
    sparse_keep = _positive("sparse_keep", sparse_keep)
    if sparse_keep > 1:
        raise InputError(f"sparse_keep: expected a number in (0, 1], got {sparse_keep!r}")
    grid = _positive_int("grid", grid)
    sampler = _NonUniformSampler(
        UNIT_SQUARE,
        density_ratio,
        (float(sparse_centre[0]), float(sparse_centre[1])),
        sparse_radius,
        sparse_keep,
    )
    q = Quadric(curvature, 0.0, 0.0)
    geometry = GraphOffsets(q.f, q.grad, q.hess, (0.0, offset), 0.5 * offset)
    return _offset_graph_dataset(
        "parabolic-cylinder",
        geometry,
        n=n,
        offset=offset,
        noise_std=noise_fraction * offset,
        domain=UNIT_SQUARE,
        grid=grid,
        outliers=0,
        seed=seed,
        sampler=sampler,
        params={
            "noise_fraction": noise_fraction,
            "surface": f"z = {curvature:g} x^2",
            "sampling": (
                f"rejection sampling of base (x, y): density {density_ratio:g}^(x + 0.5) "
                f"(relative), times {sparse_keep:g} inside the disc centre "
                f"{tuple(sampler.sparse_centre)} radius {sparse_radius:g}"
            ),
            "density_ratio": density_ratio,
            "sparse_centre": list(sampler.sparse_centre),
            "sparse_radius": sparse_radius,
            "sparse_keep": sparse_keep,
        },
    )


def three_layers(
    n: int = 20000,
    offset: float = PAPER_OFFSET,
    noise_fraction: float = PAPER_NOISE_FRACTION,
    *,
    grid: int = 8,
    seed: int = 0,
) -> Dataset:
    """Three stacked sheets: z = 0.3 (x^2 + y^2) and its true offsets at offset and 2 offset.

    The references lie on the central sheet (sheet 1).

    Parameters
    ----------
    n : int, default 20000
        Points per sheet.
    offset : float, default 0.02
        Spacing between neighbouring sheets.
    noise_fraction : float, default 0.225
    grid : int, default 8
    seed : int, default 0
    """
    n = _positive_int("n", n)
    offset = _positive("offset", offset)
    noise_fraction = _nonneg("noise_fraction", noise_fraction)
    grid = _positive_int("grid", grid)
    q = Quadric(0.3, 0.3, 0.0)
    geometry = GraphOffsets(q.f, q.grad, q.hess, (0.0, offset, 2 * offset), offset)
    return _offset_graph_dataset(
        "three-layers",
        geometry,
        n=n,
        offset=offset,
        noise_std=noise_fraction * offset,
        domain=UNIT_SQUARE,
        grid=grid,
        outliers=0,
        seed=seed,
        params={
            "noise_fraction": noise_fraction,
            "surface": "z = 0.3 (x^2 + y^2)",
            "sampling": "base (x, y) uniform in the domain",
        },
    )


def single_sheet(
    n: int = 20000,
    noise: float = PAPER_NOISE_FRACTION * PAPER_OFFSET,
    *,
    grid: int = 8,
    seed: int = 0,
) -> Dataset:
    """One noisy sheet z = 0.3 (x^2 + y^2) (for model selection: s = 1 is right here).

    Parameters
    ----------
    n : int, default 20000
    noise : float, default 0.0045
        Absolute noise std (the noise of the noisy paper pairs, 0.225 x 0.02).
    grid : int, default 8
        References on the sheet itself.
    seed : int, default 0

    Notes
    -----
    ``offset`` is 0 (there is no second sheet).
    """
    n = _positive_int("n", n)
    noise = _nonneg("noise", noise)
    grid = _positive_int("grid", grid)
    q = Quadric(0.3, 0.3, 0.0)
    geometry = GraphOffsets(q.f, q.grad, q.hess, (0.0,), 0.0)
    return _offset_graph_dataset(
        "single-sheet",
        geometry,
        n=n,
        offset=0.0,
        noise_std=noise,
        domain=UNIT_SQUARE,
        grid=grid,
        outliers=0,
        seed=seed,
        params={
            "surface": "z = 0.3 (x^2 + y^2)",
            "sampling": "base (x, y) uniform in the domain",
        },
    )


def merging_wall(
    n: int = 20000,
    offset: float = PAPER_OFFSET,
    noise_fraction: float = PAPER_NOISE_FRACTION,
    *,
    x_merge: float = 0.2,
    grid: int = 8,
    seed: int = 0,
) -> Dataset:
    """Two sheets that merge: z = 0 and z = offset * w(x), w = 1 at x = -0.5, 0 for x >= x_merge.

    w is the quintic smoothstep (C^2). The gap is vertical; its normal width
    differs from offset * w(x) by less than 0.5 % for the defaults (slope of
    sheet 1 at most 1.875 offset / (x_merge + 0.5)). For x >= x_merge both
    sheets are the plane z = 0; points drawn from sheet 1 there keep side 1.
    The middle sheet is z = offset * w(x) / 2.

    Parameters
    ----------
    n : int, default 20000
        Points per sheet, (x, y) uniform in [-0.5, 0.5]^2.
    offset : float, default 0.02
        Gap at x = -0.5.
    noise_fraction : float, default 0.225
        Noise std = noise_fraction * offset.
    x_merge : float, default 0.2
        x0: the sheets coincide for x >= x0.
    grid : int, default 8
    seed : int, default 0
    """
    n = _positive_int("n", n)
    offset = _positive("offset", offset)
    noise_fraction = _nonneg("noise_fraction", noise_fraction)
    x_merge = float(x_merge)
    if not -0.5 < x_merge <= 0.5:
        raise InputError(f"x_merge: expected a number in (-0.5, 0.5], got {x_merge!r}")
    grid = _positive_int("grid", grid)
    lower = Quadric(0.0, 0.0, 0.0)
    upper = MergeStep(offset, -0.5, x_merge)
    geometry = GraphSheets((lower, upper), MergeStep(0.5 * offset, -0.5, x_merge))
    rng = np.random.default_rng(seed)
    sheets = []
    for j in range(2):
        uv = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n)])
        sheets.append(geometry.sheet_points(uv, j))
    noise_std = noise_fraction * offset
    points, side = _assemble(rng, sheets, noise_std)
    xy = _grid_centres(UNIT_SQUARE, grid)
    references = np.column_stack([xy, geometry.middle.f(xy[:, 0], xy[:, 1])])
    return Dataset(
        name="merging-wall",
        points=points,
        side=side,
        n_sheets=2,
        kind="surface",
        offset=offset,
        noise=noise_std,
        references=references,
        params={
            "n_per_sheet": n,
            "offset": offset,
            "noise_fraction": noise_fraction,
            "noise_std": noise_std,
            "seed": seed,
            "domain": [[-0.5, 0.5], [-0.5, 0.5]],
            "x_merge": x_merge,
            "surface": (
                "sheet 0: z = 0; sheet 1: z = offset * w(x), w(t) = 6t^5 - 15t^4 + 10t^3, "
                "t = clip((x_merge - x) / (x_merge + 0.5), 0, 1)"
            ),
            "normal": "+z; sheet 0 lowest",
            "sampling": "(x, y) uniform in the domain",
            "references": f"{grid}x{grid} grid-cell centres on z = offset * w(x) / 2",
        },
        geometry=geometry,
    )


# --------------------------------------------------------------------------- closed shapes


@dataclass(frozen=True)
class ConcentricSpheres:
    """Spheres of the given radii around `centre`."""

    centre: tuple[float, float, float]
    radii: tuple[float, ...]
    center_radius: float

    def sheet_points(self, angles: Array, sheet: int) -> Array:
        """(m, 3) points at (polar, azimuth) angles (m, 2)."""
        th, ph = angles[:, 0], angles[:, 1]
        d = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        return np.asarray(self.centre) + self.radii[sheet] * d

    def _rho(self, points: Array) -> Array:
        return np.linalg.norm(points - np.asarray(self.centre), axis=1)

    def distance(self, points: Array, sheet: int) -> Array:
        return np.abs(self._rho(points) - self.radii[sheet])

    def center_distance(self, points: Array) -> Array:
        return np.abs(self._rho(points) - self.center_radius)


def _fibonacci_sphere(m: int) -> Array:
    """(m, 3) nearly uniform unit vectors (Fibonacci lattice)."""
    k = np.arange(m) + 0.5
    z = 1.0 - 2.0 * k / m
    phi = np.pi * (1.0 + np.sqrt(5.0)) * k
    r = np.sqrt(1.0 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def sphere_shell(
    n: int = 20000,
    radius: float = 0.9,
    offset: float = PAPER_OFFSET,
    noise_fraction: float = 0.0,
    *,
    n_references: int = 256,
    seed: int = 0,
) -> Dataset:
    """A closed thin wall: spheres of radius R (sheet 0) and R + offset (sheet 1), centre 0.

    Points are uniform on each sphere; the normal points outwards.

    Parameters
    ----------
    n : int, default 20000
        Points per sphere.
    radius : float, default 0.9
    offset : float, default 0.02
    noise_fraction : float, default 0.0
    n_references : int, default 256
        Fibonacci lattice on the middle sphere of radius R + offset / 2.
    seed : int, default 0
    """
    n = _positive_int("n", n)
    radius = _positive("radius", radius)
    offset = _positive("offset", offset)
    noise_fraction = _nonneg("noise_fraction", noise_fraction)
    n_references = _positive_int("n_references", n_references)
    geometry = ConcentricSpheres((0.0, 0.0, 0.0), (radius, radius + offset), radius + offset / 2)
    rng = np.random.default_rng(seed)
    sheets = []
    for r in geometry.radii:
        g = rng.normal(size=(n, 3))
        sheets.append(r * g / np.linalg.norm(g, axis=1, keepdims=True))
    noise_std = noise_fraction * offset
    points, side = _assemble(rng, sheets, noise_std)
    return Dataset(
        name="sphere-shell",
        points=points,
        side=side,
        n_sheets=2,
        kind="surface",
        offset=offset,
        noise=noise_std,
        references=geometry.center_radius * _fibonacci_sphere(n_references),
        params={
            "n_per_sheet": n,
            "radius": radius,
            "offset": offset,
            "noise_fraction": noise_fraction,
            "noise_std": noise_std,
            "seed": seed,
            "normal": "outwards; sheet 0 is the inner sphere",
            "sampling": "uniform on each sphere",
            "references": f"{n_references} Fibonacci-lattice points on the middle sphere",
        },
        geometry=geometry,
    )


@dataclass(frozen=True)
class CoaxialCylinders:
    """Infinite cylinders of the given radii around the z axis."""

    radii: tuple[float, ...]
    center_radius: float

    def sheet_points(self, theta_z: Array, sheet: int) -> Array:
        """(m, 3) points at (angle, height) parameters (m, 2)."""
        th, z = theta_z[:, 0], theta_z[:, 1]
        r = self.radii[sheet]
        return np.column_stack([r * np.cos(th), r * np.sin(th), z])

    def distance(self, points: Array, sheet: int) -> Array:
        return np.abs(np.hypot(points[:, 0], points[:, 1]) - self.radii[sheet])

    def center_distance(self, points: Array) -> Array:
        return np.abs(np.hypot(points[:, 0], points[:, 1]) - self.center_radius)


def _unit(v: Array) -> Array:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _scan_wall(
    rng: np.random.Generator,
    viewpoint: Array,
    wall_radius: float,
    from_inside: bool,
    n_target: int,
    sector: tuple[float, float],
    height: tuple[float, float],
    max_incidence: float,
    sigma0: float,
) -> dict[str, Array]:
    """One structured-light scan of the cylinder wall of radius `wall_radius`.

    A pinhole camera at `viewpoint` looks at the centre of the patch; one ray
    per pixel of a regular image grid hits the wall (first hit, in the sector
    and height range, incidence below `max_incidence`). The pixel grid makes
    the density fall with range^2 and with the incidence angle. Depth noise
    lies along the ray with std sigma0 (range / range_ref)^2 / cos(incidence):
    triangulation error grows with the square of the range, and the normal
    component of the error is sigma0 (range / range_ref)^2.
    """
    th_c, z_c = 0.5 * (sector[0] + sector[1]), 0.5 * (height[0] + height[1])
    target = np.array([wall_radius * np.cos(th_c), wall_radius * np.sin(th_c), z_c])
    axis = _unit(target - viewpoint)
    right = _unit(np.cross(axis, [0.0, 0.0, 1.0]))
    up = np.cross(right, axis)
    range_ref = float(np.linalg.norm(target - viewpoint))

    # Image-plane bounding box of the patch.
    th, zz = np.meshgrid(np.linspace(*sector, 60), np.linspace(*height, 60), indexing="ij")
    patch = np.column_stack(
        [wall_radius * np.cos(th.ravel()), wall_radius * np.sin(th.ravel()), zz.ravel()]
    )
    rel = patch - viewpoint
    depth = rel @ axis
    a, b = (rel @ right) / depth, (rel @ up) / depth
    a_lim = (a.min() - 0.02, a.max() + 0.02)
    b_lim = (b.min() - 0.02, b.max() + 0.02)

    def shoot(na: int, nb: int) -> dict[str, Array]:
        ga, gb = np.meshgrid(np.linspace(*a_lim, na), np.linspace(*b_lim, nb), indexing="ij")
        dirs = _unit(axis + ga.reshape(-1, 1) * right + gb.reshape(-1, 1) * up)
        qa = dirs[:, 0] ** 2 + dirs[:, 1] ** 2
        qb = 2.0 * (viewpoint[0] * dirs[:, 0] + viewpoint[1] * dirs[:, 1])
        qc = viewpoint[0] ** 2 + viewpoint[1] ** 2 - wall_radius**2
        disc = qb * qb - 4.0 * qa * qc
        ok = (disc >= 0) & (qa > 1e-12)
        root = np.sqrt(np.where(ok, disc, 0.0))
        denom = np.where(ok, 2.0 * qa, 1.0)
        # From inside there is one positive root; from outside the near one is seen.
        s = (-qb + root) / denom if from_inside else (-qb - root) / denom
        hit = viewpoint + s[:, None] * dirs
        ang = np.arctan2(hit[:, 1], hit[:, 0])
        normal = np.column_stack([hit[:, 0], hit[:, 1], np.zeros(len(hit))]) / wall_radius
        if from_inside:
            normal = -normal
        cos_inc = -np.einsum("ij,ij->i", dirs, normal)
        ok &= (s > 0) & (ang >= sector[0]) & (ang <= sector[1])
        ok &= (hit[:, 2] >= height[0]) & (hit[:, 2] <= height[1])
        ok &= cos_inc >= np.cos(max_incidence)
        return {"points": hit[ok], "dirs": dirs[ok], "range": s[ok], "cos_inc": cos_inc[ok]}

    # Size the pixel grid so that about n_target rays hit the patch.
    coarse = 80
    frac = max(len(shoot(coarse, coarse)["points"]) / coarse**2, 1e-3)
    aspect = (a_lim[1] - a_lim[0]) / (b_lim[1] - b_lim[0])
    total = n_target / frac
    na = max(2, round(np.sqrt(total * aspect)))
    nb = max(2, round(total / na))
    scan = shoot(na, nb)
    sigma_normal = sigma0 * (scan["range"] / range_ref) ** 2
    sigma_ray = sigma_normal / scan["cos_inc"]
    if sigma0 > 0:
        scan["points"] = (
            scan["points"] + (rng.normal(size=len(sigma_ray)) * sigma_ray)[:, None] * scan["dirs"]
        )
    scan.update(sigma_normal=sigma_normal, sigma_ray=sigma_ray, range_ref=np.array(range_ref))
    scan["pixels"] = np.array([na, nb])
    return scan


def cylinder_scan(
    n: int = 20000,
    radius: float = 0.5,
    offset: float = PAPER_OFFSET,
    noise_fraction: float = PAPER_NOISE_FRACTION,
    *,
    sector: tuple[float, float] = (-np.pi / 4, np.pi / 4),
    height: tuple[float, float] = (-0.3, 0.3),
    inner_viewpoint: tuple[float, float, float] = (0.1, 0.05, 0.05),
    outer_viewpoint: tuple[float, float, float] = (1.4, 0.05, 0.1),
    max_incidence_deg: float = 75.0,
    registration_rotation: float = 0.002,
    registration_translation: float | None = None,
    grid: int = 8,
    seed: int = 0,
) -> Dataset:
    """Fig. 18: a cylindrical shell sector seen by a simulated structured-light scanner.

    Two scans: one from `inner_viewpoint` (inside) sees the inner wall of
    radius R (sheet 0), one from `outer_viewpoint` sees the outer wall of
    radius R + offset (sheet 1); the axis is z, the normal points outwards.
    Each scan is a pinhole camera with a regular pixel grid, so the density
    depends on range and incidence; rays beyond `max_incidence_deg` are lost.
    Depth noise lies along the rays, std noise_fraction * offset *
    (range / range_ref)^2 / cos(incidence), range_ref the distance from the
    viewpoint to the patch centre. The outer scan is then misregistered by a
    rotation of `registration_rotation` radians about a random axis through
    its centroid and a translation of length `registration_translation`
    (default 0.1 * offset) in a random direction. ``distance`` uses the true
    cylinders, before the registration error.

    Parameters
    ----------
    n : int, default 20000
        Approximate number of points per scan (the pixel grid is sized for it).
    radius : float, default 0.5
    offset : float, default 0.02
    noise_fraction : float, default 0.225
    sector : (float, float), default (-pi/4, pi/4)
        Angular range of the part, within (-pi, pi].
    height : (float, float), default (-0.3, 0.3)
    inner_viewpoint, outer_viewpoint : (float, float, float)
    max_incidence_deg : float, default 75
    registration_rotation : float, default 0.002
    registration_translation : float, optional
    grid : int, default 8
        References: grid x grid (angle, height) cell centres on the middle cylinder.
    seed : int, default 0

    Notes
    -----
    ``noise`` is noise_fraction * offset, the normal-direction std at the
    reference range; ``params["normal_noise_rms"]`` gives the RMS normal
    noise of each scan.
    """
    n = _positive_int("n", n)
    radius = _positive("radius", radius)
    offset = _positive("offset", offset)
    noise_fraction = _nonneg("noise_fraction", noise_fraction)
    sector = _interval("sector", sector)
    if not (-np.pi <= sector[0] and sector[1] <= np.pi):
        raise InputError(f"sector: expected angles within [-pi, pi], got {sector!r}")
    height = _interval("height", height)
    max_incidence_deg = _positive("max_incidence_deg", max_incidence_deg)
    if max_incidence_deg >= 90:
        raise InputError(f"max_incidence_deg: expected a number below 90, got {max_incidence_deg}")
    registration_rotation = _nonneg("registration_rotation", registration_rotation)
    registration_translation = _nonneg(
        "registration_translation",
        0.1 * offset if registration_translation is None else registration_translation,
    )
    grid = _positive_int("grid", grid)
    v_in = np.asarray(inner_viewpoint, dtype=float)
    v_out = np.asarray(outer_viewpoint, dtype=float)
    if np.hypot(v_in[0], v_in[1]) >= radius:
        raise InputError(f"inner_viewpoint: must lie inside radius {radius}, got {inner_viewpoint}")
    if np.hypot(v_out[0], v_out[1]) <= radius + offset:
        raise InputError(
            f"outer_viewpoint: must lie outside radius {radius + offset}, got {outer_viewpoint}"
        )

    geometry = CoaxialCylinders((radius, radius + offset), radius + offset / 2)
    rng = np.random.default_rng(seed)
    sigma0 = noise_fraction * offset
    max_inc = np.deg2rad(max_incidence_deg)
    inner = _scan_wall(rng, v_in, radius, True, n, sector, height, max_inc, sigma0)
    outer = _scan_wall(rng, v_out, radius + offset, False, n, sector, height, max_inc, sigma0)

    axis = _unit(rng.normal(size=3))
    rotvec = registration_rotation * axis
    shift = registration_translation * _unit(rng.normal(size=3))
    centroid = outer["points"].mean(axis=0)
    moved = Rotation.from_rotvec(rotvec).apply(outer["points"] - centroid) + centroid + shift
    points, side = _assemble(rng, [inner["points"], moved], 0.0)

    (t0, t1), (z0, z1) = sector, height
    tz = _grid_centres(((t0, t1), (z0, z1)), grid)
    references = np.column_stack(
        [
            geometry.center_radius * np.cos(tz[:, 0]),
            geometry.center_radius * np.sin(tz[:, 0]),
            tz[:, 1],
        ]
    )

    def summary(scan: dict[str, Array]) -> dict[str, Any]:
        return {
            "points": len(scan["points"]),
            "pixels": [int(v) for v in scan["pixels"]],
            "range_ref": float(scan["range_ref"]),
            "range": [float(scan["range"].min()), float(scan["range"].max())],
            "incidence_deg_max": float(np.rad2deg(np.arccos(scan["cos_inc"].min()))),
            "ray_noise_std": [float(scan["sigma_ray"].min()), float(scan["sigma_ray"].max())],
        }

    return Dataset(
        name="cylinder-scan",
        points=points,
        side=side,
        n_sheets=2,
        kind="surface",
        offset=offset,
        noise=sigma0,
        references=references,
        params={
            "n_target_per_scan": n,
            "radius": radius,
            "offset": offset,
            "noise_fraction": noise_fraction,
            "noise_std": sigma0,
            "seed": seed,
            "sector": list(sector),
            "height": list(height),
            "inner_viewpoint": v_in.tolist(),
            "outer_viewpoint": v_out.tolist(),
            "max_incidence_deg": max_incidence_deg,
            "noise_model": (
                "along the ray, std = noise_std * (range / range_ref)^2 / cos(incidence)"
            ),
            "normal_noise_rms": [
                float(np.sqrt(np.mean(inner["sigma_normal"] ** 2))) if sigma0 > 0 else 0.0,
                float(np.sqrt(np.mean(outer["sigma_normal"] ** 2))) if sigma0 > 0 else 0.0,
            ],
            "registration": {
                "scan": 1,
                "rotation_vector": rotvec.tolist(),
                "rotation_centre": centroid.tolist(),
                "translation": shift.tolist(),
            },
            "scans": [summary(inner), summary(outer)],
            "normal": "radial, outwards; sheet 0 is the inner wall (radius R)",
            "references": f"{grid}x{grid} (angle, height) cell centres on radius R + offset/2",
        },
        geometry=geometry,
    )


# --------------------------------------------------------------------------- plane curves


@dataclass(frozen=True)
class SineGraph:
    """c(t) = (t, A sin t)."""

    amplitude: float = 1.0

    def __call__(self, t: Array, nu: int = 0) -> Array:
        t = np.asarray(t, dtype=float)
        x = [t, np.ones_like(t), np.zeros_like(t)][nu]
        y = self.amplitude * [np.sin(t), np.cos(t), -np.sin(t)][nu]
        return np.stack([x, y], axis=-1)


@dataclass(frozen=True)
class PolyGraph:
    """c(t) = (t, p(t)), p given by its coefficients, highest power first."""

    coeffs: tuple[float, ...]

    def __call__(self, t: Array, nu: int = 0) -> Array:
        t = np.asarray(t, dtype=float)
        p = np.poly1d(self.coeffs).deriv(nu) if nu else np.poly1d(self.coeffs)
        x = [t, np.ones_like(t), np.zeros_like(t)][nu]
        return np.stack([x, p(t)], axis=-1)


@dataclass(frozen=True)
class SplineCurve:
    """A parametric B-spline curve; evaluated with polynomial extrapolation outside its knots."""

    spline: BSpline

    def __call__(self, t: Array, nu: int = 0) -> Array:
        return self.spline(np.asarray(t, dtype=float), nu=nu, extrapolate=True)


def _curve_normal(d1: Array) -> Array:
    # t(n) = (-n2, n1) in the paper, so n = (d1_y, -d1_x) would point right;
    # rotate the tangent left instead, so that graphs get the +y normal.
    n = np.stack([-d1[..., 1], d1[..., 0]], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


@dataclass(frozen=True, eq=False)
class CurveOffsets:
    """Sheets {c(t) + o_j n(t)}, n the left unit normal of a plane curve c.

    The foot on c is found by Newton on t from the nearest of `dense_t`
    (samples over the parameter range extended by 10 % at both ends); the
    distance to sheet j is then |signed distance - o_j|.
    """

    curve: Any
    t_range: tuple[float, float]
    offsets: tuple[float, ...]
    center: float
    dense_t: Array = field(repr=False)
    dense_points: Array = field(repr=False)

    @classmethod
    def build(
        cls, curve: Any, t_range: tuple[float, float], offsets: tuple[float, ...], center: float
    ) -> CurveOffsets:
        t0, t1 = t_range
        pad = 0.1 * (t1 - t0)
        dense_t = np.linspace(t0 - pad, t1 + pad, 2001)
        return cls(curve, t_range, offsets, center, dense_t, curve(dense_t))

    def sheet_points(self, t: Array, sheet: int) -> Array:
        """(m, 2) points of sheet `sheet` at curve parameters t (m,) (or (m, 1))."""
        return self._lift(np.reshape(t, -1), self.offsets[sheet])

    def _lift(self, t: Array, offset: float) -> Array:
        return self.curve(t) + offset * _curve_normal(self.curve(t, 1))

    def signed_distance(self, points: Array) -> Array:
        """(m,) signed distance to the base curve, positive on the normal's side."""
        _, idx = cKDTree(self.dense_points).query(points)
        t = self.dense_t[idx]
        lo, hi = self.dense_t[0], self.dense_t[-1]
        active = np.arange(len(points))
        for _ in range(50):
            if active.size == 0:
                break
            ta, q = t[active], points[active]
            r = self.curve(ta) - q
            d1, d2 = self.curve(ta, 1), self.curve(ta, 2)
            speed2 = np.einsum("ij,ij->i", d1, d1)
            g = np.einsum("ij,ij->i", d1, r)
            gp = np.einsum("ij,ij->i", d2, r) + speed2
            gp = np.where(gp > 0.1 * speed2, gp, speed2)
            step = -g / gp
            t[active] = np.clip(ta + step, lo, hi)
            active = active[~(np.abs(step) <= 1e-14 * (1.0 + np.abs(ta)))]
        return np.einsum("ij,ij->i", points - self.curve(t), _curve_normal(self.curve(t, 1)))

    def distance(self, points: Array, sheet: int) -> Array:
        return np.abs(self.signed_distance(points) - self.offsets[sheet])

    def center_distance(self, points: Array) -> Array:
        return np.abs(self.signed_distance(points) - self.center)


def _arclength_sampler(curve: Any, t_range: tuple[float, float]) -> tuple[Array, Array]:
    """Dense (t, cumulative arc length) table of the curve over t_range."""
    t = np.linspace(*t_range, 20001)
    seg = np.linalg.norm(np.diff(curve(t), axis=0), axis=1)
    return t, np.concatenate([[0.0], np.cumsum(seg)])


def _offset_curves_dataset(
    name: str,
    curve: Any,
    t_range: tuple[float, float],
    *,
    n: int,
    n_sheets: int,
    offset: float,
    noise_fraction: float,
    n_references: int,
    outliers: int,
    seed: int,
    params: dict[str, Any],
) -> Dataset:
    """s sheets at offsets 0, d, ..., (s-1)d of a plane curve; n points per sheet."""
    n = _positive_int("n", n)
    offset = _positive("offset", offset)
    noise_fraction = _nonneg("noise_fraction", noise_fraction)
    n_references = _positive_int("n_references", n_references)
    outliers = _nonneg_int("outliers", outliers)
    offsets = tuple(j * offset for j in range(n_sheets))
    center = 0.5 * (n_sheets - 1) * offset
    geometry = CurveOffsets.build(curve, t_range, offsets, center)
    table_t, table_s = _arclength_sampler(curve, t_range)
    rng = np.random.default_rng(seed)
    sheets = []
    for j in range(n_sheets):
        t = np.interp(rng.uniform(0.0, table_s[-1], n), table_s, table_t)
        sheets.append(geometry.sheet_points(t, j))
    noise_std = noise_fraction * offset
    points, side = _assemble(rng, sheets, noise_std, outliers)
    s_ref = (np.arange(n_references) + 0.5) / n_references * table_s[-1]
    references = geometry._lift(np.interp(s_ref, table_s, table_t), center)
    params = {
        "n_per_sheet": n,
        "offset": offset,
        "noise_fraction": noise_fraction,
        "noise_std": noise_std,
        "seed": seed,
        "t_range": list(t_range),
        "sheet_offsets": list(offsets),
        "normal": "left unit normal of the curve (+y for graphs y = f(x)); sheet 0 lowest",
        "sampling": "uniform in arc length of the base curve, offset along the normal",
        "references": f"{n_references} points uniform in arc length on the middle curve "
        f"(offset {center:g})",
        "outliers": outliers,
        **params,
    }
    return Dataset(
        name=name,
        points=points,
        side=side,
        n_sheets=n_sheets,
        kind="curve",
        offset=offset,
        noise=noise_std,
        references=references,
        params=params,
        geometry=geometry,
    )


def sine_curves(
    n: int = 1000,
    offset: float = 0.1,
    noise_fraction: float = PAPER_NOISE_FRACTION,
    *,
    n_references: int = 32,
    outliers: int = 0,
    seed: int = 0,
) -> Dataset:
    """Fig. 3: y = sin x over [0, 2 pi] and its true offset curve at distance `offset`.

    Parameters
    ----------
    n : int, default 1000
        Points per curve, uniform in arc length.
    offset : float, default 0.1
    noise_fraction : float, default 0.225
    n_references : int, default 32
    outliers : int, default 0
        Extra uniform points (side -1), for the Fig. 2d robustness test.
    seed : int, default 0
    """
    return _offset_curves_dataset(
        "sine",
        SineGraph(1.0),
        (0.0, 2 * np.pi),
        n=n,
        n_sheets=2,
        offset=offset,
        noise_fraction=noise_fraction,
        n_references=n_references,
        outliers=outliers,
        seed=seed,
        params={"curve": "y = sin x, x in [0, 2 pi]"},
    )


BSPLINE_CONTROL_POINTS = (
    (0.0, 0.0),
    (0.8, 0.9),
    (1.8, 0.1),
    (2.6, 0.9),
    (3.4, 0.2),
    (4.0, 0.6),
)


def bspline_curves(
    n: int = 1000,
    offset: float = 0.1,
    noise_fraction: float = PAPER_NOISE_FRACTION,
    *,
    control_points: tuple[tuple[float, float], ...] = BSPLINE_CONTROL_POINTS,
    n_references: int = 32,
    outliers: int = 0,
    seed: int = 0,
) -> Dataset:
    """Fig. 5: a quadratic clamped B-spline curve and its true offset curve.

    With the default control points the smallest radius of curvature is
    0.43, well above the offset.

    Parameters
    ----------
    n : int, default 1000
        Points per curve, uniform in arc length.
    offset : float, default 0.1
    noise_fraction : float, default 0.225
    control_points : sequence of (x, y)
        Uniform clamped knots on [0, 1], degree 2.
    n_references : int, default 32
    outliers : int, default 0
    seed : int, default 0
    """
    ctrl = np.asarray(control_points, dtype=float)
    if ctrl.ndim != 2 or ctrl.shape[1] != 2 or len(ctrl) < 3:
        raise InputError(f"control_points: expected at least 3 (x, y) pairs, got {ctrl.shape}")
    k = 2
    knots = np.r_[np.zeros(k + 1), np.linspace(0.0, 1.0, len(ctrl) - k + 1)[1:-1], np.ones(k + 1)]
    curve = SplineCurve(BSpline(knots, ctrl, k))
    return _offset_curves_dataset(
        "bspline",
        curve,
        (0.0, 1.0),
        n=n,
        n_sheets=2,
        offset=offset,
        noise_fraction=noise_fraction,
        n_references=n_references,
        outliers=outliers,
        seed=seed,
        params={
            "curve": "quadratic clamped B-spline, uniform knots on [0, 1]",
            "control_points": ctrl.tolist(),
        },
    )


def four_curves(
    n: int = 500,
    offset: float = 0.05,
    noise_fraction: float = PAPER_NOISE_FRACTION,
    *,
    n_references: int = 24,
    seed: int = 0,
) -> Dataset:
    """Fig. 7: four close curves, the parabola y = -0.5 x^2 (x in [-1, 1]) and its offsets.

    Sheet j is the true offset at distance j * offset along the +y unit
    normal (the convex side, so the offsets never develop cusps).

    Parameters
    ----------
    n : int, default 500
        Points per curve, uniform in arc length.
    offset : float, default 0.05
        Spacing between neighbouring curves.
    noise_fraction : float, default 0.225
    n_references : int, default 24
        On the central offset at 1.5 * offset.
    seed : int, default 0
    """
    return _offset_curves_dataset(
        "four-curves",
        PolyGraph((-0.5, 0.0, 0.0)),
        (-1.0, 1.0),
        n=n,
        n_sheets=4,
        offset=offset,
        noise_fraction=noise_fraction,
        n_references=n_references,
        outliers=0,
        seed=seed,
        params={"curve": "y = -0.5 x^2, x in [-1, 1]"},
    )


# --------------------------------------------------------------------------- space curves


@dataclass(frozen=True)
class CoaxialHelices:
    """Helices (r_j cos t, r_j sin t, rise * t) sharing the z axis, the rise and the phase.

    Two such helices are exactly |r_1 - r_0| apart everywhere: the point of
    equal t on the other helix is the nearest one.
    """

    radii: tuple[float, ...]
    rise: float
    center_radius: float

    def sheet_points(self, t: Array, sheet: int) -> Array:
        """(m, 3) points of helix `sheet` at parameters t (m,) (or (m, 1))."""
        return self._helix(np.reshape(t, -1), self.radii[sheet])

    def _helix(self, t: Array, r: float) -> Array:
        return np.column_stack([r * np.cos(t), r * np.sin(t), self.rise * t])

    def _distance(self, points: Array, r: float) -> Array:
        # Minimise |c(t) - q|^2 / 2 = const - r rho cos(t - phi) + (h t - z)^2 / 2 from the
        # starts phi + 2 pi k for the three turns around z / h; keep the best.
        h = self.rise
        rho = np.hypot(points[:, 0], points[:, 1])
        phi = np.arctan2(points[:, 1], points[:, 0])
        z = points[:, 2]
        k0 = np.round((z / h - phi) / (2 * np.pi))
        best = np.full(len(points), np.inf)
        for dk in (-1, 0, 1):
            t = phi + 2 * np.pi * (k0 + dk)
            for _ in range(50):
                g = r * rho * np.sin(t - phi) + h * (h * t - z)
                gp = r * rho * np.cos(t - phi) + h * h
                gp = np.where(gp > 0.1 * h * h, gp, r * rho + h * h)
                step = -g / gp
                t = t + step
                if np.all(np.abs(step) <= 1e-14 * (1.0 + np.abs(t))):
                    break
            d = np.linalg.norm(points - self._helix(t, r), axis=1)
            best = np.minimum(best, d)
        return best

    def distance(self, points: Array, sheet: int) -> Array:
        return self._distance(points, self.radii[sheet])

    def center_distance(self, points: Array) -> Array:
        return self._distance(points, self.center_radius)


def double_helix(
    n: int = 2000,
    radius: float = 1.0,
    offset: float = 0.1,
    noise_fraction: float = PAPER_NOISE_FRACTION,
    *,
    rise: float = 0.25,
    turns: float = 3.0,
    n_references: int = 64,
    seed: int = 0,
) -> Dataset:
    """Fig. 8: two coaxial helices of radii r (sheet 0) and r + offset (sheet 1).

    Same axis (z), rise per radian and phase, so the two curves are exactly
    `offset` apart everywhere; the second is the first moved `offset` along
    its outward radial direction (minus its principal normal).

    Parameters
    ----------
    n : int, default 2000
        Points per helix, uniform in t (= uniform in arc length).
    radius : float, default 1.0
    offset : float, default 0.1
    noise_fraction : float, default 0.225
    rise : float, default 0.25
        z grows by `rise` per radian (pitch 2 pi rise).
    turns : float, default 3
        t in [0, 2 pi turns].
    n_references : int, default 64
        Uniform in t on the middle helix of radius r + offset / 2.
    seed : int, default 0
    """
    n = _positive_int("n", n)
    radius = _positive("radius", radius)
    offset = _positive("offset", offset)
    noise_fraction = _nonneg("noise_fraction", noise_fraction)
    rise = _positive("rise", rise)
    turns = _positive("turns", turns)
    n_references = _positive_int("n_references", n_references)
    geometry = CoaxialHelices((radius, radius + offset), rise, radius + offset / 2)
    t_max = 2 * np.pi * turns
    rng = np.random.default_rng(seed)
    sheets = [geometry.sheet_points(rng.uniform(0.0, t_max, n), j) for j in range(2)]
    noise_std = noise_fraction * offset
    points, side = _assemble(rng, sheets, noise_std)
    t_ref = (np.arange(n_references) + 0.5) / n_references * t_max
    return Dataset(
        name="double-helix",
        points=points,
        side=side,
        n_sheets=2,
        kind="curve",
        offset=offset,
        noise=noise_std,
        references=geometry._helix(t_ref, geometry.center_radius),
        params={
            "n_per_sheet": n,
            "radius": radius,
            "offset": offset,
            "rise": rise,
            "turns": turns,
            "noise_fraction": noise_fraction,
            "noise_std": noise_std,
            "seed": seed,
            "t_range": [0.0, t_max],
            "curve": "(r cos t, r sin t, rise t), r = radius (sheet 0) and radius + offset",
            "normal": "radial, outwards; sheet 0 is the inner helix",
            "sampling": "t uniform in [0, 2 pi turns]",
            "references": f"{n_references} points uniform in t on the helix of radius "
            "radius + offset/2",
        },
        geometry=geometry,
    )


# --------------------------------------------------------------------------- registry

DATASETS: dict[str, Callable[..., Dataset]] = {
    "sine": sine_curves,
    "bspline": bspline_curves,
    "four-curves": four_curves,
    "double-helix": double_helix,
    "plane": plane_pair,
    "sphere": sphere_pair,
    "elliptic-paraboloid": elliptic_paraboloid_pair,
    "hyperbolic-paraboloid": hyperbolic_paraboloid_pair,
    "parabolic-cylinder": parabolic_cylinder_pair,
    "cylinder-scan": cylinder_scan,
    "sphere-shell": sphere_shell,
    "three-layers": three_layers,
    "single-sheet": single_sheet,
    "merging-wall": merging_wall,
}
