"""B-spline curves and surfaces recovered from samples of exactly known shapes."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_rotation
from scipy.optimize import minimize_scalar

from mmcsa_sym.errors import FitError, InputError
from mmcsa_sym.fitting import (
    BSplineCurve,
    BSplineSurface,
    SheetFitError,
    fit_curve,
    fit_sheets,
    fit_surface,
    order_curve_points,
)

# ---------------------------------------------------------------------------------------------
# Curves
# ---------------------------------------------------------------------------------------------


def _circle_error(curve: BSplineCurve, centre, radius) -> float:
    q = curve.sample(4000)
    return np.abs(np.linalg.norm(q - centre, axis=1) - radius).max()


def test_circle_arc_recovered_from_shuffled_samples(rng):
    theta = rng.permutation(np.linspace(0.2, 2.7, 80))
    centre, radius = np.array([1.0, -1.0]), 2.0
    pts = centre + radius * np.c_[np.cos(theta), np.sin(theta)]
    curve = fit_curve(pts)
    assert not curve.closed
    assert _circle_error(curve, centre, radius) < 1e-4 * 2 * radius
    # The curve runs from one end of the arc to the other.
    ends = np.sort(np.arctan2(*(curve([0.0, 1.0]) - centre).T[::-1]))
    np.testing.assert_allclose(ends, [0.2, 2.7], atol=2e-4)  # 1e-4 of the size, in radians
    assert curve.distance(pts).max() < 1e-4 * 2 * radius


def test_full_circle_is_closed_and_periodic(rng):
    theta = rng.permutation(np.linspace(0, 2 * np.pi, 100, endpoint=False))
    pts = np.c_[np.cos(theta), np.sin(theta)]
    curve = fit_curve(pts)
    assert curve.closed
    assert _circle_error(curve, 0.0, 1.0) < 2e-4
    np.testing.assert_allclose(curve(np.array([0.25])), curve(np.array([1.25])), atol=1e-12)
    d1 = curve.spline.derivative(1)
    np.testing.assert_allclose(d1(0.0), d1(1.0), rtol=1e-6, atol=1e-9)


def _sine_distance(q: np.ndarray) -> np.ndarray:
    out = []
    for a, b in q:
        r = minimize_scalar(lambda t, a=a, b=b: (t - a) ** 2 + (np.sin(t) - b) ** 2,
                            bounds=(a - 0.5, a + 0.5), method="bounded",
                            options={"xatol": 1e-12})
        out.append(np.sqrt(r.fun))
    return np.array(out)


def test_sine_curve_recovered(rng):
    x = rng.permutation(np.linspace(0, 2 * np.pi, 120))
    curve = fit_curve(np.c_[x, np.sin(x)])
    assert _sine_distance(curve.sample(300)).max() < 1e-4 * 2 * np.pi


def test_helix_space_curve_recovered(rng):
    t = rng.permutation(np.linspace(0, 4 * np.pi, 200))
    pts = np.c_[np.cos(t), np.sin(t), 0.3 * t]
    curve = fit_curve(pts)
    assert curve.dim == 3 and not curve.closed
    q = curve.sample(400)
    # On the helix: unit distance from the axis, and the angle matches the height.
    np.testing.assert_allclose(np.linalg.norm(q[:, :2], axis=1), 1.0, atol=1e-4)
    angle = np.unwrap(np.arctan2(q[:, 1], q[:, 0]))
    angle -= 2 * np.pi * np.round((angle[0] - q[0, 2] / 0.3) / (2 * np.pi))
    np.testing.assert_allclose(angle, q[:, 2] / 0.3, atol=1e-4 * 4 * np.pi)


def test_ordering_independent_of_input_order(rng):
    x = np.linspace(-1, 1, 150)
    pts = np.c_[x, x**3 - 0.5 * x]
    a = fit_curve(pts[rng.permutation(150)])
    b = fit_curve(pts[rng.permutation(150)])
    # The same curve (the direction of travel is free): each lies on the other.
    assert a.distance(b.sample(500)).max() < 1e-4 * 2
    assert b.distance(a.sample(500)).max() < 1e-4 * 2
    ends_a, ends_b = a([0.0, 1.0]), b([0.0, 1.0])
    gap = min(np.abs(ends_a - ends_b).max(), np.abs(ends_a - ends_b[::-1]).max())
    assert gap < 1e-4 * 2


def test_order_curve_points_with_off_path_points(rng):
    # A noisy band: many points are off the spanning tree's longest path.
    t = np.linspace(0, 3, 600)
    pts = np.c_[t, np.sin(t)] + rng.normal(0, 0.01, (600, 2))
    order, pos, closed = order_curve_points(pts[::-1])
    assert not closed
    assert np.all(np.diff(pos) >= 0)
    true_t = t[::-1][order]
    if true_t[0] > true_t[-1]:
        true_t = true_t[::-1]
    # Order errors stay within the noise: no point is placed far from its true position.
    assert np.abs(true_t - np.sort(true_t)).max() < 0.1


def test_noisy_curve_smoothing_matches_noise(rng):
    sigma = 0.01
    theta = np.linspace(0, 2.5, 400)
    radial = 1.0 + rng.normal(0, sigma, 400)
    pts = np.c_[np.cos(theta), np.sin(theta)] * radial[:, None]
    curve = fit_curve(rng.permutation(pts))
    # s = p σ̂²: the residual RMS is the noise level, and the curve is closer to the truth.
    rms = np.sqrt(np.mean(curve.distance(pts) ** 2))
    assert 0.8 * sigma < rms < 1.1 * sigma
    q = curve(np.linspace(0.05, 0.95, 500))
    assert np.sqrt(np.mean((np.linalg.norm(q, axis=1) - 1.0) ** 2)) < 0.4 * sigma


def test_explicit_smoothing_is_used(rng):
    theta = np.linspace(0, 2.5, 200)
    pts = np.c_[np.cos(theta), np.sin(theta)] * (1 + rng.normal(0, 0.01, 200))[:, None]
    loose = fit_curve(pts, smoothing=1.0)  # allows residuals far beyond the noise
    tight = fit_curve(pts)
    assert len(loose.spline.t) < len(tight.spline.t)
    assert np.sum(loose.distance(pts) ** 2) <= 1.0 + 1e-6


def test_curve_distance_of_offset_points(rng):
    theta = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    curve = fit_curve(np.c_[np.cos(theta), np.sin(theta)])
    probe_theta = rng.uniform(0, 2 * np.pi, 300)
    offset = rng.uniform(-0.2, 0.2, 300)
    probe = np.c_[np.cos(probe_theta), np.sin(probe_theta)] * (1 + offset)[:, None]
    np.testing.assert_allclose(curve.distance(probe), np.abs(offset), atol=1e-5)


def test_curve_too_few_points():
    with pytest.raises(SheetFitError, match="at least 4"):
        fit_curve(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]]))
    # Duplicates do not count.
    with pytest.raises(SheetFitError, match="at least 4"):
        fit_curve(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0], [2.0, 0.0]]))


# ---------------------------------------------------------------------------------------------
# Surfaces
# ---------------------------------------------------------------------------------------------


def _grid(n, lo=-1.0, hi=1.0):
    g = np.linspace(lo, hi, n)
    u, v = np.meshgrid(g, g)
    return u.ravel(), v.ravel()


def test_paraboloid_recovered(rng):
    u, v = _grid(25)
    f = lambda u, v: 0.5 * (u**2 + 0.5 * v**2) - 0.2 * u * v  # noqa: E731
    surface = fit_surface(np.c_[u, v, f(u, v)][rng.permutation(625)])
    q = surface.sample(40, 40).reshape(-1, 3)
    assert np.abs(q[:, 2] - f(q[:, 0], q[:, 1])).max() < 1e-4 * 2
    np.testing.assert_allclose(surface.frame[2], [0, 0, 1], atol=1e-9)


def test_tilted_plane_in_random_pose(rng):
    u, v = rng.uniform(-2, 2, (2, 500))
    local = np.c_[u, v, 0.3 * u - 0.7 * v + 2.0]
    rot, shift = random_rotation(rng, 3), rng.uniform(-5, 5, 3)
    surface = fit_surface(local @ rot.T + shift)
    back = (surface.sample(30, 30).reshape(-1, 3) - shift) @ rot
    assert np.abs(back[:, 2] - (0.3 * back[:, 0] - 0.7 * back[:, 1] + 2.0)).max() < 1e-4 * 4
    # The frame is orthonormal and right-handed; n has a positive dominant coordinate.
    np.testing.assert_allclose(surface.frame @ surface.frame.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(surface.frame) > 0
    n = surface.frame[2]
    assert n[np.argmax(np.abs(n))] > 0


def test_wavy_surface_recovered(rng):
    f = lambda u, v: 0.2 * np.sin(2 * u) * np.cos(1.5 * v)  # noqa: E731
    u, v = rng.uniform(-1, 1, (2, 2000))
    surface = fit_surface(np.c_[u, v, f(u, v)])
    tu, tv = rng.uniform(-0.95, 0.95, (2, 500))
    truth = np.c_[tu, tv, f(tu, tv)]
    assert np.abs(surface.height(truth)).max() < 1e-4 * 2
    assert surface.distance(truth).max() < 1e-4 * 2


def test_surface_distance_of_offset_points(rng):
    u, v = _grid(30)
    surface = fit_surface(np.c_[u, v, 0.5 * (u**2 + v**2)])
    pu, pv = rng.uniform(-0.8, 0.8, (2, 300))
    normal = np.c_[-pu, -pv, np.ones(300)]
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    offset = rng.uniform(-0.1, 0.1, 300)
    probe = np.c_[pu, pv, 0.5 * (pu**2 + pv**2)] + offset[:, None] * normal
    np.testing.assert_allclose(surface.distance(probe), np.abs(offset), atol=1e-6)


def test_surface_shapes(rng):
    u, v = rng.uniform(-1, 1, (2, 300))
    surface = fit_surface(np.c_[u, v, u * v])
    assert isinstance(surface, BSplineSurface)
    assert surface(np.linspace(0, 1, 7), np.linspace(0, 1, 7)).shape == (7, 3)
    assert surface.sample(5, 4).shape == (5, 4, 3)
    assert surface.distance(np.zeros((2, 3))).shape == (2,)


def test_noisy_thick_plane_is_not_a_fold(rng):
    # Noise much larger than the point spacing must not look like a fold.
    u, v = rng.uniform(-1, 1, (2, 5000))
    sigma = 0.05
    pts = np.c_[u, v, 0.3 * u**2 + rng.normal(0, sigma, 5000)]
    surface = fit_surface(pts)
    tu, tv = rng.uniform(-0.8, 0.8, (2, 500))
    assert np.sqrt(np.mean(surface.height(np.c_[tu, tv, 0.3 * tu**2]) ** 2)) < 0.3 * sigma


def _sphere(rng, n, noise=0.0):
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * (1 + rng.normal(0, noise, n))[:, None]


@pytest.mark.parametrize("noise", [0.0, 0.02])
def test_sphere_folds(rng, noise):
    with pytest.raises(SheetFitError, match="folds over"):
        fit_surface(_sphere(rng, 1000, noise))


def test_closed_cylinder_and_half_cylinder_fold(rng):
    theta = rng.uniform(0, 2 * np.pi, 1000)
    z = rng.uniform(0, 3, 1000)
    with pytest.raises(SheetFitError, match="height field"):
        fit_surface(np.c_[np.cos(theta), np.sin(theta), z])
    # Half a cylinder projects one-to-one, but its normal turns by 90°.
    half = theta / 2
    with pytest.raises(SheetFitError, match="strongly curved"):
        fit_surface(np.c_[np.cos(half), np.sin(half), z])


def test_spherical_cap_is_a_height_field(rng):
    pts = _sphere(rng, 3000)
    cap = pts[pts[:, 2] > 0.5]  # normal turns at most 60°
    surface = fit_surface(cap)
    truth = _sphere(rng, 20000)
    truth = truth[truth[:, 2] > 0.55]
    # 750 samples 0.06 apart; the bicubic fit is within 1e-3 of the unit sphere everywhere.
    assert surface.distance(truth).max() < 1e-3


def test_surface_too_few_points(rng):
    with pytest.raises(SheetFitError, match="at least 16"):
        fit_surface(rng.normal(size=(10, 3)))


def test_surface_rejects_collinear_points():
    t = np.linspace(0, 1, 30)
    with pytest.raises(SheetFitError, match="line"):
        fit_surface(np.c_[t, 2 * t, -t])


# ---------------------------------------------------------------------------------------------
# fit_sheets
# ---------------------------------------------------------------------------------------------


def test_fit_sheets_keeps_going_after_a_bad_sheet(rng):
    m = 800
    sphere = _sphere(rng, m)
    u, v = rng.uniform(-1, 1, (2, m))
    plane = np.c_[u, v, 0.1 * u + 1.0]
    targets = np.stack([sphere, plane], axis=1)
    targets[::10] = np.nan
    sheets = fit_sheets(targets, kind="surface")
    assert len(sheets) == 2
    assert isinstance(sheets[0], SheetFitError)
    assert str(sheets[0]).startswith("sheet 0: cannot be parameterised")
    assert isinstance(sheets[1], BSplineSurface)
    assert sheets[1].distance(plane[1::10]).max() < 1e-6


def test_fit_sheets_curves_and_too_few(rng):
    x = np.linspace(0, 1, 50)
    targets = np.stack([np.c_[x, x**2], np.c_[x, x**2 + 0.1]], axis=1)
    targets[3:, 1] = np.nan  # sheet 1 keeps 3 points
    sheets = fit_sheets(targets, kind="curve")
    assert isinstance(sheets[0], BSplineCurve)
    assert isinstance(sheets[1], SheetFitError)
    assert "sheet 1:" in str(sheets[1]) and "at least 4" in str(sheets[1])


def test_fit_sheets_bad_arguments():
    with pytest.raises(InputError, match="kind"):
        fit_sheets(np.zeros((5, 2, 3)), kind="volume")
    with pytest.raises(InputError, match="targets"):
        fit_sheets(np.zeros((5, 3)), kind="curve")
    # A sheet that cannot be fitted is a fit failure, not bad input (issue 13).
    assert issubclass(SheetFitError, FitError) and not issubclass(SheetFitError, InputError)


def test_closure_detection_with_random_sampling_and_noise(rng):
    # Random angles leave gaps many median spacings wide; the ends must still be found to meet.
    theta = rng.uniform(0, 2 * np.pi, 1000)
    pts = np.c_[np.cos(theta), np.sin(theta)] * (1 + rng.normal(0, 0.005, 1000))[:, None]
    curve = fit_curve(pts)
    assert curve.closed
    assert _circle_error(curve, 0.0, 1.0) < 4 * 0.005
    # An arc with an opening of 1.8 rad stays open.
    theta = rng.uniform(0, 4.5, 1000)
    pts = np.c_[np.cos(theta), np.sin(theta)] * (1 + rng.normal(0, 0.005, 1000))[:, None]
    assert not fit_curve(pts).closed
    assert not fit_curve(pts, closed=False).closed
    assert fit_curve(pts, closed=True).closed
