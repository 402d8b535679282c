"""Every kind of bad point file raises a one-line DataError naming the file (and line)."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from mmcsa_sym.errors import DataError, InputError
from mmcsa_sym.io import load_points

XYZ = [("x", "f4"), ("y", "f4"), ("z", "f4")]


def _write(path: Path, content: str | bytes) -> Path:
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def _error(path, **kw) -> str:
    """The message of the DataError raised for ``path``; checks it is one line."""
    with pytest.raises(DataError) as info:
        load_points(path, **kw)
    msg = str(info.value)
    assert "\n" not in msg and "\r" not in msg
    assert isinstance(info.value, InputError)
    return msg


def _expect(path: Path, tail: str, **kw) -> None:
    assert _error(path, **kw) == f"{path}{tail}"


def _ply_bytes(vertex: np.ndarray, *, text: bool, byte_order: str = "<", extra=()) -> bytes:
    path = Path(tempfile.mkdtemp()) / "t.ply"
    try:
        PlyData(
            [PlyElement.describe(vertex, "vertex"), *extra], text=text, byte_order=byte_order
        ).write(str(path))
        return path.read_bytes()
    finally:
        shutil.rmtree(path.parent)


# --- empty and point-less files ---------------------------------------------------------------


@pytest.mark.parametrize("ext", [".xyz", ".txt", ".pts", ".csv", ".ply", ".npy"])
def test_empty_file(tmp_path, ext):
    _expect(_write(tmp_path / f"e{ext}", b""), ": empty file")


@pytest.mark.parametrize("ext", [".xyz", ".csv"])
def test_only_comments_and_blank_lines(tmp_path, ext):
    path = _write(tmp_path / f"c{ext}", "# nothing here\n\n   \n# still nothing\n")
    _expect(path, ": no data rows (only comments or blank lines)")


def test_header_only(tmp_path):
    _expect(_write(tmp_path / "h.csv", "x,y,z\n"), ": header only, no data rows")
    _expect(_write(tmp_path / "h2.csv", "x,y,z\n# c\n\n"), ": header only, no data rows")


def test_pts_count_without_points(tmp_path):
    _expect(_write(tmp_path / "p.pts", "0\n"), ": no data rows after the point count on line 1")


def test_pts_count_mismatch(tmp_path):
    _expect(
        _write(tmp_path / "p.pts", "# scan\n5\n1 2 3\n4 5 6\n"),
        ":2: point count 5 does not match the 2 data rows",
    )


def test_ply_without_vertices(tmp_path):
    raw = _ply_bytes(np.zeros(0, dtype=XYZ), text=False)
    _expect(_write(tmp_path / "v.ply", raw), ": no points (the PLY vertex element is empty)")


def test_npy_without_rows(tmp_path):
    np.save(tmp_path / "z.npy", np.zeros((0, 3)))
    _expect(tmp_path / "z.npy", ": no points (array of shape (0, 3))")


# --- text in numbers, column counts, NaN/inf, 1-D ---------------------------------------------


def test_varying_column_counts_csv_line_17(tmp_path):
    lines = ["x,y,z", "# comment", ""] + [f"{i},{i + 1},{i + 2}" for i in range(13)]
    lines.insert(16, "1.5,2.5")  # the 17th line as an editor numbers them
    path = _write(tmp_path / "points.csv", "\n".join(lines) + "\n1,2,3\n")
    _expect(path, ":17: expected 3 columns (as in the header), found 2")


def test_header_names_more_columns_than_rows_have(tmp_path):
    _expect(
        _write(tmp_path / "h.csv", "x,y,z,w\n1,2,3\n4,5,6\n"),
        ":2: expected 4 columns (as in the header), found 3",
    )


def test_drop_invalid_nothing_left_binary(tmp_path):
    np.save(tmp_path / "n.npy", np.full((3, 2), np.nan))
    _expect(tmp_path / "n.npy", ": no valid rows (3 dropped)", drop_invalid=True)
    v = np.array([(np.nan, 0, 0)], dtype=XYZ)
    _expect(
        _write(tmp_path / "n.ply", _ply_bytes(v, text=False)),
        ": no valid rows (1 dropped)",
        drop_invalid=True,
    )


def test_varying_column_counts_xyz(tmp_path):
    _expect(
        _write(tmp_path / "p.xyz", "1 2 3\n4 5 6\n7 8 9 10\n"), ":3: expected 3 columns, found 4"
    )
    _expect(_write(tmp_path / "q.xyz", "1 2\n\n3 4 5\n"), ":3: expected 2 columns, found 3")


@pytest.mark.parametrize(
    ("ext", "content", "tail"),
    [
        (".xyz", "1 2 3\n# c\n4 five 6\n", ":3: column 2: cannot parse 'five' as a number"),
        (".csv", "x,y,z\n1,2,3\n4,5,six\n", ":3: column 3: cannot parse 'six' as a number"),
        (".csv", "1,2,3\n4,,6\n", ":2: column 2: empty field"),
        (".csv", "1,2,3\n1;2;3\n", ":2: expected 3 columns, found 1"),
        (".xyz", "1 2 3\n4 0x10 6\n", ":2: column 2: cannot parse '0x10' as a number"),
        (".txt", "1 2 3\n4 5 1.2.3\n", ":2: column 3: cannot parse '1.2.3' as a number"),
        (".csv", "1,2,3\nx,y,z\n", ":2: column 1: cannot parse 'x' as a number"),
    ],
)
def test_text_in_numeric_column(tmp_path, ext, content, tail):
    _expect(_write(tmp_path / f"t{ext}", content), tail)


def test_long_bad_token_is_shortened(tmp_path):
    msg = _error(_write(tmp_path / "t.xyz", "1 2 " + "a" * 500 + "\n"))
    assert msg.startswith(f"{tmp_path / 't.xyz'}:1: column 3: cannot parse 'aaa")
    assert len(msg) < len(str(tmp_path)) + 100


@pytest.mark.parametrize("token", ["nan", "NaN", "inf", "-inf", "Infinity", "1e999"])
@pytest.mark.parametrize(("ext", "sep"), [(".xyz", " "), (".csv", ",")])
def test_non_finite_values(tmp_path, token, ext, sep):
    content = sep.join(["1", "2", "3"]) + "\n" + sep.join(["4", token, "6"]) + "\n"
    _expect(_write(tmp_path / f"n{ext}", content), f":2: column 2: non-finite value '{token}'")


def test_non_finite_in_ignored_column_is_fine(tmp_path):
    # the 4th column is not a coordinate, so its NaN does not matter
    pts = load_points(_write(tmp_path / "n.xyz", "1 2 3 nan\n4 5 6 1\n")).points
    np.testing.assert_array_equal(pts, [[1, 2, 3], [4, 5, 6]])


def test_non_finite_ply_and_npy(tmp_path):
    v = np.array([(1, 2, 3), (4, np.nan, 6), (np.inf, 0, 0)], dtype=XYZ)
    _expect(
        _write(tmp_path / "n.ply", _ply_bytes(v, text=False)),
        ": vertex 1 (0-based) holds NaN or inf (2 such vertices)",
    )
    np.save(tmp_path / "n.npy", np.array([[1.0, 2.0], [3.0, np.inf]]))
    _expect(tmp_path / "n.npy", ": row 1 (0-based) holds NaN or inf (1 such row)")


@pytest.mark.parametrize(("ext", "content"), [(".xyz", "1\n2\n3\n"), (".csv", "# c\n1\n2\n")])
def test_one_column_text(tmp_path, ext, content):
    line = 2 if content.startswith("#") else 1
    _expect(
        _write(tmp_path / f"o{ext}", content),
        f":{line}: 1-D data (one column); expected 2 or 3 columns",
    )


def test_one_column_csv_with_header(tmp_path):
    _expect(
        _write(tmp_path / "o.csv", "x\n1\n2\n"),
        ":2: 1-D data (one column); expected 2 or 3 columns",
    )


def test_one_d_npy(tmp_path):
    np.save(tmp_path / "a.npy", np.arange(5.0))
    _expect(tmp_path / "a.npy", ": 1-D data (shape (5,)); expected shape (n, 2) or (n, 3)")
    np.save(tmp_path / "b.npy", np.arange(5.0).reshape(5, 1))
    _expect(tmp_path / "b.npy", ": 1-D data (one column); expected 2 or 3 columns")


# --- non-UTF-8 ----------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".xyz", ".csv"])
def test_non_utf8_bytes_in_data(tmp_path, ext):
    sep = "," if ext == ".csv" else " "
    content = f"1{sep}2{sep}3\n4{sep}5{sep}6\xe9\n".encode("latin-1")
    _expect(_write(tmp_path / f"u{ext}", content), ":2: column 3: not UTF-8 text (byte 0xe9)")


def test_utf16_file(tmp_path):
    # a UTF-16 file (as some Windows tools write) holds NUL bytes between the digits
    content = "1 2 3\n4 5 6\n".encode("utf-16")
    msg = _error(_write(tmp_path / "w.xyz", content))
    assert msg.startswith(f"{tmp_path / 'w.xyz'}:1: column 1: ")


# --- PLY structure ------------------------------------------------------------------------------


@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_truncated_binary_ply(tmp_path, byte_order):
    v = np.array([(i, i + 1, i + 2) for i in range(10)], dtype=XYZ)
    raw = _ply_bytes(v, text=False, byte_order=byte_order)
    path = _write(tmp_path / "t.ply", raw[:-7])  # the last vertex loses 7 of its 12 bytes
    _expect(
        path, ": PLY element 'vertex' row 9 (0-based): property 'y': file ends early (truncated?)"
    )


def test_truncated_binary_ply_in_later_element(tmp_path):
    v = np.array([(1, 2, 3)] * 3, dtype=XYZ)
    face = np.array([([0, 1, 2],)] * 4, dtype=[("vertex_indices", "i4", (3,))])
    raw = _ply_bytes(v, text=False, extra=[PlyElement.describe(face, "face")])
    msg = _error(_write(tmp_path / "t.ply", raw[:-5]))
    assert msg.startswith(f"{tmp_path / 't.ply'}: PLY element 'face' row 3 (0-based):")
    assert msg.endswith("file ends early (truncated?)")


def test_truncated_header(tmp_path):
    raw = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
    _expect(_write(tmp_path / "t.ply", raw), ":5: invalid PLY header: early end-of-file")


def test_not_a_ply(tmp_path):
    _expect(_write(tmp_path / "t.ply", "1 2 3\n"), ":1: invalid PLY header: expected 'ply'")


ASCII_HEAD = (
    "ply\nformat ascii 1.0\ncomment made by hand\nelement camera 2\nproperty float a\n"
    "element vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    "0.5\n0.25\n"
)


@pytest.mark.parametrize(
    ("body", "tail"),
    [
        (
            "1 2 3\n4 oops 6\n7 8 9\n",
            ":14: PLY element 'vertex' row 1: property 'y': malformed input",
        ),
        ("1 2 3\n4 5\n7 8 9\n", ":14: PLY element 'vertex' row 1: property 'z': early end-of-line"),
        ("1 2 3\n4 5 6\n", ":15: PLY element 'vertex' row 2: file ends early (truncated?)"),
    ],
)
def test_ascii_ply_errors_have_line_numbers(tmp_path, body, tail):
    _expect(_write(tmp_path / "a.ply", ASCII_HEAD + body), tail)


def test_ply_vertex_without_xyz(tmp_path):
    v = np.array([(1, 0, 0, 9)], dtype=[("nx", "f4"), ("ny", "f4"), ("nz", "f4"), ("red", "u1")])
    _expect(
        _write(tmp_path / "n.ply", _ply_bytes(v, text=True)),
        ": PLY 'vertex' element has no x/y/z properties (properties: nx, ny, nz, red)",
    )
    v = np.array([(1, 0)], dtype=[("x", "f4"), ("y", "f4")])
    _expect(
        _write(tmp_path / "m.ply", _ply_bytes(v, text=False)),
        ": PLY 'vertex' element has no z property (properties: x, y)",
    )


def test_ply_without_vertex_element(tmp_path):
    pts = np.array([(1, 2, 3)], dtype=XYZ)
    raw = PlyData([PlyElement.describe(pts, "point")], text=True)
    path = tmp_path / "n.ply"
    raw.write(str(path))
    _expect(path, ": PLY file has no 'vertex' element (elements: point)")


def test_ply_list_coordinate(tmp_path):
    raw = (
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar float x\n"
        "property float y\nproperty float z\nend_header\n2 1 1 2 3\n"
    )
    _expect(
        _write(tmp_path / "l.ply", raw), ": PLY vertex property 'x' is a list, expected a scalar"
    )


def test_ply_negative_count(tmp_path):
    raw = "ply\nformat ascii 1.0\nelement vertex -2\nproperty float x\nend_header\n"
    msg = _error(_write(tmp_path / "neg.ply", raw))
    assert msg.startswith(f"{tmp_path / 'neg.ply'}:")


# --- NPY structure ------------------------------------------------------------------------------


def test_npy_pickle_refused(tmp_path):
    np.save(tmp_path / "o.npy", np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    msg = _error(tmp_path / "o.npy")
    assert msg.startswith(f"{tmp_path / 'o.npy'}: not a valid .npy file: ")
    assert "allow_pickle" in msg


def test_npy_truncated_and_garbage(tmp_path):
    np.save(tmp_path / "t.npy", np.arange(30.0).reshape(10, 3))
    raw = (tmp_path / "t.npy").read_bytes()
    _write(tmp_path / "t.npy", raw[:-20])
    assert _error(tmp_path / "t.npy").startswith(f"{tmp_path / 't.npy'}: not a valid .npy file: ")
    _write(tmp_path / "g.npy", "1 2 3\n")
    assert _error(tmp_path / "g.npy").startswith(f"{tmp_path / 'g.npy'}: not a valid .npy file: ")


def test_npz_given_as_npy(tmp_path):
    np.savez(tmp_path / "z.npz", a=np.zeros((2, 3)))
    os.replace(tmp_path / "z.npz", tmp_path / "z.npy")
    _expect(tmp_path / "z.npy", ": is an .npz archive, expected a single .npy array")


@pytest.mark.parametrize(
    ("arr", "tail"),
    [
        (np.zeros((4, 4)), ": expected 2 or 3 columns, found 4"),
        (
            np.zeros((2, 3, 3)),
            ": expected a 2-D array of shape (n, 2) or (n, 3), got shape (2, 3, 3)",
        ),
        (np.zeros((2, 3), complex), ": expected an integer or float array, got dtype complex128"),
        (np.zeros((2, 3), bool), ": expected an integer or float array, got dtype bool"),
        (np.array([("a", "b")]), ": expected an integer or float array, got dtype <U1"),
    ],
)
def test_npy_bad_arrays(tmp_path, arr, tail):
    np.save(tmp_path / "b.npy", arr)
    _expect(tmp_path / "b.npy", tail)


# --- the file itself ------------------------------------------------------------------------------


def test_unknown_extension(tmp_path):
    path = _write(tmp_path / "points.las", "1 2 3\n")
    _expect(
        path, ": unsupported file extension '.las'; supported: .csv, .npy, .ply, .pts, .txt, .xyz"
    )
    _expect(
        _write(tmp_path / "points", "1 2 3\n"),
        ": no file extension; supported: .csv, .npy, .ply, .pts, .txt, .xyz",
    )


@pytest.mark.parametrize("ext", [".xyz", ".csv", ".ply", ".npy"])
def test_missing_file(tmp_path, ext):
    _expect(tmp_path / f"missing{ext}", ": no such file")
    _expect(tmp_path / "nodir" / f"missing{ext}", ": no such file")


def test_path_through_a_file(tmp_path):
    _write(tmp_path / "plain", "x")
    _expect(tmp_path / "plain" / "p.xyz", ": no such file")


@pytest.mark.parametrize("ext", [".xyz", ".ply"])
def test_directory_given(tmp_path, ext):
    (tmp_path / f"folder{ext}").mkdir()
    _expect(tmp_path / f"folder{ext}", ": is a directory, not a point file")


def test_fifo_refused_without_blocking(tmp_path):
    # opening a FIFO for reading with no writer would block forever
    os.mkfifo(tmp_path / "pipe.xyz")
    _expect(tmp_path / "pipe.xyz", ": not a regular file")


def test_device_refused(tmp_path):
    os.symlink("/dev/zero", tmp_path / "zero.xyz")
    _expect(tmp_path / "zero.xyz", ": not a regular file")


def test_read_failure_io_error(tmp_path):
    # /proc/self/mem is a regular file whose read at offset 0 fails with EIO, even as root
    os.symlink("/proc/self/mem", tmp_path / "mem.xyz")
    _expect(tmp_path / "mem.xyz", ": cannot read: Input/output error")


@contextlib.contextmanager
def _unprivileged():
    """Drop the effective uid to 'nobody' when running as root (tests run as root in CI)."""
    if os.geteuid() != 0:
        yield
        return
    os.seteuid(65534)
    try:
        yield
    finally:
        os.seteuid(0)


@pytest.fixture
def world_dir():
    # tmp_path lies under a root-only folder, which nobody could not even enter
    d = Path(tempfile.mkdtemp(prefix="mmcsa-io-"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d)


def test_permission_denied_on_read(world_dir):
    path = _write(world_dir / "secret.xyz", "1 2 3\n")
    path.chmod(0o000)
    with _unprivileged():
        _expect(path, ": cannot read: Permission denied")


def test_permission_denied_on_folder(world_dir):
    inner = world_dir / "locked"
    inner.mkdir()
    path = _write(inner / "p.csv", "1,2\n")
    inner.chmod(0o000)
    try:
        with _unprivileged():
            _expect(path, ": cannot access: Permission denied")
    finally:
        inner.chmod(0o755)
