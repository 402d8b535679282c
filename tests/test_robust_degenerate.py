"""Degenerate data through ``MMCSA(...).fit`` (issue 6, part 3).

Every case must give a status per local model (a key of ``STATUS_MESSAGES``), a one-line
message per failure, and a summary that says how many models solved; never an exception.
The property tests check that the results are equivariant under translation, rotation and
uniform scaling (the estimator normalises translation and scale internally).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SEED, random_rotation
from hypothesis import Phase, example, given, settings
from hypothesis import strategies as st

import mmcsa_sym.solver as solver_module
from mmcsa_sym import MMCSA
from mmcsa_sym.bench.datasets import plane_pair, sine_curves, single_sheet, sphere_pair
from mmcsa_sym.errors import DataError, InputError
from mmcsa_sym.io import write_json
from mmcsa_sym.neighbourhoods import gauss_weights
from mmcsa_sym.sheet import Sheet
from mmcsa_sym.solver import STATUS_MESSAGES, SUCCESS_STATUSES, LocalSolver


def fit(model: str, points, references=None, **kw) -> MMCSA:
    return MMCSA(model, **kw).fit(points, references=references)


def check_clear(est: MMCSA, tmp_path, n: int) -> dict:
    """Every model has a status, failures say why, the summary adds up and is JSON."""
    m, s = len(est.references_), est.spec_.s
    assert est.status_.shape == (m,) and est.success_.shape == (m,)
    assert set(est.status_.tolist()) <= set(STATUS_MESSAGES)
    np.testing.assert_array_equal(est.success_, np.isin(est.status_, list(SUCCESS_STATUSES)))
    steps = est.fallback_steps_
    for i in range(m):
        msg = est.messages_[i]
        assert msg and "\n" not in msg
        if est.success_[i]:
            assert msg in steps and np.isfinite(est.targets_[i]).all()
        else:
            assert msg.startswith(f"{steps[0]}: ") and np.isnan(est.targets_[i]).all()
    assert est.labels_.shape == (n,)
    assert set(est.labels_.tolist()) <= set(range(-1, s))
    write_json(tmp_path / "summary.json", est.summary())
    summary = json.loads((tmp_path / "summary.json").read_text())
    counts = summary["counts"]
    assert counts["references"] == m and counts["points"] == n
    assert counts["succeeded"] == int(est.success_.sum())
    assert counts["failed"] == m - counts["succeeded"] == len(summary["failures"])
    assert sum(summary["statuses"].values()) == m
    return summary


# --- too little data --------------------------------------------------------------------------


def test_fewer_points_than_unknowns(tmp_path):
    # two-planes has 7 unknowns (n1 n2 n3 xi a_2 b_2 c_2); two-lines has 5.
    pts = plane_pair(n=300, seed=1).points[:5]
    est = fit("two-planes", pts)
    summary = check_clear(est, tmp_path, 5)
    assert (est.status_ == 5).all() and not est.success_.any()
    assert summary["statuses"] == {STATUS_MESSAGES[5]: len(est.status_)}
    for msg in est.messages_:
        # The chain stops at once: no weighting adds neighbours.
        assert msg == f"gauss: {STATUS_MESSAGES[5]}: 5 weighted neighbours for 7 unknowns"
    assert (est.labels_ == -1).all()
    assert all(isinstance(sh, Sheet) and not sh.patches for sh in est.sheets_)
    assert all(sh["fit_error"].startswith("sheet ") for sh in summary["sheets"])

    curve = sine_curves(n=300, seed=1).points[:3]
    est = fit("two-lines", curve)
    check_clear(est, tmp_path, 3)
    assert (est.status_ == 5).all()
    assert "3 weighted neighbours for 5 unknowns" in est.messages_[0]


def test_k_larger_than_n(tmp_path):
    # Fewer points than the smallest neighbourhood (3 x unknowns, at least 16): every ball
    # takes the whole cloud, and the models still solve.
    data = plane_pair(n=300, noise_fraction=0.0, seed=2)
    pts = data.points[np.argsort(np.linalg.norm(data.points[:, :2], axis=1))[:12]]
    est = fit("two-planes", pts, fit_sheets=False)
    check_clear(est, tmp_path, 12)
    assert (est.n_neighbours_ == 12).all()
    assert est.success_.all()
    # Clean planes z = 0.02 and z = 0.04: the targets lie on them.
    # (Sheet 0 of a flat wall is fixed by the cloud's own moments: either plane may be first.)
    np.testing.assert_allclose(np.sort(est.targets_[:, :, 2], axis=1),
                               [[0.02, 0.04]] * len(est.status_), atol=1e-9)

    curve = sine_curves(n=300, seed=1).points[:12]
    est = fit("two-lines", curve, fit_sheets=False)
    check_clear(est, tmp_path, 12)
    assert (est.n_neighbours_ == 12).all()


def test_single_reference_point(tmp_path):
    data = plane_pair(n=600, noise_fraction=0.1, seed=3, grid=2)
    ref = data.references[:1]
    est = fit("two-planes", data.points, ref)
    summary = check_clear(est, tmp_path, len(data.points))
    assert est.targets_.shape == (1, 2, 3) and est.success_.all()
    low, high = np.sort(est.targets_[0, :, 2])  # a flat wall's sheet 0: the cloud's moments
    assert abs(low - 0.02) < 0.1 * data.offset
    assert abs(high - 0.04) < 0.1 * data.offset
    # One target per sheet cannot make a B-spline: said in the summary, not raised.
    assert [sh["fit_error"] for sh in summary["sheets"]] == [
        f"sheet {j}: a degree-3 surface needs at least 16 distinct points, got 1"
        for j in range(2)
    ]
    with pytest.raises(DataError, match=r"a single point must be passed as shape \(1, d\)"):
        fit("two-planes", data.points, data.references[0])


# --- degenerate geometry ----------------------------------------------------------------------


def test_collinear_neighbours_for_a_surface_model(tmp_path):
    t = np.random.default_rng(SEED).uniform(-1, 1, 300)
    line = np.column_stack([t + 5.0, 2 * t, 1.0 - t])
    est = fit("two-planes", line)
    check_clear(est, tmp_path, len(line))
    assert (est.status_ == 7).all()
    assert est.messages_[0].startswith(
        f"gauss: {STATUS_MESSAGES[7]}: the weighted neighbours are collinear; inverse-square: "
    )
    assert (est.labels_ == -1).all()
    # A plane curve model on the same line is not degenerate: two coinciding lines.
    est = fit("two-lines", line[:, :2], fit_sheets=False)
    check_clear(est, tmp_path, len(line))
    assert est.success_.all()


def test_all_points_coincide():
    with pytest.raises(InputError, match="all points coincide"):
        fit("two-planes", np.ones((50, 3)))


def test_all_points_on_one_sheet(tmp_path):
    # One noisy sheet, a two-sheet model: no crash, and the two targets stay inside the band
    # of the data (the model does not invent a second wall outside it).
    data = single_sheet(n=1500, seed=0, grid=3)
    est = fit("two-planes", data.points, data.references, fit_sheets=False)
    check_clear(est, tmp_path, len(data.points))
    assert est.success_.any()
    band = data.distance(data.points, 0).max()
    for j in range(2):
        assert (data.distance(est.targets_[est.success_, j], 0) <= band).all()
    # One clean flat sheet: both targets on it.
    rng = np.random.default_rng(SEED)
    flat = np.column_stack([rng.uniform(-0.5, 0.5, (1500, 2)), np.zeros(1500)])
    refs = np.array([[x, y, 0.0] for x in (-0.25, 0.25) for y in (-0.25, 0.25)])
    est = fit("two-planes", flat, refs, fit_sheets=False)
    check_clear(est, tmp_path, 1500)
    assert est.success_.all()
    np.testing.assert_allclose(est.targets_[..., 2], 0.0, atol=1e-9)


def test_duplicated_points(tmp_path):
    data = plane_pair(n=1500, noise_fraction=0.1, seed=3, grid=3)
    base = fit("two-planes", data.points, data.references, fit_sheets=False)
    triple = np.repeat(data.points, 3, axis=0)
    est = fit("two-planes", triple, data.references, fit_sheets=False)
    check_clear(est, tmp_path, len(triple))
    assert est.success_.all()
    # Normalised weights make a tripled cloud the same objective; only the thickness scan
    # sees nearer k-th neighbours. The targets move by far less than the noise.
    assert np.abs(est.targets_ - base.targets_).max() < 0.1 * data.noise
    copies = est.labels_.reshape(-1, 3)
    assert (copies == copies[:, :1]).all()  # identical points, identical labels
    assert max(np.mean(copies[:, 0] == data.side), np.mean(copies[:, 0] == 1 - data.side)) > 0.97


def test_cluster_of_identical_points(tmp_path):
    # 300 copies of one reference point: 32 of them are each other's nearest neighbours at
    # distance 0 (this crashed the thickness scan). Under Gauss weights the ball is all
    # weight on X; the inverse-square step solves it.
    data = plane_pair(n=1500, noise_fraction=0.1, seed=3, grid=3)
    pts = np.vstack([data.points, np.repeat(data.references[4:5], 300, axis=0)])
    est = fit("two-planes", pts, data.references, fit_sheets=False)
    check_clear(est, tmp_path, len(pts))
    assert est.success_.all()
    assert est.messages_[4] == "inverse-square"


def test_huge_coordinates_thin_wall(tmp_path):
    # Coordinates of 1e6 with a wall 1e-3 thick: the same answer as at unit scale, to the
    # precision the input carries (1e6 has a spacing of 1.2e-10, 1.2e-7 of the wall).
    data = plane_pair(n=1500, noise_fraction=0.1, seed=3, grid=3)
    scale = 1e-3 / data.offset
    shift = np.array([1e6, -2e6, 3e6])
    base = fit("two-planes", data.points, data.references, fit_sheets=False)
    big = fit("two-planes", data.points * scale + shift, data.references * scale + shift,
              fit_sheets=False)  # fmt: skip
    check_clear(big, tmp_path, len(data.points))
    assert big.success_.all()
    back = (big.targets_ - shift) / scale
    assert np.abs(back - base.targets_).max() < 1e-5 * data.offset
    np.testing.assert_array_equal(big.labels_, base.labels_)
    np.testing.assert_allclose(big.slab_width_ / scale, base.slab_width_, rtol=1e-5)
    np.testing.assert_allclose(big.thickness_ / scale, base.thickness_, rtol=1e-5)
    np.testing.assert_allclose(big.normals_, base.normals_, atol=1e-5)


def test_reference_exactly_on_a_sheet(tmp_path):
    data = plane_pair(n=1500, noise_fraction=0.0, seed=4, grid=3)
    for height in (0.02, 0.04):  # on sheet 0, on sheet 1
        refs = data.references.copy()
        refs[:, 2] = height
        est = fit("two-planes", data.points, refs, fit_sheets=False)
        check_clear(est, tmp_path, len(data.points))
        assert est.success_.all()
        np.testing.assert_allclose(est.targets_[..., 2], [[0.02, 0.04]] * len(refs), atol=1e-12)
        tangential = np.broadcast_to(refs[:, None, :2], est.targets_[..., :2].shape)
        np.testing.assert_allclose(est.targets_[..., :2], tangential, atol=1e-12)
    # A reference that is a data point: X coincides with one neighbour.
    refs = data.points[:5]
    est = fit("two-planes", data.points, refs, fit_sheets=False)
    check_clear(est, tmp_path, len(data.points))
    assert est.success_.all()
    np.testing.assert_allclose(np.sort(est.targets_[..., 2]), [[0.02, 0.04]] * 5, atol=1e-12)


def test_initial_normal_pointing_down(tmp_path, monkeypatch):
    # References on the lower of two clean planes: their neighbourhoods' centroid lies above
    # them, so the initial normal n0 points down (n3 = -1, the pole of u(n), v(n) in the
    # paper's parametrisation). The solver's rotated frame must not care.
    seen = []
    real = solver_module.initial_guess

    def spy(*args, **kwargs):
        guess = real(*args, **kwargs)
        seen.append(guess.rotation[-1].copy())  # the row that maps n0 to e3 is n0
        return guess

    monkeypatch.setattr(solver_module, "initial_guess", spy)
    data = plane_pair(n=1500, noise_fraction=0.0, seed=4, grid=3)
    refs = data.references.copy()
    refs[:, 2] = 0.02
    est = fit("two-planes", data.points, refs, fit_sheets=False)
    check_clear(est, tmp_path, len(data.points))
    assert len(seen) >= len(refs) and all(n0[2] < -0.999 for n0 in seen)
    assert est.success_.all()
    np.testing.assert_allclose(est.targets_[..., 2], [[0.02, 0.04]] * len(refs), atol=1e-12)
    np.testing.assert_allclose(np.abs(est.normals_[:, 2]), 1.0, atol=1e-12)


def test_initial_normal_exactly_minus_e3(monkeypatch):
    # The same at the level of one local solve, with n0 = (0, 0, -1) exactly.
    data = plane_pair(n=1500, noise_fraction=0.0, seed=4, grid=3)
    x = np.array([0.1, -0.1, 0.02])
    nb = data.points[np.linalg.norm(data.points - x, axis=1) < 0.06]
    local = LocalSolver("two-planes")
    seen = []
    real = solver_module.initial_guess
    monkeypatch.setattr(
        solver_module, "initial_guess", lambda *a, **k: seen.append(real(*a, **k)) or seen[-1]
    )
    res = local.solve(x, nb, gauss_weights(nb, x), normal_hint=np.array([0.0, 0.0, -1.0]))
    np.testing.assert_array_equal(seen[0].rotation[-1], [0.0, 0.0, -1.0])
    assert res.success
    np.testing.assert_allclose(np.sort(res.targets[:, 2]), [0.02, 0.04], atol=1e-12)
    np.testing.assert_allclose(np.abs(res.normal), [0.0, 0.0, 1.0], atol=1e-12)


# --- equivariance -------------------------------------------------------------------------------

# Translations up to 1e3 with scales down to 1e-3 put |shift| / scale at 1e6: coordinates then
# carry 1e6 * 2.2e-16 = 2.2e-10 of the unit geometry, 1e-8 of its wall (0.02). Results must agree
# to 1e-6 of the wall, what such input rounding can move an optimum with a conditioned Hessian.
# No shrinking: each example is a few fits, and a failure prints the transform anyway.
PROPERTY = settings(
    derandomize=True,
    max_examples=4,
    deadline=None,
    database=None,
    phases=(Phase.explicit, Phase.generate),
)
shifts = st.lists(st.integers(-10**6, 10**6).map(lambda k: k / 1e3), min_size=3, max_size=3)
log_scales = st.integers(-3000, 3000).map(lambda k: k / 1e3)
transforms = st.tuples(st.integers(0, 2**31 - 1), shifts, log_scales)  # rotation seed first
EXTREME = (7, [1e3, -1e3, 5e2], -3.0)


@pytest.fixture(scope="module")
def sphere_base():
    data = sphere_pair(n=800, noise_fraction=0.1, seed=3, grid=3)
    return data, fit("two-planes", data.points, data.references, fit_sheets=False)


@pytest.fixture(scope="module")
def plane_base():
    data = plane_pair(n=800, noise_fraction=0.1, seed=5, grid=3)
    return data, fit("two-planes", data.points, data.references, fit_sheets=False)


@pytest.fixture(scope="module")
def sine_base():
    data = sine_curves(n=400, seed=1)
    return data, fit("two-lines", data.points, data.references[::3], fit_sheets=False)


def _transformed(data, refs, transform, d):
    seed, shift, log_scale = transform
    rot = random_rotation(np.random.default_rng(seed), d)
    shift = np.asarray(shift[:d])
    c = 10.0**log_scale
    return rot, shift, c, c * data.points @ rot.T + shift, c * refs @ rot.T + shift


def _assert_equivariant(base, est, rot, shift, c, wall, *, allow_flip):
    """est is base moved by x -> c R x + b; a flat wall may come out with the other global sign."""
    np.testing.assert_array_equal(est.success_, base.success_)
    back = ((est.targets_ - shift) / c) @ rot
    normals = est.normals_ @ rot
    s = base.spec_.s
    flipped = allow_flip and np.nanmax(np.abs(normals + base.normals_)) < 1e-6
    if flipped:  # sheet j is sheet s-1-j, every label mirrored
        back, normals = back[:, ::-1], -normals
        labels = np.where(est.labels_ >= 0, s - 1 - est.labels_, -1)
    else:
        labels = est.labels_
    ok = base.success_
    assert np.abs(back[ok] - base.targets_[ok]).max() < 1e-6 * wall
    assert np.abs(normals[ok] - base.normals_[ok]).max() < 1e-6
    np.testing.assert_array_equal(labels, base.labels_)


@PROPERTY
@given(transforms)
@example(EXTREME)
def test_equivariance_curved_wall(sphere_base, transform):
    # The sphere's normals point outwards (a decisive global sign): strictly equivariant.
    data, base = sphere_base
    rot, shift, c, pts, refs = _transformed(data, data.references, transform, 3)
    est = fit("two-planes", pts, refs, fit_sheets=False)
    _assert_equivariant(base, est, rot, shift, c, data.offset, allow_flip=False)


@PROPERTY
@given(transforms)
@example(EXTREME)
def test_equivariance_flat_wall(plane_base, transform):
    # A flat wall has no inside: its global sign is a convention of the world axes.
    data, base = plane_base
    rot, shift, c, pts, refs = _transformed(data, data.references, transform, 3)
    est = fit("two-planes", pts, refs, fit_sheets=False)
    _assert_equivariant(base, est, rot, shift, c, data.offset, allow_flip=True)


@PROPERTY
@given(transforms)
@example(EXTREME)
def test_equivariance_plane_curves(sine_base, transform):
    data, base = sine_base
    rot, shift, c, pts, refs = _transformed(data, data.references[::3], transform, 2)
    est = fit("two-lines", pts, refs, fit_sheets=False)
    _assert_equivariant(base, est, rot, shift, c, data.offset, allow_flip=True)


@settings(PROPERTY, max_examples=2)  # each example is a full fit with its own references
@given(shifts, log_scales)
@example(EXTREME[1], EXTREME[2])
def test_equivariance_automatic_references(sphere_base, shift, log_scale):
    # Automatic reference points follow translation and scaling too. (Not rotation: their
    # Poisson-disk candidates come from an axis-aligned voxel grid.)
    data, _ = sphere_base
    base = _auto_base(data)
    c, shift = 10.0**log_scale, np.asarray(shift)
    est = fit("two-planes", c * data.points + shift, fit_sheets=False)
    assert est.references_.shape == base.references_.shape
    assert np.abs((est.references_ - shift) / c - base.references_).max() < 1e-6 * data.offset
    _assert_equivariant(base, est, np.eye(3), shift, c, data.offset, allow_flip=False)


_AUTO: dict[int, MMCSA] = {}


def _auto_base(data) -> MMCSA:
    if id(data) not in _AUTO:
        _AUTO[id(data)] = fit("two-planes", data.points, fit_sheets=False)
    return _AUTO[id(data)]
