"""End to end: MMCSA(...).fit on seeded synthetic walls with known truth (issue 3)."""

from __future__ import annotations

import numpy as np
import pytest

from mmcsa_sym import MMCSA
from mmcsa_sym.atlas import atlas_project
from mmcsa_sym.bench import datasets as D
from mmcsa_sym.bench.metrics import label_accuracy, sheet_distances, target_error
from mmcsa_sym.fitting import BSplineCurve, BSplineSurface


def _check_contract(est, data):
    m, s, d = est.targets_.shape
    assert s == data.n_sheets and d == data.points.shape[1]
    assert est.references_.shape == (m, d) and est.normals_.shape == (m, d)
    assert est.success_.shape == (m,) and est.labels_.shape == (len(data.points),)
    np.testing.assert_allclose(np.linalg.norm(est.normals_[est.success_], axis=1), 1, atol=1e-9)
    assert set(est.timings_) == {"references", "neighbourhoods", "local_solve", "sheets", "meshes",
                                 "fitting"}
    # Sheet j is the same side everywhere: targets ordered along the oriented normal.
    ok = est.success_
    along = np.einsum(
        "msd,md->ms", est.targets_[ok] - est.references_[ok][:, None], est.normals_[ok]
    )
    assert np.all(np.diff(along, axis=1) >= 0)


def test_clean_plane_pair_is_recovered_exactly():
    data = D.plane_pair(n=5000, noise_fraction=0.0, seed=11)
    est = MMCSA("two-planes").fit(data.points)
    _check_contract(est, data)
    assert est.success_.all()
    assert target_error(est.targets_, data) < 1e-8
    assert label_accuracy(est.labels_, data.side) == 1.0
    assert all(isinstance(sh.patches[0], BSplineSurface) for sh in est.sheets_)
    for j, sh in enumerate(est.sheets_):
        grid = sh.patches[0].sample(10, 10).reshape(-1, 3)
        assert np.max(data.distance(grid, j)) < 1e-6


def test_noisy_plane_pair_references_targets_and_labels():
    data = D.plane_pair(n=20000, noise_fraction=0.225, seed=12)
    est = MMCSA("two-planes").fit(data.points)
    _check_contract(est, data)
    d = data.offset
    mid = np.sqrt(np.mean(data.middle_distance(est.references_) ** 2))
    assert mid < 0.1 * d
    assert est.success_.all()
    assert target_error(est.targets_, data) < 0.06 * d  # measured 0.048 d
    # Bayes-optimal labelling at sigma = 0.225 d gets 98.7 %.
    assert label_accuracy(est.labels_, data.side) >= 0.97


def test_paper_objective_is_biased_and_refinement_removes_it():
    data = D.plane_pair(n=20000, noise_fraction=0.225, seed=13)
    errs = {
        r: target_error(
            MMCSA("two-planes", refine=r, fit_sheets=False)
            .fit(data.points, references=data.references)
            .targets_,
            data,
        )
        for r in (0, 3)
    }
    d = data.offset
    # Product objective under Gaussian noise: each sheet sits sqrt(1/4 + 0.225^2) - 1/2 = 0.048 d
    # too far out, so err (14) ~ sqrt(2) * 0.048 d = 0.068 d.
    assert 0.045 * d < errs[0] < 0.08 * d
    assert errs[3] < 0.7 * errs[0]


@pytest.mark.slow
def test_sphere_shell_closed_shape():
    data = D.sphere_shell(n=20000, noise_fraction=0.225, seed=14)
    # Meshes at 1.5 d instead of the default d / 2: the closed shape and its atlas are the
    # point here (the default spacing on a sphere is test_surfaces.py's), and 9x fewer
    # vertices make this 100 s test a 20 s one.
    est = MMCSA("two-paraboloids", mesh_spacing=1.5 * data.offset).fit(data.points)
    _check_contract(est, data)
    # Closed: normals all outward (or all inward), consistently.
    outward = np.einsum("md,md->m", est.normals_, est.references_ - est.references_.mean(0))
    assert np.all(outward > 0) or np.all(outward < 0)
    assert est.success_.mean() > 0.99
    assert target_error(est.targets_, data, success=est.success_) < 0.2 * data.offset  # 0.15 d
    assert label_accuracy(est.labels_, data.side) >= 0.97
    # No sheet is a height field: each gets an atlas of patches on the true sphere.
    for sh in est.sheets_:
        assert len(sh.patches) > 1 and sh.fit_error is None
        probe = sh.mesh.vertices
        assert np.median(data.distance(atlas_project(sh.patches, probe), sh.index)) \
            < 0.3 * 0.225 * data.offset  # 0.3 sigma


def test_sine_curve_pair_with_two_lines():
    data = D.sine_curves(n=2000, seed=15)
    est = MMCSA("two-lines").fit(data.points)
    _check_contract(est, data)
    assert est.success_.all()
    assert target_error(est.targets_, data) < 0.1 * data.offset  # measured 0.062 d
    assert label_accuracy(est.labels_, data.side) >= 0.97
    assert all(isinstance(sh.patches[0], BSplineCurve) for sh in est.sheets_)
    dist = sheet_distances(est.targets_, data)
    assert np.median(dist) < 0.05 * data.offset


def test_double_helix_as_space_curves():
    data = D.double_helix(n=3000, seed=16)
    est = MMCSA("two-parabolas").fit(data.points)
    _check_contract(est, data)
    mid = np.sqrt(np.mean(data.middle_distance(est.references_) ** 2))
    assert mid < 0.1 * data.offset
    assert est.success_.mean() > 0.95
    assert target_error(est.targets_, data, success=est.success_) < 0.15 * data.offset
    assert label_accuracy(est.labels_, data.side) >= 0.97


def test_four_parabolas():
    data = D.four_curves(n=1000, seed=17)
    est = MMCSA("four-parabolas").fit(data.points)
    _check_contract(est, data)
    assert est.success_.all()
    assert target_error(est.targets_, data) < 0.15 * data.offset  # measured 0.095 d
    assert label_accuracy(est.labels_, data.side) >= 0.95


def test_four_parabolas_clean_is_near_exact():
    data = D.four_curves(n=1000, noise_fraction=0.0, seed=18)
    est = MMCSA("four-parabolas").fit(data.points)
    assert est.success_.all()
    # Not exact: the true curves are offsets of a parabola, not parabolas themselves.
    assert target_error(est.targets_, data) < 0.005 * data.offset
    assert label_accuracy(est.labels_, data.side) == 1.0


def test_point_order_does_not_matter():
    data = D.plane_pair(n=3000, noise_fraction=0.1, seed=19)
    perm = np.random.default_rng(19).permutation(len(data.points))
    a = MMCSA("two-planes", fit_sheets=False).fit(data.points, references=data.references)
    b = MMCSA("two-planes", fit_sheets=False).fit(data.points[perm], references=data.references)
    np.testing.assert_allclose(a.targets_, b.targets_, atol=1e-10)
    np.testing.assert_array_equal(a.labels_[perm], b.labels_)
