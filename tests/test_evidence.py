"""The evidence for a wall behind a fixed two-sheet fit (mmcsa_sym.evidence)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from mmcsa_sym import MMCSA
from mmcsa_sym.bench.datasets import plane_pair, single_sheet
from mmcsa_sym.estimator import ThicknessWarning
from mmcsa_sym.evidence import (
    EVIDENCE_SAMPLE,
    NOT_DISTINCT_SHARE,
    ONE_SHEET_SHARE,
    sample_rows,
)


def _fit(points, model="two-paraboloids"):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = MMCSA(model, mesh=False, fit_sheets=False).fit(points)
    return est, [w for w in caught if "looks like one face" in str(w.message)]


@pytest.mark.parametrize("noise", [0.225, 0.35])
def test_a_noisy_wall_is_a_wall(noise):
    ds = plane_pair(n=4000, noise_fraction=noise, seed=3)
    est, warned = _fit(ds.points)
    ev = est.wall_evidence_
    assert not warned and not ev.unresolved
    assert ev.not_distinct_share < NOT_DISTINCT_SHARE
    assert np.median(est.thickness_) == pytest.approx(0.02, rel=0.1)
    if noise == 0.35:
        # Balls of a few hundred points cannot pay for a second sheet whose sides overlap
        # this much: the BIC alone would call this real wall one face.
        assert ev.one_sheet_share > ONE_SHEET_SHARE
    else:
        assert ev.one_sheet_share < 0.25
    assert est.summary()["wall_evidence"] == ev.summary()


def test_a_clean_curved_pair_is_a_wall():
    # Where a side has too few points for a paraboloid's jet, its lower-degree jet misfits the
    # curvature and the ball reads "not distinct" (a fifth of them here); the BIC is clear.
    from mmcsa_sym.bench.datasets import DATASETS

    ds = DATASETS["elliptic-paraboloid"](n=3000, seed=0)
    est, warned = _fit(ds.points)
    ev = est.wall_evidence_
    assert not warned and not ev.unresolved and len(ev.rows) > 50
    assert ev.one_sheet_share < 0.05 and ev.not_distinct_share < NOT_DISTINCT_SHARE


def test_the_airfoil_of_a_ct_blade_is_a_wall():
    # tests/data/README.md: a clean wall 1-2.5 thick. A third of its balls' sheets are not
    # distinct modes of the heights, which alone would call it one face.
    from pathlib import Path

    pts = np.load(Path(__file__).parent / "data" / "turbineblade-airfoil.npz")["points"]
    est, warned = _fit(pts.astype(float))
    ev = est.wall_evidence_
    assert not warned and not ev.unresolved
    assert ev.one_sheet_share < 0.2 and ev.not_distinct_share > NOT_DISTINCT_SHARE


@pytest.mark.parametrize("model", ["two-planes", "two-paraboloids"])
def test_one_noisy_face_split_into_two_sheets_warns(model):
    ds = single_sheet(n=6000, noise=0.005, seed=2)
    est, warned = _fit(ds.points, model)
    ev = est.wall_evidence_
    assert ev.unresolved and len(warned) == 1
    assert ev.one_sheet_share > 0.85 and ev.not_distinct_share > 0.35
    assert warned[0].category is ThicknessWarning
    assert "measures its noise, not a wall" in str(warned[0].message)
    assert est.summary()["wall_evidence"]["unresolved"] is True


def test_a_one_sheet_model_is_not_weighed():
    # Nor is auto, which chooses the number of sheets itself (selection_ is set there).
    ds = plane_pair(n=800, noise_fraction=0.1, grid=3, seed=1)
    est = MMCSA("mpa-surface", mesh=False, fit_sheets=False).fit(ds.points)
    assert est.wall_evidence_ is None and est.summary()["wall_evidence"] is None


def test_sample_rows_spreads_a_fixed_number_over_the_valid_rows():
    valid = np.arange(1000) % 3 != 0
    rows = sample_rows(valid)
    assert len(rows) == EVIDENCE_SAMPLE and valid[rows].all()
    assert rows[0] == np.flatnonzero(valid)[0] and rows[-1] == np.flatnonzero(valid)[-1]
    assert np.all(np.diff(rows) > 0)
    np.testing.assert_array_equal(sample_rows(valid[:30]), np.flatnonzero(valid[:30]))
