"""Print the measured tolerances of docs/cad.md (the test cases of tests/test_atlas.py).

Run from the repository root: ``python docs/atlas_tolerances.py`` (about two minutes).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_atlas import (
    CASES,
    SIGMA,
    _noisy_targets,
    _overlap_gaps,
    _patch_samples,
)

from mmcsa_sym.atlas import atlas_distance, fit_surface_atlas


def main() -> None:
    for case in CASES:
        name, build, per_vertex = case.values
        rng = np.random.default_rng(7)  # the tests' seed
        shape = build()
        targets = _noisy_targets(shape, rng, per_vertex)
        t0 = time.perf_counter()
        patches = fit_surface_atlas(shape.vertices, shape.faces, shape.normals, targets=targets)
        seconds = time.perf_counter() - t0
        truth, _ = shape.sample(rng, 5000)
        cover = np.mean(atlas_distance(patches, truth) <= 1.5 * shape.spacing)
        median = np.median(shape.distance(_patch_samples(patches))) / SIGMA
        gaps = _overlap_gaps(patches, shape.vertices) / SIGMA
        print(f"{name}: {len(shape.vertices)} vertices, {len(targets)} targets, "
              f"{len(patches)} patches, {seconds:.1f} s; coverage {cover:.3f}; "
              f"median {median:.3f} sigma; overlap median {np.median(gaps):.2f}, "
              f"p95 {np.percentile(gaps, 95):.2f}, max {gaps.max():.2f} sigma; "
              f"tilt {max(p.tilt for p in patches):.1f} deg", flush=True)


if __name__ == "__main__":
    main()
