"""Tests for mmcsa_sym.references: even spread and projection onto the middle of the wall."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_rotation
from scipy.spatial import cKDTree

from mmcsa_sym.errors import InputError
from mmcsa_sym.neighbourhoods import global_thickness
from mmcsa_sym.references import SURFACE_SPACING_FACTOR, auto_references, poisson_disk

NOISE = 0.225  # the paper's noise: 22.5 % of the offset


def plane_pair(rng, n, d, sigma):
    """n points per sheet of z = ±d/2 over [-0.5, 0.5]^2; the middle is z = 0."""
    xy = rng.uniform(-0.5, 0.5, (2 * n, 2))
    z = np.r_[np.full(n, d / 2), np.full(n, -d / 2)] + rng.normal(0, sigma, 2 * n)
    return np.column_stack([xy, z])


def sine_pair(rng, n, d, sigma):
    """Offset curves of y = sin x, x in [0, 2 pi], at ±d/2; the middle is y = sin x."""
    x = rng.uniform(0, 2 * np.pi, 2 * n)
    nrm = np.column_stack([-np.cos(x), np.ones_like(x)])
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    off = np.r_[np.full(n, d / 2), np.full(n, -d / 2)] + rng.normal(0, sigma, 2 * n)
    return np.column_stack([x, np.sin(x)]) + nrm * off[:, None]


def sphere_shell(rng, n, radius, d, sigma):
    """Closed shell radius ± d/2, same density on both spheres; the middle is the sphere radius."""
    outer, inner = (radius + d / 2) ** 2, (radius - d / 2) ** 2
    n_out = round(2 * n * outer / (outer + inner))
    v = rng.normal(size=(2 * n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    r = np.r_[np.full(n_out, radius + d / 2), np.full(2 * n - n_out, radius - d / 2)]
    return v * (r + rng.normal(0, sigma, 2 * n))[:, None]


def helix_pair(rng, n, d, sigma):
    """Two helices radius 1 ± d/2 (space curves); the middle is the helix of radius 1."""
    s = rng.uniform(0, 4 * np.pi, 2 * n)
    off = np.r_[np.full(n, d / 2), np.full(n, -d / 2)] + rng.normal(0, sigma, 2 * n)
    return np.column_stack([(1 + off) * np.cos(s), (1 + off) * np.sin(s), 0.3 * s])


def distance_to_curve(points, curve):
    return cKDTree(curve).query(points)[0]


# ----------------------------------------------------------------------------- middle
@pytest.mark.parametrize("d", [0.02, 0.05])
def test_references_lie_on_the_middle_of_a_noisy_plane_pair(rng, d):
    pts = plane_pair(rng, 20000, d, NOISE * d)
    refs = auto_references(pts)
    assert 10 <= len(refs) <= 5000
    assert np.sqrt(np.mean(refs[:, 2] ** 2)) < 0.1 * d


def test_references_lie_on_the_middle_of_a_tilted_plane_pair(rng):
    d = 0.03
    rot, shift = random_rotation(rng, 3), np.array([5.0, -2.0, 1.0])
    pts = plane_pair(rng, 20000, d, NOISE * d) @ rot.T + shift
    refs = auto_references(pts)
    height = (refs - shift) @ rot[:, 2]
    assert np.sqrt(np.mean(height**2)) < 0.1 * d


def test_references_lie_on_the_middle_of_a_noisy_sine_pair(rng):
    d = 0.1
    pts = sine_pair(rng, 5000, d, NOISE * d)
    refs = auto_references(pts)
    assert refs.shape[1] == 2 and len(refs) >= 10
    x = np.linspace(-1, 2 * np.pi + 1, 200001)
    dist = distance_to_curve(refs, np.column_stack([x, np.sin(x)]))
    assert np.sqrt(np.mean(dist**2)) < 0.1 * d
    # The curve is covered from end to end.
    assert refs[:, 0].min() < 0.5 and refs[:, 0].max() > 2 * np.pi - 0.5


@pytest.mark.parametrize("noise", [0.0, NOISE])
def test_references_lie_on_the_middle_of_a_closed_sphere_shell(rng, noise):
    d, radius = 0.05, 1.0
    pts = sphere_shell(rng, 10000, radius, d, noise * d)
    refs = auto_references(pts)
    err = np.linalg.norm(refs, axis=1) - radius
    assert np.sqrt(np.mean(err**2)) < 0.1 * d
    # All around the sphere: every direction has a reference within a few spacings.
    directions = rng.normal(size=(500, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    gap = cKDTree(refs).query(directions * radius)[0].max()
    nn = np.median(cKDTree(refs).query(refs, k=2)[0][:, 1])
    assert gap < 2 * nn


def test_references_lie_on_the_middle_of_a_helix_pair(rng):
    d = 0.1
    pts = helix_pair(rng, 6000, d, NOISE * d)
    refs = auto_references(pts, dim_manifold=1)
    s = np.linspace(-1, 4 * np.pi + 1, 400001)
    dist = distance_to_curve(refs, np.column_stack([np.cos(s), np.sin(s), 0.3 * s]))
    assert np.sqrt(np.mean(dist**2)) < 0.1 * d


@pytest.mark.parametrize("seed", [0, 1])
def test_references_on_a_tube_of_three_walls_stay_on_its_wall(seed):
    # The frame ball of the pull (twice its ball) holds the whole cross-section of a tube of
    # 3 wall thicknesses, and its PCA has no normal: about a quarter of the reference points
    # were pulled off the wall, some onto the axis (3.5 d from the wall's middle), where
    # their balls join both sides of the tube. They stay on the wall, within a slab of it.
    from mmcsa_sym.bench import walls

    d, spacing = 0.02, 0.02 / 1.2
    n = int(2 * 2 * np.pi * 3 * d * 0.6 / spacing**2)
    tube = walls.tube(n=n, radius=3 * d, length=0.6, d=d, noise=0.2, seed=seed)
    t = global_thickness(tube.points)
    refs = auto_references(tube.points)
    off = np.abs(np.hypot(refs[:, 0], refs[:, 1]) - 3.5 * d)
    assert off.max() <= 1.5 * t


def test_projection_moves_along_the_normal_only(rng):
    d = 0.04
    pts = plane_pair(rng, 20000, d, NOISE * d)
    start = auto_references(pts, n_iter=0)
    pulled = auto_references(pts, n_iter=5)
    assert start.shape == pulled.shape
    # n_iter = 0 gives data points; the projection changes their heights, hardly their xy.
    assert set(map(tuple, start)) <= set(map(tuple, pts))
    assert np.sqrt(np.mean(start[:, 2] ** 2)) > 0.3 * d
    assert np.max(np.linalg.norm(pulled[:, :2] - start[:, :2], axis=1)) < 0.05 * d


# ----------------------------------------------------------------------------- spread
def test_explicit_spacing_gives_an_even_cover(rng):
    d, spacing = 0.02, 0.06
    pts = plane_pair(rng, 20000, d, NOISE * d)
    start = auto_references(pts, spacing=spacing, n_iter=0)
    refs = auto_references(pts, spacing=spacing)
    # Poisson-disk: no two data points chosen closer than the spacing ...
    assert cKDTree(start).query(start, k=2)[0][:, 1].min() >= spacing
    # ... so along the wall (after the projection) no closer than sqrt(s^2 - band^2), the band
    # of the noisy wall being at most ~ d + 8 sigma here.
    tree = cKDTree(refs[:, :2])
    band = d + 8 * NOISE * d
    assert tree.query(refs[:, :2], k=2)[0][:, 1].min() >= np.sqrt(spacing**2 - band**2)
    # No hole: every interior location is within (1 + sqrt(3)/4) spacings of a reference.
    g = np.stack(np.meshgrid(*2 * [np.linspace(-0.5 + spacing, 0.5 - spacing, 60)]), axis=-1)
    assert tree.query(g.reshape(-1, 2))[0].max() <= (1 + np.sqrt(3) / 4) * spacing
    # The count is that of a disc packing: between 1/(2 s^2) and 2/s^2 over the unit square.
    assert 0.5 / spacing**2 < len(refs) < 2 / spacing**2


def test_default_spacing_is_even_and_follows_the_thickness(rng):
    d = 0.03
    pts = plane_pair(rng, 20000, d, NOISE * d)
    thickness = global_thickness(pts)
    refs = auto_references(pts, thickness=thickness)
    nn = cKDTree(refs[:, :2]).query(refs[:, :2], k=2)[0][:, 1]
    g = np.stack(np.meshgrid(*2 * [np.linspace(-0.4, 0.4, 50)]), axis=-1).reshape(-1, 2)
    gap = cKDTree(refs[:, :2]).query(g)[0].max()
    assert gap < 2 * np.median(nn)
    assert nn.min() > 0.5 * np.median(nn)
    # The spacing is SURFACE_SPACING_FACTOR (0.7) neighbourhood radii, 2.5 x thickness.
    spacing = SURFACE_SPACING_FACTOR * 2.5 * thickness
    assert 0.9 * spacing < np.median(nn) < 2 * spacing


def test_max_references_caps_the_default_spacing(rng):
    pts = plane_pair(rng, 20000, 0.01, 0.0)
    t = global_thickness(pts)
    free = auto_references(pts, n_iter=0, thickness=t, max_references=None)
    capped = auto_references(pts, n_iter=0, thickness=t, max_references=100)
    assert len(free) > 200
    assert 50 <= len(capped) <= 100
    # An explicit spacing is used as given.
    assert len(auto_references(pts, n_iter=0, spacing=0.02, max_references=10)) > 10


def test_poisson_disk_separates_and_covers(rng):
    pts = rng.uniform(size=(5000, 2))
    spacing = 0.05
    idx = poisson_disk(pts, spacing)
    chosen = pts[idx]
    assert np.all(np.diff(np.unique(idx)) > 0) and len(np.unique(idx)) == len(idx)
    assert cKDTree(chosen).query(chosen, k=2)[0][:, 1].min() > spacing
    assert cKDTree(chosen).query(pts)[0].max() <= (1 + np.sqrt(2) / 4) * spacing


def test_poisson_disk_does_not_depend_on_the_order_of_the_points(rng):
    pts = rng.uniform(size=(5000, 3))
    perm = rng.permutation(len(pts))
    a = pts[poisson_disk(pts, 0.1)]
    b = pts[perm][poisson_disk(pts[perm], 0.1)]
    assert np.array_equal(a, b)


# ----------------------------------------------------------------------------- determinism
def test_auto_references_are_deterministic_and_order_independent(rng):
    d = 0.03
    pts = plane_pair(rng, 10000, d, NOISE * d)
    a = auto_references(pts)
    np.testing.assert_array_equal(a, auto_references(pts))
    perm = rng.permutation(len(pts))
    thickness = global_thickness(pts)
    a = auto_references(pts, thickness=thickness)
    b = auto_references(pts[perm], thickness=thickness)
    assert len(a) == len(b)
    # Same candidates; the pulled heights agree up to the random subsample large balls are read
    # from (which follows the order of the points).
    dist, _ = cKDTree(b).query(a)
    assert dist.max() < 0.05 * d


def test_bad_arguments_raise_input_errors(rng):
    pts = plane_pair(rng, 500, 0.03, 0.0)
    with pytest.raises(InputError, match="spacing"):
        auto_references(pts, spacing=0.0)
    with pytest.raises(InputError, match="spacing"):
        poisson_disk(pts, -1.0)
    with pytest.raises(InputError, match="thickness"):
        auto_references(pts, thickness=-1.0)
    with pytest.raises(InputError, match="n_iter"):
        auto_references(pts, n_iter=-1)
    with pytest.raises(InputError, match="dim_manifold"):
        auto_references(pts[:, :2], dim_manifold=2)
    with pytest.raises(InputError, match="max_references"):
        auto_references(pts, max_references=0)
