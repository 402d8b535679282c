"""Failing local solves (issue 6, part 4).

The fallback chain runs Gauss weights, then inverse-square weights, then the Gauss weights
again from the other side; ``summary.json`` records per reference point the step that
succeeded, or why every step failed. A failing model, even one whose solve raises, never stops
the run: it is a row with ``success=0``.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from mmcsa_sym import MMCSA
from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.cli import main
from mmcsa_sym.io.results import write_fit
from mmcsa_sym.local import STATUS_MESSAGES, Status, registry
from mmcsa_sym.local.ipopt import ipopt_backend

STEPS = ["gauss", "inverse-square", "gauss, other side"]


@pytest.fixture(scope="module")
def data():
    return plane_pair(n=600, noise_fraction=0.1, grid=3, seed=8)


class ForcedSolve:
    """A backend (IPOPT underneath): step j of reference i fails when j < fail[i].

    Registered as solver "forced" for the test; every product solve of a reference point is
    recorded (the refit's solves are not counted).
    """

    def __init__(self, fail: dict[int, int], raise_at: int | None = None) -> None:
        self.fail = fail
        self.raise_at = raise_at
        self.calls: list[int] = []
        self.__name__ = "forced"

    def install(self, monkeypatch) -> None:
        monkeypatch.setitem(registry._BACKENDS, "forced", self)

    def __call__(self, problem):
        res = ipopt_backend(problem)
        if problem.objective != "product":
            return res
        for j, i in enumerate(problem.index.tolist()):
            step = self.calls.count(i)
            self.calls.append(i)
            if i == self.raise_at:
                message = "Error in Function::call for 'solver'\n  boom: forced by the test"
                raise RuntimeError(message)
            if step < self.fail.get(i, 0):
                res.success[j] = False
                res.status[j] = Status.SOLVER_FAILED
                res.message[j] = "IPOPT failed: forced"
        return res


def _run_cli(tmp_path, data, capsys, *extra):
    src = tmp_path / "cloud.npy"
    np.save(src, data.points)
    refs = tmp_path / "refs.xyz"
    np.savetxt(refs, data.references)
    out = tmp_path / "out"
    code = main(["fit", str(src), "--model", "two-planes", "--out", str(out), "--quiet",
                 "--no-preview", "--references", str(refs),
                 "--solver", "forced", *extra])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    return out, json.loads((out / "summary.json").read_text())


def _targets_rows(out):
    with open(out / "targets.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def test_fallback_chain_order_recorded_per_reference(tmp_path, data, monkeypatch, capsys):
    # Reference 0 needs the second step, reference 1 the third, reference 2 fails at all three.
    forced = ForcedSolve({0: 1, 1: 2, 2: 3})
    forced.install(monkeypatch)
    out, summary = _run_cli(tmp_path, data, capsys)
    m = len(data.references)
    # The chain stops at the first success (its order: the failure message below).
    assert [forced.calls.count(i) for i in range(m)] == [2, 3, 3] + [1] * (m - 3)
    steps = [r["step"] for r in summary["references"]]
    assert steps == ["inverse-square", "gauss, other side", None] + ["gauss"] * (m - 3)
    assert [r["reference"] for r in summary["references"]] == list(range(m))
    assert summary["fallback_steps"] == {"gauss": m - 3, "inverse-square": 1,
                                         "gauss, other side": 1}  # fmt: skip
    assert summary["failures"] == [
        {
            "reference": 2,
            "status": 3,
            "message": "gauss: IPOPT failed: forced; inverse-square: IPOPT failed: forced; "
            "gauss, other side: IPOPT failed: forced",
        }
    ]
    assert summary["counts"]["failed"] == 1 and summary["counts"]["succeeded"] == m - 1
    assert summary["statuses"] == {STATUS_MESSAGES[0]: m - 1, STATUS_MESSAGES[3]: 1}
    header, rows = _targets_rows(out)
    assert header == ["reference", "sheet", "x", "y", "z", "success", "thickness", "std"]
    assert [r[5] for r in rows] == ["1"] * 4 + ["0"] * 2 + ["1"] * (2 * m - 6)
    assert rows[4][2:5] == ["nan"] * 3 and rows[5][2:5] == ["nan"] * 3
    # The fallback steps found the planes as the first step does elsewhere.
    ok = [r for r in rows if r[5] == "1"]
    z = np.array([[float(r[4]) for r in ok if r[1] == str(j)] for j in range(2)])
    z = z[np.argsort(z.mean(axis=1))]  # a flat wall's sheet 0 is set by the cloud's moments
    assert np.abs(z[0] - 0.02).max() < 0.15 * data.offset
    assert np.abs(z[1] - 0.04).max() < 0.15 * data.offset


def test_fallback_can_be_switched_off(data, monkeypatch):
    forced = ForcedSolve({0: 1})
    forced.install(monkeypatch)
    est = MMCSA("two-planes", solver="forced", fallback=False, fit_sheets=False).fit(
        data.points, references=data.references
    )
    assert est.fallback_steps_ == ["gauss"]
    assert not est.success_[0] and est.success_[1:].all()
    assert est.messages_[0] == "gauss: IPOPT failed: forced"
    assert forced.calls.count(0) == 1


def test_inverse_square_first_skips_that_step(data, monkeypatch):
    forced = ForcedSolve({0: 3})
    forced.install(monkeypatch)
    est = MMCSA("two-planes", solver="forced", weight="inverse-square", fit_sheets=False).fit(
        data.points, references=data.references
    )
    assert est.fallback_steps_ == ["inverse-square", "inverse-square, other side"]
    assert forced.calls.count(0) == 2
    assert est.messages_[0] == (
        "inverse-square: IPOPT failed: forced; inverse-square, other side: IPOPT failed: forced"
    )


def test_every_solve_stopped_by_max_iter(tmp_path, data):
    # A real failure: one IPOPT iteration cannot reach tol 1e-12 on noisy data.
    est = MMCSA("two-planes", solver="ipopt", nlpsol_opts={"ipopt.max_iter": 1}).fit(
        data.points, references=data.references
    )
    m = len(data.references)
    assert (est.status_ == 2).all() and not est.success_.any()
    reason = STATUS_MESSAGES[2]
    assert est.messages_ == [
        f"gauss: {reason}; inverse-square: {reason}; gauss, other side: {reason}"
    ] * m
    assert np.isnan(est.targets_).all() and (est.labels_ == -1).all()
    # The run still writes its outputs, every row marked as failed.
    files = write_fit(est, tmp_path / "out", preview=False)
    assert {f.name for f in files} == {"targets.csv", "labels.csv", "sheet-0.ply",
                                       "sheet-1.ply", "summary.json"}  # fmt: skip
    _, rows = _targets_rows(tmp_path / "out")
    assert len(rows) == 2 * m and {r[5] for r in rows} == {"0"}
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["counts"]["failed"] == m
    assert summary["statuses"] == {reason: m}
    assert all(r["step"] is None for r in summary["references"])
    assert all(s["fit_error"].startswith("sheet ") for s in summary["sheets"])


def test_a_solve_that_raises_does_not_stop_the_run(tmp_path, data, monkeypatch, capsys):
    forced = ForcedSolve({}, raise_at=3)
    forced.install(monkeypatch)
    out, summary = _run_cli(tmp_path, data, capsys)
    m = len(data.references)
    assert summary["counts"]["succeeded"] == m - 1
    (failure,) = summary["failures"]
    assert failure["reference"] == 3 and failure["status"] == 9
    reason = (
        f"{STATUS_MESSAGES[9]}: RuntimeError: Error in Function::call for 'solver' "
        "boom: forced by the test"
    )
    assert failure["message"] == "; ".join(f"{step}: {reason}" for step in STEPS)
    _, rows = _targets_rows(out)
    assert [r[5] for r in rows[6:8]] == ["0", "0"]
