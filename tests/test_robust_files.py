"""Bad point files through the command line (issue 6, part 1).

Every case must end with exit status 2 and exactly one line on stderr that names the file
(and the line, for text formats), no traceback, and nothing written into ``--out``: neither
a new folder, nor a changed file of an earlier run, nor a staging folder left beside it.
``--drop-invalid`` skips the bad rows instead and reports how many it dropped.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.cli import main
from mmcsa_sym.io import write_ply

PREFIX = "mmcsa-sym: error: "
XYZ = [("x", "f4"), ("y", "f4"), ("z", "f4")]
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def cloud():
    return plane_pair(n=400, noise_fraction=0.1, grid=2, seed=11)


def _write(path: Path, content: str | bytes) -> Path:
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def _ply(path: Path, vertex: np.ndarray, *, text: bool) -> Path:
    PlyData([PlyElement.describe(vertex, "vertex")], text=text).write(str(path))
    return path


def _snapshot(folder: Path) -> dict[str, bytes]:
    """Every file below ``folder`` (and its siblings' names), to prove nothing changed."""
    files = {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    files["<siblings>"] = " ".join(sorted(p.name for p in folder.parent.iterdir())).encode()
    return files


def _fit_fails(path: Path, out: Path, capsys, *extra: str, model: str = "two-planes") -> str:
    """Run ``fit`` on a bad file; check status 2, one line, no traceback; return the line."""
    code = main(["fit", str(path), "--model", model, "--out", str(out), "--quiet", *extra])
    captured = capsys.readouterr()
    assert code == 2, captured.err
    assert captured.out == ""
    err = captured.err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err
    assert err.startswith(PREFIX)
    return err[len(PREFIX) : -1]


# Each case: file name, content (bytes/str, or a callable writing the file), expected message
# after the path. The messages are those of the readers (tests/test_io_bad_files.py checks
# their wording in depth); here they must reach the user unchanged through the CLI.
def _truncated_ply(path: Path) -> Path:
    v = np.array([(i, i + 1, i + 2) for i in range(10)], dtype=XYZ)
    _ply(path, v, text=False)
    raw = path.read_bytes()
    return _write(path, raw[:-7])


def _ply_without_xyz(path: Path) -> Path:
    v = np.array([(1, 0, 0, 9)], dtype=[("nx", "f4"), ("ny", "f4"), ("nz", "f4"), ("red", "u1")])
    return _ply(path, v, text=True)


CASES = [
    ("empty", "e.xyz", "", ": empty file"),
    ("empty-csv", "e.csv", "", ": empty file"),
    ("empty-ply", "e.ply", "", ": empty file"),
    ("empty-npy", "e.npy", "", ": empty file"),
    ("header-only", "h.csv", "x,y,z\n", ": header only, no data rows"),
    ("comments-only", "c.xyz", "# scan\n\n# nothing\n",
     ": no data rows (only comments or blank lines)"),
    ("text-xyz", "t.xyz", "1 2 3\n# c\n4 five 6\n",
     ":3: column 2: cannot parse 'five' as a number"),
    ("text-csv", "t.csv", "x,y,z\n1,2,3\n4,5,six\n",
     ":3: column 3: cannot parse 'six' as a number"),
    ("columns-xyz", "c.xyz", "1 2 3\n4 5 6\n7 8 9 10\n", ":3: expected 3 columns, found 4"),
    ("columns-csv", "c.csv", "x,y,z\n1,2,3\n1.5,2.5\n",
     ":3: expected 3 columns (as in the header), found 2"),
    ("nan", "n.xyz", "1 2 3\n4 nan 6\n", ":2: column 2: non-finite value 'nan'"),
    ("inf", "i.csv", "1,2,3\n4,5,6\n-inf,8,9\n", ":3: column 1: non-finite value '-inf'"),
    ("one-d", "o.xyz", "1\n2\n3\n", ":1: 1-D data (one column); expected 2 or 3 columns"),
    ("one-d-csv", "o.csv", "x\n1\n2\n", ":2: 1-D data (one column); expected 2 or 3 columns"),
    ("truncated-ply", "t.ply", _truncated_ply,
     ": PLY element 'vertex' row 9 (0-based): property 'y': file ends early (truncated?)"),
    ("ply-no-xyz", "n.ply", _ply_without_xyz,
     ": PLY 'vertex' element has no x/y/z properties (properties: nx, ny, nz, red)"),
    ("not-utf8", "u.xyz", "1 2 3\n4 5 6\xe9\n".encode("latin-1"),
     ":2: column 3: not UTF-8 text (byte 0xe9)"),
    ("extension", "p.las", "1 2 3\n",
     ": unsupported file extension '.las'; supported: .csv, .npy, .ply, .pts, .txt, .xyz"),
]  # fmt: skip


def _make(tmp_path: Path, name: str, content) -> Path:
    path = tmp_path / name
    return content(path) if callable(content) else _write(path, content)


@pytest.mark.parametrize(
    ("name", "content", "tail"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_file_exit_2_one_line_nothing_written(tmp_path, capsys, name, content, tail):
    path = _make(tmp_path, name, content)
    out = tmp_path / "out"
    assert _fit_fails(path, out, capsys) == f"{path}{tail}"
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no staging folder either


@pytest.mark.parametrize("case", ["text-csv", "truncated-ply", "nan"])
def test_bad_file_leaves_an_earlier_run_intact(tmp_path, capsys, cloud, case):
    # A good run first, then a bad file into the same --out, even with --overwrite.
    good = tmp_path / "good.npy"
    np.save(good, cloud.points)
    refs = tmp_path / "refs.xyz"
    np.savetxt(refs, cloud.references)
    out = tmp_path / "out"
    args = ["--out", str(out), "--quiet", "--no-preview", "--references", str(refs)]
    assert main(["fit", str(good), "--model", "two-planes", *args]) == 0
    _, name, content, tail = next(c for c in CASES if c[0] == case)
    bad = _make(tmp_path, name, content)
    before = _snapshot(out)
    assert {"targets.csv", "labels.csv", "summary.json", "sheet-0.ply"} <= set(before)
    capsys.readouterr()
    assert _fit_fails(bad, out, capsys, "--overwrite") == f"{bad}{tail}"
    assert _snapshot(out) == before


def test_dimension_wrong_for_the_model(tmp_path, capsys, cloud):
    flat = tmp_path / "flat.csv"
    np.savetxt(flat, cloud.points[:, :2], delimiter=",")
    assert _fit_fails(flat, tmp_path / "o", capsys) == (
        f"{flat}: model 'two-planes' expects 3-D points, got 2-D"
    )
    space = tmp_path / "space.xyz"
    np.savetxt(space, np.tile([1.0, 2.0, 3.0], (5, 1)))
    assert _fit_fails(space, tmp_path / "o", capsys, model="two-lines") == (
        f"{space}: all points coincide"
    )
    assert not (tmp_path / "o").exists()


def test_bad_references_file_is_named(tmp_path, capsys, cloud):
    src = tmp_path / "c.npy"
    np.save(src, cloud.points)
    refs2d = tmp_path / "refs.xyz"
    np.savetxt(refs2d, cloud.references[:, :2])
    assert _fit_fails(src, tmp_path / "o", capsys, "--references", str(refs2d)) == (
        f"{refs2d}: expected 3-D reference points like {src}, got 2-D"
    )
    bad = _write(tmp_path / "r.csv", "1,2,3\n4,x,6\n")
    assert _fit_fails(src, tmp_path / "o", capsys, "--references", str(bad)) == (
        f"{bad}:2: column 2: cannot parse 'x' as a number"
    )
    assert not (tmp_path / "o").exists()


# --- the file itself ----------------------------------------------------------------------------


def test_missing_file_and_directory(tmp_path, capsys):
    out = tmp_path / "out"
    missing = tmp_path / "nowhere" / "scan.xyz"
    assert _fit_fails(missing, out, capsys) == f"{missing}: no such file"
    folder = tmp_path / "scan.ply"
    folder.mkdir()
    assert _fit_fails(folder, out, capsys) == f"{folder}: is a directory, not a point file"
    fifo = tmp_path / "pipe.xyz"
    os.mkfifo(fifo)  # reading a FIFO without a writer would block forever
    assert _fit_fails(fifo, out, capsys) == f"{fifo}: not a regular file"
    assert not out.exists()


def test_file_that_cannot_be_read_io_error(tmp_path, capsys):
    # /proc/self/mem is a regular file whose read at offset 0 fails with EIO, even for root.
    link = tmp_path / "mem.xyz"
    os.symlink("/proc/self/mem", link)
    assert _fit_fails(link, tmp_path / "out", capsys) == f"{link}: cannot read: Input/output error"


@contextlib.contextmanager
def _unprivileged():
    """Drop the effective uid to 'nobody' when running as root (CI runs tests as root)."""
    if os.geteuid() != 0:
        yield
        return
    os.seteuid(65534)
    try:
        yield
    finally:
        os.seteuid(0)


def test_file_that_cannot_be_read_permission(capsys):
    # tmp_path lies below a root-only folder that 'nobody' could not even enter.
    world = Path(tempfile.mkdtemp(prefix="mmcsa-robust-"))
    try:
        world.chmod(0o755)
        path = _write(world / "secret.xyz", "1 2 3\n4 5 6\n")
        path.chmod(0o000)
        # An output folder 'nobody' may create: it is checked before the input (issue 12).
        free = world / "free"
        free.mkdir()
        free.chmod(0o777)
        with _unprivileged():
            msg = _fit_fails(path, free / "out", capsys)
        assert msg == f"{path}: cannot read: Permission denied"
        assert not (free / "out").exists()
    finally:
        shutil.rmtree(world)


# --- --drop-invalid -------------------------------------------------------------------------------


def _dirty_csv(path: Path, points: np.ndarray) -> tuple[Path, int]:
    """The cloud as CSV with 4 bad rows spliced in: text, NaN, inf, a short row."""
    lines = ["x,y,z"] + [",".join(f"{v:.17g}" for v in p) for p in points]
    bad = ["0.1,oops,0.2", "nan,0.1,0.2", "0.1,0.2,inf", "0.1,0.2"]
    for k, row in enumerate(bad):
        lines.insert(1 + (k + 1) * len(points) // (len(bad) + 1), row)
    path.write_text("\n".join(lines) + "\n")
    return path, len(bad)


def test_drop_invalid_skips_and_reports(tmp_path, capsys, cloud):
    src, n_bad = _dirty_csv(tmp_path / "dirty.csv", cloud.points)
    refs = tmp_path / "refs.xyz"
    np.savetxt(refs, cloud.references)
    out = tmp_path / "out"
    common = ["--references", str(refs), "--no-preview"]
    # Without the flag: the first bad row is named, and nothing is written.
    line = _fit_fails(src, out, capsys, *common)
    assert line.startswith(f"{src}:") and "column 2: cannot parse 'oops' as a number" in line
    assert not out.exists()
    # With it: the fit runs on the good rows and says how many were dropped.
    code = main(["fit", str(src), "--model", "two-planes", "--out", str(out), "--drop-invalid",
                 *common])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"{src}: dropped {n_bad} invalid rows" in captured.err.splitlines()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["input"]["dropped_rows"] == n_bad
    assert summary["input"]["points"] == len(cloud.points)
    assert summary["counts"]["points"] == len(cloud.points)
    labels = np.loadtxt(out / "labels.csv", delimiter=",", skiprows=1)
    assert len(labels) == len(cloud.points)
    # The good rows are the cloud itself, so the run is the one on the clean file.
    clean = tmp_path / "clean.ply"
    write_ply(clean, cloud.points)
    out2 = tmp_path / "out2"
    assert main(["fit", str(clean), "--model", "two-planes", "--out", str(out2), "--quiet",
                 *common]) == 0  # fmt: skip
    assert (out / "targets.csv").read_bytes() == (out2 / "targets.csv").read_bytes()


def test_drop_invalid_with_nothing_left(tmp_path, capsys):
    src = _write(tmp_path / "junk.xyz", "a b c\nnan 1 2\n")
    assert _fit_fails(src, tmp_path / "o", capsys, "--drop-invalid") == (
        f"{src}: no valid rows (2 dropped)"
    )


# --- the real entry point ---------------------------------------------------------------------


def test_subprocess_has_no_traceback(tmp_path):
    # The console script runs main() under the interpreter: the same single line, status 2.
    bad = _write(tmp_path / "bad.csv", "x,y,z\n1,2,3\n4,5\n")
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "mmcsa_sym.cli", "fit", str(bad), "--model", "two-planes",
         "--out", str(out)],
        capture_output=True, text=True, cwd=REPO, timeout=120,
        env={**os.environ, "MMCSA_SYM_DEBUG": ""},
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr == f"{PREFIX}{bad}:3: expected 3 columns (as in the header), found 2\n"
    assert not out.exists()
