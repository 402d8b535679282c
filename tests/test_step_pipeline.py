"""STEP output of whole fits: MMCSA.write_step and ``mmcsa-sym fit --step``."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from mmcsa_sym import MMCSA
from mmcsa_sym.atlas import sheet_patches
from mmcsa_sym.bench import datasets as D
from mmcsa_sym.cli import main
from mmcsa_sym.io import step

# Every built-in surface model on an example it is meant for.
EXAMPLES = [
    ("two-planes", lambda: D.plane_pair(n=3000, noise_fraction=0.1, seed=21)),
    ("two-paraboloids", lambda: D.elliptic_paraboloid_pair(n=3000, noise_fraction=0.1, seed=22)),
    ("plane-paraboloid", lambda: D.plane_pair(n=3000, noise_fraction=0.1, seed=23)),
    ("mpa-surface", lambda: D.single_sheet(n=3000, seed=24)),
]


def _needs_cad():
    pytest.importorskip("OCP", reason="the cad extra (cadquery-ocp) is not installed")


@pytest.mark.parametrize(("model", "make"), EXAMPLES, ids=[m for m, _ in EXAMPLES])
def test_every_builtin_surface_model_writes_bspline_step(tmp_path, model, make):
    _needs_cad()
    data = make()
    est = MMCSA(model).fit(data.points)
    files = est.write_step(tmp_path / "cad")
    assert [f.name for f in files] == [f"sheet-{j}.step" for j in range(len(est.sheets_))]
    for j, path in enumerate(files):
        surfaces, curves = step.read_step_faces(path)
        patches = sheet_patches(est.sheets_[j])
        assert len(surfaces) == len(patches) and not curves
        assert all(is_bspline for _, is_bspline in surfaces)
        for (surface, _), patch in zip(surfaces, patches, strict=True):
            b = patch.surface.bounds
            a, c = np.linspace(b[0], b[1], 9), np.linspace(b[2], b[3], 9)
            theirs = np.array([[surface.Value(float(x), float(y)).Coord(k) for k in (1, 2, 3)]
                               for x, y in zip(a, c, strict=True)])
            assert np.abs(theirs - patch.surface._world(a, c)).max() <= 1e-6 * patch.size


def test_cli_fit_step_writes_one_file_per_sheet(tmp_path):
    _needs_cad()
    data = D.plane_pair(n=3000, noise_fraction=0.1, seed=3)
    src = tmp_path / "cloud.npy"
    np.save(src, data.points)
    out = tmp_path / "out"
    code = main(["fit", str(src), "--model", "two-planes", "--out", str(out), "--step",
                 "--step-unit", "m", "--no-preview", "--quiet"])
    assert code == 0
    for j in range(2):
        path = out / f"sheet-{j}.step"
        assert "SI_UNIT($,.METRE.)" in path.read_text()
        surfaces, _ = step.read_step_faces(path, unit="M")
        assert len(surfaces) == 1 and surfaces[0][1]


def test_cli_step_without_the_extra_exits_2_with_one_line(tmp_path):
    # A stand-in OCP package that fails to import, first on the path: as if not installed.
    fake = tmp_path / "fake"
    (fake / "OCP").mkdir(parents=True)
    (fake / "OCP" / "__init__.py").write_text("raise ImportError('No module named OCP')\n")
    src = tmp_path / "cloud.npy"
    np.save(src, D.plane_pair(n=500, noise_fraction=0.1, seed=3).points)
    out = tmp_path / "out"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(fake), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-m", "mmcsa_sym.cli", "fit", str(src), "--model", "two-planes",
         "--out", str(out), "--step"],
        capture_output=True, text=True, env=env, timeout=120, check=False,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and 'pip install "mmcsa_sym[cad]"' in lines[0], proc.stderr
    assert not out.exists()  # checked before the fit: nothing written


def test_write_step_without_the_extra_raises_before_writing(tmp_path, monkeypatch):
    data = D.plane_pair(n=1500, noise_fraction=0.1, seed=5)
    est = MMCSA("two-planes").fit(data.points)
    monkeypatch.setitem(sys.modules, "OCP", None)  # "import OCP..." now raises ImportError
    monkeypatch.setitem(sys.modules, "OCP.OCP", None)
    with pytest.raises(step.CadUnavailableError, match=r'pip install "mmcsa_sym\[cad\]"'):
        est.write_step(tmp_path / "cad")
    assert not step.cad_available()
    assert not (tmp_path / "cad").exists()
