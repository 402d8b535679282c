"""Neighbourhoods B_x of the reference points: local thickness, radius and weights.

The paper (Sect. 4) takes for every reference point X the ball B_x whose radius is 2.5 times the
local thickness of the cloud, and weights its points by the normalised Gauss function (4) or, where
that fails, by 1/‖P − X‖². This module estimates the thickness from the data, finds the balls and
computes both weights.

Thickness
---------
The thickness at a centre c, seen at scale r, is the robust width w(r) of the points of the ball
B(c, r) across the local manifold (a surface, or a plane or space curve):

1. a PCA of the ball gives the tangent space (``dim_manifold`` directions) and the normal space;
2. the points inside a cylinder around the normal line through c are kept, so that both sheets of
   a wall enter in equal measure even when c lies on one of them;
3. a graph h = q(t) (constant or quadratic) is fitted by least squares and subtracted, so that
   the bending of a curved wall does not count as thickness;
4. w is the 2.5 %–97.5 % quantile range of the residuals along the normal (for space curves, along
   the direction of largest residual spread in the normal plane).

The scale is chosen by consistency: the thickness T is a width measured in a ball of radius
``scale_factor`` × T. :func:`estimate_thickness` scans r over a geometric grid and takes the largest
stable fixed point of r = scale_factor · w(r). Scanning from small to large scales and taking the
largest fixed point matters: a ball smaller than the offset of two clean sheets sees only one of
them and its width is 0, so a fixed-point iteration started from a small k-NN radius would stop
there. Beyond the consistent scales (c · w(r) < r) the scan stops where the wall bends by more
than a radian across the frame ball (|κ| · 2r > 1) and by more than its width, so a folded shape
(a pipe, a helix) does not report its diameter. A tube only a few wall thicknesses wide has no
fixed point at all (its width grows with the ball up to the diameter); within the consistent
scales the scan of a surface stops where, after the wall was found, the width grows faster
than the ball while the wall turns by more than a radian across the frame ball and bends
across the ball by more than its width, and keeps the scale nearest to a fixed point before it.

Two more details keep w(r) honest: the PCA frame of scale r is taken from the ball of radius 2r
(a ball hardly wider than the wall is as thick as it is wide, and its PCA may swap normal and
tangent), and the residual width is the smaller of those of a constant and of a quadratic graph
(on a flat wall a quadratic through a few hundred points of two sheets overfits them).

Large balls are sampled, not enumerated: the widths only need a few hundred points, so a ball
holding many points is read from a nested uniform random subsample of the cloud (a "pyramid" of
halvings). :func:`find_neighbourhoods` is exact: it returns every point of every ball.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from mmcsa_sym.errors import InputError
from mmcsa_sym.geometry import canonical_sign, fit_graphs, quadratic_design, weighted_pca
from mmcsa_sym.io import validate_points
from mmcsa_sym.parallel import map_blocks, map_each, n_threads

__all__ = [
    "TANGENTIAL_WEIGHTS",
    "WEIGHTS",
    "CloudTree",
    "Neighbourhoods",
    "cloud_tree",
    "estimate_thickness",
    "find_neighbourhoods",
    "gauss_weights",
    "global_thickness",
    "inverse_square_weights",
    "local_frames",
    "neighbourhood_radius",
    "neighbourhood_weights",
    "padded_rho",
    "padded_weights",
]

# 2.5 %–97.5 % quantile range: for a clean two-sheet wall every inner quantile pair falls on the
# two sheets, so the width is exactly their offset d; it ignores up to 2.5 % stray points on each
# side; with Gaussian noise σ it grows to about d + 3.3 σ, i.e. it covers the noisy band, which is
# what "the thickness of the point cloud" should mean for the neighbourhood radius. The IQR would
# stay ≈ d for balanced noisy sheets and so would not grow with the noise.
WIDTH_QUANTILES = (0.025, 0.975)
DEFAULT_SCALE_FACTOR = 2.5  # the paper's radius / thickness ratio (Sect. 4)
DEFAULT_K0 = 32  # neighbours of the smallest scale of the scan
SAMPLE_POINTS = 256  # points per ball used by the thickness fits
CURVATURE_MIN_POINTS_PER_TERM = 10  # curvature of a quadratic fit needs 10 points per term
SCAN_STEP = 2.0 ** (1 / 3)  # ratio of consecutive scan radii
FRAME_LAG = 3  # the local frame is the PCA of a ball SCAN_STEP^FRAME_LAG = 2 times wider
FRAME_FACTOR = SCAN_STEP**FRAME_LAG
# Centres per block of the thickness scan and of the ball fits: the blocks the fit's workers
# share out (mmcsa_sym.parallel), small enough that the 128 centres of the global thickness
# and the ~250 reference points of a default fit make several, and they bound memory.
SCAN_CHUNK = 32
FIT_CHUNK = 64
# Rows and (rows x largest ball) entries per block of find_neighbourhoods' ball cutting.
BALL_CHUNK_ROWS = 32
BALL_CHUNK_ENTRIES = 1_000_000
MAX_RADIUS_FRACTION = 0.25  # largest scanned radius, as a fraction of the bounding-box diagonal
# Smallest scanned radius, as a fraction of the largest: k0 duplicated points put the k0-th
# neighbour at distance 0, from where a geometric scan never starts. 1e-6 is 60 scan steps, and
# far below the k0-th neighbour distance of any cloud short of 1e11 points.
MIN_RADIUS_FRACTION = 1e-6
GLOBAL_CENTERS = 128  # centres of the global (median) thickness estimate
# Share of the global estimate's centres that must have measured a wall (a fixed point of
# r = c w(r)) for the median to be over those alone (see global_thickness).
MIN_MEASURED = 0.25
RHO_MAX_POINTS = 2000  # above this many points, rho of (4) is computed on a stride subsample
INVERSE_SQUARE_EPS = 0.1  # floor distance of 1/|P-X|^2, relative to rho


# ----------------------------------------------------------------------------- validation
def check_points(points: Any, name: str = "points") -> np.ndarray:
    return validate_points(points, name=name)


def _check_centers(centers: Any, d: int, name: str = "centers") -> np.ndarray:
    return validate_points(centers, dim=d, name=name)


def check_dim_manifold(d: int, dim_manifold: int | None) -> int:
    """Manifold dimension: 1 for curves (plane or space), 2 for surfaces; default d - 1."""
    if dim_manifold is None:
        return d - 1
    if dim_manifold not in (1, 2) or dim_manifold >= d:
        raise InputError(
            f"dim_manifold: expected 1 (curves) or 2 (surfaces, 3-D only), got {dim_manifold!r} "
            f"for {d}-D points"
        )
    return int(dim_manifold)


def _check_positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise InputError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


def tree_for(points: np.ndarray, tree: cKDTree | None) -> cKDTree:
    if tree is None:
        return cKDTree(points)
    if tree.n != len(points) or tree.m != points.shape[1]:
        raise InputError(
            f"tree: built on {tree.n} points of dimension {tree.m}, "
            f"but points has shape {points.shape}"
        )
    return tree


def _bbox_diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


# ----------------------------------------------------------------------------- helpers
def _masked_quantile(values: np.ndarray, mask: np.ndarray, *qs: float) -> np.ndarray:
    """Row-wise quantiles of ``values[i, mask[i]]`` with NumPy's default linear interpolation.

    values, mask : (m, k); returns (len(qs), m), NaN for empty rows. One sort for all ``qs``.
    """
    v = np.where(mask, values, np.inf)
    v.sort(axis=1)
    cnt = mask.sum(axis=1)
    rows = np.arange(len(v))
    last = np.maximum(cnt - 1, 0)
    out = np.empty((len(qs), len(v)))
    for j, q in enumerate(qs):
        pos = q * last
        lo = np.floor(pos).astype(np.intp)
        hi = np.minimum(lo + 1, last)
        a, b = v[rows, lo], v[rows, hi]
        frac = pos - lo
        with np.errstate(invalid="ignore"):
            val = a + (b - a) * frac
        val = np.where(frac == 0, a, val)  # avoids inf - inf when lo is the last valid entry
        out[j] = np.where(cnt > 0, val, np.nan)
    return out


def _search_bound(radius: float | np.ndarray) -> np.ndarray:
    """A search radius just above ``radius`` (the exact ball is cut afterwards).

    Never below 1e-150: cKDTree compares squared distances, and a bound of 1e-300 squares to 0,
    which finds nothing even at distance 0.
    """
    return np.maximum(np.asarray(radius, dtype=float) * (1 + 1e-9), 1e-150)


def k_nearest_distance(tree: cKDTree, centers: np.ndarray, k: int) -> np.ndarray:
    """Distance from every centre to its k-th nearest point (inf if fewer points).

    Widened by a relative 1e-9: a ball of exactly this radius has the k-th point on its
    boundary, where rounding alone decides whether it is inside, so a translated or scaled
    copy of the cloud would get other balls (and another thickness).
    """
    k = min(k, tree.n)
    dist, _ = tree.query(centers, k=[k], workers=n_threads())
    return dist[:, 0] * (1 + 1e-9)


class CloudTree(cKDTree):
    """A KD-tree of a cloud that also keeps the subsample levels of the :class:`BallSampler`
    built on it.

    The thickness scan, the pull of the reference points and the local frames each sample
    balls of the same cloud with the same seed; on this tree they build each coarser level
    once. ``pyramids`` maps a seed to its permutation and its trees by level.
    """

    def __init__(self, data: np.ndarray, *args: Any, **kwargs: Any) -> None:
        super().__init__(data, *args, **kwargs)
        self.pyramids: dict[int, tuple[np.ndarray, dict[int, cKDTree]]] = {}


def cloud_tree(points: np.ndarray, *, seed: int = 0) -> CloudTree:
    """The :class:`CloudTree` of ``points``, with the levels of the seed ``seed`` built.

    On :func:`~mmcsa_sym.parallel.n_threads` threads the levels are built beside the tree
    itself (cKDTree releases the GIL): their points add up to about the cloud's once more,
    so on two threads both cost about what the tree alone does. On one thread they are left
    to be built when a ball is first read from them.
    """
    pts = np.asarray(points, dtype=float)
    n = len(pts)
    levels = _coarse_levels(n, SAMPLE_POINTS)
    if n_threads() <= 1 or not levels:
        return CloudTree(pts)
    perm = np.random.default_rng(seed).permutation(n)
    with ThreadPoolExecutor(n_threads()) as pool:
        whole = pool.submit(CloudTree, pts)
        built = list(pool.map(lambda lev: cKDTree(pts[perm[: _level_size(n, lev)]]), levels))
        tree = whole.result()
    tree.pyramids[seed] = (perm, {0: tree, **dict(zip(levels, built, strict=True))})
    return tree


def _level_size(n: int, level: int) -> int:
    """Points of level ``level`` of a :class:`BallSampler` of ``n`` points: ceil(n / 2^level)."""
    return -(-n // 2**level)


def _coarse_levels(n: int, n_sample: int) -> list[int]:
    """The levels >= 1 that balls sampled to ``n_sample`` points may be read from: those of at
    least 2 ``n_sample`` points (or of all of them, if fewer), and at least 2."""
    cap = max(min(2 * n_sample, n), 2)
    levels = []
    while _level_size(n, len(levels) + 1) >= cap:
        levels.append(len(levels) + 1)
    return levels


class BallSampler:
    """Uniform samples of at most about ``n_sample`` points from balls B(c, r) of any size.

    Level l of the pyramid is the first ceil(n / 2^l) points of a fixed random permutation, i.e. a
    uniform random subsample of density 2^-l. A ball is read from the finest level where it holds
    at most ``2 n_sample`` points, so the cost per ball is bounded whatever the radius and the
    density. Level 0 is the full cloud (and its tree, which callers may share); coarser levels are
    built when first needed.
    """

    def __init__(
        self,
        points: np.ndarray,
        tree: cKDTree | None = None,
        *,
        dim_manifold: int,
        n_sample: int = SAMPLE_POINTS,
        seed: int = 0,
    ) -> None:
        self.points = points
        self.n = len(points)
        self.dim_manifold = dim_manifold
        self.n_sample = n_sample
        tree = tree_for(points, tree)
        shared = getattr(tree, "pyramids", None)
        if shared is not None and seed in shared:
            self.perm, self._trees = shared[seed]
            return
        self.perm = np.random.default_rng(seed).permutation(self.n)
        self._trees: dict[int, cKDTree] = {0: tree}
        if shared is not None:
            # Every sampler of this seed on this tree now reads and fills the same levels.
            shared[seed] = (self.perm, self._trees)

    def tree(self, level: int) -> cKDTree:
        if level not in self._trees:
            self._trees[level] = cKDTree(self.points[self.perm[: _level_size(self.n, level)]])
        return self._trees[level]

    def build_levels(self, n_sample: int) -> None:
        """Build now every level that balls sampled to ``n_sample`` points may be read from.

        Before the balls are shared out to forked workers (:func:`~mmcsa_sym.parallel.map_blocks`):
        a tree a worker builds stays in that worker, so each would build its own. The trees are
        built on :func:`~mmcsa_sym.parallel.n_threads` threads (cKDTree releases the GIL).
        """
        todo = [lev for lev in _coarse_levels(self.n, n_sample) if lev not in self._trees]
        if not todo:
            return
        with ThreadPoolExecutor(max(1, min(n_threads(), len(todo)))) as pool:
            built = pool.map(
                lambda lev: cKDTree(self.points[self.perm[: _level_size(self.n, lev)]]), todo)
            self._trees.update(zip(todo, built, strict=True))

    def sample(
        self,
        centers: np.ndarray,
        radii: np.ndarray,
        r_k0: np.ndarray,
        k0: int,
        n_sample: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Indices (m, <= 2 n_sample) into ``points`` (−1 padded) and the level of each row.

        ``r_k0`` is the distance of each centre to its k0-th nearest point; it predicts how many
        points a ball holds (k0 (r / r_k0)^dim_manifold) and so the level to read it from.
        """
        n_sample = self.n_sample if n_sample is None else n_sample
        cap = min(2 * n_sample, self.n)
        n_levels = 1 + len(_coarse_levels(self.n, n_sample))
        m = len(centers)
        with np.errstate(divide="ignore", invalid="ignore"):
            expected = k0 * (radii / r_k0) ** self.dim_manifold
        expected = np.where(np.isfinite(expected), expected, self.n)
        level = np.floor(np.log2(np.maximum(expected / n_sample, 1.0))).astype(int)
        level = np.clip(level, 0, n_levels - 1)
        # Choose the level on counts alone (cheap); a row moves only one way (coarser when its
        # ball overflows, finer when the density prediction was too high), so this ends.
        direction = np.zeros(m, dtype=int)
        todo = np.arange(m)
        while len(todo):
            moves = []
            for lev in np.unique(level[todo]):
                rows = todo[level[todo] == lev]
                cnt = np.atleast_1d(
                    self.tree(int(lev)).query_ball_point(
                        centers[rows], radii[rows], return_length=True
                    )
                )
                up = (cnt > cap) & (lev < n_levels - 1) & (direction[rows] >= 0)
                down = (cnt < n_sample // 4) & (lev > 0) & (direction[rows] <= 0)
                direction[rows[up]] = 1
                direction[rows[down]] = -1
                moves.append(rows[up | down])
            todo = np.concatenate(moves)
            level[todo] += direction[todo]

        out = np.full((m, cap), -1, dtype=np.intp)
        for lev in np.unique(level):
            rows = np.flatnonzero(level == lev)
            found = self.tree(int(lev)).query_ball_point(
                centers[rows], radii[rows], return_sorted=True
            )
            # Sorted by index, the entries of a level >= 1 are in random order (the level is a
            # permuted subsample), so the first ``cap`` of an overfull ball on the coarsest level
            # are still a uniform sample of it.
            parts = [np.asarray(lst[: cap], dtype=np.intp) for lst in found]
            keep = np.fromiter(map(len, parts), dtype=np.intp, count=len(parts))
            flat = np.concatenate(parts) if parts else np.empty(0, dtype=np.intp)
            if lev > 0:
                flat = self.perm[flat]
            block = np.full((len(rows), cap), -1, dtype=np.intp)
            block[np.arange(cap)[None, :] < keep[:, None]] = flat
            out[rows] = block
        # Trim the padding: the fits cost in proportion to the width of the array.
        out = out[:, : max(int((out >= 0).sum(axis=1).max(initial=0)), 1)]
        return out, level


@dataclass(frozen=True)
class _LocalFit:
    """Result of :func:`_local_fit` for m centres (codim = d - dim_manifold)."""

    tangents: np.ndarray  # (m, dim_manifold, d) PCA tangent directions, largest variance first
    normals: np.ndarray  # (m, codim, d) PCA normal directions, smallest variance first
    offset: np.ndarray  # (m, codim) height of the fitted quadratic (or mean) at the centre
    width: np.ndarray  # (m,) robust residual width across the manifold
    curvature: np.ndarray  # (m,) largest |principal curvature| of the fitted quadratic
    count: np.ndarray  # (m,) points used by the quadratic fit


def _local_fit(
    points: np.ndarray,
    centers: np.ndarray,
    idx: np.ndarray,
    radii: np.ndarray,
    dim_manifold: int,
    frame_idx: np.ndarray | None = None,
) -> _LocalFit:
    """Local frame, quadratic graph and residual width of the balls ``idx`` (m, k; −1 padded).

    The PCA frame is taken from the balls ``frame_idx`` (default ``idx``). A ball hardly wider
    than the wall is about as thick as it is wide and its PCA may take a tangent for the normal;
    :func:`fit_balls` therefore passes balls of twice the radius for the frame.
    """
    m, d = centers.shape
    codim = d - dim_manifold
    valid = idx >= 0
    q = points[np.maximum(idx, 0)] - centers[:, None, :]
    q[~valid] = 0.0
    if frame_idx is None:
        _, _, vecs = weighted_pca(q, valid)
    else:
        fvalid = frame_idx >= 0
        fq = points[np.maximum(frame_idx, 0)] - centers[:, None, :]
        fq[~fvalid] = 0.0
        _, _, vecs = weighted_pca(fq, fvalid)
    normals = canonical_sign(vecs[:, :codim, :])
    tangents = canonical_sign(vecs[:, codim:, :][:, ::-1, :])
    h = q @ np.swapaxes(normals, 1, 2)
    t = q @ np.swapaxes(tangents, 1, 2)

    # Cylinder |t| <= sqrt(r^2 - H^2), H the far normal extent of the ball: for a centre on one
    # sheet of a wall the ball reaches the other sheet only over a smaller disc, and without the
    # cylinder the extra rim of the near sheet would tilt the fit (bias seen: +20 % width).
    habs = np.linalg.norm(h, axis=2)
    far = _masked_quantile(habs, valid, 0.99)[0]
    far = np.where(np.isfinite(far), far, 0.0)
    rt = np.sqrt(np.maximum(radii**2 - far**2, 0.0))
    tn = np.linalg.norm(t, axis=2)
    use = valid & (tn <= rt[:, None])
    # A ball no wider than it is thick has an empty cylinder: measure the whole ball.
    empty = use.sum(axis=1) == 0
    use[empty] = valid[empty]
    rt = np.where(rt > 0, rt, radii)

    # Least squares graphs h = g(t / rt) (scaled for conditioning): a constant (the PCA plane,
    # from the wider frame ball, needs no tilt) and a quadratic. The quadratic removes the bending
    # of a curved wall, but on a flat one with a few hundred points it overfits the two sheets
    # (+15 % width seen; a fitted tilt alone adds +10 %), so the model with the smaller width is
    # kept: the plane on flat walls, the quadratic where the wall bends.
    ts = t / rt[:, None, None]
    design = quadratic_design(ts)
    count = use.sum(axis=1)
    coef_lin, width_lin = _graph_fit(design[..., :1], h, use)
    coef_quad, width_quad = _graph_fit(design, h, use)
    n_terms = design.shape[2]
    quad_ok = count >= 2 * n_terms
    take_quad = quad_ok & (width_quad < width_lin)
    width = np.where(take_quad, width_quad, width_lin)
    # The value at the centre is the quadratic's whenever it can be fitted: unbiased on curved
    # walls (the mean height of a cap is off by κ rt² / 4), at some cost in variance.
    offset = np.where(quad_ok[:, None], coef_quad[:, 0, :], coef_lin[:, 0, :])

    # Principal curvatures of the quadratic at t = 0 (Hessian in unscaled t); trusted only with
    # enough points, since a quadratic through a few points of two sheets bends at random.
    p = dim_manifold
    hess = np.zeros((m, codim, p, p))
    col = 1 + p  # the quadratic terms follow the constant and the p linear ones
    for j in range(p):
        for l in range(j, p):
            c = coef_quad[:, col, :] / rt[:, None] ** 2
            if j == l:
                hess[:, :, j, j] = 2 * c
            else:
                hess[:, :, j, l] = hess[:, :, l, j] = c
            col += 1
    curvature = np.abs(np.linalg.eigvalsh(hess)).max(axis=(1, 2))
    curvature = np.where(count >= CURVATURE_MIN_POINTS_PER_TERM * n_terms, curvature, 0.0)
    return _LocalFit(tangents, normals, offset, width, curvature, count)


def _graph_fit(
    design: np.ndarray, h: np.ndarray, use: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Batched least squares h ≈ design @ coef over the rows ``use``, and the residual width.

    design : (m, k, p); h : (m, k, codim); use : (m, k) bool. Rows with fewer than 2 p points
    get the mean of h (coefficients beyond the constant are 0). Returns coef (m, p, codim) and
    width (m,) (the quantile range along the normal, or for codim 2 along the direction of
    largest residual spread: the offset of two space curves is one direction of the normal plane).
    """
    coef = fit_graphs(design, h, use)
    resid = h - design @ coef
    if h.shape[2] == 1:
        e = resid[..., 0]
    else:
        _, _, rvecs = weighted_pca(resid, use)
        e = (resid @ rvecs[:, -1, :, None])[..., 0]
    lo, hi = _masked_quantile(e, use, *WIDTH_QUANTILES)
    width = hi - lo
    return coef, np.where(np.isfinite(width), width, 0.0)


def fit_balls(
    sampler: BallSampler,
    centers: np.ndarray,
    radii: np.ndarray,
    r_k0: np.ndarray,
    k0: int,
) -> _LocalFit:
    """:func:`_local_fit` on sampled balls, in chunks of centres to bound memory.

    The frames come from balls of radius ``FRAME_FACTOR`` × r, sampled to ``SAMPLE_POINTS``.
    The blocks of ``FIT_CHUNK`` centres are shared out to the fit's workers
    (:func:`~mmcsa_sym.parallel.map_blocks`); their size does not depend on the number of
    workers, nor therefore do the results (the padding of a block changes the last bits of its
    sums).
    """

    def block(sl: slice) -> _LocalFit:
        idx, _ = sampler.sample(centers[sl], radii[sl], r_k0[sl], k0)
        fidx, _ = sampler.sample(
            centers[sl], FRAME_FACTOR * radii[sl], r_k0[sl], k0, n_sample=SAMPLE_POINTS
        )
        return _local_fit(sampler.points, centers[sl], idx, radii[sl], sampler.dim_manifold, fidx)

    if len(centers) > FIT_CHUNK and n_threads() > 1:
        sampler.build_levels(min(sampler.n_sample, SAMPLE_POINTS))
    parts = map_blocks(block, len(centers), FIT_CHUNK)
    if not parts:
        return _local_fit(sampler.points, centers, np.zeros((0, 1), np.intp), radii,
                          sampler.dim_manifold)
    return _LocalFit(*(np.concatenate([getattr(p, f) for p in parts])
                       for f in _LocalFit.__dataclass_fields__))


def _scan(
    sampler: BallSampler,
    centers: np.ndarray,
    r_lo: np.ndarray,
    r_hi: float,
    r_k0: np.ndarray,
    k0: int,
    scale_factor: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Largest stable fixed point of r = scale_factor · w(r) on r_lo · SCAN_STEP^j <= r_hi.

    Returns the width there (or at r_lo if c · w(r) < r at every scale), the largest radius
    a refinement may use (the scale before a fold within the consistent scales, inf elsewhere),
    and whether a consistent scale was found at all (else the width is r_lo's, a floor).
    The frame ball of scale j (radius 2 r_j) is the ball of scale j + FRAME_LAG, so every ball
    is sampled once.
    """
    m = len(centers)
    n_scales = int(np.ceil(np.log(r_hi / r_lo.min()) / np.log(SCAN_STEP))) + 1
    samples: dict[int, np.ndarray] = {}

    def ball(j: int) -> np.ndarray:
        if j not in samples:
            samples[j] = sampler.sample(centers, r_lo * SCAN_STEP**j, r_k0, k0)[0]
        return samples[j]

    best = np.full(m, np.nan)
    first = np.zeros(m)
    admissible = np.ones(m, dtype=bool)
    prev_width, prev_consistent = np.zeros(m), np.zeros(m, dtype=bool)
    found = np.zeros(m, dtype=bool)
    cap = np.full(m, np.inf)
    near_ratio, near_width, near_r = np.full(m, np.inf), np.zeros(m), np.full(m, np.inf)
    for j in range(n_scales):
        r = r_lo * SCAN_STEP**j
        active = admissible & (r <= r_hi * (1 + 1e-9))
        if j > 0 and not active.any():
            break
        fit = _local_fit(
            sampler.points, centers, ball(j), r, sampler.dim_manifold, ball(j + FRAME_LAG)
        )
        del samples[j]
        if j == 0:
            first = fit.width
        # Stop where the wall bends by more than a radian across the frame ball (|κ| 2r > 1) of a
        # ball clearly wider than the wall (c w < r), by more than the width: a fold, beyond which
        # the "width" is the size of the object (a pipe's or a helix's diameter), not its wall.
        # In balls barely wider than the wall (c w >= r) a quadratic bends to reach the few
        # points of the far sheet near the centre (|κ| r up to 7 seen on flat walls), so they are
        # not tested; the largest fixed point is never in such a fold-free ball beyond a fold.
        kr = fit.curvature * r
        consistent = scale_factor * fit.width >= r
        bent = (FRAME_FACTOR * kr > 1) & (0.5 * kr * r > fit.width) & ~consistent
        # Within the consistent scales, a wall that closes on itself within a few ball radii (a
        # tube of 3 wall thicknesses) has no fixed point: its width grows with the ball, so
        # c · w(r) stays above r up to the tube's diameter. There the width grows faster than
        # the ball, the wall turns by more than a radian across the frame ball, and the bend
        # across the ball (0.5 κ r²) exceeds the width one scale before: the growth is the
        # quadratic failing to follow the wall, not more wall. A fold needs a wall found before
        # it: a consistent scale whose width grew no faster than the ball. A ball first
        # reaching the far sheet of a flat wall also widens fast, and its quadratic may bend
        # to reach the few far points, but its width came from nothing (a clean sheet: w = 0
        # one scale before). Before the fold, the scale nearest to a fixed point (the smallest
        # c · w(r) / r) is kept. Surfaces only: on the paper's four parabolas the further
        # curves enter the ball one by one, each a jump of the width with a quadratic bent to
        # reach it, which this rule took for a fold (thickness 0.18 -> 0.04); no narrow closed
        # wall of curves was studied.
        growth = np.divide(fit.width, prev_width, out=np.full(m, np.inf), where=prev_width > 0)
        folded = active & found & prev_consistent & (growth > SCAN_STEP) & (
            FRAME_FACTOR * kr > 1) & (0.5 * kr * r > prev_width) & (sampler.dim_manifold == 2)
        found |= consistent & (growth <= SCAN_STEP)
        best[folded], cap[folded] = near_width[folded], near_r[folded]
        admissible &= ~(active & bent) & ~folded
        ok = active & consistent & ~folded
        best[ok] = fit.width[ok]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(ok, scale_factor * fit.width / r, np.inf)
        nearer = ratio < near_ratio
        near_ratio[nearer], near_width[nearer], near_r[nearer] = (
            ratio[nearer], fit.width[nearer], r[nearer])
        prev_width, prev_consistent = fit.width, consistent
    return np.where(np.isnan(best), first, best), cap, ~np.isnan(best)


# ----------------------------------------------------------------------------- local frames
def local_frames(
    points: Any,
    centers: Any,
    radius_or_k: float | int | np.ndarray,
    *,
    tree: cKDTree | None = None,
    dim_manifold: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Local PCA frames of the cloud around each centre.

    Parameters
    ----------
    points : (n, d) float
    centers : (m, d) float
    radius_or_k : int, float or (m,) float
        An ``int`` takes the k nearest points of each centre; a float (or one per centre) takes
        the ball of that radius (a ball with more than 1024 points is read from a uniform random
        subsample of it, see the module notes).
    tree : cKDTree, optional
        Tree of ``points``, reused if given.
    dim_manifold : {1, 2}, optional
        1 for curves (plane or space), 2 for surfaces; default ``d - 1``.

    Returns
    -------
    normals : (m, d) float
        Unit direction of least variance (the normal of the local line or plane; for space curves
        the normal of the best local plane, which is the plane the paper projects onto). Its sign
        makes the largest-magnitude component positive; it is *not* consistently oriented.
    tangents : (m, dim_manifold, d) float
        Unit tangent directions, largest variance first.
    """
    pts = check_points(points)
    n, d = pts.shape
    ctr = _check_centers(centers, d)
    dm = check_dim_manifold(d, dim_manifold)
    tree = tree_for(pts, tree)
    def frames(idx: np.ndarray, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        valid = idx >= 0
        q = pts[np.maximum(idx, 0)] - centers[:, None, :]
        _, _, vecs = weighted_pca(q, valid)
        return (canonical_sign(vecs[:, 0, :]),
                canonical_sign(vecs[:, d - dm:, :][:, ::-1, :]))  # fmt: skip

    if isinstance(radius_or_k, int | np.integer) and not isinstance(radius_or_k, bool):
        k = min(_check_positive_int(radius_or_k, "radius_or_k"), n)
        _, idx = tree.query(ctr, k=[*range(1, k + 1)], workers=n_threads())
        return frames(idx, ctr)
    radii = np.broadcast_to(np.asarray(radius_or_k, dtype=float), (len(ctr),)).copy()
    if not np.all(np.isfinite(radii) & (radii > 0)):
        raise InputError("radius_or_k: radii must be finite and positive")
    sampler = BallSampler(pts, tree, dim_manifold=dm, n_sample=SAMPLE_POINTS)
    r_k0 = k_nearest_distance(tree, ctr, DEFAULT_K0)

    def block(sl: slice) -> tuple[np.ndarray, np.ndarray]:
        return frames(sampler.sample(ctr[sl], radii[sl], r_k0[sl], DEFAULT_K0)[0], ctr[sl])

    # Blocks of FIT_CHUNK centres on the workers, as fit_balls.
    if len(ctr) > FIT_CHUNK and n_threads() > 1:
        sampler.build_levels(SAMPLE_POINTS)
    parts = [block(slice(0, 0)), *map_blocks(block, len(ctr), FIT_CHUNK)]
    normals, tangents = (np.concatenate(a) for a in zip(*parts, strict=True))
    return normals, tangents


# ----------------------------------------------------------------------------- thickness
def estimate_thickness(
    points: Any,
    centers: Any = None,
    *,
    tree: cKDTree | None = None,
    k0: int | None = None,
    dim_manifold: int | None = None,
    prior: float | None = None,
    scale_factor: float = DEFAULT_SCALE_FACTOR,
    max_radius: float | None = None,
    n_iter: int = 2,
    seed: int = 0,
    return_fold: bool = False,
    return_measured: bool = False,
) -> np.ndarray | tuple[np.ndarray, ...]:
    """Local thickness of the cloud at each centre, estimated from the data.

    See the module notes for the width w(r) of a ball and why the scale is scanned upwards.

    Parameters
    ----------
    points : (n, d) float
        The cloud, d = 2 or 3.
    centers : (m, d) float, optional
        Where to measure; default every point (costly for large clouds: see
        :func:`global_thickness` for one robust number).
    tree : cKDTree, optional
        Tree of ``points``, reused if given.
    k0 : int, optional
        The smallest scale is the distance to the k0-th nearest point (default 32).
    dim_manifold : {1, 2}, optional
        1 for curves (plane or space), 2 for surfaces; default ``d - 1``.
    prior : float, optional
        A thickness known roughly (e.g. from :func:`global_thickness`). Instead of the full scan,
        iterate r <- scale_factor · w(r) from r = 1.5 · scale_factor · prior, clipped to
        [r_k0, 4 · scale_factor · prior]. Much cheaper; finds a local thickness within a factor of
        about 3.75 of the prior (a thicker wall is not seen by a ball of radius 3.75 · prior).
    scale_factor : float
        Radius / thickness ratio of the ball the width is measured in (2.5, as the paper's B_x).
    max_radius : float, optional
        Largest scanned radius; default a quarter of the bounding-box diagonal of the cloud.
    n_iter : int
        Fixed-point iterations after the scan (or from the prior).
    seed : int
        Seed of the random subsample used to read large balls.
    return_fold : bool
        Also return, per centre, the radius of the scale before a fold within the consistent
        scales of a surface (the module notes; inf where the scan found none, and always with
        ``prior``).
    return_measured : bool
        Also return, per centre, whether the scan found a scale with c · w(r) >= r (False: no
        fixed point, and the thickness is the width of the smallest ball, a floor; always True
        with ``prior``).

    Returns
    -------
    thickness : (m,) float
        ≈ d for two clean sheets at offset d; ≈ d + 3.3 σ with Gaussian noise σ; ≈ 3.9 σ for one
        noisy sheet and ≈ 0 for one clean sheet (callers then fall back to a sampling radius, see
        :func:`find_neighbourhoods`).
    fold : (m,) float
        Only with ``return_fold``.
    measured : (m,) bool
        Only with ``return_measured``.
    """
    pts = check_points(points)
    d = pts.shape[1]
    ctr = pts if centers is None else _check_centers(centers, d)
    dm = check_dim_manifold(d, dim_manifold)
    k0 = DEFAULT_K0 if k0 is None else _check_positive_int(k0, "k0")
    if not (np.isfinite(scale_factor) and scale_factor > 0):
        raise InputError(f"scale_factor: expected a positive number, got {scale_factor!r}")
    tree = tree_for(pts, tree)
    sampler = BallSampler(pts, tree, dim_manifold=dm, seed=seed)
    m = len(ctr)

    def result(thickness: np.ndarray, fold: np.ndarray | None = None,
               measured: np.ndarray | None = None) -> Any:  # fmt: skip
        out = [thickness]
        if return_fold:
            out.append(np.full(m, np.inf) if fold is None else fold)
        if return_measured:
            out.append(np.ones(m, dtype=bool) if measured is None else measured)
        return out[0] if len(out) == 1 else tuple(out)

    if m == 0:
        return result(np.empty(0))
    r_k0 = k_nearest_distance(tree, ctr, k0)
    r_hi = MAX_RADIUS_FRACTION * _bbox_diagonal(pts) if max_radius is None else float(max_radius)
    if not (np.isfinite(r_hi) and r_hi > 0):
        # All points coincide: no thickness at any scale.
        return result(np.zeros(m))
    r_k0 = np.maximum(r_k0, MIN_RADIUS_FRACTION * r_hi)

    if prior is not None:
        prior = float(prior)
        if not (np.isfinite(prior) and prior >= 0):
            raise InputError(f"prior: expected a non-negative thickness, got {prior!r}")
        lo = np.minimum(r_k0, r_hi)
        hi = np.maximum(4 * scale_factor * prior, lo)
        r = np.clip(np.full(m, 1.5 * scale_factor * prior), lo, hi)
        width = fit_balls(sampler, ctr, r, r_k0, k0).width
        for _ in range(n_iter):
            r = np.clip(scale_factor * width, lo, hi)
            width = fit_balls(sampler, ctr, r, r_k0, k0).width
        return result(width)

    r_lo = np.minimum(r_k0, r_hi)
    if m > SCAN_CHUNK and n_threads() > 1:
        sampler.build_levels(SAMPLE_POINTS)
    parts = map_blocks(lambda sl: _scan(sampler, ctr[sl], r_lo[sl], r_hi, r_k0[sl], k0,
                                        scale_factor), m, SCAN_CHUNK)  # fmt: skip
    thickness, r_cap, measured = (np.concatenate(a) for a in zip(*parts, strict=True))

    # Refine on the fixed point r = scale_factor * w(r) the scan has bracketed; where the scan
    # found a fold and no fixed point, within the last scale before the fold.
    for _ in range(n_iter):
        r = np.clip(scale_factor * thickness, r_lo, np.maximum(r_cap, r_lo))
        thickness = fit_balls(sampler, ctr, r, r_k0, k0).width
    return result(thickness, r_cap, measured)


def global_thickness(
    points: Any,
    *,
    tree: cKDTree | None = None,
    dim_manifold: int | None = None,
    n_centers: int = GLOBAL_CENTERS,
    seed: int = 0,
    return_fold: bool = False,
    return_measured: bool = False,
    **kwargs: Any,
) -> float | tuple[float, ...]:
    """One robust thickness for the whole cloud: the median of :func:`estimate_thickness`.

    Parameters
    ----------
    points : (n, d) float
    tree : cKDTree, optional
    dim_manifold : {1, 2}, optional
        Default ``d - 1``.
    n_centers : int
        Number of data points (a seeded uniform choice) the thickness is measured at.
    seed : int
    return_fold : bool
        Also return the median over the centres of the radius before a fold
        (:func:`estimate_thickness`): finite where most of the wall folds within balls of a few
        thicknesses (a narrow tube), inf elsewhere.
    return_measured : bool
        Also return the share of the centres that measured a wall (below
        :data:`MIN_MEASURED`, the thickness is a floor: the median of the smallest balls'
        widths, as on a single clean sheet).
    **kwargs
        Passed to :func:`estimate_thickness` (``k0``, ``scale_factor``, ``max_radius``, ...).

    Returns
    -------
    thickness : float
    fold : float
        Only with ``return_fold``.
    measured : float
        Only with ``return_measured``.
    """
    pts = check_points(points)
    n_centers = _check_positive_int(n_centers, "n_centers")
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(len(pts), size=min(n_centers, len(pts)), replace=False))
    t, fold, measured = estimate_thickness(pts, pts[pick], tree=tree, dim_manifold=dim_manifold,
                                           seed=seed, return_fold=True, return_measured=True,
                                           **kwargs)  # fmt: skip
    # A centre whose scan found no scale with c w(r) >= r measured no wall: its width is the
    # smallest ball's, a floor. On a clean faceted scan (a CT mesh's vertices), a ball that
    # first catches the far face bends its quadratic towards those few points, and the scan
    # stops there as at a fold at about half the centres: the median of all centres then
    # flips between ~0 and the wall with the sample. Where at least MIN_MEASURED of the
    # centres measured a wall, the median is theirs; a clean single sheet measures none.
    share = float(measured.mean())
    if share >= MIN_MEASURED:
        t, fold = t[measured], fold[measured]
    out = [float(np.median(t))]
    if return_fold:
        out.append(float(np.median(fold)))
    if return_measured:
        out.append(share)
    return out[0] if len(out) == 1 else tuple(out)


def neighbourhood_radius(
    thickness: float | np.ndarray, radius_factor: float = DEFAULT_SCALE_FACTOR
) -> np.ndarray:
    """Radius of B_x: ``radius_factor`` × the local thickness (Sect. 4 of the paper).

    Parameters
    ----------
    thickness : float or (m,) float
    radius_factor : float
        2.5 in the paper.

    Returns
    -------
    radius : (m,) float (0-d for a scalar thickness)
    """
    if not (np.isfinite(radius_factor) and radius_factor > 0):
        raise InputError(f"radius_factor: expected a positive number, got {radius_factor!r}")
    t = np.asarray(thickness, dtype=float)
    if not np.all(np.isfinite(t) & (t >= 0)):
        raise InputError("thickness: expected finite non-negative values")
    return radius_factor * t


# ----------------------------------------------------------------------------- neighbourhoods
@dataclass(frozen=True)
class Neighbourhoods:
    """The neighbourhoods B_x of m reference points, padded to a common width.

    Attributes
    ----------
    index : (m, kmax) int
        Indices into ``points``; row i holds its ``count[i]`` neighbours first, sorted by distance
        to the reference point and then by index, then ``-1`` padding. The layout pads up to one
        size, which is what one compiled solver for many reference points needs
        (docs/architecture.md, "The local NLP").
    count : (m,) int
        Number of real neighbours k_i.
    radius : (m,) float
        Radius of each ball.
    thickness : (m,) float
        Local thickness the radius came from.
    """

    index: np.ndarray
    count: np.ndarray
    radius: np.ndarray
    thickness: np.ndarray

    def __len__(self) -> int:
        return len(self.count)

    @property
    def mask(self) -> np.ndarray:
        """(m, kmax) bool, True at real neighbours."""
        return self.index >= 0

    def neighbours(self, i: int) -> np.ndarray:
        """(k_i,) int, the neighbour indices of reference point i."""
        return self.index[i, : self.count[i]]


def _resolve_thickness(
    thickness: Any,
    pts: np.ndarray,
    refs: np.ndarray,
    tree: cKDTree,
    dim_manifold: int | None,
) -> np.ndarray:
    m = len(refs)
    if thickness is None or (isinstance(thickness, str) and thickness == "global"):
        return np.full(m, global_thickness(pts, tree=tree, dim_manifold=dim_manifold))
    if isinstance(thickness, str):
        if thickness != "local":
            raise InputError(
                f"thickness: expected None, 'global', 'local', a number or one per reference "
                f"point, got {thickness!r}"
            )
        prior = global_thickness(pts, tree=tree, dim_manifold=dim_manifold)
        return estimate_thickness(pts, refs, tree=tree, dim_manifold=dim_manifold, prior=prior)
    try:
        t = np.asarray(thickness, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"thickness: not a number or an array of numbers ({exc})") from exc
    if t.ndim == 0:
        t = np.full(m, float(t))
    if t.shape != (m,):
        raise InputError(f"thickness: expected a scalar or shape ({m},), got shape {t.shape}")
    if not np.all(np.isfinite(t) & (t >= 0)):
        raise InputError("thickness: expected finite non-negative values")
    return t


def find_neighbourhoods(
    points: Any,
    references: Any,
    *,
    radius_factor: float = DEFAULT_SCALE_FACTOR,
    thickness: Any = None,
    tree: cKDTree | None = None,
    max_k: int | None = None,
    min_k: int | None = None,
    dim_manifold: int | None = None,
    max_radius: float | None = None,
) -> Neighbourhoods:
    """The ball B_x of every reference point, radius 2.5 × local thickness (Sect. 4).

    Parameters
    ----------
    points : (n, d) float
    references : (m, d) float
    radius_factor : float
        Radius / thickness (the paper: 2.5).
    thickness : None, "global", "local", float or (m,) float
        ``None`` or ``"global"``: one value for all, :func:`global_thickness`. ``"local"``: one per
        reference point, :func:`estimate_thickness` started from the global value. A number or an
        array is used as given.
    tree : cKDTree, optional
        Tree of ``points``, reused if given.
    max_k : int, optional
        Keep at most this many points per ball: the ``max_k`` entries at evenly spaced ranks of
        the distance order (the nearest and the farthest always), so the ball keeps its extent.
    min_k : int, optional
        The radius is never smaller than the distance to the ``min_k``-th nearest point (so a
        clean single sheet, thickness ≈ 0, still gets enough points). Pass about 8 × the number of
        unknowns of the local model; default ``8 (d + 1)``.
    dim_manifold : {1, 2}, optional
        For the thickness estimate; default ``d - 1``.
    max_radius : float, optional
        No radius is larger (but none is below the ``min_k`` bound): the fold radius of
        :func:`global_thickness`, where the wall folds within a few thicknesses.

    Returns
    -------
    Neighbourhoods
    """
    pts = check_points(points)
    n, d = pts.shape
    refs = _check_centers(references, d, name="references")
    m = len(refs)
    tree = tree_for(pts, tree)
    min_k = 8 * (d + 1) if min_k is None else _check_positive_int(min_k, "min_k")
    if max_k is not None:
        max_k = _check_positive_int(max_k, "max_k")
        if max_k < min(min_k, n):
            raise InputError(f"max_k: {max_k} is smaller than min_k = {min_k}")
    thick = _resolve_thickness(thickness, pts, refs, tree, dim_manifold)
    radius = neighbourhood_radius(thick, radius_factor)
    if max_radius is not None:
        if not (np.isfinite(max_radius) and max_radius > 0):
            raise InputError(f"max_radius: expected a positive number, got {max_radius!r}")
        radius = np.minimum(radius, float(max_radius))
    if m:
        radius = np.maximum(radius, k_nearest_distance(tree, refs, min(min_k, n)))

    # Counts on slightly larger balls (a ball of radius 0 finds nothing in cKDTree); the exact
    # ball |P - X| <= r is cut from the query below.
    counts = np.asarray(
        tree.query_ball_point(refs, _search_bound(radius), return_length=True,
                              workers=n_threads()),
        dtype=np.intp,
    ).reshape(m)
    kmax = int(counts.max(initial=0))
    width = kmax if max_k is None else min(kmax, max_k)
    # Chunks of similar counts, so that one k-NN query per chunk wastes little memory; they
    # are the blocks the fit's workers share out, and every row is cut the same whatever
    # chunk it is in.
    order = np.argsort(counts, kind="stable")
    chunks = []
    s = 0
    while s < m:
        e = s + 1
        while e < m and e - s < BALL_CHUNK_ROWS and \
                (e - s + 1) * int(counts[order[e]]) <= BALL_CHUNK_ENTRIES:
            e += 1
        chunks.append(order[s:e])
        s = e

    def cut(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ball of every row: (r, width) indices, −1 padded, and (r,) counts."""
        out = np.full((len(rows), width), -1, dtype=np.intp)
        k_chunk = int(counts[rows].max())
        if k_chunk == 0:
            return out, np.zeros(len(rows), dtype=np.intp)
        bound = float(_search_bound(radius[rows].max()))
        _, idx = tree.query(refs[rows], k=[*range(1, k_chunk + 1)], distance_upper_bound=bound,
                            workers=n_threads())
        # Exact distances and a deterministic (distance, index) order; the ball is |P - X| <= r.
        safe = np.minimum(idx, n - 1)
        exact = np.linalg.norm(pts[safe] - refs[rows, None, :], axis=2)
        inside = (idx < n) & (exact <= radius[rows, None])
        srt = np.lexsort((np.where(inside, idx, n), np.where(inside, exact, np.inf)), axis=1)
        idx_sorted = np.take_along_axis(np.where(inside, idx, -1), srt, axis=1)
        cnt = inside.sum(axis=1)
        if max_k is not None and k_chunk > max_k:
            # Rows with more than max_k points keep evenly spaced ranks 0 .. cnt - 1.
            ranks = np.arange(max_k)
            thin = cnt > max_k
            pos = np.where(
                thin[:, None],
                np.rint(ranks[None, :] * (np.maximum(cnt, 2) - 1)[:, None] / max(max_k - 1, 1)),
                ranks[None, :],
            ).astype(np.intp)
            picked = np.take_along_axis(idx_sorted, np.minimum(pos, k_chunk - 1), axis=1)
            picked[~thin[:, None] & (ranks[None, :] >= cnt[:, None])] = -1
            out[:, :max_k] = picked
            cnt = np.minimum(cnt, max_k)
        else:
            out[:, :k_chunk] = idx_sorted
        return out, cnt

    index = np.full((m, width), -1, dtype=np.intp)
    for rows, (block, cnt) in zip(chunks, map_each(cut, chunks), strict=True):
        index[rows] = block
        counts[rows] = cnt
    index = index[:, : int(counts.max(initial=0))]
    return Neighbourhoods(index=index, count=counts, radius=radius, thickness=thick)


# ----------------------------------------------------------------------------- weights
def _check_local(points_local: Any, center: Any) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points_local, dtype=float)
    c = np.asarray(center, dtype=float)
    if p.ndim != 2 or c.shape != (p.shape[1],):
        raise InputError(
            f"points_local, center: expected shapes (k, d) and (d,), got {p.shape} and {c.shape}"
        )
    return p, c


def _rho(p: np.ndarray) -> float:
    """Half the mean pairwise distance of the points of B_x (the paper's ρ of (4)).

    Above ``RHO_MAX_POINTS`` points the mean is taken over an evenly spaced subsample of the rows
    (stratified by distance when the rows are sorted by distance, as in :class:`Neighbourhoods`),
    an unbiased estimate of the full mean at O(RHO_MAX_POINTS²) cost.
    """
    if len(p) > RHO_MAX_POINTS:
        p = p[np.linspace(0, len(p) - 1, RHO_MAX_POINTS).round().astype(np.intp)]
    return 0.5 * float(pdist(p).mean())


def _running_sum(a: np.ndarray) -> np.ndarray:
    """Sums of the rows of a (m, K) in point order: zero padding changes no bit."""
    return np.cumsum(a, axis=1)[:, -1] if a.shape[1] else np.zeros(len(a))


#: The weights that take the distance in the tangent plane when given normals.
TANGENTIAL_WEIGHTS = frozenset({"gauss"})


def padded_rho(points: np.ndarray, count: np.ndarray) -> np.ndarray:
    """ρ of (4) of m zero-padded neighbourhoods: (m,) float, 0 below two points.

    Parameters
    ----------
    points : (m, K, d) float
        Row i holds the ``count[i]`` points of its neighbourhood first; the rest is padding.
    count : (m,) int
    """
    return np.array([_rho(points[i, :k]) if k > 1 else 0.0 for i, k in enumerate(count)])


def padded_weights(
    name: str,
    points: np.ndarray,
    centers: np.ndarray,
    count: np.ndarray,
    *,
    rho: np.ndarray | None = None,
    eps: float = INVERSE_SQUARE_EPS,
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """The weights ``name`` of m neighbourhoods at once, zero-padded.

    Parameters
    ----------
    name : {"gauss", "inverse-square"}
    points : (m, K, d) float
        Row i holds the ``count[i]`` points of its neighbourhood first; the rest is padding.
    centers : (m, d) float
        The reference points.
    count : (m,) int
    rho : (m,) float, optional
        Default: half the mean pairwise distance of each neighbourhood (the paper).
    eps : float
        Floor distance of the inverse-square weights, relative to rho.
    normals : (m, d) float, optional
        Unit normals at the centers. Given, Gauss weights are of the distance in the tangent
        plane, ‖(I − nnᵀ)(P − X)‖, instead of ‖P − X‖ (rows whose normal is not finite keep
        the latter). The fits of one sheet in a ball of a wall use them: the centre X lies
        between the sides, so the 3-D distance would favour the points that noise moved
        towards the middle and pull each fitted side inward. Inverse-square weights ignore
        them (:data:`TANGENTIAL_WEIGHTS`): of the tangential distance they would give the few
        points nearest the normal line nearly all the weight (the floor eps rho, where the
        3-D distance stays near half the wall), halving the effective points of each side.

    Returns
    -------
    weights : (m, K) float
        Each row as :func:`gauss_weights` or :func:`inverse_square_weights` of its points
        (sums in point order, so a row does not depend on its padding), 0 on the padding.
    """
    if name not in WEIGHTS:
        raise InputError(f"weight: expected one of {sorted(WEIGHTS)}, got {name!r}")
    size = points.shape[1]
    count = np.asarray(count, dtype=np.int64)
    real = np.arange(size)[None, :] < count[:, None]
    if rho is None:
        rho = padded_rho(points, count)
    rho = np.asarray(rho, dtype=float)
    rel = points - centers[:, None, :]
    d2 = np.sum(rel**2, axis=2)
    if normals is not None and name in TANGENTIAL_WEIGHTS:
        normals = np.asarray(normals, dtype=float)
        fine = np.all(np.isfinite(normals), axis=1)
        h = np.einsum("mkd,md->mk", rel, np.where(fine[:, None], normals, 0.0))
        d2 = np.maximum(d2 - h * h, 0.0)
    uniform = real / np.maximum(count, 1)[:, None]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if name == "gauss":
            # Shifting by the smallest d2 leaves the normalised weights unchanged and avoids
            # underflow.
            low = np.min(np.where(real, d2, np.inf), axis=1, initial=np.inf)
            e = np.where(real, np.exp(-(d2 - low[:, None]) / rho[:, None] ** 2), 0.0)
        else:
            e = np.where(real, 1.0 / np.maximum(d2, (eps * rho[:, None]) ** 2), 0.0)
        w = e / _running_sum(e)[:, None]
    return np.where((rho > 0)[:, None], w, uniform)


def gauss_weights(points_local: Any, center: Any, *, rho: float | None = None) -> np.ndarray:
    """Normalised Gauss weights (4): exp(−‖P_i − X‖²/ρ²) / Σ_j exp(−‖P_j − X‖²/ρ²).

    Parameters
    ----------
    points_local : (k, d) float
        The points P_i of B_x.
    center : (d,) float
        The reference point X.
    rho : float, optional
        Default: half the mean pairwise distance between the points of B_x (the paper).

    Returns
    -------
    weights : (k,) float
        Positive, sum 1, decreasing with ‖P_i − X‖. Uniform if all points coincide (ρ = 0).
    """
    p, c = _check_local(points_local, center)
    return _one_row("gauss", p, c, rho)


def _one_row(name: str, p: np.ndarray, c: np.ndarray, rho: float | None, **kw) -> np.ndarray:
    k = len(p)
    if k <= 1:
        return np.ones(k)
    r = None if rho is None else np.array([float(rho)])
    return padded_weights(name, p[None], c[None], np.array([k]), rho=r, **kw)[0]


def inverse_square_weights(
    points_local: Any, center: Any, *, eps: float = INVERSE_SQUARE_EPS, rho: float | None = None
) -> np.ndarray:
    """Normalised inverse-square weights 1/‖P_i − X‖² (the paper's fallback, Sect. 5.1).

    A point at or very near X would take all the weight, so distances are floored at
    ``eps`` · ρ (ρ as in :func:`gauss_weights`): with eps = 0.1 such a point weighs 100 times a
    point at distance ρ.

    Parameters
    ----------
    points_local : (k, d) float
    center : (d,) float
    eps : float
        Floor distance relative to ρ.
    rho : float, optional
        Default as in :func:`gauss_weights`.

    Returns
    -------
    weights : (k,) float
        Positive, sum 1, non-increasing with ‖P_i − X‖.
    """
    p, c = _check_local(points_local, center)
    if not (np.isfinite(eps) and eps > 0):
        raise InputError(f"eps: expected a positive number, got {eps!r}")
    return _one_row("inverse-square", p, c, rho, eps=eps)


WEIGHTS = {"gauss": gauss_weights, "inverse-square": inverse_square_weights}


def neighbourhood_weights(
    points: Any,
    references: Any,
    neighbourhoods: Neighbourhoods,
    weight: str = "gauss",
    normals: np.ndarray | None = None,
) -> np.ndarray:
    """Weights of every neighbourhood, zero-padded like ``neighbourhoods.index``.

    Parameters
    ----------
    points : (n, d) float
    references : (m, d) float
    neighbourhoods : Neighbourhoods
    weight : {"gauss", "inverse-square"}
    normals : (m, d) float, optional
        Weights of the distance in the tangent plane (see :func:`padded_weights`).

    Returns
    -------
    weights : (m, kmax) float
        Row i sums to 1 over its real neighbours and is 0 on the padding, so a solver padded to
        kmax points gives the same objective as one on the k_i real points.
    """
    if weight not in WEIGHTS:
        raise InputError(f"weight: expected one of {sorted(WEIGHTS)}, got {weight!r}")
    pts = check_points(points)
    refs = _check_centers(references, pts.shape[1], name="references")
    nb = neighbourhoods
    if len(nb) != len(refs):
        raise InputError(
            f"neighbourhoods: {len(nb)} neighbourhoods for {len(refs)} reference points"
        )
    count = np.asarray(nb.count, dtype=np.int64)
    real = np.arange(nb.index.shape[1])[None, :] < count[:, None]
    return padded_weights(weight, pts[np.where(real, nb.index, 0)], refs, count, normals=normals)
