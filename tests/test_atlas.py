"""B-spline atlases of sheets of known shape: sphere shell, open tube, bowl whose rim folds over."""

from __future__ import annotations

import numpy as np
import pytest
from atlas_shapes import bowl, sphere, tube, vertex_normals
from conftest import random_rotation

from mmcsa_sym.atlas import (
    CHART_TILT_DEG,
    CurvePatch,
    SurfacePatch,
    atlas_distance,
    atlas_project,
    fit_curve_atlas,
    fit_sheet_atlas,
    fit_surface_atlas,
)
from mmcsa_sym.errors import InputError
from mmcsa_sym.fitting import SheetFitError, fit_surface

SIGMA = 0.01

# (name, shape builder, targets per mesh vertex): the two sides of a wall carry uneven densities.
CASES = [
    pytest.param("sphere shell, inner side", lambda: sphere(1.0, 0.1), 3, id="sphere-inner"),
    pytest.param("sphere shell, outer side", lambda: sphere(1.1, 0.1), 1, id="sphere-outer"),
    pytest.param("open tube", lambda: tube(), 3, id="tube"),
    pytest.param("bowl, inner side", lambda: bowl(0.08), 3, id="bowl-inner",
                 marks=pytest.mark.slow),
    pytest.param("bowl, outer side", lambda: bowl(0.08, 0.05), 1, id="bowl-outer",
                 marks=pytest.mark.slow),
]


def _noisy_targets(shape, rng, per_vertex):
    pts, nrm = shape.sample(rng, per_vertex * len(shape.vertices))
    return pts + SIGMA * rng.normal(size=(len(pts), 1)) * nrm


def _patch_samples(patches):
    """Supported grid nodes of every patch, (q, 3)."""
    return np.concatenate([p.surface(*p.surface._dense[0].T) for p in patches])


def _overlap_gaps(patches, vertices):
    """Distance to every neighbour of each patch's foot points at the vertices they share."""
    member = np.zeros((len(patches), len(vertices)), dtype=bool)
    for i, p in enumerate(patches):
        member[i, p.vertices] = True
    out = []
    for i, a in enumerate(patches):
        feet = a.project(vertices[a.vertices])
        for j in np.flatnonzero(member[:, a.vertices].any(axis=1)):
            if j != i:
                out.append(patches[j].distance(feet[member[j, a.vertices]]))
    return np.concatenate(out)


@pytest.mark.parametrize(("name", "build", "per_vertex"), CASES)
def test_atlas_covers_noisy_sheet(name, build, per_vertex):
    rng = np.random.default_rng(7)
    shape = build()
    targets = _noisy_targets(shape, rng, per_vertex)
    patches = fit_surface_atlas(shape.vertices, shape.faces, shape.normals, targets=targets)
    assert len(patches) > 1, name  # none of these is a height field
    # The cores cover the mesh; every chart is a height field within the tilt bound.
    assert np.isin(np.arange(len(shape.vertices)),
                   np.concatenate([p.core for p in patches])).all()
    assert max(p.tilt for p in patches) <= CHART_TILT_DEG + 1e-9
    # Coverage: 95 % of the true side within 1.5 mesh spacings of some patch.
    truth, _ = shape.sample(rng, 5000)
    assert np.mean(atlas_distance(patches, truth) <= 1.5 * shape.spacing) >= 0.95
    # The patches lie on the true surface: median within 0.3 sigma.
    assert np.median(shape.distance(_patch_samples(patches))) <= 0.3 * SIGMA
    # Neighbours agree on their overlap: 95 % of shared vertices within one sigma.
    gaps = _overlap_gaps(patches, shape.vertices)
    assert np.percentile(gaps, 95) <= SIGMA
    assert max(p.overlap_gap for p in patches) == pytest.approx(gaps.max(), rel=1e-9)
    # Reported deviations are what they say.
    for p in patches[:3]:
        assert p.mesh_deviation == pytest.approx(
            p.surface.distance(shape.vertices[p.vertices]).max(), rel=1e-12)
        assert np.isfinite(p.target_deviation) and p.target_deviation >= 2 * SIGMA


def test_clean_sphere_is_recovered_exactly():
    shape = sphere(1.0, 0.1)
    patches = fit_surface_atlas(shape.vertices, shape.faces, shape.normals)
    h = shape.spacing
    err = shape.distance(_patch_samples(patches))
    assert np.median(err) < 1e-3 * h
    assert err.max() < 0.05 * h
    assert max(p.overlap_gap for p in patches) < 0.01 * h
    assert max(p.mesh_deviation for p in patches) < 0.01 * h
    assert all(np.isnan(p.target_deviation) for p in patches)


def _height_field(n=30):
    g = np.linspace(-1, 1, n)
    u, v = (a.ravel() for a in np.meshgrid(g, g, indexing="ij"))
    verts = np.c_[u, v, 0.4 * u**2 - 0.3 * v**2 + 0.2 * u * v]
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [(a, d, c), (a, b, d)]  # normals along -z
    faces = np.array(faces)
    return verts, faces, vertex_normals(verts, faces)


def test_height_field_stays_one_patch(rng):
    verts, faces, normals = _height_field()
    targets = verts + rng.normal(0, SIGMA, verts.shape) * [0, 0, 1]
    (patch,) = fit_surface_atlas(verts, faces, normals, targets=targets)
    assert np.array_equal(np.sort(patch.core), np.arange(len(verts)))
    # The same surface as today's fit over the plane, facing the way of the mesh normals.
    today = fit_surface(targets)
    assert today.frame[2] @ normals.mean(axis=0) < 0  # so the atlas had to turn it over
    q = np.c_[rng.uniform(-0.9, 0.9, (200, 2)), np.zeros(200)]
    q[:, 2] = 0.4 * q[:, 0] ** 2 - 0.3 * q[:, 1] ** 2 + 0.2 * q[:, 0] * q[:, 1]
    np.testing.assert_allclose(patch.distance(q), today.distance(q), atol=1e-9)
    assert patch.surface.frame[2] @ normals.mean(axis=0) > 0


def test_signed_distance_follows_the_sheet_normal(rng):
    shape = tube()
    patches = fit_surface_atlas(shape.vertices, shape.faces, shape.normals)
    theta, z = rng.uniform(0, 2 * np.pi, 300), rng.uniform(0.3, 2.7, 300)
    offset = rng.uniform(-0.1, 0.1, 300)
    probe = np.c_[(1 + offset)[:, None] * np.c_[np.cos(theta), np.sin(theta)], z]
    # Through clean mesh vertices the patches are exact to a hundredth of the spacing.
    err = atlas_distance(patches, probe, signed=True) - offset
    assert np.median(np.abs(err)) < 1e-3 * shape.spacing
    assert np.abs(err).max() < 1e-2 * shape.spacing
    feet = atlas_project(patches, probe)
    np.testing.assert_allclose(np.linalg.norm(feet - probe, axis=1), np.abs(offset),
                               atol=1e-2 * shape.spacing)
    np.testing.assert_allclose(np.hypot(feet[:, 0], feet[:, 1]), 1.0, atol=1e-2 * shape.spacing)


def test_atlas_invariant_under_rigid_motion(rng):
    shape = tube()
    # A bent, elliptic tube: no symmetry leaves the choice of chart seeds to rounding.
    x, y, z = shape.vertices.T
    verts = np.c_[1.3 * x + 0.1 * z**2, y, z + 0.1 * np.sin(2 * y)]
    normals = vertex_normals(verts, shape.faces)
    rot, shift = random_rotation(rng, 3), rng.uniform(-3, 3, 3)
    a = fit_surface_atlas(verts, shape.faces, normals)
    b = fit_surface_atlas(verts @ rot.T + shift, shape.faces, normals @ rot.T)
    assert len(a) == len(b)
    probe = verts[rng.choice(len(verts), 500)] + rng.normal(0, 0.05, (500, 3))
    np.testing.assert_allclose(atlas_distance(b, probe @ rot.T + shift),
                               atlas_distance(a, probe), atol=1e-6)


def test_patch_evaluate_and_shapes():
    shape = sphere(1.0, 0.15)
    patches = fit_surface_atlas(shape.vertices, shape.faces, shape.normals)
    p = patches[0]
    assert isinstance(p, SurfacePatch) and p.kind == "surface" and p.size > 0
    pts = p.evaluate(np.linspace(0.3, 0.7, 5), np.full(5, 0.5))
    assert pts.shape == (5, 3)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 1.0, atol=1e-3)
    assert p.distance(np.zeros(3)).shape == (1,)


def test_bad_mesh_arrays():
    shape = sphere(1.0, 0.3)
    with pytest.raises(InputError, match="vertices"):
        fit_surface_atlas(shape.vertices[:, :2], shape.faces, shape.normals)
    with pytest.raises(InputError, match="normals"):
        fit_surface_atlas(shape.vertices, shape.faces, shape.normals[:-1])
    with pytest.raises(InputError, match="faces"):
        fit_surface_atlas(shape.vertices, shape.faces + len(shape.vertices), shape.normals)
    with pytest.raises(InputError, match="targets"):
        fit_surface_atlas(shape.vertices, shape.faces, shape.normals, targets=np.zeros((4, 2)))
    with pytest.raises(InputError, match="no patches"):
        atlas_distance([], np.zeros((1, 3)))


# ---------------------------------------------------------------------------------------------
# Curves
# ---------------------------------------------------------------------------------------------


def test_closed_polyline_gives_periodic_arc_length_spline():
    theta = np.linspace(0, 2 * np.pi, 200, endpoint=False) + 0.3
    (patch,) = fit_curve_atlas(np.c_[2 * np.cos(theta), 2 * np.sin(theta)], True)
    assert isinstance(patch, CurvePatch) and patch.closed
    q = patch.evaluate(np.linspace(0, 1, 1000))
    assert np.abs(np.linalg.norm(q, axis=1) - 2).max() < 1e-5
    # Arc-length parameter: equal parameter steps are equal steps along the circle.
    angle = np.unwrap(np.arctan2(q[:, 1], q[:, 0]))
    np.testing.assert_allclose(np.diff(angle), np.diff(angle).mean(), rtol=1e-3)
    d1 = patch.curve.spline.derivative(1)
    np.testing.assert_allclose(d1(0.0), d1(1.0), atol=1e-8)
    # Signed distance: positive on the left of the direction of travel (here: inside).
    inside = np.array([[1.5, 0.0]])
    assert patch.distance(inside, signed=True)[0] == pytest.approx(0.5, abs=1e-5)


def test_open_space_curve_from_noisy_targets(rng):
    t = np.linspace(0, 4 * np.pi, 120)
    line = np.c_[np.cos(t), np.sin(t), 0.3 * t]
    s = rng.uniform(0, 4 * np.pi, 1200)
    truth = np.c_[np.cos(s), np.sin(s), 0.3 * s]
    targets = truth + rng.normal(0, SIGMA, truth.shape)
    (patch,) = fit_curve_atlas(line, False, targets=targets)
    assert not patch.closed
    q = patch.evaluate(np.linspace(0.02, 0.98, 800))
    off_axis = np.abs(np.hypot(q[:, 0], q[:, 1]) - 1.0)
    assert np.median(off_axis) <= 0.3 * SIGMA
    assert patch.target_deviation >= 2 * SIGMA
    assert patch.mesh_deviation == pytest.approx(patch.distance(line).max(), rel=1e-12)
    assert np.median(patch.distance(line)) < 0.5 * SIGMA


def test_curve_too_few_vertices():
    with pytest.raises(SheetFitError, match="at least 4"):
        fit_curve_atlas(np.zeros((3, 2)), False)
    with pytest.raises(InputError, match="polyline"):
        fit_curve_atlas(np.zeros((5, 4)), False)


# ---------------------------------------------------------------------------------------------
# Sheet objects (the interface of mmcsa_sym.sheet: kind, mesh, targets)
# ---------------------------------------------------------------------------------------------


def _sheet(kind, vertices, faces, normals, targets, closed=False):
    from types import SimpleNamespace

    mesh = SimpleNamespace(vertices=vertices, faces=faces, normals=normals, closed=closed)
    return SimpleNamespace(kind=kind, mesh=mesh, targets=targets)


def test_fit_sheet_atlas_surface_and_curve(rng):
    shape = tube(spacing=0.15)
    patches, err = fit_sheet_atlas(_sheet("surface", shape.vertices, shape.faces, shape.normals,
                                          None))
    assert err is None and len(patches) > 1
    truth, _ = shape.sample(rng, 2000)
    assert np.mean(atlas_distance(patches, truth) <= 1.5 * shape.spacing) >= 0.95
    # A closed polyline given as segments out of order.
    theta = np.linspace(0, 2 * np.pi, 150, endpoint=False)
    perm = rng.permutation(150)
    verts = np.empty((150, 2))
    verts[perm] = np.c_[np.cos(theta), np.sin(theta)]
    segs = np.c_[perm, np.roll(perm, -1)][rng.permutation(150)]
    (curve,), err = fit_sheet_atlas(_sheet("curve", verts, segs, None, None, closed=True))
    assert err is None and curve.closed
    q = curve.evaluate(np.linspace(0, 1, 500))
    assert np.abs(np.linalg.norm(q, axis=1) - 1).max() < 1e-4  # as fit_curve on a circle


def test_fit_sheet_atlas_reports_a_sheet_too_small(rng):
    verts = np.array([[0.0, 0], [1, 0], [2, 1]])
    patches, err = fit_sheet_atlas(_sheet("curve", verts, np.array([[0, 1], [1, 2]]), None, None))
    assert patches == [] and "at least 4" in err


def test_a_crumpled_corner_leaves_the_rest_of_the_sheet_its_patches():
    # A scanned sheet can be crumpled somewhere (a CT blade's root fillets): around those
    # vertices no chart carries a spline. The whole sheet used to get no patch at all; with
    # partial=True the rest keeps its patches and the vertices on none are reported.
    shape = tube()
    rng = np.random.default_rng(11)
    verts, normals = shape.vertices, shape.normals.copy()
    centre = verts[np.argmin(np.abs(verts[:, 2] - np.median(verts[:, 2])))]
    spacing = np.median(np.linalg.norm(verts[shape.faces[:, 0]] - verts[shape.faces[:, 1]],
                                       axis=1))
    crumpled = np.linalg.norm(verts - centre, axis=1) < 2.5 * spacing
    turned = rng.normal(size=(crumpled.sum(), 3))
    normals[crumpled] = turned / np.linalg.norm(turned, axis=1, keepdims=True)
    with pytest.raises(SheetFitError, match="no chart"):
        fit_surface_atlas(verts, shape.faces, normals)
    patches, uncovered, failed_at = fit_surface_atlas(verts, shape.faces, normals, partial=True)
    assert patches and failed_at is not None and uncovered.any()
    # What is on no patch is the crumpled corner and at most a chart's band around it.
    far = np.linalg.norm(verts - centre, axis=1) > 6 * spacing
    assert not uncovered[far].any()
    on_patch = np.zeros(len(verts), dtype=bool)
    for p in patches:
        on_patch[p.vertices] = True
    np.testing.assert_array_equal(on_patch, ~uncovered)


def test_a_chart_spline_that_leaves_its_vertices_is_refitted_with_wider_knots(monkeypatch):
    from mmcsa_sym import atlas

    class Fake:
        def __init__(self, dev):
            self.dev = dev

        def height(self, pts):
            return np.full(len(pts), -self.dev)  # below the vertices: the offset's size counts

    calls = []

    def fake_fit(pts, *, knot_spacing, **kw):
        calls.append(knot_spacing)
        return Fake({2.0: np.nan, 3.0: 0.3, 4.5: 0.8}[knot_spacing])

    monkeypatch.setattr(atlas, "fit_surface", fake_fit)
    pts = np.zeros((5, 3))
    # The first spline is not finite at the vertices, the second is within half a spacing.
    got, heights = atlas._fit_following(pts, pts, 1.0, None, 3, np.array([0.0, 0.0, 1.0]))
    assert got.dev == 0.3 and calls == [2.0, 3.0]
    np.testing.assert_array_equal(heights, -0.3)  # the chosen spline's, for the caller's test
    calls.clear()
    monkeypatch.setattr(atlas, "CHART_DEVIATION", 0.1)  # none is good enough: the nearest wins
    got, _ = atlas._fit_following(pts, pts, 1.0, None, 3, np.array([0.0, 0.0, 1.0]))
    assert got.dev == 0.3 and calls == [2.0, 3.0, 4.5]

    def failing_wider(pts, *, knot_spacing, **kw):
        if knot_spacing > 2.0:
            raise atlas.SheetFitError("too few points for these knots")
        return Fake(5.0)

    monkeypatch.setattr(atlas, "fit_surface", failing_wider)
    assert atlas._fit_following(pts, pts, 1.0, None, 3, np.array([0.0, 0.0, 1.0]))[0].dev == 5.0
