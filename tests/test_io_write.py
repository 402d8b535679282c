"""Atomic writers, their round trip through the readers, and the staged output folder."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData

from mmcsa_sym.errors import InputError
from mmcsa_sym.io import (
    atomic_write,
    load_points,
    read_points,
    staged_output,
    write_csv,
    write_json,
    write_ply,
)
from mmcsa_sym.io import writers as writers_module

SEED = 7
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(SEED)


def _hard_floats(rng, n: int, d: int) -> np.ndarray:
    """Floats whose decimal forms are long: random mantissas over a wide exponent range."""
    a = rng.standard_normal((n, d)) * 10.0 ** rng.integers(-300, 300, (n, d))
    a[0, 0], a[0, 1] = -0.0, 5e-324  # negative zero and the smallest subnormal
    a[1, 0], a[1, 1] = 0.1, 1 / 3
    return a


def _snapshot(folder: Path) -> dict[str, tuple[bytes, int, int]]:
    """Relative path -> (content, mode, mtime_ns) of every file below ``folder``."""
    out = {}
    for root, _, files in os.walk(folder):
        for name in files:
            p = Path(root) / name
            st = p.stat()
            out[str(p.relative_to(folder))] = (p.read_bytes(), st.st_mode, st.st_mtime_ns)
    return out


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# --- atomic_write -------------------------------------------------------------------------------


def test_atomic_write_text_and_binary(tmp_path):
    with atomic_write(tmp_path / "a.txt") as fh:
        fh.write("h\u00e9llo\nworld\n")
    assert (tmp_path / "a.txt").read_bytes() == "h\u00e9llo\nworld\n".encode()
    with atomic_write(tmp_path / "b.bin", "wb") as fh:
        fh.write(b"\x00\x01\r\n")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01\r\n"
    assert sorted(os.listdir(tmp_path)) == ["a.txt", "b.bin"]


def test_atomic_write_mode_bits(tmp_path):
    with atomic_write(tmp_path / "new.txt") as fh:
        fh.write("x")
    assert (tmp_path / "new.txt").stat().st_mode & 0o777 == 0o666 & ~_umask()
    existing = tmp_path / "old.txt"
    existing.write_text("old")
    existing.chmod(0o640)
    with atomic_write(existing) as fh:
        fh.write("new")
    assert existing.read_text() == "new"
    assert existing.stat().st_mode & 0o777 == 0o640


@pytest.mark.parametrize("exc", [ValueError("boom"), KeyboardInterrupt(), SystemExit(3)])
def test_atomic_write_failure_keeps_old_file(tmp_path, exc):
    target = tmp_path / "out.csv"
    target.write_text("previous content\n")
    before = _snapshot(tmp_path)
    with pytest.raises(type(exc)):
        with atomic_write(target) as fh:
            fh.write("half of the new")
            raise exc
    assert _snapshot(tmp_path) == before  # no temp file left, old one untouched


def test_atomic_write_failure_creates_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_write(tmp_path / "never.txt") as fh:
            fh.write("x")
            raise RuntimeError
    assert os.listdir(tmp_path) == []


def test_atomic_write_rejects_non_write_modes(tmp_path):
    for mode in ("r", "a", "x", "rb", "ab"):
        with pytest.raises(ValueError, match="write mode"):
            with atomic_write(tmp_path / "f", mode):
                pass
    assert os.listdir(tmp_path) == []


def test_atomic_write_bad_open_kwargs_leave_no_temp(tmp_path):
    with pytest.raises(LookupError):
        with atomic_write(tmp_path / "f.txt", encoding="no-such-codec"):
            pass
    assert os.listdir(tmp_path) == []


# --- write_csv ----------------------------------------------------------------------------------


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("fmt", [None, "%.17g"])
def test_csv_round_trip_is_exact(tmp_path, rng, d, fmt):
    pts = _hard_floats(rng, 200, d)
    header = ["x", "y", "z"][:d]
    write_csv(tmp_path / "p.csv", header, pts, fmt=fmt)
    back = read_points(tmp_path / "p.csv")
    np.testing.assert_array_equal(back, pts)
    assert np.signbit(back[0, 0])  # -0.0 survives


def test_csv_targets_layout_round_trips_through_header_names(tmp_path, rng):
    # the layout of targets.csv: the reader picks x, y, z by name
    m = 25
    xyz = rng.standard_normal((m, 3))
    rows = [(i, i % 2, *xyz[i], bool(i % 3)) for i in range(m)]
    write_csv(tmp_path / "targets.csv", ["reference", "sheet", "x", "y", "z", "success"], rows)
    np.testing.assert_array_equal(read_points(tmp_path / "targets.csv"), xyz)
    lines = (tmp_path / "targets.csv").read_text().splitlines()
    assert lines[0] == "reference,sheet,x,y,z,success"
    assert lines[1].split(",")[0:2] == ["0", "0"] and lines[1].endswith(",0")
    assert lines[2].endswith(",1")


def test_csv_value_formatting(tmp_path):
    rows = [
        [3.0, 0.1, -0.0, 1e16],
        [np.float32(0.1), np.int64(7), True, np.bool_(False)],
        [math.nan, math.inf, -math.inf, "label"],
        [2.5e-8, 123456789.0, 1 / 3, np.float64(-2.0)],
    ]
    write_csv(tmp_path / "v.csv", ["a", "b", "c", "d"], rows)
    assert (tmp_path / "v.csv").read_text() == (
        "a,b,c,d\n"
        "3,0.1,-0,1e+16\n"
        "0.10000000149011612,7,1,0\n"
        "nan,inf,-inf,label\n"
        "2.5e-08,123456789,0.3333333333333333,-2\n"
    )


def test_csv_per_column_format(tmp_path):
    write_csv(tmp_path / "f.csv", ["i", "v"], np.array([[1, 0.5], [2, 0.25]]), fmt=["%d", "%.3f"])
    assert (tmp_path / "f.csv").read_text() == "i,v\n1,0.500\n2,0.250\n"


def test_csv_is_byte_identical_across_runs(tmp_path, rng):
    pts = _hard_floats(rng, 100, 3)
    write_csv(tmp_path / "a.csv", ["x", "y", "z"], pts)
    write_csv(tmp_path / "b.csv", ["x", "y", "z"], pts.copy())
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()


def test_csv_labels_integers(tmp_path):
    labels = np.array([0, 1, -1, 2])
    write_csv(tmp_path / "labels.csv", ["index", "sheet"], np.column_stack([np.arange(4), labels]))
    assert (tmp_path / "labels.csv").read_text() == "index,sheet\n0,0\n1,1\n2,-1\n3,2\n"


@pytest.mark.parametrize(
    ("header", "rows", "fmt", "error", "match"),
    [
        (["x", "y"], [[1.0, 2.0, 3.0]], None, ValueError, "row 0 has 3 values, the header has 2"),
        (["x", "y"], np.zeros(4), None, ValueError, "rows must be a 2-D array"),
        (["a,b", "c"], [[1, 2]], None, ValueError, "holds a comma"),
        (["a", "b"], [[1, "p,q"]], None, ValueError, "holds a comma"),
        (["a", "b"], [[1, "p\nq"]], None, ValueError, "line break"),
        ([], [], None, ValueError, "header is empty"),
        (["a"], [[None]], None, TypeError, "NoneType"),
        (["a", "b"], [[1, 2]], ["%d"], ValueError, "1 formats given for 2 columns"),
    ],
)
def test_csv_bad_arguments_write_nothing(tmp_path, header, rows, fmt, error, match):
    target = tmp_path / "bad.csv"
    target.write_text("old\n")
    with pytest.raises(error, match=match):
        write_csv(target, header, rows, fmt=fmt)
    assert target.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["bad.csv"]


# --- write_ply ----------------------------------------------------------------------------------


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip_is_exact(tmp_path, rng, binary):
    pts = _hard_floats(rng, 300, 3)
    write_ply(tmp_path / "s.ply", pts, binary=binary, comments=["sheet 0"])
    res = load_points(tmp_path / "s.ply")
    assert res.format == "ply"
    np.testing.assert_array_equal(res.points, pts)
    ply = PlyData.read(str(tmp_path / "s.ply"))
    assert ply.text is (not binary)
    assert ply.comments == ["sheet 0"]
    assert [(p.name, p.val_dtype) for p in ply["vertex"].properties] == [
        ("x", "f8"),
        ("y", "f8"),
        ("z", "f8"),
    ]
    assert b"property double x\n" in (tmp_path / "s.ply").read_bytes()[:200]
    if binary:
        assert ply.byte_order == "<"


def test_ply_is_byte_identical_across_runs(tmp_path, rng):
    pts = rng.standard_normal((50, 3))
    write_ply(tmp_path / "a.ply", pts)
    write_ply(tmp_path / "b.ply", pts)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


def test_ply_rejects_non_3d(tmp_path):
    with pytest.raises(ValueError, match=r"shape \(n, 3\), got \(4, 2\)"):
        write_ply(tmp_path / "s.ply", np.zeros((4, 2)))
    assert os.listdir(tmp_path) == []


# --- write_json ---------------------------------------------------------------------------------


@dataclass
class _Opts:
    radius_factor: float
    weight: str


def test_json_conversion_and_layout(tmp_path):
    obj = {
        "timings": {"sheets": np.float64(0.5), "fitting": 1.25},
        "counts": np.array([3, 4], dtype=np.int32),
        "nan": math.nan,
        "inf": np.float32(np.inf),
        "targets": np.array([[1.0, np.nan], [-np.inf, 2.0]]),
        "ok": np.bool_(True),
        "input": Path("data/points.xyz"),
        "ids": {3, 1, 2},
        "options": _Opts(2.5, "gauss"),
        7: "int key",
        "n": np.int64(12),
        "tuple": (1, "a"),
    }
    write_json(tmp_path / "summary.json", obj)
    text = (tmp_path / "summary.json").read_text()
    assert text.endswith("}\n")
    back = json.loads(text)
    assert back == {
        "timings": {"sheets": 0.5, "fitting": 1.25},
        "counts": [3, 4],
        "nan": None,
        "inf": None,
        "targets": [[1.0, None], [None, 2.0]],
        "ok": True,
        "input": "data/points.xyz",
        "ids": [1, 2, 3],
        "options": {"radius_factor": 2.5, "weight": "gauss"},
        "7": "int key",
        "n": 12,
        "tuple": [1, "a"],
    }
    keys = [line.split('"')[1] for line in text.splitlines() if line.startswith('  "')]
    assert keys == sorted(keys)
    assert '\n  "counts": [\n    3,\n    4\n  ],\n' in text  # indent 2
    assert "NaN" not in text and "Infinity" not in text


def test_json_is_byte_identical_and_unicode(tmp_path):
    obj = {"b": 1, "a": "Stra\u00dfe", "c": [0.1, 1e-300]}
    write_json(tmp_path / "a.json", obj)
    write_json(tmp_path / "b.json", dict(reversed(list(obj.items()))))
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert "Stra\u00dfe" in (tmp_path / "a.json").read_text(encoding="utf-8")


def test_json_unsupported_type_writes_nothing(tmp_path):
    with pytest.raises(TypeError, match="object"):
        write_json(tmp_path / "s.json", {"x": object()})
    assert os.listdir(tmp_path) == []


# --- staged_output ------------------------------------------------------------------------------


def _populate(folder: Path) -> None:
    write_csv(folder / "targets.csv", ["x", "y"], [[1.0, 2.0]])
    write_json(folder / "summary.json", {"ok": True})
    (folder / "figures").mkdir()
    (folder / "figures" / "preview.png").write_bytes(b"\x89PNG fake")


def test_staged_output_new_folder(tmp_path):
    out = tmp_path / "runs" / "first"  # the parent is missing too
    with staged_output(out) as stage:
        assert stage.parent == out.parent and stage != out
        assert os.listdir(stage) == []
        _populate(stage)
        assert not out.exists()  # nothing visible until the end
    assert sorted(_snapshot(out)) == ["figures/preview.png", "summary.json", "targets.csv"]
    assert os.listdir(out.parent) == ["first"]  # staging folder gone
    assert out.stat().st_mode & 0o777 == 0o777 & ~_umask()
    np.testing.assert_array_equal(read_points(out / "targets.csv"), [[1.0, 2.0]])


def test_staged_output_existing_empty_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    with staged_output(out) as stage:
        _populate(stage)
    assert sorted(_snapshot(out)) == ["figures/preview.png", "summary.json", "targets.csv"]
    assert os.listdir(tmp_path) == ["out"]


def test_staged_output_refuses_non_empty_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "labels.csv").write_text("index,sheet\n")
    before = _snapshot(tmp_path)
    entered = False
    with pytest.raises(InputError) as info:
        with staged_output(out):
            entered = True
    assert str(info.value) == f"{out}: exists and is not empty; pass --overwrite"
    assert not entered
    assert _snapshot(tmp_path) == before and os.listdir(tmp_path) == ["out"]


def test_staged_output_refuses_a_file(tmp_path):
    (tmp_path / "out").write_text("x")
    with pytest.raises(InputError, match=r"out: exists and is not a directory$"):
        with staged_output(tmp_path / "out", overwrite=True):
            pass


def test_staged_output_overwrite_replaces_written_files_keeps_others(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "targets.csv").write_text("stale\n")
    (out / "sheet-3.ply").write_text("from an earlier run with more sheets\n")
    with staged_output(out, overwrite=True) as stage:
        _populate(stage)
    snap = _snapshot(out)
    assert sorted(snap) == ["figures/preview.png", "sheet-3.ply", "summary.json", "targets.csv"]
    assert snap["targets.csv"][0] == b"x,y\n1,2\n"
    assert snap["sheet-3.ply"][0] == b"from an earlier run with more sheets\n"
    assert os.listdir(tmp_path) == ["out"]


def _existing_run(tmp_path: Path) -> Path:
    out = tmp_path / "out"
    out.mkdir()
    _populate(out)
    return out


class _Terminated(BaseException):
    """What a SIGTERM handler of the command line might raise."""


@pytest.mark.parametrize("kind", ["error", "keyboard", "systemexit", "sigterm"])
@pytest.mark.parametrize("existing", [False, True])
def test_staged_output_failure_leaves_folder_as_it_was(tmp_path, kind, existing):
    out = _existing_run(tmp_path) if existing else tmp_path / "new" / "out"
    before = _snapshot(tmp_path)
    listing = sorted(os.listdir(tmp_path))
    raised = {
        "error": RuntimeError,
        "keyboard": KeyboardInterrupt,
        "systemexit": SystemExit,
        "sigterm": _Terminated,
    }[kind]

    def on_term(signum, frame):
        raise _Terminated

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        with pytest.raises(raised):
            with staged_output(out, overwrite=True) as stage:
                write_csv(stage / "targets.csv", ["x", "y"], [[9.0, 9.0]])
                (stage / "summary.json").write_text('{"half": ')
                if kind == "error":
                    raise RuntimeError("solver crashed")
                if kind == "keyboard":
                    raise KeyboardInterrupt
                if kind == "systemexit":
                    raise SystemExit(1)
                os.kill(os.getpid(), signal.SIGTERM)  # a real signal, handled in this thread
                for _ in range(1000):  # the handler runs at the next bytecode boundary
                    pass
                pytest.fail("SIGTERM handler did not run")
    finally:
        signal.signal(signal.SIGTERM, old)
    assert _snapshot(tmp_path) == before
    assert sorted(os.listdir(tmp_path)) == listing  # no staging folder, no created parents


def test_staged_output_interrupt_during_move_is_deferred(tmp_path, monkeypatch):
    out = _existing_run(tmp_path)
    real_replace = os.replace
    calls = []
    armed = False  # set when the body is done, so only the moves of the commit count

    def replace_and_interrupt(src, dst):
        if not armed:
            return real_replace(src, dst)
        calls.append(dst)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass
        return real_replace(src, dst)

    monkeypatch.setattr(writers_module.os, "replace", replace_and_interrupt)
    with pytest.raises(KeyboardInterrupt):
        with staged_output(out, overwrite=True) as stage:
            write_csv(stage / "a.csv", ["x", "y"], [[1.0, 1.0]])
            write_csv(stage / "b.csv", ["x", "y"], [[2.0, 2.0]])
            write_csv(stage / "c.csv", ["x", "y"], [[3.0, 3.0]])
            armed = True
    monkeypatch.undo()
    assert len(calls) == 3
    # the interrupt came after the first move, yet every file was moved before it was raised
    assert {"a.csv", "b.csv", "c.csv"} <= set(os.listdir(out))
    np.testing.assert_array_equal(read_points(out / "c.csv"), [[3.0, 3.0]])
    assert os.listdir(tmp_path) == ["out"]


def test_staged_output_sigkill_leaves_folder_untouched(tmp_path):
    out = _existing_run(tmp_path)
    before = _snapshot(out)
    child = textwrap.dedent(
        f"""
        import os, signal, sys
        sys.path.insert(0, {str(REPO)!r})
        from mmcsa_sym.io import staged_output, write_csv
        with staged_output({str(out)!r}, overwrite=True) as stage:
            write_csv(stage / "targets.csv", ["x", "y"], [[5.0, 5.0]])
            os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", child], capture_output=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert _snapshot(out) == before
    # the hidden staging folder is what a hard kill leaves behind
    leftovers = sorted(n for n in os.listdir(tmp_path) if n != "out")
    assert len(leftovers) == 1 and leftovers[0].startswith(".out.")
    assert leftovers[0].endswith(".tmp")


def test_staged_output_dot_means_current_folder(tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    (work / "input.xyz").write_text("1 2 3\n")
    monkeypatch.chdir(work)
    with staged_output(".", overwrite=True) as stage:
        assert stage.parent == tmp_path  # beside the folder, not inside it
        write_json(stage / "summary.json", {"n": 1})
    assert sorted(os.listdir(work)) == ["input.xyz", "summary.json"]
    assert os.listdir(tmp_path) == ["work"]


@pytest.mark.parametrize("conflict", ["file_where_dir", "dir_where_file"])
def test_staged_output_conflict_refused_before_any_move(tmp_path, conflict):
    out = tmp_path / "out"
    out.mkdir()
    (out / "targets.csv").write_text("old targets\n")
    if conflict == "file_where_dir":
        (out / "figures").write_text("a file where the new run puts a folder\n")
        expected = f"{out / 'figures'}: exists and is not a directory"
    else:
        (out / "summary.json").mkdir()
        expected = f"{out / 'summary.json'}: is a directory; cannot replace it with a file"
    before = _snapshot(tmp_path)
    with pytest.raises(InputError) as info:
        with staged_output(out, overwrite=True) as stage:
            _populate(stage)  # writes targets.csv first, then summary.json and figures/
    assert str(info.value) == expected
    assert _snapshot(tmp_path) == before
    assert os.listdir(tmp_path) == ["out"]


def test_staged_output_from_a_worker_thread(tmp_path):
    out = tmp_path / "out"
    errors: list[BaseException] = []

    def work():
        try:
            with staged_output(out) as stage:
                write_json(stage / "summary.json", {"thread": True})
        except BaseException as exc:  # reported to the test below
            errors.append(exc)

    t = threading.Thread(target=work)
    t.start()
    t.join(30)
    assert errors == []
    assert json.loads((out / "summary.json").read_text()) == {"thread": True}


def test_staged_output_handlers_restored(tmp_path):
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    with staged_output(tmp_path / "out") as stage:
        write_json(stage / "a.json", {})
    assert {s: signal.getsignal(s) for s in before} == before


@pytest.fixture
def readonly_parent():
    """A folder that the unprivileged user 'nobody' can enter but not write."""
    d = Path(tempfile.mkdtemp(prefix="mmcsa-io-"))
    d.chmod(0o555)
    yield d
    d.chmod(0o755)
    shutil.rmtree(d)


def _as_nobody(fn):
    # Tests run as root, for whom permissions do not apply; drop the effective uid instead.
    if os.geteuid() != 0:
        return fn()
    os.seteuid(65534)
    try:
        return fn()
    finally:
        os.seteuid(0)


def test_staged_output_unwritable_parent(readonly_parent):
    out = readonly_parent / "out"

    def run():
        with staged_output(out):
            pytest.fail("the block must not run")

    with pytest.raises(InputError) as info:
        _as_nobody(run)
    assert str(info.value) == f"{out}: cannot create a staging folder: Permission denied"
    assert os.listdir(readonly_parent) == []


def test_staged_output_cannot_create_parents(readonly_parent):
    out = readonly_parent / "a" / "b" / "out"

    def run():
        with staged_output(out):
            pytest.fail("the block must not run")

    with pytest.raises(InputError) as info:
        _as_nobody(run)
    assert str(info.value) == (
        f"{out}: cannot create folder {readonly_parent / 'a'}: Permission denied"
    )
    assert os.listdir(readonly_parent) == []
