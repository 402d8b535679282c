"""Property-based fuzzing of the point readers (PLY, CSV/XYZ/PTS, NPY).

Every input either gives valid points or a :class:`DataError` with one line naming the
file (which the command line turns into exit status 2): never another exception (exit 1),
never a crash, and never silent garbage. "Garbage" is checked against the known truth of
the file a mutation started from (truncations, mutated PLY headers, binary/text mix-ups): a
damaged file that still reads must give the truth (or, for text cut inside its last line,
the truth up to that line). Random bytes and single-byte edits are checked for the contract
only: a flipped digit is a valid file with another value.
"""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mmcsa_sym.cli import main
from mmcsa_sym.errors import DataError
from mmcsa_sym.io import load_points

SETTINGS = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,  # fixed examples: CI runs the same cases every time
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
EXTENSIONS = [".ply", ".csv", ".xyz", ".txt", ".pts", ".npy"]
TRUTH = np.random.default_rng(12).normal(size=(40, 3)).astype(np.float32).astype(np.float64)
_COUNTER = itertools.count()


def _write(tmp_path: Path, ext: str, data: bytes) -> Path:
    path = tmp_path / f"f{next(_COUNTER)}{ext}"
    path.write_bytes(data)
    return path


def _read(path: Path) -> np.ndarray | None:
    """The points, or None after a DataError that obeys the one-line contract."""
    try:
        pf = load_points(path)
    except DataError as exc:
        message = str(exc)
        assert message.startswith(str(path)), message
        assert "\n" not in message and "\r" not in message, message
        return None
    pts = pf.points
    assert pts.ndim == 2 and pts.shape[1] in (2, 3) and len(pts) >= 1
    assert pts.dtype == np.float64 and np.isfinite(pts).all()
    return pts


def _ply_header(fmt: str, count: int, ptype: str = "float") -> bytes:
    return (
        f"ply\nformat {fmt} 1.0\nelement vertex {count}\nproperty {ptype} x\n"
        f"property {ptype} y\nproperty {ptype} z\nend_header\n"
    ).encode()


def _text_rows(points: np.ndarray, sep: str = " ") -> bytes:
    return "".join(sep.join(repr(float(v)) for v in row) + "\n" for row in points).encode()


def _valid_files() -> dict[str, bytes]:
    n = len(TRUTH)
    return {
        ".ply-binary": _ply_header("binary_little_endian", n) + TRUTH.astype("<f4").tobytes(),
        ".ply-ascii": _ply_header("ascii", n) + _text_rows(TRUTH),
        ".csv": b"x,y,z\n" + _text_rows(TRUTH, ","),
        ".xyz": _text_rows(TRUTH),
        ".pts": f"{n}\n".encode() + _text_rows(TRUTH),
        ".npy": _npy(TRUTH),
    }


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


VALID = _valid_files()


def _ext(kind: str) -> str:
    return kind.split("-")[0]


def test_the_valid_files_read_exactly(tmp_path):
    for kind, data in VALID.items():
        np.testing.assert_array_equal(_read(_write(tmp_path, _ext(kind), data)), TRUTH)


@SETTINGS
@given(ext=st.sampled_from(EXTENSIONS), data=st.binary(max_size=600))
def test_random_bytes(tmp_path, ext, data):
    _read(_write(tmp_path, ext, data))


@SETTINGS
@given(
    ext=st.sampled_from(EXTENSIONS),
    head=st.sampled_from([b"ply\n", b"\x93NUMPY", b"x,y,z\n", b"# points\n", b"3\n", b""]),
    data=st.binary(max_size=400),
)
def test_random_bytes_after_a_plausible_start(tmp_path, ext, head, data):
    _read(_write(tmp_path, ext, head + data))


@SETTINGS
@given(kind=st.sampled_from(sorted(VALID)), cut=st.floats(0.0, 1.0, exclude_max=True))
def test_truncations(tmp_path, kind, cut):
    data = VALID[kind]
    size = int(cut * len(data))
    pts = _read(_write(tmp_path, _ext(kind), data[:size]))
    if pts is None:
        return
    # Only text can be cut and still read: at a line end, or inside its last number.
    assert kind in (".csv", ".xyz", ".pts", ".ply-ascii"), kind
    # (A single line cut after its second number is a valid 2-D file.)
    assert pts.shape[1] == 3 or len(pts) == 1
    assert len(pts) <= len(TRUTH)
    np.testing.assert_array_equal(pts[:-1], TRUTH[: len(pts) - 1])
    last_line = data[:size].rstrip(b"\n").rsplit(b"\n", 1)[-1]
    truth_line = _text_rows(TRUTH[len(pts) - 1 : len(pts)], "," if kind == ".csv" else " ")
    assert truth_line.startswith(last_line)


_PLY_TYPES = ["char", "uchar", "short", "ushort", "int", "uint", "float", "double"]
_SIZES = {"char": 1, "uchar": 1, "short": 2, "ushort": 2, "int": 4, "uint": 4, "float": 4,
          "double": 8}  # fmt: skip


@SETTINGS
@given(
    fmt=st.sampled_from(["binary_little_endian", "ascii"]),
    body_fmt=st.sampled_from(["binary_little_endian", "ascii"]),
    count=st.integers(1, 80),
    ptype=st.sampled_from(_PLY_TYPES),
)
def test_mutated_ply_headers(tmp_path, fmt, body_fmt, count, ptype):
    # The body of the 40 true points (as floats), under a header that may say otherwise.
    body = VALID[".ply-binary" if body_fmt != "ascii" else ".ply-ascii"].split(b"end_header\n")[1]
    pts = _read(_write(tmp_path, ".ply", _ply_header(fmt, count, ptype) + body))
    n = len(TRUTH)
    if fmt == body_fmt == "binary_little_endian" and count * _SIZES[ptype] == n * 4:
        # The same number of bytes reinterpreted (int over float bytes, 20 doubles over 40
        # floats): indistinguishable from a real file of that type, which must read.
        assert pts is not None
        if ptype == "float":
            np.testing.assert_array_equal(pts, TRUTH)
        return
    if fmt == body_fmt == "ascii" and count == n and pts is not None:
        np.testing.assert_allclose(pts, TRUTH, rtol=1e-6)  # any type that parses the text
        return
    assert pts is None, (fmt, body_fmt, count, ptype)


@SETTINGS
@given(rows=st.integers(1, 600), seed=st.integers(0, 2**16))
def test_binary_header_over_a_text_body_is_refused(tmp_path, rows, seed):
    pts = np.random.default_rng(seed).normal(size=(rows, 3))
    data = _ply_header("binary_little_endian", rows) + _text_rows(pts)
    assert _read(_write(tmp_path, ".ply", data)) is None


@SETTINGS
@given(rows=st.integers(1, 200), seed=st.integers(0, 2**16))
def test_text_header_over_a_binary_body_is_refused(tmp_path, rows, seed):
    pts = np.random.default_rng(seed).normal(size=(rows, 3))
    data = _ply_header("ascii", rows) + pts.astype("<f4").tobytes()
    assert _read(_write(tmp_path, ".ply", data)) is None


@SETTINGS
@given(
    kind=st.sampled_from(sorted(VALID)),
    data=st.data(),
)
def test_byte_flips_and_insertions(tmp_path, kind, data):
    raw = bytearray(VALID[kind])
    pos = data.draw(st.integers(0, len(raw) - 1))
    op = data.draw(st.sampled_from(["flip", "insert", "delete"]))
    byte = data.draw(st.integers(0, 255))
    if op == "flip":
        raw[pos] = byte
    elif op == "insert":
        raw.insert(pos, byte)
    else:
        del raw[pos]
    _read(_write(tmp_path, _ext(kind), bytes(raw)))


@pytest.mark.parametrize("rows", [500])
def test_the_issue_file_exits_2_with_one_line(tmp_path, capsys, rows):
    # Before: read as garbage (values up to 5e22), exit 0 with numeric warnings, or exit 1.
    pts = np.random.default_rng(3).normal(size=(rows, 3))
    path = _write(tmp_path, ".ply", _ply_header("binary_little_endian", rows) + _text_rows(pts))
    out = tmp_path / "out"
    assert main(["fit", str(path), "--model", "two-planes", "--out", str(out), "--quiet"]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line == (
        f"mmcsa-sym: error: {path}: the PLY body does not match the header: the header says "
        "'format binary_little_endian 1.0' but the body is text (use 'format ascii 1.0')"
    )
    assert not out.exists()


def test_semicolon_separated_csv_gets_a_hint(tmp_path, capsys):
    path = _write(tmp_path, ".csv", b"x;y;z\n" + _text_rows(TRUTH, ";"))
    out = tmp_path / "out"
    assert main(["fit", str(path), "--model", "two-planes", "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line == (
        f"mmcsa-sym: error: {path}:2: 1-D data (one column); expected 2 or 3 columns; "
        "looks like ';'-separated: use commas or spaces"
    )
    # Decimal commas with ';' between the fields: the same hint on the field at fault.
    path = _write(tmp_path, ".csv", b"1,5;2,5;3,5\n")
    assert main(["fit", str(path), "--model", "two-planes", "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.endswith("cannot parse '5;2' as a number; looks like ';'-separated: use "
                         "commas or spaces")  # fmt: skip
