"""Determinism (issue 6, part 6): the same input and options give byte-identical outputs.

``targets.csv``, ``labels.csv``, the sheet files and ``summary.json`` (apart from its "run"
section: timings, workers, executor) must not depend on the number of worker processes, nor
differ from one run to the next. The work is split into chunks of reference points, so with
``--workers 2`` the local solves run in 8 chunks on two spawned processes.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from mmcsa_sym.bench.datasets import plane_pair, sine_curves
from mmcsa_sym.cli import main
from mmcsa_sym.io import write_csv

CASES = {
    # automatic references: their choice is part of what must not change
    "surface": ("two-planes", ".npy", ["sheet-0.ply", "sheet-1.ply", "points-0.ply",
                                       "points-1.ply"]),
    "curve": ("two-lines", ".csv", ["sheet-0.csv", "sheet-1.csv", "points-0.csv",
                                    "points-1.csv"]),
}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("determinism")
    surface = plane_pair(n=700, noise_fraction=0.2, seed=21).points
    np.save(root / "surface.npy", surface)
    curve = sine_curves(n=400, seed=22).points
    write_csv(root / "curve.csv", ["x", "y"], curve)
    return root


def _run(root, case: str, out, *extra: str) -> dict[str, bytes]:
    model, ext, _ = CASES[case]
    code = main(["fit", str(root / f"{case}{ext}"), "--model", model, "--out", str(out),
                 "--quiet", "--no-preview", *extra])  # fmt: skip
    assert code == 0
    return {p.name: p.read_bytes() for p in sorted(out.iterdir())}


def _without_run(summary: bytes) -> dict:
    doc = json.loads(summary)
    assert set(doc["run"]) >= {"timings", "n_jobs"}
    del doc["run"]
    return doc


@pytest.mark.parametrize("case", list(CASES))
def test_outputs_do_not_depend_on_the_workers(tmp_path, inputs, case):
    one = _run(inputs, case, tmp_path / "w1", "--workers", "1")
    again = _run(inputs, case, tmp_path / "w1-again", "--workers", "1")
    two = _run(inputs, case, tmp_path / "w2", "--workers", "2")
    sheets = CASES[case][2]
    assert set(one) == {"targets.csv", "labels.csv", "summary.json", *sheets}
    assert set(two) == set(one) == set(again)
    for name in ["targets.csv", "labels.csv", *sheets]:
        assert two[name] == one[name], name
        assert again[name] == one[name], name
    assert _without_run(two["summary.json"]) == _without_run(one["summary.json"])
    assert _without_run(again["summary.json"]) == _without_run(one["summary.json"])
    assert json.loads(two["summary.json"])["run"]["n_jobs"] == 2
    # Not vacuous: the run solved many reference points, over several chunks.
    summary = json.loads(one["summary.json"])
    assert summary["counts"]["references"] >= 16
    assert summary["counts"]["succeeded"] >= 0.9 * summary["counts"]["references"]
