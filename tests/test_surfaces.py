"""Sheet meshes, thickness map, standard errors and sheet numbering, against exact walls."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mmcsa_sym import MMCSA
from mmcsa_sym.atlas import atlas_project
from mmcsa_sym.bench import walls
from mmcsa_sym.meshing import boundary_loops, edge_counts, euler_characteristic
from mmcsa_sym.sheet import Sheet


def _fit(wall: walls.Wall, model: str = "two-paraboloids", **kw) -> MMCSA:
    return MMCSA(model, **kw).fit(wall.points)


def _topology(mesh) -> tuple[int, int, int]:
    return (euler_characteristic(mesh.vertices, mesh.faces), boundary_loops(mesh.faces),
            int(np.count_nonzero(edge_counts(mesh.faces) > 2)))


def _check_sides(est: MMCSA, wall: walls.Wall) -> None:
    """Every sheet is a Sheet; sheet j is the true side j (0 inner); no face crosses the wall."""
    assert all(isinstance(sh, Sheet) for sh in est.sheets_)
    assert np.mean(est.labels_ == wall.side) >= 0.97
    for sh in est.sheets_:
        # A face crosses the wall when one of its vertices is on the other side of the middle.
        on_side = wall.side_of(sh.mesh.vertices) == sh.index
        assert np.all(on_side[sh.mesh.faces].all(axis=1))


def _accuracy(est: MMCSA, wall: walls.Wall) -> list[tuple[float, float]]:
    """(median distance / σ, coverage) of every sheet's mesh against its true side."""
    out = []
    for sh in est.sheets_:
        med = float(np.median(wall.distance(sh.mesh.vertices, sh.index))) / wall.noise
        true = wall.sample_side(sh.index, 20000, seed=99)
        gap, _ = cKDTree(sh.mesh.vertices).query(true)
        out.append((med, float(np.mean(gap <= 1.5 * est.mesh_spacing_))))
    return out


# ----------------------------------------------------------------------------- topology
def test_small_sphere_shell_is_one_closed_manifold_per_side():
    wall = walls.sphere_shell(n=16000, radius=0.3, d=0.03, noise=0.1, seed=1)
    est = _fit(wall)
    _check_sides(est, wall)
    for sh in est.sheets_:
        assert _topology(sh.mesh) == (2, 0, 0)
    assert est.mesh_spacing_ <= 0.5 * np.nanmedian(est.thickness_) + 1e-12


@pytest.mark.slow
def test_sphere_shell_meshes_are_closed_with_sheet0_inside():
    wall = walls.sphere_shell(n=60000, radius=0.5, d=0.02, noise=0.1, seed=2)
    est = _fit(wall)
    _check_sides(est, wall)
    for sh in est.sheets_:
        assert _topology(sh.mesh) == (2, 0, 0)
    # Sheet 0 is the inner sphere.
    r = [np.median(np.linalg.norm(sh.mesh.vertices, axis=1)) for sh in est.sheets_]
    assert r[0] < r[1]
    for med, cover in _accuracy(est, wall):
        assert med <= 0.25 and cover >= 0.95


@pytest.mark.slow
def test_tube_meshes_have_two_boundary_loops_and_sheet0_inside():
    wall = walls.tube(n=60000, radius=0.3, length=1.2, d=0.02, noise=0.1, seed=3)
    est = _fit(wall)
    _check_sides(est, wall)
    for sh in est.sheets_:
        assert _topology(sh.mesh) == (0, 2, 0)
    rho = [np.median(np.hypot(*sh.mesh.vertices[:, :2].T)) for sh in est.sheets_]
    assert rho[0] < rho[1]
    for med, cover in _accuracy(est, wall):
        assert med <= 0.25 and cover >= 0.95


# ----------------------------------------------------------------------------- accuracy
@pytest.mark.slow
@pytest.mark.parametrize("make", [walls.bent_sheet, walls.bowl], ids=["bent-sheet", "bowl"])
def test_meshes_of_curved_walls_with_uneven_density(make):
    wall = make(seed=4)  # 3x as many points on the inner side as on the outer
    assert np.bincount(wall.side)[0] == 3 * np.bincount(wall.side)[1]
    est = _fit(wall)
    # On this seed the bent sheet's scan corner (x = -0.4, y = 0.25) has a reference point
    # whose two sheets collapsed onto the dense side; it is dropped (status 12), and with it
    # the 8 outer-side vertices that used to lie on the inner side's level.
    assert np.count_nonzero(est.status_ == 12) <= 0.01 * len(est.status_)
    _check_sides(est, wall)
    for sh in est.sheets_:
        chi, loops, bad = _topology(sh.mesh)
        assert (chi, loops, bad) == (1, 1, 0)  # one disc each: the bowl's rim folds over
    for med, cover in _accuracy(est, wall):
        assert med <= 0.25
        assert cover >= 0.95


def test_hole_in_the_data_stays_a_hole():
    wall = walls.linear_wall(n=20000, size=1.0, d=0.03, noise=0.1, seed=5)
    hole = np.hypot(wall.points[:, 0] - 0.1, wall.points[:, 1] + 0.05) < 0.12
    est = MMCSA("two-planes").fit(wall.points[~hole])
    for sh in est.sheets_:
        chi, loops, bad = _topology(sh.mesh)
        assert (loops, bad) == (2, 0) and chi == 0  # an annulus
        v = sh.mesh.vertices
        assert not np.any(np.hypot(v[:, 0] - 0.1, v[:, 1] + 0.05) < 0.06)


# ----------------------------------------------------------------------------- thickness map
def test_thickness_map_of_a_linearly_thickening_wall():
    wall = walls.linear_wall(n=40000, size=1.0, d=0.02, noise=0.1, seed=6)
    est = _fit(wall, "two-planes")
    inner = np.all(np.abs(est.references_[:, :2]) < 0.4, axis=1)  # away from the border
    t, std = est.thickness_[inner, 0], est.thickness_std_[inner, 0]
    true = wall.true_thickness(est.references_[inner])
    rel = (t - true) / true
    assert np.sqrt(np.mean(rel**2)) <= 0.03
    z = np.sqrt(np.mean(((t - true) / std) ** 2))
    assert 0.6 <= z <= 1.6
    # The mesh carries the same map at its vertices.
    m = est.sheets_[0].mesh
    keep = np.all(np.abs(m.vertices[:, :2]) < 0.4, axis=1)
    vrel = (m.thickness[keep] - wall.true_thickness(m.vertices[keep])) / wall.true_thickness(
        m.vertices[keep])
    assert np.sqrt(np.mean(vrel**2)) <= 0.03


def test_target_standard_errors_are_calibrated_over_repeated_draws():
    """RMS of (target error / std) over noisy draws of the same wall lies in [0.7, 1.4]."""
    g = np.linspace(-0.3, 0.3, 4)
    refs = np.array([[x, y, 0.02] for x in g for y in g])
    z = []
    for seed in range(6):
        wall = walls.linear_wall(n=16000, size=1.0, d=0.04, noise=0.15, seed=100 + seed)
        est = MMCSA("two-planes", fit_sheets=False).fit(wall.points, references=refs)
        for j in (0, 1):
            # A flat wall's sheet 0 is fixed by the cloud's own moments, not by the generator.
            side = np.bincount(wall.side[est.labels_ == j]).argmax()
            err = wall.distance(est.targets_[:, j], side)
            z.append(err / est.target_std_[:, j])
    z = np.concatenate(z)
    rms = float(np.sqrt(np.mean(z**2)))
    assert 0.7 <= rms <= 1.4, rms


def test_min_thickness_flags_the_thin_part():
    wall = walls.linear_wall(n=20000, size=1.0, d=0.02, noise=0.1, seed=7)
    est = _fit(wall, "two-planes", min_thickness=0.025)
    thin = est.thin_references()
    true = wall.true_thickness(est.references_)
    assert thin.size and np.all(true[thin] < 0.0275)
    assert np.all(true[np.setdiff1d(np.arange(len(true)), thin)] > 0.0225)
    summary = est.summary()["thickness"]
    assert summary["thin_count"] == thin.size and summary["min_thickness"] == 0.025


# ----------------------------------------------------------------------------- numbering
def _saddle(seed: int = 8, n: int = 12000, d: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-0.5, 0.5, (n, 2))
    f = 0.4 * (uv[:, 0] ** 2 - uv[:, 1] ** 2)
    nrm = np.column_stack([-0.8 * uv[:, 0], 0.8 * uv[:, 1], np.ones(n)])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    side = (np.arange(n) % 2).astype(int)
    base = np.column_stack([uv, f])
    pts = base + ((side - 0.5) * d)[:, None] * nrm + rng.normal(0, 0.1 * d, (n, 3))
    return pts, side


@pytest.mark.parametrize("case", ["saddle", "plane-pair"])
def test_numbering_does_not_change_under_a_rigid_motion(case):
    if case == "saddle":
        pts, _ = _saddle()
        model = "two-paraboloids"
    else:
        wall = walls.linear_wall(n=12000, size=1.0, d=0.03, noise=0.1, density=1.0, seed=9)
        pts, model = wall.points, "two-planes"
    rot = Rotation.from_rotvec([0.7, -1.9, 2.4])
    moved = rot.apply(pts) + np.array([3.0, -1.0, 7.0])
    a = MMCSA(model, fit_sheets=False).fit(pts)
    b = MMCSA(model, fit_sheets=False).fit(moved)
    assert np.mean(a.labels_ == b.labels_) > 0.999


def test_flat_wall_numbering_follows_the_skewed_least_variance_axis():
    # The rule uses only the points' own moments, so any orthogonal map of the cloud (here a
    # mirror image, which no rule based on coordinate axes survives) keeps every point's sheet.
    wall = walls.linear_wall(n=16000, size=1.0, d=0.03, noise=0.1, density=3.0, seed=10)
    est = MMCSA("two-planes", fit_sheets=False).fit(wall.points)
    flipped = MMCSA("two-planes", fit_sheets=False).fit(wall.points * np.array([1, 1, -1]))
    assert np.mean(est.labels_ == flipped.labels_) > 0.999


# ----------------------------------------------------------------------------- sheet object
def test_sheet_object_projects_and_measures_distance():
    wall = walls.sphere_shell(n=16000, radius=0.3, d=0.03, noise=0.1, seed=11)
    est = _fit(wall)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(200, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    q = 0.315 * u  # on the middle sphere
    for sh in est.sheets_:
        p = sh.project(q)
        assert np.median(wall.distance(p, sh.index)) < 0.25 * wall.thickness
        dist = sh.distance(q)
        # Signed along the sheet's normal, which points outwards: the middle is above sheet 0.
        expect = 0.015 if sh.index == 0 else -0.015
        assert abs(np.median(dist) - expect) < 0.1 * wall.thickness
        assert len(sh.sample()) == sh.mesh.n_vertices
        # A closed shell is no height field: an atlas of overlapping patches covers it.
        assert len(sh.patches) > 1 and sh.fit_error is None
        on_atlas = atlas_project(sh.patches, p)
        assert np.median(wall.distance(on_atlas, sh.index)) < 0.25 * wall.thickness
        # A sheet evaluates its own column of the blend only: the same values, to rounding.
        every = sh._jets.blend((q - sh._center) / sh._scale)
        np.testing.assert_allclose(dist, -every["offset"][:, sh.index] * sh._scale,
                                   rtol=1e-12, atol=1e-15)  # fmt: skip
        d2, n2 = sh.distance_and_normals(q)
        np.testing.assert_allclose(n2, every["sheet_normal"][:, sh.index], rtol=1e-12,
                                   atol=1e-15)  # fmt: skip
        np.testing.assert_allclose(d2, dist, rtol=1e-12, atol=1e-15)
        one = sh._jets.blend((q - sh._center) / sh._scale, sheets=[sh.index])
        other = 1 - sh.index
        assert np.isnan(one["offset"][:, other]).all() and not one["weight"][:, other].any()


# ----------------------------------------------------------------------------- curves
def test_closed_plane_curve_gives_closed_polylines(tmp_path):
    from mmcsa_sym.io.results import write_fit

    rng = np.random.default_rng(12)
    n, d = 3000, 0.03
    ang = rng.uniform(0, 2 * np.pi, 2 * n)
    side = np.repeat([0, 1], n)
    r = 0.4 + side * d
    pts = np.column_stack([r * np.cos(ang), r * np.sin(ang)]) + rng.normal(0, 0.1 * d, (2 * n, 2))
    est = MMCSA("two-parabolas").fit(pts)
    assert np.mean(est.labels_ == side) >= 0.99  # sheet 0 is the inner circle
    for sh in est.sheets_:
        assert sh.mesh.closed == (True,)
        rad = np.linalg.norm(sh.mesh.vertices, axis=1)
        assert np.median(np.abs(rad - (0.4 + sh.index * d))) < 0.25 * 0.1 * d
        assert np.max(np.linalg.norm(np.diff(sh.mesh.vertices, axis=0), axis=1)) < \
            2 * est.mesh_spacing_
    np.testing.assert_allclose(est.thickness_[:, 0], d, rtol=0.1)
    write_fit(est, tmp_path / "out", points=pts, preview=False)
    rows = np.loadtxt(tmp_path / "out" / "sheet-0.csv", delimiter=",", skiprows=1)
    assert rows.shape[1] == 4 and np.all(np.isfinite(rows))
    np.testing.assert_array_equal(rows[0], rows[-1])  # the polyline closes
    side_pts = np.loadtxt(tmp_path / "out" / "points-0.csv", delimiter=",", skiprows=1)
    assert len(side_pts) == np.count_nonzero(est.labels_ == 0)


def test_space_curves_are_polylines_of_their_bsplines(tmp_path):
    import plyfile

    from mmcsa_sym.bench.datasets import double_helix
    from mmcsa_sym.io.results import write_fit

    data = double_helix(n=3000, seed=16)
    est = MMCSA("two-lines").fit(data.points)
    for sh in est.sheets_:
        assert sh.mesh.faces.shape[1] == 2 and sh.mesh.n_vertices > 10
        near = min(np.median(data.distance(sh.mesh.vertices, j)) for j in range(2))
        assert near < 0.2 * data.offset
    write_fit(est, tmp_path / "out", points=data.points, preview=False)
    ply = plyfile.PlyData.read(str(tmp_path / "out" / "sheet-0.ply"))
    assert {e.name for e in ply.elements} == {"vertex", "edge"}


@pytest.mark.slow
def test_thickness_map_beats_m3c2_on_the_bowl():
    """On the same split and at the same points, |T1 − T0| is at least as accurate as M3C2."""
    from mmcsa_sym.bench.m3c2 import m3c2_thickness

    wall = walls.bowl(seed=13)
    est = _fit(wall)
    refs = est.references_
    r = float(np.median(est.radius_))
    below = wall.below_rim(refs, r)
    true = wall.true_thickness(refs[below])
    ours = (est.thickness_[below, 0] - true) / true
    m3c2 = m3c2_thickness(wall.points[est.labels_ == 0], wall.points[est.labels_ == 1],
                          refs[below], normals=est.normals_[below], cyl_radius=0.5 * r,
                          max_distance=5 * wall.thickness)
    theirs = (np.abs(m3c2["distance"]) - true) / true
    assert np.sqrt(np.mean(ours**2)) <= np.sqrt(np.nanmean(theirs**2))
    assert abs(np.median(ours)) < 0.02


def test_default_mesh_spacing_is_half_the_wall_and_never_far_below_the_references():
    from mmcsa_sym.surfaces import default_spacing

    # References 1.75 slab widths apart, as the surface default puts them (slab 0.03).
    g = np.arange(10) * 0.0525
    refs = np.array([[x, y, 0.0] for x in g for y in g])
    wall = np.full((len(refs), 1), 0.02)
    assert default_spacing(wall, np.full(len(refs), 0.03), refs) == pytest.approx(0.01)
    # Both sheets on one face of a solid thicker than the balls: a "wall" of 0.0005 would ask
    # for 10^4 vertices per reference; a tenth of the reference spacing is the floor.
    refs5 = refs / 0.0525 * 0.5
    thin = np.full((len(refs), 1), 0.0005)
    assert default_spacing(thin, np.full(len(refs), 0.008), refs5) == pytest.approx(0.05)
    assert default_spacing(thin, np.full(len(refs), 0.008)) == pytest.approx(0.00025)
