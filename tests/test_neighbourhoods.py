"""Tests for mmcsa_sym.neighbourhoods: thickness, radius, balls B_x and the weights (4)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_rotation
from scipy.optimize import brentq
from scipy.spatial import cKDTree
from scipy.stats import norm

from mmcsa_sym.errors import InputError
from mmcsa_sym.neighbourhoods import (
    WEIGHTS,
    Neighbourhoods,
    estimate_thickness,
    find_neighbourhoods,
    gauss_weights,
    global_thickness,
    inverse_square_weights,
    local_frames,
    neighbourhood_radius,
    neighbourhood_weights,
    padded_rho,
    padded_weights,
)


# ----------------------------------------------------------------------------- data
def plane_pair(rng, n, d, sigma=0.0, size=1.0):
    """n points per sheet of z = ±d/2 over [-size/2, size/2]^2, Gaussian noise sigma."""
    xy = rng.uniform(-size / 2, size / 2, (2 * n, 2))
    z = np.r_[np.full(n, d / 2), np.full(n, -d / 2)] + rng.normal(0, sigma, 2 * n)
    return np.column_stack([xy, z])


def sphere_shell(rng, n, radius, d, sigma=0.0):
    """Sphere radius ± d/2, n points per sheet (uniform on each sphere)."""
    v = rng.normal(size=(2 * n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    r = np.r_[np.full(n, radius + d / 2), np.full(n, radius - d / 2)] + rng.normal(0, sigma, 2 * n)
    return v * r[:, None]


def sine_pair(rng, n, d, sigma=0.0):
    """Offset curves of y = sin x, x in [0, 2 pi], at ±d/2 along the normal."""
    x = rng.uniform(0, 2 * np.pi, 2 * n)
    nrm = np.column_stack([-np.cos(x), np.ones_like(x)])
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    off = np.r_[np.full(n, d / 2), np.full(n, -d / 2)] + rng.normal(0, sigma, 2 * n)
    return np.column_stack([x, np.sin(x)]) + nrm * off[:, None]


def helix_pair(rng, n, d):
    """Two helices (radius 1 ± d/2, pitch 0.3 per radian): space curves."""
    s = rng.uniform(0, 4 * np.pi, 2 * n)
    off = np.r_[np.full(n, d / 2), np.full(n, -d / 2)]
    return np.column_stack([(1 + off) * np.cos(s), (1 + off) * np.sin(s), 0.3 * s])


def pipe(rng, n, radius, length, d):
    """Cylinder wall radius ± d/2, length ``length``: folded at scales beyond its radius."""
    th = rng.uniform(0, 2 * np.pi, 2 * n)
    z = rng.uniform(0, length, 2 * n)
    r = np.r_[np.full(n, radius + d / 2), np.full(n, radius - d / 2)]
    return np.column_stack([r * np.cos(th), r * np.sin(th), z])


def mixture_width(d, sigma, lo=0.025, hi=0.975):
    """Exact quantile range of 0.5 N(-d/2, sigma) + 0.5 N(d/2, sigma)."""
    if sigma == 0:
        return d

    def cdf(q, p):
        return 0.5 * norm.cdf((q + d / 2) / sigma) + 0.5 * norm.cdf((q - d / 2) / sigma) - p

    span = d + 10 * sigma
    return brentq(cdf, -span, span, args=(hi,)) - brentq(cdf, -span, span, args=(lo,))


# ----------------------------------------------------------------------------- thickness
@pytest.mark.parametrize(
    ("d", "n"), [(0.02, 20000), (0.05, 20000), (0.02, 6000), (0.035, 10000)]
)
def test_thickness_of_two_clean_planes_is_their_offset(rng, d, n):
    pts = plane_pair(rng, n, d) @ random_rotation(rng, 3).T
    t = global_thickness(pts)
    assert t == pytest.approx(d, rel=0.10)


def test_local_thickness_of_two_clean_planes(rng):
    d = 0.03
    pts = plane_pair(rng, 20000, d)
    centers = pts[rng.choice(len(pts), 40, replace=False)]
    scan = estimate_thickness(pts, centers)
    from_prior = estimate_thickness(pts, centers, prior=global_thickness(pts))
    for t in (scan, from_prior):
        assert np.median(t) == pytest.approx(d, rel=0.10)
        assert np.all((t > 0.8 * d) & (t < 1.3 * d))


def test_thickness_grows_with_noise_like_the_noisy_band(rng):
    d = 0.03
    fractions = [0.0, 0.1, 0.225, 0.4]
    ts = [global_thickness(plane_pair(rng, 20000, d, f * d)) for f in fractions]
    assert np.all(np.diff(ts) > 0)
    for f, t in zip(fractions, ts, strict=True):
        # The 2.5-97.5 % range of the two-Gaussian mixture across the wall.
        assert t == pytest.approx(mixture_width(d, f * d), rel=0.12)


def test_single_noisy_sheet_has_the_noise_band_as_thickness(rng):
    sigma = 0.004
    t = global_thickness(plane_pair(rng, 20000, 0.0, sigma))
    assert t == pytest.approx(2 * norm.ppf(0.975) * sigma, rel=0.15)


def test_single_clean_sheet_falls_back_to_the_sampling_radius(rng):
    pts = plane_pair(rng, 10000, 0.0)[:10000]
    assert global_thickness(pts) < 1e-9
    refs = pts[rng.choice(len(pts), 30, replace=False)]
    min_k = 40
    nb = find_neighbourhoods(pts, refs, min_k=min_k)
    assert np.all(nb.count >= min_k)
    kth = cKDTree(pts).query(refs, k=min_k)[0][:, -1]
    np.testing.assert_allclose(nb.radius, kth)


@pytest.mark.parametrize(
    ("name", "make", "d", "dim_manifold"),
    [
        ("sphere shell", lambda rng: sphere_shell(rng, 10000, 1.0, 0.05), 0.05, 2),
        ("sine pair", lambda rng: sine_pair(rng, 5000, 0.1), 0.1, 1),
        ("helix pair", lambda rng: helix_pair(rng, 6000, 0.1), 0.1, 1),
        ("pipe", lambda rng: pipe(rng, 20000, 1.0, 6.0, 0.05), 0.05, 2),
    ],
)
def test_thickness_of_curved_and_folded_walls(rng, name, make, d, dim_manifold):
    # The pipe is the case of the curvature stop: beyond its radius a ball sees the whole
    # section and a fixed point at the pipe's diameter exists (tens of d without the stop).
    t = global_thickness(make(rng), dim_manifold=dim_manifold)
    assert t == pytest.approx(d, rel=0.2), name


@pytest.mark.parametrize(("bend", "seed"), [(3, 0), (3, 1), (4, 0), (4, 1)])
def test_thickness_of_a_tube_a_few_walls_wide_is_its_wall(bend, seed):
    # A tube of 3-4 wall thicknesses, the wall 1.2 point spacings thick, noise 0.2 d: every
    # ball up to the diameter is consistent (c · w(r) >= r, the width growing with the ball),
    # so the scan used to report the diameter (7.8 d and 9.8 d). The fold within the
    # consistent scales stops it at the wall's noisy band.
    from mmcsa_sym.bench import walls

    d, spacing = 0.02, 0.02 / 1.2
    n = int(2 * 2 * np.pi * bend * d * 0.6 / spacing**2)
    tube = walls.tube(n=n, radius=bend * d, length=0.6, d=d, noise=0.2, seed=seed)
    t = global_thickness(tube.points)
    band = mixture_width(d, 0.2 * d)
    assert band <= t <= 1.3 * band


def test_thickness_is_invariant_under_rigid_motion_and_permutation(rng):
    d = 0.03
    pts = plane_pair(rng, 10000, d, 0.1 * d)
    rot = random_rotation(rng, 3)
    moved = pts @ rot.T + np.array([3.0, -1.0, 2.0])
    perm = rng.permutation(len(pts))
    base = global_thickness(pts)
    assert global_thickness(moved) == pytest.approx(base, rel=0.05)
    assert global_thickness(pts[perm]) == pytest.approx(base, rel=0.05)


def test_thickness_is_deterministic(rng):
    pts = plane_pair(rng, 5000, 0.03, 0.005)
    assert global_thickness(pts) == global_thickness(pts)


# ----------------------------------------------------------------------------- radius
def test_radius_is_radius_factor_times_thickness():
    t = np.array([0.0, 0.01, 0.2])
    np.testing.assert_allclose(neighbourhood_radius(t), 2.5 * t)
    np.testing.assert_allclose(neighbourhood_radius(t, 3.0), 3.0 * t)
    with pytest.raises(InputError):
        neighbourhood_radius(-1.0)
    with pytest.raises(InputError):
        neighbourhood_radius(t, 0.0)


@pytest.mark.parametrize("thickness", [None, "local", 0.04])
def test_neighbourhood_radius_follows_the_thickness(rng, thickness):
    d = 0.03
    pts = plane_pair(rng, 20000, d, 0.1 * d)
    refs = np.column_stack([rng.uniform(-0.4, 0.4, (25, 2)), np.zeros(25)])
    nb = find_neighbourhoods(pts, refs, thickness=thickness, min_k=16)
    np.testing.assert_allclose(nb.radius, 2.5 * nb.thickness)
    if thickness == 0.04:
        np.testing.assert_allclose(nb.thickness, 0.04)
    else:
        assert np.median(nb.thickness) == pytest.approx(mixture_width(d, 0.1 * d), rel=0.12)


# ----------------------------------------------------------------------------- neighbourhoods
def brute_force_balls(pts, refs, radius):
    dist = np.linalg.norm(pts[None, :, :] - refs[:, None, :], axis=2)
    return [np.flatnonzero(dist[i] <= radius[i]) for i in range(len(refs))], dist


@pytest.mark.parametrize("dim", [2, 3])
def test_neighbourhoods_equal_a_brute_force_ball_query(rng, dim):
    pts = rng.uniform(0, 1, (3000, dim))
    refs = rng.uniform(0, 1, (40, dim))
    thickness = rng.uniform(0.04, 0.1, 40)
    nb = find_neighbourhoods(pts, refs, thickness=thickness, min_k=1, dim_manifold=dim - 1)
    assert isinstance(nb, Neighbourhoods) and len(nb) == 40
    balls, dist = brute_force_balls(pts, refs, nb.radius)
    np.testing.assert_allclose(nb.radius, 2.5 * thickness)
    assert nb.index.shape[1] == nb.count.max()
    for i, ball in enumerate(balls):
        got = nb.neighbours(i)
        assert nb.count[i] == len(ball)
        assert np.array_equal(np.sort(got), ball)
        assert np.all(np.diff(dist[i, got]) >= 0)  # nearest first
        assert np.all(nb.index[i, nb.count[i]:] == -1)
    assert np.array_equal(nb.mask, nb.index >= 0)


def test_ties_are_ordered_by_index():
    # A square grid: many points at exactly the same distance from the centre.
    g = np.stack(np.meshgrid(np.arange(-3, 4), np.arange(-3, 4)), axis=-1).reshape(-1, 2) * 1.0
    pts = np.concatenate([g, g])  # every point twice
    nb = find_neighbourhoods(pts, np.zeros((1, 2)), thickness=1.0, min_k=1)
    got = nb.neighbours(0)
    key = np.linalg.norm(pts[got], axis=1)
    order = np.lexsort((got, key))
    assert np.array_equal(order, np.arange(len(got)))
    assert len(got) == 2 * np.count_nonzero(np.linalg.norm(g, axis=1) <= 2.5)


def test_max_k_keeps_the_extent_of_the_ball(rng):
    pts = rng.uniform(0, 1, (4000, 3))
    refs = rng.uniform(0.3, 0.7, (10, 3))
    full = find_neighbourhoods(pts, refs, thickness=0.06, min_k=1)
    thin = find_neighbourhoods(pts, refs, thickness=0.06, min_k=1, max_k=20)
    assert np.all(full.count > 20)
    assert np.all(thin.count == 20) and thin.index.shape[1] == 20
    for i in range(len(refs)):
        f, t = full.neighbours(i), thin.neighbours(i)
        assert set(t) <= set(f)
        assert t[0] == f[0] and t[-1] == f[-1]  # nearest and farthest kept


def test_neighbourhood_sets_are_invariant_under_permutation(rng):
    pts = plane_pair(rng, 3000, 0.03, 0.005)
    refs = pts[rng.choice(len(pts), 20, replace=False)]
    perm = rng.permutation(len(pts))
    a = find_neighbourhoods(pts, refs, thickness=0.03)
    b = find_neighbourhoods(pts[perm], refs, thickness=0.03)
    np.testing.assert_allclose(a.radius, b.radius)
    for i in range(len(refs)):
        assert set(a.neighbours(i)) == set(perm[b.neighbours(i)])


def test_neighbourhood_sets_are_invariant_under_rigid_motion(rng):
    pts = sphere_shell(rng, 3000, 1.0, 0.05, 0.005)
    refs = pts[rng.choice(len(pts), 20, replace=False)]
    rot, shift = random_rotation(rng, 3), np.array([10.0, -5.0, 1.0])
    a = find_neighbourhoods(pts, refs, thickness=0.05)
    b = find_neighbourhoods(pts @ rot.T + shift, refs @ rot.T + shift, thickness=0.05)
    for i in range(len(refs)):
        assert np.array_equal(a.neighbours(i), b.neighbours(i))


def test_tree_is_reused_and_checked(rng):
    pts = rng.uniform(size=(500, 3))
    tree = cKDTree(pts)
    a = find_neighbourhoods(pts, pts[:5], thickness=0.05, tree=tree)
    b = find_neighbourhoods(pts, pts[:5], thickness=0.05)
    assert np.array_equal(a.index, b.index)
    with pytest.raises(InputError, match="tree"):
        find_neighbourhoods(pts[:400], pts[:5], thickness=0.05, tree=tree)


def test_bad_arguments_raise_input_errors(rng):
    pts = rng.uniform(size=(200, 3))
    with pytest.raises(InputError, match="thickness"):
        find_neighbourhoods(pts, pts[:5], thickness=np.ones(4))
    with pytest.raises(InputError, match="thickness"):
        find_neighbourhoods(pts, pts[:5], thickness=-0.1)
    with pytest.raises(InputError, match="thickness"):
        find_neighbourhoods(pts, pts[:5], thickness="thick")
    with pytest.raises(InputError, match="references"):
        find_neighbourhoods(pts, pts[:5, :2], thickness=0.1)
    with pytest.raises(InputError, match="dim_manifold"):
        estimate_thickness(pts[:, :2], dim_manifold=2)
    with pytest.raises(InputError, match="min_k"):
        find_neighbourhoods(pts, pts[:5], thickness=0.1, min_k=0)


# ----------------------------------------------------------------------------- local frames
@pytest.mark.parametrize("k", [30, 0.15])
def test_local_frames_of_a_tilted_plane(rng, k):
    rot = random_rotation(rng, 3)
    pts = np.column_stack([rng.uniform(-1, 1, (4000, 2)), np.zeros(4000)]) @ rot.T
    normals, tangents = local_frames(pts, pts[:10], k)
    assert normals.shape == (10, 3) and tangents.shape == (10, 2, 3)
    np.testing.assert_allclose(np.abs(normals @ rot[:, 2]), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.einsum("md,mtd->mt", normals, tangents), 0.0, atol=1e-9)


def test_local_frames_of_a_space_curve(rng):
    s = rng.uniform(0, 2 * np.pi, 5000)
    pts = np.column_stack([np.cos(s), np.sin(s), 0.3 * s])
    centers = pts[:5]
    _, tangents = local_frames(pts, centers, 0.1, dim_manifold=1)
    c = s[:5]
    true_t = np.column_stack([-np.sin(c), np.cos(c), np.full(5, 0.3)])
    true_t /= np.linalg.norm(true_t, axis=1)[:, None]
    np.testing.assert_allclose(np.abs(np.sum(tangents[:, 0] * true_t, axis=1)), 1.0, atol=1e-3)


# ----------------------------------------------------------------------------- weights
def test_gauss_weights_equal_eq4_by_hand():
    p = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [1.0, 2.0]])
    x = np.array([0.25, 0.5])
    # Pairwise distances: 1, 2, sqrt(5), sqrt(5), 2, 1 -> mean (6 + 2 sqrt 5) / 6.
    rho = 0.5 * (6 + 2 * np.sqrt(5)) / 6
    d2 = np.array([0.3125, 0.8125, 2.3125, 2.8125])
    e = np.exp(-d2 / rho**2)
    np.testing.assert_allclose(gauss_weights(p, x), e / e.sum(), rtol=1e-12)
    # An explicit rho replaces the default.
    e1 = np.exp(-d2 / 0.7**2)
    np.testing.assert_allclose(gauss_weights(p, x, rho=0.7), e1 / e1.sum(), rtol=1e-12)


def test_inverse_square_weights_by_hand_and_the_floor():
    p = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [1.0, 2.0]])
    x = np.array([0.25, 0.5])
    w = 1 / np.array([0.3125, 0.8125, 2.3125, 2.8125])
    np.testing.assert_allclose(inverse_square_weights(p, x), w / w.sum(), rtol=1e-12)
    # A point on X gets the weight of the floor distance eps * rho, not infinity.
    rho = 0.5 * (6 + 2 * np.sqrt(5)) / 6
    on = inverse_square_weights(p, p[0], eps=0.1)
    raw = np.array([1 / (0.1 * rho) ** 2, 1.0, 1 / 4, 1 / 5])
    np.testing.assert_allclose(on, raw / raw.sum(), rtol=1e-12)


@pytest.mark.parametrize("kind", sorted(WEIGHTS))
def test_weights_are_positive_normalised_and_decreasing(rng, kind):
    pts = rng.normal(size=(300, 3))
    x = rng.normal(size=3) * 0.1
    w = WEIGHTS[kind](pts, x)
    assert w.shape == (300,)
    assert np.all(w > 0)
    assert w.sum() == pytest.approx(1.0, abs=1e-12)
    order = np.argsort(np.linalg.norm(pts - x, axis=1))
    assert np.all(np.diff(w[order]) <= 1e-15)


@pytest.mark.parametrize("kind", sorted(WEIGHTS))
def test_weights_of_degenerate_neighbourhoods(kind):
    fn = WEIGHTS[kind]
    assert fn(np.empty((0, 3)), np.zeros(3)).shape == (0,)
    np.testing.assert_allclose(fn(np.ones((1, 3)), np.zeros(3)), [1.0])
    np.testing.assert_allclose(fn(np.ones((4, 3)), np.zeros(3)), np.full(4, 0.25))
    with pytest.raises(InputError):
        fn(np.ones((4, 3)), np.zeros(2))


def test_gauss_weights_do_not_underflow():
    # Points 30 units from X, spread over 0.6: every exp(-|P - X|^2 / rho^2) underflows to 0, but
    # the normalised weights are well defined (the paper's (4) is invariant to a common factor).
    theta = np.array([0.0, 0.01, 0.02])
    p = np.vstack([30 * np.column_stack([np.cos(theta), np.sin(theta)]), [[30.01, 0.0]]])
    w = gauss_weights(p, np.zeros(2))
    assert np.all(np.isfinite(w)) and w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(w[:3], w[0])
    assert 0 < w[3] < w[0]


@pytest.mark.parametrize("kind", sorted(WEIGHTS))
def test_neighbourhood_weights_are_padded_rows_of_the_weights(rng, kind):
    pts = rng.uniform(size=(2000, 3))
    refs = rng.uniform(0.2, 0.8, (8, 3))
    nb = find_neighbourhoods(pts, refs, thickness=rng.uniform(0.02, 0.06, 8), min_k=1)
    w = neighbourhood_weights(pts, refs, nb, kind)
    assert w.shape == nb.index.shape
    assert np.all(w[~nb.mask] == 0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    for i in range(len(refs)):
        np.testing.assert_allclose(
            w[i, : nb.count[i]], WEIGHTS[kind](pts[nb.neighbours(i)], refs[i]), rtol=1e-12
        )
    with pytest.raises(InputError, match="weight"):
        neighbourhood_weights(pts, refs, nb, "cauchy")


def test_tangential_weights_ignore_the_height(rng):
    """With normals the Gauss weights are those of the points projected on the tangent plane:
    moving a point along the normal changes no weight, and they are rotation-invariant.
    Inverse-square weights ignore the normals."""
    m, k = 5, 60
    pts = rng.normal(size=(m, k, 3))
    refs = rng.normal(size=(m, 3))
    normals = rng.normal(size=(m, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    count = np.array([60, 41, 60, 2, 17])
    rho = padded_rho(pts, count)
    w = padded_weights("gauss", pts, refs, count, rho=rho, normals=normals)
    moved = pts + rng.normal(size=(m, k, 1)) * normals[:, None, :]
    np.testing.assert_allclose(padded_weights("gauss", moved, refs, count, rho=rho,
                                              normals=normals), w, rtol=1e-10, atol=0)
    rel = pts - refs[:, None, :]
    flat = pts - np.einsum("mkd,md->mk", rel, normals)[:, :, None] * normals[:, None, :]
    np.testing.assert_allclose(padded_weights("gauss", flat, refs, count, rho=rho), w,
                               rtol=1e-10)
    R = random_rotation(rng, 3)
    np.testing.assert_allclose(padded_weights("gauss", pts @ R.T, refs @ R.T, count, rho=rho,
                                              normals=normals @ R.T), w, rtol=1e-10)
    # A row without a finite normal keeps the weights of the 3-D distance.
    bad = normals.copy()
    bad[1] = np.nan
    np.testing.assert_allclose(padded_weights("gauss", pts, refs, count, rho=rho,
                                              normals=bad)[1],
                               padded_weights("gauss", pts, refs, count, rho=rho)[1],
                               rtol=1e-12)
    np.testing.assert_array_equal(
        padded_weights("inverse-square", pts, refs, count, rho=rho, normals=normals),
        padded_weights("inverse-square", pts, refs, count, rho=rho))


def test_coincident_points_form_one_ball_of_radius_zero():
    pts = np.ones((50, 3))
    assert global_thickness(pts) == 0.0
    nb = find_neighbourhoods(pts, np.ones((2, 3)))
    np.testing.assert_array_equal(nb.radius, 0.0)
    np.testing.assert_array_equal(nb.count, 50)
    assert np.array_equal(nb.neighbours(0), np.arange(50))


def test_global_thickness_of_a_clean_faceted_scan_is_its_wall():
    # The airfoil of a CT-derived turbine blade (tests/data/README.md), a wall 1-2.5 thick:
    # at about half the centres the scan stops where a ball first catches the far face and
    # bends its quadratic towards those few points, and their widths are floors (0.002-0.04,
    # 0.02-0.4 after the fixed-point refinement).
    # The median of all centres flipped between those and the wall with the sample (0.56-1.98
    # over seeds 0-4); the median over the centres that measured a wall does not.
    from pathlib import Path

    from mmcsa_sym.neighbourhoods import estimate_thickness, global_thickness

    pts = np.load(Path(__file__).parent / "data" / "turbineblade-airfoil.npz")["points"]
    pts = pts.astype(float)
    runs = np.array([global_thickness(pts, seed=seed, return_measured=True)
                     for seed in range(5)])  # fmt: skip
    thickness, measured = runs[:, 0], runs[:, 1]
    assert all(0.25 < m < 0.9 for m in measured), measured
    assert min(thickness) > 1.5 and max(thickness) < 3.0, thickness
    assert max(thickness) / min(thickness) < 1.25, thickness
    pick = np.sort(np.random.default_rng(4).choice(len(pts), 128, replace=False))
    t, measured = estimate_thickness(pts, pts[pick], seed=4, return_measured=True)
    assert 0.25 < measured.mean() < 0.9
    assert np.median(t[~measured]) < 0.5 < 1.5 < np.median(t[measured])


def test_the_thickness_of_a_clean_single_sheet_measures_no_wall():
    from mmcsa_sym.bench.datasets import plane_pair, single_sheet
    from mmcsa_sym.neighbourhoods import estimate_thickness, global_thickness

    clean = single_sheet(n=3000, noise=0.0, seed=2).points
    t, measured = estimate_thickness(clean, clean[:40], return_measured=True)
    assert not measured.any() and np.all(t < 1e-4)
    assert global_thickness(clean) < 1e-4
    pair = plane_pair(n=3000, noise_fraction=0.225, seed=1).points
    t, measured = estimate_thickness(pair, pair[:40], return_measured=True)
    assert measured.all()
    _, fold, measured = estimate_thickness(pair, pair[:5], prior=0.03, return_fold=True,
                                           return_measured=True)  # fmt: skip
    assert measured.all() and np.all(np.isinf(fold))


def test_a_two_sheet_fit_where_the_scan_measured_no_wall_warns():
    from mmcsa_sym import MMCSA
    from mmcsa_sym.bench.datasets import plane_pair, single_sheet
    from mmcsa_sym.estimator import ThicknessWarning

    clean = single_sheet(n=1500, noise=0.0, grid=4, seed=3).points
    with pytest.warns(ThicknessWarning, match="measured no wall"):
        MMCSA("two-planes", fit_sheets=False).fit(clean)
    import warnings

    # A noisy pair, and a clean one whose offset (0.02) is below its point spacing (0.028):
    # the scan measures the wall at (nearly) every centre, and the sheets come apart.
    for noise in (0.225, 0.0):
        pair = plane_pair(n=1000, noise_fraction=noise, grid=4, seed=3)
        with warnings.catch_warnings():
            warnings.simplefilter("error", ThicknessWarning)
            est = MMCSA("two-planes", fit_sheets=False).fit(pair.points)
        assert np.median(est.thickness_) == pytest.approx(0.02, rel=0.2)


def test_ball_samplers_on_a_cloud_tree_share_its_levels_and_sample_as_on_their_own():
    from mmcsa_sym.bench.datasets import plane_pair as paper_pair
    from mmcsa_sym.neighbourhoods import SAMPLE_POINTS, BallSampler, CloudTree, cloud_tree
    from mmcsa_sym.parallel import threads

    pts = paper_pair(n=6000, noise_fraction=0.2, seed=3).points
    centers, radii = pts[::97], np.full(len(pts[::97]), 0.3)
    alone = BallSampler(pts, cKDTree(pts), dim_manifold=2)
    r_k0 = alone.tree(0).query(centers, k=[16])[0][:, 0]
    want = alone.sample(centers, radii, r_k0, 16)
    for workers in (1, 2):
        with threads(workers):
            tree = cloud_tree(pts)
        assert isinstance(tree, CloudTree)
        first = BallSampler(pts, tree, dim_manifold=2)
        got = first.sample(centers, radii, r_k0, 16)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        # Another sampler of the same seed reads the levels the first built (or that the tree
        # was built with, on two workers); another seed builds its own.
        second = BallSampler(pts, tree, dim_manifold=2, n_sample=2 * SAMPLE_POINTS)
        assert second._trees is first._trees and second.perm is first.perm
        assert len(first._trees) > 1
        other = BallSampler(pts, tree, dim_manifold=2, seed=1)
        assert other._trees is not first._trees and not np.array_equal(other.perm, first.perm)
