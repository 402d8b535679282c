"""Reading good point files, drop_invalid, the fast path, and validate_points."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from mmcsa_sym.errors import DataError
from mmcsa_sym.io import LOADERS, PointFile, load_points, read_points, validate_points

SEED = 20240611


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(SEED)


def _text(rows: np.ndarray, sep: str = " ") -> str:
    # repr is the shortest exact form, so equality of the parsed floats is exact.
    return "".join(sep.join(repr(float(v)) for v in row) + "\n" for row in rows)


def _write(path: Path, content: str | bytes) -> Path:
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def _ply(path: Path, vertex: np.ndarray, *, text: bool, byte_order: str = "<", extra=()) -> Path:
    PlyData(
        [PlyElement.describe(vertex, "vertex"), *extra], text=text, byte_order=byte_order
    ).write(str(path))
    return path


# --- registry ---------------------------------------------------------------------------------


def test_registry_keys():
    assert set(LOADERS) == {".xyz", ".txt", ".pts", ".csv", ".ply", ".npy"}


def test_custom_loader_is_used_and_its_output_validated(tmp_path, monkeypatch):
    def load_foo(path, *, drop_invalid=False):
        return PointFile(np.array([[1, 2], [3, 4]]), path, "foo", 0)

    def load_bad(path, *, drop_invalid=False):
        return PointFile(np.array([[1.0, np.nan]]), path, "bad", 0)

    monkeypatch.setitem(LOADERS, ".foo", load_foo)
    monkeypatch.setitem(LOADERS, ".bad", load_bad)
    res = load_points(tmp_path / "a.foo")
    assert res.format == "foo"
    assert res.points.dtype == np.float64
    np.testing.assert_array_equal(res.points, [[1.0, 2.0], [3.0, 4.0]])
    with pytest.raises(DataError, match=r"a\.bad: 1 row\(s\) hold NaN or inf"):
        load_points(tmp_path / "a.bad")


# --- whitespace text ----------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".xyz", ".txt", ".pts", ".XYZ"])
@pytest.mark.parametrize("d", [2, 3])
def test_whitespace_exact_values(tmp_path, rng, ext, d):
    pts = rng.standard_normal((50, d)) * 10.0 ** rng.integers(-8, 8, (50, 1))
    path = _write(tmp_path / f"p{ext}", _text(pts))
    res = load_points(path)
    assert isinstance(res, PointFile)
    assert res.format == "xyz"
    assert res.path == path
    assert res.n_dropped == 0
    assert res.points.shape == (50, d)
    assert res.points.dtype == np.float64 and res.points.flags.c_contiguous
    np.testing.assert_array_equal(res.points, pts)
    np.testing.assert_array_equal(read_points(str(path)), pts)


def test_comments_blank_lines_tabs_crlf_bom(tmp_path):
    content = (
        "\ufeff# scanner output\n\n1 2 3   # first point\r\n   \t\n4\t5\t6\r\n# 9 9\n  7  8  9\n"
    )
    res = load_points(_write(tmp_path / "p.xyz", content))
    np.testing.assert_array_equal(res.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])


def test_lone_cr_line_ends(tmp_path):
    res = load_points(_write(tmp_path / "p.xyz", "1 2\r3 4\r5 6\r"))
    np.testing.assert_array_equal(res.points, [[1, 2], [3, 4], [5, 6]])


def test_non_utf8_in_comment_is_accepted(tmp_path):
    content = "# Messung M\xfcnchen\n1 2 3\n4 5 6\n".encode("latin-1")
    np.testing.assert_array_equal(
        read_points(_write(tmp_path / "p.xyz", content)), [[1, 2, 3], [4, 5, 6]]
    )


def test_more_than_three_columns_uses_first_three(tmp_path):
    # normals, colour and a text label: only x y z are parsed
    content = "1 2 3 0 0 1 255 wall\n4 5 6 0 1 0 128 floor\n"
    np.testing.assert_array_equal(
        read_points(_write(tmp_path / "p.xyz", content)), [[1, 2, 3], [4, 5, 6]]
    )
    numeric = "1 2 3 0.5 0.25\n4 5 6 0.125 1\n"
    np.testing.assert_array_equal(
        read_points(_write(tmp_path / "q.txt", numeric)), [[1, 2, 3], [4, 5, 6]]
    )


def test_pts_count_line(tmp_path, rng):
    pts = rng.random((4, 3))
    res = load_points(_write(tmp_path / "p.pts", "4\n" + _text(pts)))
    np.testing.assert_array_equal(res.points, pts)
    # in a .xyz file the same line is data: a first row of one column
    with pytest.raises(DataError, match=r"p\.xyz:1: 1-D data \(one column\)"):
        load_points(_write(tmp_path / "p.xyz", "4\n" + _text(pts)))


def test_special_spellings(tmp_path):
    content = "1e3 -2.5E-2 +3\n.5 -0 1_0\n"
    res = read_points(_write(tmp_path / "p.xyz", content))
    np.testing.assert_array_equal(res, [[1000.0, -0.025, 3.0], [0.5, -0.0, 10.0]])
    assert np.signbit(res[1, 1])


# --- CSV ----------------------------------------------------------------------------------------


def test_csv_without_header(tmp_path, rng):
    pts = rng.standard_normal((30, 3))
    res = load_points(_write(tmp_path / "p.csv", _text(pts, ",")))
    assert res.format == "csv"
    np.testing.assert_array_equal(res.points, pts)


@pytest.mark.parametrize(
    ("header", "row", "expected"),
    [
        ("x,y,z", "1,2,3", [1, 2, 3]),
        ("X, Y, Z", "1, 2, 3", [1, 2, 3]),
        ('"x","y","z"', "1,2,3", [1, 2, 3]),
        ("id,Z,y,X,label", "7,3,2,1,wall", [1, 2, 3]),
        ("x,y", "1,2", [1, 2]),
        ("reference,sheet,x,y,success", "0,1,5,6,1", [5, 6]),
        ("a,b,c,d", "1,2,3,4", [1, 2, 3]),  # no x/y names: by position
        ("u,v", "1,2", [1, 2]),
    ],
)
def test_csv_header(tmp_path, header, row, expected):
    content = f"# exported\n{header}\n{row}\n{row}\n"
    res = read_points(_write(tmp_path / "p.csv", content))
    np.testing.assert_array_equal(res, [expected, expected])


def test_csv_header_not_detected_for_numeric_first_row(tmp_path):
    np.testing.assert_array_equal(
        read_points(_write(tmp_path / "p.csv", "1,2\n3,4\n")), [[1, 2], [3, 4]]
    )


def test_csv_trailing_comma_and_spaces(tmp_path):
    content = "x,y,z,\n 1 , 2 ,3,\n4,5,6,\n"
    np.testing.assert_array_equal(
        read_points(_write(tmp_path / "p.csv", content)), [[1, 2, 3], [4, 5, 6]]
    )


# --- PLY ----------------------------------------------------------------------------------------


def _rich_vertex(rng, n=20, coord="f8"):
    v = np.empty(
        n,
        dtype=[
            ("nx", "f4"),
            ("x", coord),
            ("y", coord),
            ("red", "u1"),
            ("z", coord),
            ("intensity", "f4"),
        ],
    )
    xyz = rng.standard_normal((n, 3))
    if np.dtype(coord).kind in "iu":
        xyz = np.round(xyz * 100)
    v["x"], v["y"], v["z"] = xyz.T
    v["nx"], v["red"], v["intensity"] = 0.5, 200, 1.5
    return v


@pytest.mark.parametrize(("text", "byte_order"), [(True, "="), (False, "<"), (False, ">")])
def test_ply_formats_extra_properties_and_elements(tmp_path, rng, text, byte_order):
    v = _rich_vertex(rng)
    face = np.array([([0, 1, 2],), ([2, 3, 4],)], dtype=[("vertex_indices", "i4", (3,))])
    camera = np.array([(1.0, 2.0)], dtype=[("view_px", "f4"), ("view_py", "f4")])
    path = _ply(
        tmp_path / "p.ply",
        v,
        text=text,
        byte_order=byte_order,
        extra=[PlyElement.describe(face, "face"), PlyElement.describe(camera, "camera")],
    )
    res = load_points(path)
    assert res.format == "ply" and res.n_dropped == 0
    assert res.points.shape == (20, 3) and res.points.dtype == np.float64
    assert res.points.flags.c_contiguous
    np.testing.assert_array_equal(res.points, np.column_stack([v["x"], v["y"], v["z"]]))


@pytest.mark.parametrize("coord", ["f4", "i4", "u2"])
def test_ply_coordinate_types(tmp_path, rng, coord):
    if coord == "u2":
        v = np.array([(1, 2, 3), (40000, 5, 6)], dtype=[("x", coord), ("y", coord), ("z", coord)])
    else:
        v = _rich_vertex(rng, coord=coord)
    res = read_points(_ply(tmp_path / "p.ply", v, text=False))
    np.testing.assert_array_equal(res, np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64))


def test_ply_2d_like_data_is_still_3d(tmp_path):
    v = np.array([(1.0, 2.0, 0.0), (3.0, 4.0, 0.0)], dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    assert read_points(_ply(tmp_path / "p.ply", v, text=True)).shape == (2, 3)


# --- NPY ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("dtype", ["f8", "f4", "i8", "u1"])
def test_npy(tmp_path, rng, d, dtype):
    arr = (rng.random((15, d)) * 100).astype(dtype)
    arr = np.asfortranarray(arr)
    np.save(tmp_path / "p.npy", arr)
    res = load_points(tmp_path / "p.npy")
    assert res.format == "npy" and res.points.dtype == np.float64
    assert res.points.flags.c_contiguous
    np.testing.assert_array_equal(res.points, arr.astype(np.float64))


# --- drop_invalid -------------------------------------------------------------------------------


def test_drop_invalid_text(tmp_path):
    content = (
        "1 2 3\n"
        "4 abc 6\n"  # text
        "7 8\n"  # wrong column count
        "nan 1 1\n"  # NaN
        "1 inf 1\n"  # inf
        "9 10 11 # ok\n"
        "12 13 14 15\n"  # wrong column count
        "16 17 \xff\n"  # not UTF-8
    ).encode("latin-1")
    path = _write(tmp_path / "p.xyz", content)
    res = load_points(path, drop_invalid=True)
    np.testing.assert_array_equal(res.points, [[1, 2, 3], [9, 10, 11]])
    assert res.n_dropped == 6
    with pytest.raises(DataError, match=r"p\.xyz:2: column 2: cannot parse 'abc'"):
        load_points(path)


def test_drop_invalid_majority_decides_dimension(tmp_path):
    # the first line is 2-D but most lines are 3-D
    content = "1 2\n1 2 3\n4 5 6\n7 8 9\n10 11\n"
    res = load_points(_write(tmp_path / "p.xyz", content), drop_invalid=True)
    np.testing.assert_array_equal(res.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    assert res.n_dropped == 2
    # a tie goes to the count of the earliest line
    res = load_points(_write(tmp_path / "q.xyz", "1 2\n1 2 3\n4 5\n6 7 8\n"), drop_invalid=True)
    np.testing.assert_array_equal(res.points, [[1, 2], [4, 5]])


def test_drop_invalid_csv_header_fixes_columns(tmp_path):
    content = "x,y,z\n1,2\n3,4\n5,6,7\n8,9,x\n"
    res = load_points(_write(tmp_path / "p.csv", content), drop_invalid=True)
    np.testing.assert_array_equal(res.points, [[5, 6, 7]])
    assert res.n_dropped == 3


def test_drop_invalid_clean_file_drops_nothing(tmp_path, rng):
    pts = rng.random((10, 3))
    res = load_points(_write(tmp_path / "p.xyz", _text(pts)), drop_invalid=True)
    assert res.n_dropped == 0
    np.testing.assert_array_equal(res.points, pts)


def test_drop_invalid_pts_count_not_checked(tmp_path):
    res = load_points(_write(tmp_path / "p.pts", "3\n1 2 3\nbad 1 1\n4 5 6\n"), drop_invalid=True)
    assert res.n_dropped == 1 and res.points.shape == (2, 3)


def test_drop_invalid_ply_and_npy(tmp_path):
    v = np.array(
        [(1, 2, 3), (np.nan, 0, 0), (4, 5, 6), (0, -np.inf, 0)],
        dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")],
    )
    res = load_points(_ply(tmp_path / "p.ply", v, text=False), drop_invalid=True)
    np.testing.assert_array_equal(res.points, [[1, 2, 3], [4, 5, 6]])
    assert res.n_dropped == 2
    np.save(tmp_path / "p.npy", np.array([[1.0, 2.0], [np.nan, 1.0], [3.0, 4.0]]))
    res = load_points(tmp_path / "p.npy", drop_invalid=True)
    np.testing.assert_array_equal(res.points, [[1, 2], [3, 4]])
    assert res.n_dropped == 1


def test_drop_invalid_nothing_left(tmp_path):
    with pytest.raises(DataError, match=r"^\S*p\.xyz: no valid rows \(2 dropped\)$"):
        load_points(_write(tmp_path / "p.xyz", "1 2 nan\na b c\n"), drop_invalid=True)


# --- speed and line numbers in big files ---------------------------------------------------------


def _big_block(rng, rows: int, sep: str) -> tuple[str, np.ndarray]:
    block = np.round(rng.standard_normal((1000, 3)), 6)
    text = _text(block, sep) * (rows // 1000)
    return text, np.tile(block, (rows // 1000, 1))


@pytest.mark.parametrize(("ext", "sep"), [(".xyz", " "), (".csv", ",")])
def test_million_rows_load_fast(tmp_path, rng, ext, sep):
    text, expected = _big_block(rng, 1_000_000, sep)
    path = _write(tmp_path / f"big{ext}", text)
    t0 = time.perf_counter()
    pts = read_points(path)
    elapsed = time.perf_counter() - t0
    np.testing.assert_array_equal(pts, expected)
    # measured 0.5-0.7 s here (1.1-1.3 s with 17-digit values); the requirement is "a couple
    # of seconds", the bound leaves room for a loaded CI machine
    assert elapsed < 4.0, f"1e6 rows took {elapsed:.2f} s"


def test_error_line_number_deep_in_big_file(tmp_path, rng):
    text, _ = _big_block(rng, 100_000, " ")
    lines = text.splitlines(keepends=True)
    lines.insert(50_000, "# a comment line\n\n")  # one physical entry holding two lines
    lines.insert(90_000, "1 2 oops\n")
    path = _write(tmp_path / "big.xyz", "".join(lines))
    # lines before the bad one: 90_000 list entries, one of which holds two lines
    with pytest.raises(DataError, match=r"big\.xyz:90002: column 3: cannot parse 'oops'"):
        read_points(path)


# --- validate_points ----------------------------------------------------------------------------


def test_validate_points_converts():
    out = validate_points([[1, 2, 3], [4, 5, 6]])
    assert out.dtype == np.float64 and out.flags.c_contiguous and out.shape == (2, 3)
    arr = np.asfortranarray(np.arange(6.0).reshape(3, 2))
    out = validate_points(arr, dim=2)
    assert out.flags.c_contiguous
    np.testing.assert_array_equal(out, arr)


def test_validate_points_copy_flag():
    arr = np.zeros((4, 3))
    assert validate_points(arr) is arr
    out = validate_points(arr, copy=True)
    assert out is not arr and not np.shares_memory(out, arr)


@pytest.mark.parametrize(
    ("value", "kwargs", "message"),
    [
        (
            np.zeros(3),
            {},
            r"points: expected a 2-D array of shape \(n, d\), got 1-D array of "
            r"shape \(3,\); a single point must be passed as shape \(1, d\)",
        ),
        (np.zeros((2, 2, 2)), {}, r"points: expected a 2-D array .* got 3-D"),
        (np.zeros((5, 4)), {}, r"points: expected 2 or 3 columns \(2-D or 3-D points\), got 4"),
        (np.zeros((5, 1)), {}, r"got 1$"),
        (np.zeros((0, 3)), {}, r"points: no points \(array of shape \(0, 3\)\)"),
        (
            np.array([[0, 0], [1, np.inf], [np.nan, 0]]),
            {},
            r"points: 2 row\(s\) hold NaN or inf, the first is row 1 \(0-based\)",
        ),
        (
            np.zeros((3, 2)),
            {"dim": 3, "model_name": "two-planes"},
            r"^points: model 'two-planes' expects 3-D points, got 2-D$",
        ),
        (
            np.zeros((3, 3)),
            {"dim": 2, "name": "references"},
            r"^references: expected 2-D points, got 3-D$",
        ),
        ([[1, 2], [3]], {}, r"points: not a numeric array"),
        ([["a", "b"]], {}, r"points: expected a real numeric array, got dtype <U1"),
        (np.zeros((2, 2), complex), {}, r"got dtype complex128"),
        ("1 2", {}, r"points: expected a numeric array .* got a string"),
    ],
)
def test_validate_points_errors(value, kwargs, message):
    with pytest.raises(DataError, match=message) as info:
        validate_points(value, **kwargs)
    assert "\n" not in str(info.value)


def test_long_comment_block_before_header(tmp_path, rng):
    # the preamble lies beyond the first 64 KiB that are looked at first
    pts = rng.random((5, 3))
    comments = "".join(f"# provenance line {i:06d} {'.' * 60}\n" for i in range(2000))
    path = _write(tmp_path / "p.csv", comments + "x,y,z\n" + _text(pts, ","))
    assert path.stat().st_size > 1 << 17
    np.testing.assert_array_equal(read_points(path), pts)


def test_validate_points_dimension_reported_before_nan():
    arr = np.array([[np.nan, 0.0], [1.0, 2.0]])
    with pytest.raises(
        DataError, match=r"^points: model 'two-planes' expects 3-D points, got 2-D$"
    ):
        validate_points(arr, dim=3, model_name="two-planes")


def test_drop_invalid_across_parse_chunks(tmp_path, rng):
    # the scan converts rows in chunks and redoes a chunk row by row when it holds a bad token
    pts = np.round(rng.standard_normal((10_000, 3)), 9)
    lines = _text(pts).splitlines(keepends=True)
    bad = {0: "x 1 2\n", 4095: "1 2 three\n", 4096: "nan 0 0\n", 8191: "1 2\n", 9999: "1 inf 2\n"}
    for i, line in bad.items():
        lines[i] = line
    res = load_points(_write(tmp_path / "p.xyz", "".join(lines)), drop_invalid=True)
    keep = np.ones(len(pts), bool)
    keep[list(bad)] = False
    assert res.n_dropped == len(bad)
    np.testing.assert_array_equal(res.points, pts[keep])
    with pytest.raises(DataError, match=r"p\.xyz:1: column 1: cannot parse 'x' as a number$"):
        load_points(tmp_path / "p.xyz")
