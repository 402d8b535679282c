"""A local model with fewer points on a sheet than the sheet's free parameters is a failure."""

from __future__ import annotations

import numpy as np
import pytest

from mmcsa_sym.estimator import MMCSA
from mmcsa_sym.solver import STATUS_MESSAGES, LocalSolver


def _two_planes(rng, n: int, on_second: int) -> np.ndarray:
    xy = rng.uniform(-1, 1, (n, 2))
    z = np.where(np.arange(n) < on_second, 0.1, 0.0)
    return np.column_stack([xy, z])


def test_free_parameters_per_sheet():
    # Anchored plane: the normal (2) and xi; second plane: a, b, c.
    assert LocalSolver("two-planes").sheet_parameters().tolist() == [3, 3]
    assert LocalSolver("two-lines").sheet_parameters().tolist() == [2, 2]
    assert LocalSolver("line-parabola").sheet_parameters().tolist() == [2, 3]


def test_twenty_points_split_two_and_eighteen_fail_with_their_own_status(rng):
    # Before: "success" on every reference, two points fitted exactly by a whole plane.
    est = MMCSA("two-planes", progress=False).fit(_two_planes(rng, 20, on_second=2))
    assert not est.success_.any()
    assert set(est.status_.tolist()) == {10}
    assert all("2 points for 3 parameters" in m for m in est.messages_)
    summary = est.summary()
    assert summary["statuses"] == {STATUS_MESSAGES[10]: len(est.success_)}


def test_three_points_on_the_second_sheet_are_enough(rng):
    pts = _two_planes(rng, 20, on_second=3)
    est = MMCSA("two-planes", progress=False).fit(pts)
    assert est.success_.all()
    # Exact recovery: the targets lie on the two planes the points were drawn on.
    heights = np.sort(est.targets_[:, :, 2], axis=1)
    np.testing.assert_allclose(heights, np.tile([0.0, 0.1], (len(heights), 1)), atol=1e-6)


@pytest.mark.parametrize("solver", ["ipopt", "batch"])
def test_both_solvers_apply_the_check(rng, solver):
    est = MMCSA("two-planes", solver=solver, progress=False, refine=0)
    est.fit(_two_planes(rng, 20, on_second=2))
    assert set(est.status_.tolist()) == {10}
