"""Normal orientation, sheet ordering and point labels against exactly known geometry."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.stats import norm

from mmcsa_sym.sheets import (
    collapsed_sheets,
    label_points,
    order_sheets,
    orient_normals,
    tangent_basis,
    valid_references,
)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _random_signs(rng: np.random.Generator, m: int) -> np.ndarray:
    return rng.choice([-1.0, 1.0], size=m)[:, None]


def _fibonacci_sphere(m: int) -> np.ndarray:
    i = np.arange(m) + 0.5
    phi = np.arccos(1 - 2 * i / m)
    theta = np.pi * (1 + 5**0.5) * i
    return np.c_[np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)]


# ---------------------------------------------------------------------------------------------
# orient_normals
# ---------------------------------------------------------------------------------------------


def test_orient_sphere_shell_all_outward(rng):
    m = 1500
    u = _unit(rng.normal(size=(m, 3)))
    centre = np.array([1.0, -2.0, 0.5])
    refs = centre + 2.0 * u
    noisy = _unit(u + rng.normal(0, 0.05, (m, 3)))
    out = orient_normals(refs, noisy * _random_signs(rng, m))
    assert np.all(np.einsum("ij,ij->i", out, u) > 0)
    # Only signs change.
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", out, noisy)), 1.0, atol=1e-12)


def test_orient_sphere_inward_input_still_outward(rng):
    # The global sign does not depend on the sign the input happens to start with.
    u = _fibonacci_sphere(400)
    assert np.all(np.einsum("ij,ij->i", orient_normals(u, -u), u) > 0)


def test_orient_flat_wall_follows_the_points_skew(rng):
    # A flat wall: the normals point to the side of positive third moment of the points
    # along the least-variance axis, whatever the coordinates (here the skew is downwards).
    m = 1000
    refs = np.c_[rng.uniform(0, 10, (m, 2)), 5.0 - rng.exponential(0.01, m)]
    normals = _unit(np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.05, (m, 3)))
    out = orient_normals(refs, normals * _random_signs(rng, m))
    assert np.all(out[:, 2] < 0)
    # A rotation of the wall rotates the choice with it.
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    turned = orient_normals(refs @ rot.T, (normals * _random_signs(rng, m)) @ rot.T)
    np.testing.assert_allclose(turned, out @ rot.T, atol=1e-12)


def test_orient_tilted_plane_positive_along_dominant_axis(rng):
    m = 800
    n = _unit(np.array([[0.3, -0.8, 0.2]]))[0]  # largest magnitude: y, negative
    basis = tangent_basis(n[None])[0]
    refs = rng.uniform(-3, 3, (m, 2)) @ basis
    out = orient_normals(refs, np.tile(n, (m, 1)) * _random_signs(rng, m))
    np.testing.assert_allclose(out, np.tile(-n, (m, 1)), atol=1e-12)


def test_orient_cylinder_shell_all_outward(rng):
    m = 2000
    theta = rng.uniform(0, 2 * np.pi, m)
    z = rng.uniform(-2, 2, m)
    radial = np.c_[np.cos(theta), np.sin(theta), np.zeros(m)]
    refs = radial + np.c_[np.zeros((m, 2)), z]
    out = orient_normals(refs, radial * _random_signs(rng, m))
    assert np.all(np.einsum("ij,ij->i", out, radial) > 0)


@pytest.mark.parametrize("seed", range(3))
def test_orient_a_narrow_tube_whose_neighbours_reach_across_it(seed):
    # About 1.3 radii between references: the k = 8 nearest of one reach the far side of
    # the tube, whose normal is antiparallel to its own. Agreement by n_i·n_j alone reads that
    # pair as flipped, and the spanning tree, for which it is the cheapest edge, carries a
    # wrong sign around (the previous rule fails at each of these seeds).
    rng = np.random.default_rng(seed)
    m = 60
    theta = rng.uniform(0, 2 * np.pi, m)
    z = rng.uniform(0, 8, m)
    radial = np.c_[np.cos(theta), np.sin(theta), np.zeros(m)]
    refs = radial + np.c_[np.zeros((m, 2)), z]
    noisy = _unit(radial + rng.normal(0, 0.05, (m, 3)))
    out = orient_normals(refs, noisy * _random_signs(rng, m), wall=0.1)
    assert np.all(np.einsum("ij,ij->i", out, radial) > 0)


def test_the_reflected_agreement_of_two_sphere_normals_is_one(rng):
    # The reflection across the chord's bisecting plane maps a sphere onto itself, so it maps
    # one outward normal exactly onto the other at any angle between them.
    from mmcsa_sym.sheets import _agreement

    u, v = _unit(rng.normal(size=(200, 3))), _unit(rng.normal(size=(200, 3)))
    chord = 3.0 * (v - u)  # points 3u and 3v on a sphere of radius 3, a wall of 1e-9
    np.testing.assert_allclose(_agreement(u, v, chord, 1e-9), 1.0, atol=1e-12)
    np.testing.assert_allclose(_agreement(u, -v, chord, 1e-9), -1.0, atol=1e-12)
    # Without the wall, n_i·n_j: far from 1 for most of these pairs.
    assert np.mean(_agreement(u, v, chord, None) < 0.5) > 0.5


def test_orient_references_stacked_within_a_thick_wall():
    # Reference points that are data points of a wall 1.2 spacings thick: neighbours stacked
    # across it have their chord along both (parallel) normals, which the reflection reads as
    # flipped. Within the wall's width n_i·n_j decides.
    rng = np.random.default_rng(3)
    refs = np.c_[rng.uniform(0, 30, (2000, 2)), rng.uniform(0, 1.2, 2000)]
    normals = np.tile([0.0, 0.0, 1.0], (2000, 1))
    out = orient_normals(refs, normals * _random_signs(rng, 2000), wall=1.2)
    assert np.all(out[:, 2] > 0) or np.all(out[:, 2] < 0)


def test_orient_components_separately_and_skips_invalid(rng):
    u = _fibonacci_sphere(500)
    refs = np.r_[u, u + np.array([10.0, 0.0, 0.0])]  # two shells, far apart: two components
    normals = np.r_[u, u] * _random_signs(rng, 1000)
    normals[::7] = np.nan
    valid = np.ones(1000, dtype=bool)
    valid[3::11] = False
    out = orient_normals(refs, normals, valid=valid)
    bad = ~np.isfinite(normals).all(axis=1) | ~valid
    assert np.isnan(out[bad]).all()
    assert np.all(np.einsum("ij,ij->i", out[~bad], np.r_[u, u][~bad]) > 0)


def test_orient_plane_curves(rng):
    theta = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    circle = np.c_[np.cos(theta), np.sin(theta)]
    out = orient_normals(circle, circle * _random_signs(rng, 300))
    assert np.all(np.einsum("ij,ij->i", out, circle) > 0)

    x = np.linspace(0, 2 * np.pi, 300)
    normal = _unit(np.c_[-np.cos(x), np.ones_like(x)])
    out = orient_normals(np.c_[x, np.sin(x)], normal * _random_signs(rng, 300))
    np.testing.assert_allclose(out, normal, atol=1e-12)


def test_orient_all_invalid_returns_nan():
    out = orient_normals(np.zeros((3, 3)), np.full((3, 3), np.nan))
    assert out.shape == (3, 3) and np.isnan(out).all()


# ---------------------------------------------------------------------------------------------
# order_sheets
# ---------------------------------------------------------------------------------------------


def test_order_sheets_sorts_along_normal(rng):
    m, s = 200, 3
    refs = rng.normal(size=(m, 3))
    normals = _unit(rng.normal(size=(m, 3)))
    heights = np.sort(rng.uniform(-1, 1, (m, s)), axis=1)
    truth = refs[:, None, :] + heights[:, :, None] * normals[:, None, :]
    perm = np.argsort(rng.random((m, s)), axis=1)
    shuffled = np.take_along_axis(truth, perm[:, :, None], axis=1)
    shuffled[5] = np.nan
    shuffled[9, 1] = np.nan  # one sheet missing: the row cannot be ordered
    out, order = order_sheets(shuffled, normals)
    ok = np.ones(m, dtype=bool)
    ok[[5, 9]] = False
    np.testing.assert_allclose(out[ok], truth[ok], atol=1e-12)
    np.testing.assert_array_equal(np.take_along_axis(shuffled, order[:, :, None], axis=1)[ok],
                                  out[ok])
    assert np.isnan(out[~ok]).all()
    np.testing.assert_array_equal(order[~ok], np.tile(np.arange(s), (2, 1)))


# ---------------------------------------------------------------------------------------------
# label_points
# ---------------------------------------------------------------------------------------------


def _plane_pair(rng, n, d, sigma):
    """Two planes z = ±d/2 with Gaussian noise along z, and the true middle references."""
    side = rng.integers(0, 2, n)
    pts = np.c_[rng.uniform(0, 20 * d, (n, 2)), (side - 0.5) * d + rng.normal(0, sigma, n)]
    g = np.linspace(0, 20 * d, 21)
    refs = np.c_[np.array(np.meshgrid(g, g)).reshape(2, -1).T, np.zeros(len(g) ** 2)]
    normals = np.tile([0.0, 0.0, 1.0], (len(refs), 1))
    targets = refs[:, None, :] + np.array([-0.5, 0.5])[None, :, None] * d * normals[:, None, :]
    return pts, side, refs, normals, targets


def test_label_noisy_plane_pair(rng):
    d = 0.02
    pts, side, refs, normals, targets = _plane_pair(rng, 40000, d, 0.225 * d)
    labels = label_points(pts, refs, normals, targets)
    accuracy = np.mean(labels == side)  # -1 counts as wrong
    bayes = norm.cdf(0.5 / 0.225)  # ≈ 0.987
    assert accuracy >= 0.97
    assert accuracy >= bayes - 0.005


def test_label_clean_plane_pair_is_exact(rng):
    pts, side, refs, normals, targets = _plane_pair(rng, 20000, 0.02, 0.0)
    np.testing.assert_array_equal(label_points(pts, refs, normals, targets), side)


def _sphere_pair(rng, n, radius, d, sigma, m):
    side = rng.integers(0, 2, n)
    u = _unit(rng.normal(size=(n, 3)))
    pts = u * (radius + side * d + rng.normal(0, sigma, n))[:, None]
    normals = _fibonacci_sphere(m)
    refs = normals * (radius + d / 2)
    targets = np.stack([normals * radius, normals * (radius + d)], axis=1)
    return pts, side, refs, normals, targets


def test_label_sphere_pair_sparse_references_needs_curvature(rng):
    # Reference spacing ≈ 0.2 R with d = 0.05 R: the tangent-plane height is biased by
    # ρ²/2R ~ d/4 between references, which the second-order correction removes.
    pts, side, refs, normals, targets = _sphere_pair(rng, 30000, 1.0, 0.05, 0.0, 100)
    with_curv = label_points(pts, refs, normals, targets)
    np.testing.assert_array_equal(with_curv, side)
    flat = label_points(pts, refs, normals, targets, curvature=False)
    assert np.mean(flat == side) < 0.9


def test_label_noisy_sphere_pair(rng):
    d = 0.05
    pts, side, refs, normals, targets = _sphere_pair(rng, 30000, 1.0, d, 0.225 * d, 100)
    labels = label_points(pts, refs, normals, targets)
    assert np.mean(labels == side) >= 0.97


def test_label_circle_pair_2d(rng):
    n, d = 20000, 0.05
    side = rng.integers(0, 2, n)
    theta = rng.uniform(0, 2 * np.pi, n)
    pts = np.c_[np.cos(theta), np.sin(theta)] * (1.0 + side * d)[:, None]
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    normals = np.c_[np.cos(t), np.sin(t)]
    targets = np.stack([normals, normals * (1 + d)], axis=1)
    labels = label_points(pts, normals * (1 + d / 2), normals, targets)
    np.testing.assert_array_equal(labels, side)


def test_label_undecided_far_midway_and_nan(rng):
    _, _, refs, normals, targets = _plane_pair(rng, 100, 0.02, 0.0)
    probe = np.array([
        [0.2, 0.2, 0.0],  # exactly midway between the sheets
        [0.2, 0.2, 0.5],  # far from every reference
        [np.nan, 0.2, 0.0],
        [0.2, 0.2, 0.0101],  # just above the middle: sheet 1
    ])
    labels = label_points(probe, refs, normals, targets)
    np.testing.assert_array_equal(labels, [-1, -1, -1, 1])
    # An explicit max_distance wins over the default.
    assert label_points(probe[1:2], refs, normals, targets, max_distance=10.0)[0] == 1


def test_label_skips_invalid_references(rng):
    pts, side, refs, normals, targets = _plane_pair(rng, 5000, 0.02, 0.0)
    targets = targets.copy()
    targets[::3, 0] = np.nan
    normals = normals.copy()
    normals[1::5] = np.nan
    # Corrupt the invalid rows elsewhere too: they must not be used at all.
    targets[::3, 1] = 1e3
    np.testing.assert_array_equal(label_points(pts, refs, normals, targets), side)


def test_label_reuses_tree_and_checks_it(rng):
    pts, side, refs, normals, targets = _plane_pair(rng, 2000, 0.02, 0.0)
    normals = normals.copy()
    normals[0] = np.nan
    ok = valid_references(normals, targets)
    tree = cKDTree(refs[ok])
    np.testing.assert_array_equal(label_points(pts, refs, normals, targets, tree=tree), side)
    with pytest.raises(ValueError, match="valid references"):
        label_points(pts, refs, normals, targets, tree=cKDTree(refs))


def test_label_chunking_does_not_change_result(rng):
    d = 0.02
    pts, _, refs, normals, targets = _plane_pair(rng, 5000, d, 0.225 * d)
    a = label_points(pts, refs, normals, targets)
    b = label_points(pts, refs, normals, targets, chunk=777)
    np.testing.assert_array_equal(a, b)


def test_tangent_basis_is_orthonormal(rng):
    for d in (2, 3):
        n = _unit(rng.normal(size=(50, d)))
        frame = np.concatenate([tangent_basis(n), n[:, None, :]], axis=1)
        np.testing.assert_allclose(frame @ np.swapaxes(frame, 1, 2),
                                   np.broadcast_to(np.eye(d), (50, d, d)), atol=1e-12)
        if d == 3:
            np.testing.assert_allclose(np.linalg.det(frame), 1.0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# collapsed_sheets
# ---------------------------------------------------------------------------------------------


def _wall_references(gap, sigma: float, rng: np.random.Generator, signs: bool = False):
    """A 12 x 12 grid of references on z = 0 with sheets at ∓gap/2 (gap a function of x), the
    normals of random sign, and the slab width gap + 3.3 σ."""
    g = np.linspace(-1, 1, 12)
    refs = np.array([[x, y, 0.0] for x in g for y in g])
    m = len(refs)
    sep = gap(refs[:, 0])
    n = np.tile([0.0, 0.0, 1.0], (m, 1)) * (_random_signs(rng, m) if signs else 1.0)
    targets = refs[:, None, :] + np.stack([-sep / 2, sep / 2], axis=1)[..., None] * [0, 0, 1.0]
    return refs, n, targets, sep + 3.3 * sigma


def test_a_collapsed_model_among_resolved_neighbours_is_found(rng):
    refs, n, targets, slab = _wall_references(lambda x: np.full_like(x, 0.02), 0.003, rng,
                                              signs=True)
    i = 50
    targets[i, 1] = targets[i, 0] + [0, 0, 0.002]  # both sheets on the lower side
    bad = collapsed_sheets(refs, n, targets, slab)
    assert np.flatnonzero(bad).tolist() == [i]


def test_a_wall_that_thins_or_merges_is_not_collapsed(rng):
    # From d to 2d across the grid: neighbours differ by a few per cent.
    refs, n, targets, slab = _wall_references(lambda x: 0.02 * (1.5 + 0.5 * x), 0.003, rng)
    assert not collapsed_sheets(refs, n, targets, slab).any()
    # Two sheets on the left, merged (gap at the noise level) on the right: the merged models
    # are next to resolved ones, but their own slab is noise, not a wall.
    noise = np.random.default_rng(3).uniform(0, 0.002, 144)
    gap = lambda x: np.where(x < 0, 0.02, noise)  # noqa: E731
    refs, n, targets, slab = _wall_references(gap, 0.003, rng)
    assert not collapsed_sheets(refs, n, targets, slab).any()


def test_collapsed_sheets_needs_two_sheets_and_valid_rows(rng):
    refs, n, targets, slab = _wall_references(lambda x: np.full_like(x, 0.02), 0.003, rng)
    assert not collapsed_sheets(refs, n, targets[:, :1], slab).any()
    targets[50] = np.nan  # a failed model is neither judged nor a neighbour
    n[51] = np.nan
    assert not collapsed_sheets(refs, n, targets, slab).any()
