"""Tests of the seeded experiment generators and of their exact distances."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mmcsa_sym.bench import datasets as dsm
from mmcsa_sym.bench.datasets import DATASETS, Dataset
from mmcsa_sym.errors import DataError, InputError

SEED = 7

# Small but statistically useful sizes; keys are the registry names.
SMALL = {
    "sine": {"n": 400},
    "bspline": {"n": 400},
    "four-curves": {"n": 300},
    "double-helix": {"n": 400},
    "plane": {"n": 1500},
    "sphere": {"n": 1500},
    "elliptic-paraboloid": {"n": 1500},
    "hyperbolic-paraboloid": {"n": 1500},
    "parabolic-cylinder": {"n": 1500},
    "cylinder-scan": {"n": 1500},
    "sphere-shell": {"n": 1500},
    "three-layers": {"n": 1000},
    "single-sheet": {"n": 1500},
    "merging-wall": {"n": 1500},
}

# Generators whose sheets are exact offsets at spacing `offset` (distance between
# sheets j and k is |j - k| * offset everywhere).
OFFSET_FAMILIES = [
    "sine",
    "bspline",
    "four-curves",
    "double-helix",
    "plane",
    "sphere",
    "elliptic-paraboloid",
    "hyperbolic-paraboloid",
    "parabolic-cylinder",
    "sphere-shell",
    "three-layers",
    "cylinder-scan",
]


def clean(name: str, **extra) -> Dataset:
    kwargs = {**SMALL[name], "seed": SEED, **extra}
    if name == "single-sheet":
        kwargs["noise"] = 0.0
    else:
        kwargs["noise_fraction"] = 0.0
    if name == "cylinder-scan":
        kwargs.update(registration_rotation=0.0, registration_translation=0.0)
    return DATASETS[name](**kwargs)


def noisy(name: str, **extra) -> Dataset:
    kwargs = {**SMALL[name], "seed": SEED, **extra}
    if name != "single-sheet":
        kwargs.setdefault("noise_fraction", dsm.PAPER_NOISE_FRACTION)
    return DATASETS[name](**kwargs)


def test_registry_names():
    assert set(DATASETS) == {
        "sine",
        "bspline",
        "four-curves",
        "double-helix",
        "plane",
        "sphere",
        "elliptic-paraboloid",
        "hyperbolic-paraboloid",
        "parabolic-cylinder",
        "cylinder-scan",
        "sphere-shell",
        "three-layers",
        "single-sheet",
        "merging-wall",
    }
    assert set(SMALL) == set(DATASETS)


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_shapes_counts_and_fields(name):
    ds = noisy(name)
    dim = {"curve": 2, "surface": 3}[ds.kind] if name != "double-helix" else 3
    n, d = ds.points.shape
    assert d == dim and ds.points.dtype == np.float64
    assert ds.side.shape == (n,) and np.issubdtype(ds.side.dtype, np.integer)
    assert set(np.unique(ds.side)) == set(range(ds.n_sheets))
    counts = np.bincount(ds.side)
    if name == "cylinder-scan":
        # The pixel grid is sized for about n hits per scan.
        assert np.all(np.abs(counts - SMALL[name]["n"]) < 0.15 * SMALL[name]["n"])
        assert ds.params["scans"][0]["points"] == counts[0]
    else:
        assert np.all(counts == SMALL[name]["n"])
        assert ds.params["n_per_sheet"] == SMALL[name]["n"]
    assert ds.references is not None and ds.references.shape[1] == dim
    assert ds.params["seed"] == SEED
    assert ds.params["offset"] == ds.offset
    assert ds.params["noise_std"] == pytest.approx(ds.noise)
    assert np.all(np.isfinite(ds.points))
    if ds.n_sheets > 1:
        # Shuffled: the sides alternate often along the point order.
        assert np.count_nonzero(np.diff(ds.side)) > 0.25 * n


def test_surface_references_are_the_64_models():
    for name in ["plane", "sphere", "elliptic-paraboloid", "hyperbolic-paraboloid"]:
        ds = DATASETS[name](n=100)
        assert ds.references.shape == (64, 3)
        assert ds.offset == dsm.PAPER_OFFSET
        # Cell centres of the 8 x 8 partition, before the move along the normal.
        if name == "plane":
            np.testing.assert_allclose(np.unique(ds.references[:, 0]), np.arange(-7, 8, 2) / 16)
            np.testing.assert_allclose(ds.references[:, 2], 0.02 + dsm.PAPER_OFFSET / 2)


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_determinism(name):
    a, b, c = noisy(name), noisy(name), noisy(name, seed=SEED + 1)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.side, b.side)
    np.testing.assert_array_equal(a.references, b.references)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)


@pytest.mark.parametrize("name", OFFSET_FAMILIES)
def test_clean_points_lie_on_their_sheet_at_exact_spacing(name):
    ds = clean(name)
    for j in range(ds.n_sheets):
        own = ds.points[ds.side == j]
        assert ds.distance(own, j).max() < 1e-9
        for k in range(ds.n_sheets):
            if k != j:
                expected = abs(j - k) * ds.offset
                np.testing.assert_allclose(ds.distance(own, k), expected, rtol=1e-6)
    if ds.n_sheets == 2:
        np.testing.assert_allclose(ds.middle_distance(ds.points), ds.offset / 2, rtol=1e-6)


def _height(ds: Dataset) -> np.ndarray:
    """The coordinate that grows along the stated normal convention."""
    if ds.name in {"double-helix", "cylinder-scan"}:
        return np.hypot(ds.points[:, 0], ds.points[:, 1])
    if ds.name == "sphere-shell":
        return np.linalg.norm(ds.points, axis=1)
    return ds.points[:, -1]


@pytest.mark.parametrize("name", OFFSET_FAMILIES)
def test_sheet_zero_is_lowest(name):
    ds = clean(name)
    h = _height(ds)
    means = [h[ds.side == j].mean() for j in range(ds.n_sheets)]
    assert np.all(np.diff(means) > 0)


@pytest.mark.parametrize("name", sorted(set(DATASETS) - {"cylinder-scan"}))
def test_noise_rms_matches_noise_std(name):
    ds = noisy(name)
    own = np.concatenate([ds.distance(ds.points[ds.side == j], j) for j in range(ds.n_sheets)])
    # Isotropic noise: the distance is the norm of its component normal to the
    # sheet, which has 1 dimension (surfaces, plane curves) or 2 (space curves).
    codim = 2 if name == "double-helix" else 1
    expected = ds.noise * np.sqrt(codim)
    assert ds.noise > 0
    assert np.sqrt(np.mean(own**2)) == pytest.approx(expected, rel=0.1)


def test_noise_fraction_sets_noise():
    ds = dsm.sphere_pair(n=50, noise_fraction=0.225, offset=0.03)
    assert ds.noise == pytest.approx(0.225 * 0.03)
    assert dsm.single_sheet(n=50, noise=0.01).noise == 0.01


# --------------------------------------------------------------------------- brute force


def _brute_force(geometry, q: np.ndarray, sheet: int, bounds: list[tuple[float, float]]):
    """min |q - S(params)| over a dense parameter grid, zoomed in six times (10x each)."""
    k = len(bounds)
    coarse = 5001 if k == 1 else 151
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    centre = None
    step = (hi - lo) / (coarse - 1)
    for level in range(7):
        if level == 0:
            axes = [np.linspace(lo[i], hi[i], coarse) for i in range(k)]
        else:
            m = 2001 if k == 1 else 41
            axes = [np.linspace(c - 2 * h, c + 2 * h, m) for c, h in zip(centre, step, strict=True)]
            step = 4 * step / (m - 1)
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, k)
        with np.errstate(invalid="ignore"):  # the sphere cap is NaN outside its disc
            pts = geometry.sheet_points(grid, sheet)
        d = np.linalg.norm(pts - q, axis=1)
        best = np.nanargmin(d)
        centre = grid[best]
    return d[best]


BOUNDS = {
    "sine": [(-0.6, 2 * np.pi + 0.6)],
    "bspline": [(-0.1, 1.1)],
    "four-curves": [(-1.2, 1.2)],
    "double-helix": [(-1.0, 6 * np.pi + 1.0)],
    "sphere-shell": [(0.0, np.pi), (-np.pi, np.pi)],
    "cylinder-scan": [(-np.pi, np.pi), (-0.4, 0.4)],
}


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_distance_matches_brute_force(name):
    ds = noisy(name)
    rng = np.random.default_rng(SEED)
    # Noisy sample points plus points pushed well off the wall on both sides.
    pick = rng.choice(len(ds.points), 12, replace=False)
    q = ds.points[pick]
    q = np.concatenate([q, q + rng.normal(0, 1.5 * max(ds.offset, ds.noise), q.shape)])
    bounds = BOUNDS.get(name, [(-0.7, 0.7), (-0.7, 0.7)])
    for j in range(ds.n_sheets):
        fast = ds.distance(q, j)
        slow = np.array([_brute_force(ds.geometry, p, j, bounds) for p in q])
        np.testing.assert_allclose(fast, slow, atol=1e-8)


def test_graph_signed_distance_against_sphere_closed_form():
    ds = dsm.sphere_pair(n=2000, noise_fraction=1.0, seed=SEED)
    cap = dsm.SphereCap(0.9)
    exact = np.linalg.norm(ds.points, axis=1) - 0.9
    sd = dsm.graph_signed_distance(ds.points, cap.f, cap.grad, cap.hess)
    np.testing.assert_allclose(sd, exact, atol=1e-12)
    # Without a Hessian (central differences of the gradient) the foot is still exact.
    sd_fd = dsm.graph_signed_distance(ds.points, cap.f, cap.grad)
    np.testing.assert_allclose(sd_fd, exact, atol=1e-12)


def test_offset_surface_pair_with_user_functions():
    ds = dsm.offset_surface_pair(
        np.hypot,
        lambda x, y: (x / np.hypot(x, y), y / np.hypot(x, y)),
        n=200,
        domain=((0.5, 1.0), (0.5, 1.0)),
        offset=0.05,
        seed=SEED,
        surface="cone",
    )
    # The cone z = r and its offset: the distance of sheet-1 points to sheet 0 is 0.05.
    np.testing.assert_allclose(ds.distance(ds.points[ds.side == 1], 0), 0.05, rtol=1e-9)
    assert ds.params["surface"] == "cone"
    assert ds.references.shape == (64, 3)


# --------------------------------------------------------------------------- references


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_references_on_middle(name):
    ds = noisy(name)
    if ds.n_sheets == 2:
        assert ds.middle_distance(ds.references).max() < 1e-9
    else:
        with pytest.raises(InputError, match="middle_distance"):
            ds.middle_distance(ds.references)
        assert ds.geometry.center_distance(ds.references).max() < 1e-9
        # The centre of the stack: equidistant from the outer sheets.
        lo = ds.distance(ds.references, 0)
        hi = ds.distance(ds.references, ds.n_sheets - 1)
        np.testing.assert_allclose(lo, hi, atol=1e-9)


# --------------------------------------------------------------------------- specific data


def test_parabolic_cylinder_is_non_uniform():
    ds = dsm.parabolic_cylinder_pair(n=20000, noise_fraction=0.0, seed=SEED)
    base = ds.points[ds.side == 0]
    np.testing.assert_allclose(base[:, 2], base[:, 0] ** 2, atol=1e-15)
    x, y = base[:, 0], base[:, 1]
    left = np.count_nonzero(x < -0.3)
    right = np.count_nonzero(x > 0.3)
    # density 10^(x + 0.5 - 1): the strip ratio is 10^0.8
    assert right / left == pytest.approx(10**0.8, rel=0.1)
    inside = np.count_nonzero(np.hypot(x + 0.15, y - 0.2) < 0.1)
    mirror = np.count_nonzero(np.hypot(x + 0.15, y + 0.2) < 0.1)
    assert 0.05 < inside / mirror < 0.2


def test_merging_wall_geometry():
    ds = dsm.merging_wall(n=3000, noise_fraction=0.0, seed=SEED)
    x0 = ds.params["x_merge"]
    lower = ds.points[ds.side == 0]
    upper = ds.points[ds.side == 1]
    assert ds.distance(lower, 0).max() < 1e-9 and ds.distance(upper, 1).max() < 1e-9
    np.testing.assert_allclose(lower[:, 2], 0.0, atol=0)
    gap = upper[:, 2]
    # merged beyond x0, full gap d at the left end, monotone in between
    assert np.all(gap[upper[:, 0] >= x0] == 0.0)
    np.testing.assert_allclose(gap[upper[:, 0] < -0.49], ds.offset, rtol=1e-4)
    order = np.argsort(upper[:, 0])
    assert np.all(np.diff(gap[order]) <= 1e-15)
    # the normal distance between the sheets is the vertical gap within 0.5 %
    d = ds.distance(lower, 1)
    wall = dsm.MergeStep(ds.offset, -0.5, x0).f(lower[:, 0], lower[:, 1])
    assert np.all(d <= wall + 1e-15) and np.all(d >= 0.995 * wall)
    np.testing.assert_allclose(ds.middle_distance(lower), d / 2, rtol=5e-3, atol=1e-12)


def test_cylinder_scan_is_a_rigidly_misregistered_pair_of_scans():
    kwargs = dict(n=1500, noise_fraction=0.0, seed=SEED)
    exact = dsm.cylinder_scan(registration_rotation=0.0, registration_translation=0.0, **kwargs)
    ds = dsm.cylinder_scan(**kwargs)
    reg = ds.params["registration"]
    assert np.linalg.norm(reg["rotation_vector"]) == pytest.approx(0.002)
    assert np.linalg.norm(reg["translation"]) == pytest.approx(0.1 * ds.offset)
    # Same seed, same rays and shuffle: the outer scan is moved rigidly, the inner one not.
    np.testing.assert_array_equal(ds.side, exact.side)
    inner = ds.side == 0
    np.testing.assert_array_equal(ds.points[inner], exact.points[inner])
    rot = Rotation.from_rotvec(reg["rotation_vector"])
    c = np.asarray(reg["rotation_centre"])
    moved = rot.apply(exact.points[~inner] - c) + c + np.asarray(reg["translation"])
    np.testing.assert_allclose(ds.points[~inner], moved, atol=1e-14)
    # The distance is to the true cylinders, so the registration error shows.
    err = ds.distance(ds.points[~inner], 1)
    assert err.max() > 0.3 * np.linalg.norm(reg["translation"])
    # Inside the part: sector and height range.
    th = np.arctan2(exact.points[:, 1], exact.points[:, 0])
    assert th.min() >= -np.pi / 4 and th.max() <= np.pi / 4
    assert np.abs(exact.points[:, 2]).max() <= 0.3


def test_cylinder_scan_noise_and_density():
    ds = dsm.cylinder_scan(
        n=4000, registration_rotation=0.0, registration_translation=0.0, seed=SEED
    )
    for j in range(2):
        d = ds.distance(ds.points[ds.side == j], j)
        rms = ds.params["normal_noise_rms"][j]
        assert rms > ds.noise  # noise grows with range beyond the reference range
        assert np.sqrt(np.mean(d**2)) == pytest.approx(rms, rel=0.1)
        lo, hi = ds.params["scans"][j]["ray_noise_std"]
        assert hi > 1.5 * lo
    # Uneven density: the pixel grid thins out with range and incidence.
    p = ds.points[ds.side == 0]
    hist, _, _ = np.histogram2d(
        np.arctan2(p[:, 1], p[:, 0]), p[:, 2], bins=4, range=[ds.params["sector"], [-0.3, 0.3]]
    )
    assert hist.max() > 2 * hist.min() > 0


def test_outliers_are_labelled():
    ds = dsm.sine_curves(n=200, outliers=30, seed=SEED)
    assert np.count_nonzero(ds.side == -1) == 30
    assert len(ds.points) == 430
    assert ds.params["outliers"] == 30


def test_four_curves_spacing():
    ds = clean("four-curves")
    assert ds.n_sheets == 4 and ds.params["sheet_offsets"] == pytest.approx([0, 0.05, 0.1, 0.15])


def test_bspline_offsets_stay_below_the_radius_of_curvature():
    ds = dsm.bspline_curves(n=10)
    t = np.linspace(0.0, 1.0, 5001)
    d1, d2 = ds.geometry.curve(t, 1), ds.geometry.curve(t, 2)
    kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
    # The offset curve c + d n is regular (no cusp) while 1 - kappa d > 0.
    assert np.min(1.0 - kappa * ds.offset) > 0.5


def test_double_helix_is_exactly_offset_apart():
    ds = clean("double-helix")
    inner = ds.points[ds.side == 0]
    np.testing.assert_allclose(np.hypot(inner[:, 0], inner[:, 1]), 1.0, rtol=1e-12)
    np.testing.assert_allclose(ds.distance(inner, 1), ds.offset, rtol=1e-9)


# --------------------------------------------------------------------------- API


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_pickle_round_trip(name):
    ds = noisy(name)
    back = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(back.points, ds.points)
    np.testing.assert_array_equal(back.distance(ds.points[:50], 0), ds.distance(ds.points[:50], 0))


def test_invalid_arguments():
    with pytest.raises(InputError, match=r"^n:"):
        dsm.plane_pair(n=0)
    with pytest.raises(InputError, match=r"^offset:"):
        dsm.sine_curves(offset=-0.1)
    with pytest.raises(InputError, match=r"^noise_fraction:"):
        dsm.sphere_shell(noise_fraction=-1)
    with pytest.raises(InputError, match=r"^x_merge:"):
        dsm.merging_wall(x_merge=0.9)
    with pytest.raises(InputError, match=r"^inner_viewpoint:"):
        dsm.cylinder_scan(inner_viewpoint=(2.0, 0.0, 0.0))
    ds = dsm.plane_pair(n=10)
    with pytest.raises(InputError, match=r"^sheet:"):
        ds.distance(ds.points, 2)
    with pytest.raises(DataError, match=r"^points:"):
        ds.distance(ds.points[:, :2], 0)


@pytest.mark.parametrize("name", ["sine", "double-helix", "sphere", "merging-wall"])
def test_distance_is_one_lipschitz_on_many_points(name):
    # A distance function moves by at most the step: |d(p + e) - d(p)| <= |e|, on 10^5 points
    # at once (vectorised; its speed is not a pass/fail matter).
    ds = noisy(name)
    rng = np.random.default_rng(SEED)
    p = ds.points[rng.integers(0, len(ds.points), 100_000)]
    e = rng.normal(0, ds.offset, p.shape)
    dp, dq = ds.distance(p, 0), ds.distance(p + e, 0)
    assert dp.shape == dq.shape == (len(p),) and np.all(dp >= 0) and np.all(dq >= 0)
    assert np.all(np.abs(dq - dp) <= np.linalg.norm(e, axis=1) * (1 + 1e-9) + 1e-12)


def test_the_quadric_pairs_are_one_table():
    # Each figure's generator is made from its row, under the registry name.
    assert set(dsm.QUADRIC_PAIRS) <= set(DATASETS)
    for name, row in dsm.QUADRIC_PAIRS.items():
        gen = DATASETS[name]
        assert gen.__name__ == name.replace("-", "_") + "_pair" and row.surface in gen.__doc__
        a = gen(n=200, noise_fraction=0.1, seed=SEED)
        b = dsm.quadric_pair(name, n=200, noise_fraction=0.1, seed=SEED)
        np.testing.assert_array_equal(a.points, b.points)
        assert a.name == name and a.params["surface"] == row.surface
        # The points of sheet 0 lie on the row's graph up to the noise.
        x, y, z = a.points[a.side == 0].T
        assert np.abs(z - row.graph.f(x, y)).max() < 6 * a.noise
    with pytest.raises(InputError, match="name"):
        dsm.quadric_pair("torus")
