"""The reproduction report: baselines and scores against known truth, the quick run, the tables."""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mmcsa_sym.bench.datasets import plane_pair, sphere_pair
from mmcsa_sym.bench.reproduce.baselines import boundary_targets, cluster_targets, kmeans_1d
from mmcsa_sym.bench.reproduce.experiments import (
    EXPERIMENTS,
    FULL,
    TABLE_EXPERIMENTS,
    Runner,
    outward_errors,
    score,
    wall_offset,
)

REPORT = Path(__file__).resolve().parents[1] / "reports" / "paper"
TABLE_ROWS = [e.row for e in TABLE_EXPERIMENTS]


def _err_stats(obj):
    """Every summary stored under an "err" key of a JSON tree."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k == "err" and isinstance(v, dict):
                yield v
            else:
                yield from _err_stats(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _err_stats(v)


def _numbers(obj):
    """Every int/float in a JSON tree (bools excluded)."""
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _numbers(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _numbers(v)
    elif isinstance(obj, int | float) and not isinstance(obj, bool):
        yield obj


# --------------------------------------------------------------------------- baselines and scores


def test_kmeans_1d_splits_two_groups(rng):
    h = np.concatenate([rng.normal(-1.0, 0.1, 300), rng.normal(1.0, 0.1, 200)])
    labels = kmeans_1d(h, 2)
    assert np.array_equal(labels, (h > 0).astype(int))


@pytest.mark.parametrize("fn", [boundary_targets, cluster_targets])
def test_baselines_on_clean_planes(fn):
    ds = plane_pair(n=4000, grid=4, seed=3)
    targets, normals = fn(ds.points, ds.references, 0.08)
    assert targets.shape == (16, 2, 3)
    assert np.all(np.isfinite(targets))
    # Sheet 0 is the lower one along the oriented normals.
    assert np.all(np.einsum("id,id->i", targets[:, 1] - targets[:, 0], normals) > 0)
    err = score(targets, np.ones(16, dtype=bool), [], ds)["err"]
    if fn is cluster_targets:
        # Each cluster is one exact plane, whatever the tilt of the normal line.
        assert err < 1e-12
    else:
        # The envelope is exact up to the tilt of the sampled PCA normal times the ball's
        # radius (about 1e-2 rad x 0.08 here); it must not be near the clean sheets' offset.
        assert err < 0.1 * ds.offset


def test_boundary_envelope_is_biased_outward_by_noise_cluster_is_not():
    # Noise std 0.225 d: the 1 % / 99 % envelope sits about 2 std outside each sheet, while
    # the cluster split's plane fits stay within a few hundredths of d.
    ds = plane_pair(n=8000, grid=4, noise_fraction=0.225, seed=4)
    tb, _ = boundary_targets(ds.points, ds.references, 0.1)
    tc, _ = cluster_targets(ds.points, ds.references, 0.1)
    sigma = 0.225
    assert np.mean(outward_errors(ds, tb)) > 1.5 * sigma
    assert abs(np.mean(outward_errors(ds, tc))) < 0.1 * sigma


def test_score_of_one_middle_sheet_counts_both_true_sheets():
    # A single target on the middle plane is d/2 from each true sheet: err = sqrt(2) d / 2.
    ds = plane_pair(n=500, grid=4, seed=0)
    sc = score(ds.references[:, None, :], np.ones(16, dtype=bool), [], ds)
    assert sc["err"] == pytest.approx(np.sqrt(2) * ds.offset / 2, rel=1e-12)
    assert sc["rms"] == pytest.approx([ds.offset / 2] * 2, rel=1e-12)


def test_wall_offset_of_the_true_sheets():
    ds = sphere_pair(n=500, grid=4, seed=0)
    for j in range(2):
        o = wall_offset(ds, ds.points[ds.side == j])
        assert np.allclose(o, j - 0.5, atol=1e-9)


# --------------------------------------------------------------------------- the tables


def test_clean_plane_row_of_table_1_is_below_1e8():
    # The full protocol (20,000 points per sheet, 64 grid references), one seed: two exact
    # planes must come out to solver precision, with either objective.
    exp = TABLE_EXPERIMENTS[0]
    assert exp.row == "Plane (clean data)"
    res = Runner(replace(FULL, seeds=(0,))).experiment(exp)
    for variant in ("paper", "ours"):
        assert res[variant]["solved"] == [64]
        assert res[variant]["err"]["mean"] < 1e-8


def test_committed_report_tables():
    results = json.loads((REPORT / "results.json").read_text())
    assert results["protocol"]["name"] == "full"
    assert len(results["protocol"]["seeds"]) >= 5
    plane = results["experiments"]["fig09-plane-clean"]
    assert plane["ours"]["err"]["max"] < 1e-8
    assert plane["paper"]["err"]["max"] < 1e-8
    readme = (REPORT / "README.md").read_text()
    for row in TABLE_ROWS:
        assert row in readme
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", readme):
        assert (REPORT / link).is_file(), link


# --------------------------------------------------------------------------- the quick run


@pytest.mark.slow
def test_quick_reproduce_writes_a_complete_report(tmp_path):
    from mmcsa_sym.bench.reproduce import reproduce

    out = tmp_path / "paper"
    results = reproduce(out, quick=True, verbose=False)
    readme = (out / "README.md").read_text()
    assert "## Table 1" in readme and "## Table 2" in readme
    for row in TABLE_ROWS:
        assert re.search(rf"^\| {re.escape(row)} \| ", readme, re.M), row
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", readme)
    assert len(links) == len(EXPERIMENTS) + 2  # one per experiment, Fig. 19, the sweeps
    for link in links:
        assert (out / link).is_file() and (out / link).stat().st_size > 1000, link
    data = json.loads((out / "results.json").read_text())
    assert data["protocol"]["name"] == "quick"
    numbers = list(_numbers(data))
    assert numbers and all(math.isfinite(v) for v in numbers)
    # Non-finite values would be written as null: every err of every section must be a number.
    stats = list(_err_stats(data))
    assert len(stats) > 2 * len(EXPERIMENTS)
    assert all(isinstance(st["mean"], float) and math.isfinite(st["mean"]) for st in stats)
    assert data["experiments"]["fig09-plane-clean"]["ours"]["err"]["mean"] < 1e-8
    assert results["runtime"]["fits"] > 0
