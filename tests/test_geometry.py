"""The shared geometry helpers (mmcsa_sym.geometry) against direct computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mmcsa_sym.geometry import (
    canonical_sign,
    fit_graphs,
    frame_vectors,
    frame_with_normal,
    normal_rotation,
    quadratic_design,
    tangent_basis,
    weighted_pca,
    weighted_plane,
)


def test_weighted_pca_is_the_eigen_decomposition_of_the_weighted_covariance(rng):
    q = rng.normal(size=(5, 40, 3)) * [3.0, 1.0, 0.1]
    w = rng.uniform(size=(5, 40))
    centroid, var, axes = weighted_pca(q, w)
    for i in range(5):
        cov = np.cov(q[i].T, aweights=w[i], bias=True)
        np.testing.assert_allclose(centroid[i], np.average(q[i], axis=0, weights=w[i]))
        np.testing.assert_allclose(var[i], np.linalg.eigvalsh(cov), atol=1e-12)
        for v, a in zip(var[i], axes[i], strict=True):
            np.testing.assert_allclose(cov @ a, v * a, atol=1e-12)
    assert np.all(np.diff(var, axis=1) >= 0)


def test_a_mask_selects_rows_and_an_empty_set_is_uniform(rng):
    q = rng.normal(size=(2, 30, 3))
    mask = np.zeros((2, 30), dtype=bool)
    mask[0, :20] = True
    c, v, _ = weighted_pca(q, mask)
    c0, v0, _ = weighted_pca(q[0, :20], np.ones(20))
    np.testing.assert_allclose(c[0], c0)
    np.testing.assert_allclose(v[0], v0)
    np.testing.assert_allclose(c[1], q[1].mean(axis=0))


def test_weighted_plane_finds_the_normal_of_a_rotated_plane(rng):
    rot = Rotation.random(random_state=3).as_matrix()
    flat = np.c_[rng.uniform(-1, 1, (200, 2)) * [2.0, 1.0], np.zeros(200)]
    centroid, axes = weighted_plane(flat @ rot.T + 5.0, np.ones(200))
    np.testing.assert_allclose(centroid, flat.mean(axis=0) @ rot.T + 5.0, atol=1e-12)
    assert abs(abs(axes[-1] @ rot[:, 2]) - 1) < 1e-12
    assert abs(abs(axes[0] @ rot[:, 0]) - 1) < 1e-3  # the longest direction first
    rotation = normal_rotation(axes, centroid - 6.0)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    assert abs(rotation[-1] @ axes[-1]) == pytest.approx(1.0)


def test_frames_are_orthonormal(rng):
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    basis = tangent_basis(n)
    frame = np.concatenate([basis, n[:, None, :]], axis=1)
    np.testing.assert_allclose(
        frame @ np.swapaxes(frame, 1, 2), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(frame), 1.0)
    for ni in n[n[:, 2] > -0.5]:
        u, v = frame_vectors(ni)
        assert abs(u @ ni) < 1e-12 and abs(v @ ni) < 1e-12
    g = frame_with_normal(np.eye(3), np.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(g, np.eye(3))


def test_canonical_sign_makes_the_largest_component_positive(rng):
    v = rng.normal(size=(20, 3))
    s = canonical_sign(v)
    np.testing.assert_allclose(np.abs(s), np.abs(v))
    assert np.all(s[np.arange(20), np.abs(v).argmax(axis=1)] > 0)
    np.testing.assert_array_equal(canonical_sign(-v), s)


def test_fit_graphs_recovers_a_quadratic_exactly(rng):
    t = rng.uniform(-1, 1, size=(3, 60, 2))
    design = quadratic_design(t)
    assert design.shape == (3, 60, 6)
    coef = rng.normal(size=(3, 6, 1))
    h = design @ coef
    use = np.ones((3, 60), dtype=bool)
    use[1, 30:] = False
    np.testing.assert_allclose(fit_graphs(design, h, use), coef, atol=1e-6)
    few = np.zeros((3, 60), dtype=bool)
    few[:, :5] = True  # fewer than 2 p rows: the mean height
    got = fit_graphs(design, h, few)
    np.testing.assert_allclose(got[:, 0, 0], h[:, :5, 0].mean(axis=1))
    assert np.all(got[:, 1:] == 0)


@pytest.mark.parametrize("d", [2, 3])
def test_frame_with_normal_stacks_frames_and_skips_dependent_axes(d):
    rng = np.random.default_rng(7)
    m = 40
    axes = rng.normal(size=(m, d, d))
    normals = rng.normal(size=(m, d))
    # Some rows whose first candidate is the normal itself, so it must be skipped.
    axes[::3, 0] = 5 * normals[::3]
    stack = frame_with_normal(axes, normals)
    assert stack.shape == (m, d, d)
    for i in range(m):
        one = frame_with_normal(axes[i], normals[i])
        np.testing.assert_allclose(stack[i], one, atol=1e-14)
        np.testing.assert_allclose(one @ one.T, np.eye(d), atol=1e-12)
        np.testing.assert_allclose(one[-1], normals[i] / np.linalg.norm(normals[i]), atol=1e-14)
        # The first tangent follows the first candidate that is not along the normal.
        first = axes[i, 1] if i % 3 == 0 else axes[i, 0]
        t = first - (first @ one[-1]) * one[-1]
        np.testing.assert_allclose(one[0], t / np.linalg.norm(t), atol=1e-12)
