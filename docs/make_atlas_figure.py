"""Make docs/atlas-bowl.png: the B-spline atlas of both sides of a bowl whose rim folds over.

Run from the repository root: ``python docs/make_atlas_figure.py``. The two sides of the wall are
the exact meshes of the test suite's bowl (tests/atlas_shapes.py), fitted to noisy samples of
uneven density (sigma = 0.01; three samples per mesh vertex inside, one outside).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from atlas_shapes import bowl  # noqa: E402

from mmcsa_sym.atlas import fit_surface_atlas  # noqa: E402
from mmcsa_sym.plotting import plot_atlas  # noqa: E402


def main() -> None:
    rng = np.random.default_rng(1)
    sheets = []
    for shape, per_vertex in [(bowl(0.08), 3), (bowl(0.08, 0.05), 1)]:
        pts, nrm = shape.sample(rng, per_vertex * len(shape.vertices))
        targets = pts + 0.01 * rng.normal(size=(len(pts), 1)) * nrm
        patches = fit_surface_atlas(shape.vertices, shape.faces, shape.normals, targets=targets)
        sheets.append((shape.vertices, shape.faces, patches))
    plot_atlas(sheets, ROOT / "docs" / "atlas-bowl.png",
               title="Bowl with a folded rim: B-spline atlas of the inner (0) and outer (1) side,"
                     " cut open at y = 0")


if __name__ == "__main__":
    main()
