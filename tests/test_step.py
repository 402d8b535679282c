"""STEP files of B-spline atlases, read back with the same OpenCASCADE binding."""

from __future__ import annotations

import numpy as np
import pytest
from atlas_shapes import sphere, tube

from mmcsa_sym.atlas import fit_curve_atlas, fit_surface_atlas
from mmcsa_sym.errors import InputError
from mmcsa_sym.io import step

OCP = pytest.importorskip("OCP", reason="the cad extra (cadquery-ocp) is not installed")


@pytest.fixture(scope="module")
def sphere_patches():
    shape = sphere(1.0, 0.15)
    rng = np.random.default_rng(3)
    pts, nrm = shape.sample(rng, 2 * len(shape.vertices))
    targets = pts + 0.01 * rng.normal(size=(len(pts), 1)) * nrm
    return fit_surface_atlas(shape.vertices, shape.faces, shape.normals, targets=targets)


def _xyz(p):
    return [p.X(), p.Y(), p.Z()]


def test_every_face_is_a_bspline_matching_its_patch(tmp_path, sphere_patches, rng):
    path = step.write_step(tmp_path / "sheet-0.step", sphere_patches)
    surfaces, curves = step.read_step_faces(path)
    assert len(surfaces) == len(sphere_patches) and not curves
    assert all(is_bspline for _, is_bspline in surfaces)
    for (surface, _), patch in zip(surfaces, sphere_patches, strict=True):
        # Sample where the patch is used (its supported nodes) and anywhere in its box.
        uv = patch.surface._dense[0]
        b = patch.surface.bounds
        a = np.r_[b[0] + uv[::7, 0] * (b[1] - b[0]), rng.uniform(b[0], b[1], 50)]
        c = np.r_[b[2] + uv[::7, 1] * (b[3] - b[2]), rng.uniform(b[2], b[3], 50)]
        theirs = np.array([_xyz(surface.Value(float(x), float(y)))
                           for x, y in zip(a, c, strict=True)])
        ours = patch.surface._world(a, c)
        assert np.abs(theirs - ours).max() <= 1e-6 * patch.size


def _mesh_area(vertices, faces, keep):
    f = faces[np.isin(faces, keep).all(axis=1)]
    a, b, c = (vertices[f[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()


def test_faces_are_valid_and_trimmed_to_their_charts(sphere_patches):
    ocp = step._ocp()
    shape = step.step_shape(sphere_patches)
    assert ocp.BRepCheck.BRepCheck_Analyzer(shape).IsValid()
    areas = []
    exp = ocp.TopExp.TopExp_Explorer(shape, ocp.TopAbs.TopAbs_FACE)
    while exp.More():
        props = ocp.GProp.GProp_GProps()
        ocp.BRepGProp.BRepGProp.SurfaceProperties_s(exp.Current(), props)
        areas.append(props.Mass())
        exp.Next()
    untrimmed = []
    for p in sphere_patches:
        face = step._face(ocp, p, 0)
        surface = ocp.BRep.BRep_Tool.Surface_s(face)
        whole = ocp.BRepBuilderAPI.BRepBuilderAPI_MakeFace(surface, 1e-9).Face()
        props = ocp.GProp.GProp_GProps()
        ocp.BRepGProp.BRepGProp.SurfaceProperties_s(whole, props)
        untrimmed.append(props.Mass())
    mesh = sphere(1.0, 0.15)
    chart = np.array([_mesh_area(mesh.vertices, mesh.faces, p.vertices) for p in sphere_patches])
    ratio = np.array(areas) / chart
    # The face is the chart's footprint with its overhang of about half a spacing; the
    # untrimmed parameter box would be larger than both.
    assert (ratio > 0.95).all() and (ratio < 1.4).all(), ratio
    assert (np.array(areas) < 0.92 * np.array(untrimmed)).all()


def test_curves_round_trip_periodic_and_open(tmp_path):
    theta = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    closed = fit_curve_atlas(np.c_[np.cos(theta), np.sin(theta), 0.2 * np.sin(3 * theta)], True)
    x = np.linspace(0, 3, 60)
    open_ = fit_curve_atlas(np.c_[x, np.sin(x)], False)  # a plane curve, written at z = 0
    path = step.write_step(tmp_path / "curves.step", closed + open_)
    surfaces, curves = step.read_step_faces(path)
    assert not surfaces and len(curves) == 2 and all(ok for _, ok in curves)
    assert curves[0][0].IsPeriodic() and not curves[1][0].IsPeriodic()
    u = np.linspace(0, 1, 41)
    for (curve, _), patch in zip(curves, closed + open_, strict=True):
        theirs = np.array([_xyz(curve.Value(float(t))) for t in u])
        ours = patch.evaluate(u)
        ours = np.c_[ours, np.zeros((len(u), 3 - ours.shape[1]))]
        assert np.abs(theirs - ours).max() <= 1e-6 * patch.size


def test_units_label_the_numbers_without_scaling(tmp_path):
    shape = tube(spacing=0.25)
    patches = fit_surface_atlas(shape.vertices, shape.faces, shape.normals)
    path = step.write_step(tmp_path / "m.step", patches, unit="m")
    text = path.read_text()
    assert "SI_UNIT($,.METRE.)" in text and ".MILLI." not in text
    surfaces, _ = step.read_step_faces(path, unit="M")
    p, (surface, _) = patches[0], surfaces[0]
    b = p.surface.bounds
    centre = np.array([(b[0] + b[1]) / 2, (b[2] + b[3]) / 2])
    np.testing.assert_allclose(_xyz(surface.Value(*map(float, centre))),
                               p.surface._world(centre[:1], centre[1:])[0], atol=1e-9)
    with pytest.raises(InputError, match="unit"):
        step.write_step(tmp_path / "x.step", patches, unit="cubit")


def test_write_is_atomic(tmp_path, sphere_patches):
    path = tmp_path / "sheet-0.step"
    path.write_text("old")
    with pytest.raises(InputError, match="no patches"):
        step.write_step(path, [])
    with pytest.raises(InputError, match="patch 1"):
        step.write_step(path, [sphere_patches[0], object()])
    assert path.read_text() == "old"
    step.write_step(path, sphere_patches[:2])
    assert path.read_text().startswith("ISO-10303-21;")
    assert sorted(q.name for q in tmp_path.iterdir()) == ["sheet-0.step"]  # no leftovers
