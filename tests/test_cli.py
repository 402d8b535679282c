"""The command line: every input format, references, outputs that parse back, exit codes."""

from __future__ import annotations

import csv
import json

import numpy as np
import plyfile
import pytest

from mmcsa_sym.bench.datasets import plane_pair, sine_curves
from mmcsa_sym.cli import main
from mmcsa_sym.io import read_points, write_csv, write_ply


@pytest.fixture(scope="module")
def plane_data():
    return plane_pair(n=3000, noise_fraction=0.1, seed=3)


def _write_points(path, pts):
    if path.suffix == ".npy":
        np.save(path, pts)
    elif path.suffix == ".ply":
        write_ply(path, pts)
    elif path.suffix == ".csv":
        write_csv(path, ["x", "y", "z"][: pts.shape[1]], pts)
    else:
        np.savetxt(path, pts)


def _read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


@pytest.mark.parametrize("ext", [".xyz", ".txt", ".pts", ".csv", ".ply", ".npy"])
def test_fit_every_format(tmp_path, plane_data, ext, capsys):
    src = tmp_path / f"cloud{ext}"
    _write_points(src, plane_data.points)
    out = tmp_path / "out"
    code = main(
        [
            "fit",
            str(src),
            "--model",
            "two-planes",
            "--out",
            str(out),
            "--quiet",
            "--references",
            str(_refs(tmp_path, plane_data)),
            "--no-preview",
        ]
    )
    assert code == 0, capsys.readouterr().err
    header, rows = _read_csv(out / "targets.csv")
    assert header == ["reference", "sheet", "x", "y", "z", "success", "thickness", "std"]
    m = len(plane_data.references)
    assert len(rows) == 2 * m
    targets = np.array([[float(v) for v in r[2:5]] for r in rows]).reshape(m, 2, 3)
    ok = np.array([r[5] == "1" for r in rows[::2]])
    assert ok.all()
    # Sheet 0 is the lower one along the oriented normal (+z here), at every reference.
    assert np.all(targets[:, 0, 2] < targets[:, 1, 2])
    assert np.abs(targets[:, 0, 2] - 0.02).max() < 0.1 * plane_data.offset
    lh, lrows = _read_csv(out / "labels.csv")
    assert lh == ["index", "sheet"] and len(lrows) == len(plane_data.points)
    labels = np.array([int(r[1]) for r in lrows])
    assert np.mean(labels == plane_data.side) > 0.97
    for j in range(2):
        # A triangle mesh of the plane z = 0.02 j ... (sheet 0 lowest), denser than the targets.
        ply = plyfile.PlyData.read(str(out / f"sheet-{j}.ply"))
        vertex = ply["vertex"]
        assert {"x", "y", "z", "nx", "ny", "nz", "thickness", "std"} <= {
            p.name for p in vertex.properties}
        assert vertex.count > 4 * m and ply["face"].count > 4 * m
        z = np.asarray(vertex["z"])
        assert np.median(np.abs(z - np.median(targets[:, j, 2]))) < 0.1 * plane_data.offset
        side = read_points(out / f"points-{j}.ply")
        assert len(side) == np.count_nonzero(labels == j)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"]["name"] == "two-planes"
    assert summary["counts"]["references"] == m and summary["counts"]["failed"] == 0
    assert set(summary["run"]["timings"]) == {
        "references",
        "neighbourhoods",
        "local_solve",
        "sheets",
        "meshes",
        "fitting",
    }


def _refs(tmp_path, data):
    path = tmp_path / "refs.xyz"
    np.savetxt(path, data.references)
    return path


def test_fit_2d_with_automatic_references_and_preview(tmp_path, capsys):
    data = sine_curves(n=600, seed=1)
    src = tmp_path / "sine.csv"
    write_csv(src, ["x", "y"], data.points)
    out = tmp_path / "o"
    assert (
        main(
            [
                "fit",
                str(src),
                "--model",
                "two-lines",
                "--out",
                str(out),
                "--quiet",
                "--spacing",
                "0.15",
            ]
        )
        == 0
    )
    header, _rows = _read_csv(out / "targets.csv")
    assert header == ["reference", "sheet", "x", "y", "success", "thickness", "std"]
    for j in (0, 1):
        assert (out / f"sheet-{j}.csv").exists() and (out / f"points-{j}.csv").exists()
    assert (out / "preview.png").stat().st_size > 1000
    assert (out / "thickness.png").stat().st_size > 1000
    assert not list(tmp_path.glob(".o*"))  # no staging folder left behind


def test_models_lists_every_builtin(capsys):
    from mmcsa_sym.spec import builtin_model_names

    assert main(["models"]) == 0
    out = capsys.readouterr().out
    for name in builtin_model_names():
        assert name in out
    assert "n1 n2 n3 xi a_2 b_2 c_2" in out


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["fit", "missing.xyz", "--model", "two-planes"], ["missing.xyz"]),
        (["fit", "{cloud}", "--model", "no-such-model"], ["no-such-model"]),
        (["fit", "{cloud}", "--model", "two-planes", "--workers", "0"], ["--workers"]),
        (["fit", "{cloud}"], ["--model"]),
        (["frobnicate"], ["frobnicate"]),
    ],
)
def test_bad_usage_is_one_line_and_status_2(tmp_path, plane_data, capsys, argv, words):
    cloud = tmp_path / "c.xyz"
    np.savetxt(cloud, plane_data.points[:50])
    argv = [a.replace("{cloud}", str(cloud)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    for w in words:
        assert w in err


def test_2d_points_with_a_surface_model(tmp_path, capsys):
    cloud = tmp_path / "flat.xyz"
    np.savetxt(cloud, np.random.default_rng(0).normal(size=(100, 2)))
    assert main(["fit", str(cloud), "--model", "two-planes", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "expects 3-D points, got 2-D" in err
    assert not (tmp_path / "o").exists()


def test_existing_output_needs_overwrite(tmp_path, plane_data, capsys):
    src = tmp_path / "c.npy"
    np.save(src, plane_data.points)
    out = tmp_path / "out"
    args = [
        "fit",
        str(src),
        "--model",
        "two-planes",
        "--out",
        str(out),
        "--quiet",
        "--no-preview",
        "--references",
        str(_refs(tmp_path, plane_data)),
    ]
    assert main(args) == 0
    before = (out / "targets.csv").read_bytes()
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "targets.csv").read_bytes() == before
    assert main([*args, "--overwrite"]) == 0
    assert (out / "targets.csv").read_bytes() == before  # deterministic
