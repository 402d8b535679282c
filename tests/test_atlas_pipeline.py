"""The atlas inside a whole fit: closed, tubular and folded walls get B-spline patches that
cover each side and lie on it, and write to STEP."""

from __future__ import annotations

import numpy as np
import pytest

from mmcsa_sym import MMCSA
from mmcsa_sym.atlas import SurfacePatch, atlas_distance
from mmcsa_sym.bench import walls

WALLS = [
    pytest.param(lambda: walls.sphere_shell(n=16000, radius=0.3, d=0.03, noise=0.1, seed=31),
                 id="sphere-shell"),
    pytest.param(lambda: walls.tube(n=16000, radius=0.3, length=1.0, d=0.03, noise=0.1, seed=32),
                 id="tube"),
    pytest.param(lambda: walls.bowl(n=20000, radius=0.4, d=0.03, noise=0.1, seed=33),
                 id="bowl"),
]


@pytest.mark.slow
@pytest.mark.parametrize("make", WALLS)
def test_every_side_of_a_folded_wall_gets_an_atlas(make, tmp_path):
    wall = make()
    est = MMCSA("two-paraboloids").fit(wall.points)
    h = est.mesh_spacing_
    for sh in est.sheets_:
        assert sh.fit_error is None and len(sh.patches) > 1
        assert all(isinstance(p, SurfacePatch) for p in sh.patches)
        # Every patch follows its own chart (a FITPACK spline that followed nothing, heights of
        # 600 on this 0.6-wide shell, used to pass every other check here: 3.8e8).
        assert max(p.mesh_deviation for p in sh.patches) <= 5 * h
        truth = wall.sample_side(sh.index, 4000, seed=sh.index)
        cover = np.mean(atlas_distance(sh.patches, truth) <= 1.5 * h)
        assert cover >= 0.95, (sh.index, cover)
        on = np.concatenate([p.surface(*p.surface._dense[0].T) for p in sh.patches])
        assert np.median(wall.distance(on, sh.index)) <= 0.3 * wall.noise
    pytest.importorskip("OCP", reason="the cad extra (cadquery-ocp) is not installed")
    from mmcsa_sym.io.step import read_step_faces

    files = est.write_step(tmp_path / "cad")
    for sh, path in zip(est.sheets_, files, strict=True):
        surfaces, _ = read_step_faces(path)
        assert len(surfaces) == len(sh.patches) and all(ok for _, ok in surfaces)
