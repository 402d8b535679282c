"""The command line checks before the work, says one line on exit 2, and counts its warnings.

Rows of issue 12: the order of checks (arguments, spec, output folder, input file, then the
work), far outliers, numeric warnings counted in ``summary.json`` instead of printed, the
``--overwrite`` rule of ``reproduce``, and a demo that may replace its own earlier output.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest

from mmcsa_sym.bench import datasets
from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.cli import DEMO_MARKER, main
from mmcsa_sym.errors import DataError

PREFIX = "mmcsa-sym: error: "


def _fails(argv, capsys) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(PREFIX)
    return lines[0][len(PREFIX) :]


@pytest.fixture
def cloud(tmp_path) -> Path:
    data = plane_pair(n=300, noise_fraction=0.1, grid=2, seed=5)
    path = tmp_path / "cloud.xyz"
    np.savetxt(path, data.points)
    return path


# --- order of checks ----------------------------------------------------------------------------


def test_a_singular_family_is_refused_before_any_point_is_read(tmp_path, capsys):
    spec = tmp_path / "m.toml"
    spec.write_text(
        "kind = 'curve'\n[[component]]\nfamily = 'line'\n"
        "[[component]]\nexpr = 'a/t + b*t + c'\nparams = ['a', 'b', 'c']\n"
    )
    missing = tmp_path / "never-read.xyz"
    msg = _fails(["fit", str(missing), "--model", str(spec), "--out", str(tmp_path / "o")], capsys)
    assert msg == f"{spec}: component[1].expr: singular at t = 0 (the anchor point)"


def test_arguments_before_the_spec(tmp_path, capsys):
    missing_spec = tmp_path / "nowhere.toml"
    for flag, value in (("--thickness", "thick"), ("--refine", "-1")):
        argv = ["fit", "x.xyz", "--model", str(missing_spec), flag, value]
        msg = _fails(argv, capsys)
        assert flag in msg and "nowhere.toml" not in msg, msg


def test_the_output_folder_before_the_input(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    missing = tmp_path / "never-read.xyz"
    out = blocker / "out"
    msg = _fails(["fit", str(missing), "--model", "two-planes", "--out", str(out)], capsys)
    assert msg == f"{out}: cannot be created: {blocker} is not a folder"
    deep = blocker / "a" / "b"
    msg = _fails(["fit", str(missing), "--model", "two-planes", "--out", str(deep)], capsys)
    assert msg == f"{deep}: cannot be created: {blocker} is not a folder"


@contextlib.contextmanager
def _unprivileged():
    """As 'nobody' when running as root (root may write anywhere); as is otherwise."""
    if os.geteuid() != 0:
        yield
        return
    os.seteuid(65534)
    try:
        yield
    finally:
        os.seteuid(0)


def test_a_read_only_output_folder_before_the_input(capsys):
    world = Path(tempfile.mkdtemp(prefix="mmcsa-readonly-"))
    try:
        world.chmod(0o555)  # nobody (or this user) may enter it but not create in it
        out = world / "out"
        with _unprivileged():
            msg = _fails(["fit", str(world / "never-read.xyz"), "--model", "two-planes",
                          "--out", str(out)], capsys)  # fmt: skip
        assert msg == f"{out}: cannot be created in {world}: Permission denied"
        assert not out.exists()
    finally:
        world.chmod(0o755)
        shutil.rmtree(world)


def test_nothing_is_solved_when_the_output_folder_is_bad(tmp_path, cloud, capsys, monkeypatch):
    import mmcsa_sym.estimator as estimator

    def no_fit(*args, **kwargs):
        raise AssertionError("the fit ran")

    monkeypatch.setattr(estimator.MMCSA, "fit", no_fit)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    msg = _fails(["fit", str(cloud), "--model", "two-planes", "--out", str(tmp_path / "full")],
                 capsys)  # fmt: skip
    assert msg == f"{tmp_path / 'full'}: exists and is not empty; pass --overwrite"


# --- extreme coordinates ------------------------------------------------------------------------


@pytest.mark.parametrize("far", [1e20, 1e300, -1e12])
def test_one_far_coordinate_is_refused_with_the_true_reason(tmp_path, capsys, far):
    # Before: exit 1 (invalid entry in coordinates array) or "all points coincide".
    pts = plane_pair(n=300, noise_fraction=0.1, grid=2, seed=5).points
    pts[17, 1] = far
    path = tmp_path / "far.xyz"
    np.savetxt(path, pts, fmt="%.17g")
    msg = _fails(["fit", str(path), "--model", "two-planes", "--out", str(tmp_path / "o")], capsys)
    assert msg.startswith(f"{path}: 1 far outlier(s), e.g. point 17 (0-based) at ")
    assert msg.endswith("; remove them")
    assert not (tmp_path / "o").exists()


def test_far_outliers_are_refused_by_the_estimator_too():
    from mmcsa_sym.errors import InputError
    from mmcsa_sym.estimator import MMCSA

    pts = plane_pair(n=300, noise_fraction=0.1, grid=2, seed=5).points
    pts[3] = [1e20, 0.0, 0.0]
    with pytest.raises(InputError, match=r"^points: 1 far outlier\(s\), e.g. point 3 "):
        MMCSA("two-planes").fit(pts)


@pytest.mark.parametrize("scale", [1e100, 1e152, 1e153, 1e154, 1e200])
def test_coordinates_whose_squares_overflow_are_refused_and_large_ones_are_not(scale):
    from mmcsa_sym.errors import InputError
    from mmcsa_sym.estimator import check_extent

    pts = plane_pair(n=300, noise_fraction=0.1, grid=2, seed=5).points * scale
    # Refused exactly where the squared distances about the mean, summed, overflow: near
    # 1e153 for this cloud of size 1 (1e100 never does, 1e200 always).
    with np.errstate(over="ignore"):
        overflows = not np.isfinite(np.sum((pts - pts.mean(axis=0)) ** 2))
    assert overflows in ((False,) if scale < 1e150 else (True,) if scale > 1e160 else (0, 1))
    if overflows:
        with pytest.raises(InputError, match=r"^points: coordinates too large \(\|x\| up to "):
            check_extent(pts)
    else:
        check_extent(pts)


def test_coincident_points_whose_mean_overflows_are_refused():
    # No spread, so no square can overflow; their sum for the mean does.
    from mmcsa_sym.errors import InputError
    from mmcsa_sym.estimator import check_extent

    with pytest.raises(InputError, match=r"^points: coordinates too large"):
        check_extent(np.full((1000, 3), 1e306))
    check_extent(np.full((1000, 3), 1e300))


def test_a_large_but_plausible_spread_is_accepted(tmp_path, cloud, capsys):
    # A cloud 1e8 away from the origin, or 1e5 times its size away from a lone point, is
    # not refused: only points beyond FAR_OUTLIER times the typical distance are.
    from mmcsa_sym.estimator import FAR_OUTLIER, check_extent

    pts = np.loadtxt(cloud)
    check_extent(pts + 1e8)
    pts[0] *= FAR_OUTLIER / 10
    check_extent(pts)


# --- warnings -----------------------------------------------------------------------------------


def _noisy_stage(monkeypatch):
    """Make a stage of the fit raise real numeric warnings: NumPy's and CasADi's NaN lines."""
    import casadi as ca

    import mmcsa_sym.sheets as sheets

    real = sheets.label_points

    def label_points(*args, **kwargs):
        with np.errstate(all="warn"):
            np.log(np.array([-1.0, 0.0]))  # RuntimeWarning x2 (invalid, divide)
        x = ca.SX.sym("x")
        nlp = ca.nlpsol("nan", "ipopt", {"x": x, "f": ca.sqrt(x)},
                        {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"})  # fmt: skip
        nlp(x0=-1.0)  # CasADi: "NaN detected" warnings on stderr
        return real(*args, **kwargs)

    monkeypatch.setattr(sheets, "label_points", label_points)


def test_numeric_warnings_are_counted_not_printed(tmp_path, cloud, capsys, monkeypatch):
    _noisy_stage(monkeypatch)
    out = tmp_path / "out"
    argv = ["fit", str(cloud), "--model", "two-planes", "--out", str(out), "--no-preview"]
    assert main([*argv, "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    counts = json.loads((out / "summary.json").read_text())["warnings"]
    assert counts["by_category"]["RuntimeWarning"] >= 2
    assert counts["by_category"]["CasADi"] >= 1
    assert any("NaN detected" in m for m in counts["messages"])
    assert counts["total"] == sum(counts["by_category"].values())
    # Without --quiet: the report on stdout, still no numeric warning on stderr.
    assert main([*argv, "--overwrite"]) == 0
    captured = capsys.readouterr()
    assert "NaN" not in captured.err and "RuntimeWarning" not in captured.err
    assert "local models solved" in captured.out


def test_on_exit_2_stderr_holds_exactly_one_line(tmp_path, cloud, capsys, monkeypatch):
    import mmcsa_sym.io as io_module

    real = io_module.load_points

    def load_points(path, **kwargs):
        warnings.warn("overflow encountered in cast", RuntimeWarning, stacklevel=1)
        print('CasADi - 2026-01-01 00:00:00 WARNING("f:g failed: NaN detected")', file=sys.stderr)
        real(path, **kwargs)
        raise DataError(f"{path}: pretend the file is bad")

    monkeypatch.setattr(io_module, "load_points", load_points)
    msg = _fails(["fit", str(cloud), "--model", "two-planes", "--out", str(tmp_path / "o")], capsys)
    assert msg == f"{cloud}: pretend the file is bad"


def test_other_stderr_output_passes_through(capsys):
    from mmcsa_sym import capture

    with capture.captured() as counts:
        print("CasADi - 2026 ERROR: not a warning", file=sys.stderr)
        sys.stderr.write('CasADi - 2026-01-01 00:00:00 WARNING("a: NaN detected")\nprogress\r')
        sys.stderr.write("CasADi - 2026-01-01 00:00:00 WARN")
        sys.stderr.write('ING("b: NaN detected for output x")\n')
    err = capsys.readouterr().err
    assert err == "CasADi - 2026 ERROR: not a warning\nprogress\r"
    assert counts.by_category == {"CasADi": 2}


# --- reproduce and demo -------------------------------------------------------------------------


def test_reproduce_over_a_report_needs_overwrite(tmp_path, capsys, monkeypatch):
    import mmcsa_sym.bench.reproduce as reproduce

    def no_run(*args, **kwargs):
        raise AssertionError("the experiments ran")

    monkeypatch.setattr(reproduce, "run", no_run)
    report = tmp_path / "paper"
    report.mkdir()
    (report / "README.md").write_text("a committed report\n")
    msg = _fails(["reproduce", "--out", str(report), "--quick"], capsys)
    assert msg == f"{report}: exists and is not empty; pass --overwrite"
    assert (report / "README.md").read_text() == "a committed report\n"


def test_reproduce_overwrite_replaces_the_report(tmp_path, monkeypatch):
    import mmcsa_sym.bench.reproduce as reproduce

    class Reached(Exception):
        pass

    def run(*args, **kwargs):
        raise Reached

    monkeypatch.setattr(reproduce, "run", run)
    report = tmp_path / "paper"
    report.mkdir()
    (report / "README.md").write_text("a committed report\n")
    # With overwrite the experiments are reached (stopped there: they take minutes).
    with pytest.raises(Reached):
        reproduce.reproduce(report, quick=True, verbose=False, overwrite=True)


@pytest.fixture
def small_demo(monkeypatch):
    # The demo's own cloud at a tenth of its size: the rerun logic is what is tested here.
    real = datasets.sphere_pair
    monkeypatch.setattr(datasets, "sphere_pair", lambda n, **kw: real(n=n // 10, **kw))


def test_a_demo_rerun_replaces_its_own_output(tmp_path, capsys, small_demo):
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--quiet", "--no-preview"]
    assert main(argv) == 0
    assert (out / DEMO_MARKER).is_file()
    first = (out / "targets.csv").read_text()
    assert main(argv) == 0  # before: "exists and is not empty"
    assert capsys.readouterr().err == ""
    assert (out / "targets.csv").read_text() == first and (out / DEMO_MARKER).is_file()


def test_a_demo_does_not_replace_other_files(tmp_path, capsys, small_demo):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "results.txt").write_text("precious\n")
    msg = _fails(["demo", "--out", str(out), "--quiet"], capsys)
    assert msg == f"{out}: exists and is not empty; pass --overwrite"
    assert (out / "results.txt").read_text() == "precious\n"


def _warn_per_reference(chunk, **kwargs):
    for _ in range(len(chunk.references)):
        warnings.warn("invalid value encountered in divide", RuntimeWarning, stacklevel=1)
    return len(chunk.references)


def test_warnings_of_worker_processes_travel_back():
    # What a worker process runs (local.stage._apply), here in this process.
    from mmcsa_sym import capture
    from mmcsa_sym.local.stage import _apply, make_chunks

    data = plane_pair(n=200, noise_fraction=0.1, grid=2, seed=5)
    refs = data.references[:2]
    index = [np.arange(len(data.points))] * 2
    (chunk,) = make_chunks(data.points, refs, index, np.ones(2), 1)
    out, counts = _apply((_warn_per_reference, chunk, {}, True))
    assert out == 2 and counts.by_category["RuntimeWarning"] == 2  # one per reference
    with capture.captured() as merged:
        capture.merge(counts)
    assert merged.by_category == counts.by_category
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out, none = _apply((_warn_per_reference, chunk, {}, False))  # no capture asked for
    assert out == 2 and none is None
