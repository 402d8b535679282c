"""Writers by extension (issue 13): every registered writer reads back, and fit --mesh-format."""

from __future__ import annotations

import numpy as np
import plyfile
import pytest

from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.cli import main
from mmcsa_sym.io import (
    LOADERS,
    MESH_WRITERS,
    POINT_WRITERS,
    load_points,
    write_mesh,
    write_points,
)
from mmcsa_sym.io.writers import POINT_DIMS


def _read_obj(path):
    v, vn, f, lines = [], [], [], []
    for line in path.read_text().splitlines():
        tag, *rest = line.split()
        if tag == "v":
            v.append([float(x) for x in rest])
        elif tag == "vn":
            vn.append([float(x) for x in rest])
        elif tag == "f":
            f.append([int(x.split("/")[0]) - 1 for x in rest])
        elif tag == "l":
            lines.append([int(x) - 1 for x in rest])
    return np.array(v), np.array(vn), np.array(f, dtype=int), np.array(lines, dtype=int)


def _cloud(d, n=57, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, d)) * [1e-3, 10.0, 3e4][:d]
    return pts, {"nx": rng.normal(size=n), "distance": rng.normal(size=n)}


@pytest.mark.parametrize("ext", sorted(POINT_WRITERS))
@pytest.mark.parametrize("d", [2, 3])
def test_every_point_writer_reads_back_exactly(tmp_path, ext, d):
    pts, props = _cloud(d)
    path = tmp_path / f"p{ext}"
    if d not in POINT_DIMS[ext]:
        with pytest.raises(ValueError, match=ext):
            write_points(path, pts, props)
        assert not path.exists()
        return
    assert ext in LOADERS
    if ext == ".xyz" and d == 2:
        # Extra columns after 2-D coordinates would read back as z: refused.
        with pytest.raises(ValueError, match="2-D"):
            write_points(path, pts, props)
        props = None
    write_points(path, pts, props)
    back = load_points(path).points
    np.testing.assert_array_equal(back, pts)


def test_unknown_extension_names_the_supported_ones(tmp_path):
    pts, _ = _cloud(3)
    with pytest.raises(ValueError, match=r"\.stl.*supported: \.csv, \.ply, \.xyz"):
        write_points(tmp_path / "p.stl", pts)
    with pytest.raises(ValueError, match=r"supported: \.obj, \.ply"):
        write_mesh(tmp_path / "m.stl", pts)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("ext", sorted(MESH_WRITERS))
@pytest.mark.parametrize("cells", ["faces", "edges"])
def test_every_mesh_writer_reads_back(tmp_path, ext, cells):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(40, 3))
    nrm = rng.normal(size=(40, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    c = rng.integers(0, 40, size=(25, 3 if cells == "faces" else 2))
    props = {"nx": nrm[:, 0], "ny": nrm[:, 1], "nz": nrm[:, 2], "thickness": rng.random(40)}
    path = tmp_path / f"m{ext}"
    write_mesh(path, v, properties=props, **{cells: c})
    if ext == ".ply":
        ply = plyfile.PlyData.read(str(path))
        vert = ply["vertex"]
        np.testing.assert_array_equal(np.column_stack([vert["x"], vert["y"], vert["z"]]), v)
        np.testing.assert_allclose(vert["thickness"], props["thickness"], rtol=1e-7)
        if cells == "faces":
            np.testing.assert_array_equal(np.vstack(ply["face"]["vertex_indices"]), c)
        else:
            np.testing.assert_array_equal(
                np.column_stack([ply["edge"]["vertex1"], ply["edge"]["vertex2"]]), c)
    else:
        bv, bn, bf, bl = _read_obj(path)
        np.testing.assert_array_equal(bv, v)
        np.testing.assert_allclose(bn, nrm, atol=1e-8)
        np.testing.assert_array_equal(bf if cells == "faces" else bl, c)


def test_fit_writes_the_sheets_in_the_chosen_mesh_format(tmp_path, capsys):
    ds = plane_pair(n=2500, noise_fraction=0.1, seed=5)
    src = tmp_path / "cloud.npy"
    np.save(src, ds.points)
    outs = {}
    for fmt in ("ply", "obj"):
        out = tmp_path / fmt
        code = main(["fit", str(src), "--model", "two-planes", "--out", str(out), "--quiet",
                     "--no-preview", "--mesh-format", fmt])
        assert code == 0, capsys.readouterr().err
        outs[fmt] = out
    for j in (0, 1):
        ply = plyfile.PlyData.read(str(outs["ply"] / f"sheet-{j}.ply"))
        v = np.column_stack([ply["vertex"][c] for c in "xyz"])
        f = np.vstack(ply["face"]["vertex_indices"])
        bv, bn, bf, _ = _read_obj(outs["obj"] / f"sheet-{j}.obj")
        np.testing.assert_array_equal(bv, v)
        np.testing.assert_array_equal(bf, f)
        assert len(bf) > 100
        np.testing.assert_allclose(np.linalg.norm(bn, axis=1), 1.0, atol=1e-6)
        # The labelled points stay PLY, which carries their distances.
        assert (outs["obj"] / f"points-{j}.ply").exists()
    assert not list(outs["obj"].glob("sheet-*.ply"))


def test_fit_refuses_an_unknown_mesh_format(tmp_path, capsys):
    src = tmp_path / "cloud.npy"
    np.save(src, plane_pair(n=500, seed=1).points)
    code = main(["fit", str(src), "--model", "two-planes", "--out", str(tmp_path / "o"),
                 "--mesh-format", "stl"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--mesh-format" in err and "'obj'" in err
    assert not (tmp_path / "o").exists()
