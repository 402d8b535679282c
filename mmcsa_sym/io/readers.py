"""Point-cloud readers behind a loader registry keyed by file extension.

Supported formats
-----------------
``.xyz``, ``.txt``, ``.pts``
    Whitespace separated numbers, one point per line. ``#`` starts a comment (whole line or
    trailing); blank lines are ignored. Every data line must have the same number of columns
    as the first one (as the header, for ``.csv`` with a header). Two columns give 2-D points,
    three give 3-D points; with more than three columns (normals, colours, intensity, ...)
    the first three are the coordinates and the others are ignored (they are not even
    parsed). One column is an error ("1-D data"). A ``.pts`` file may start with a line
    holding a single integer, the point count; when present it must equal the number of data
    lines (not checked with ``drop_invalid=True``).
``.csv``
    Comma separated, same rules as above (``#`` comments too). The first row is a header when
    none of its fields is a number. If the header names columns ``x`` and ``y`` (and ``z``),
    case-insensitively, those columns are used in that order (so ``id,x,y,z,label`` works);
    otherwise the columns are taken by position as for ``.xyz``. Quoted fields are not
    supported.
``.ply``
    ASCII or binary (little or big endian), read with :mod:`plyfile`. The ``x``, ``y``, ``z``
    properties of the ``vertex`` element are the points, always 3-D; other properties and
    elements (normals, colours, faces, ...) are ignored.
``.npy``
    ``numpy.load(allow_pickle=False)``; a 2-D integer or float array with 2 or 3 columns.

Text files are UTF-8 (a leading byte-order mark is accepted). Bytes that are not UTF-8 are
accepted inside comments only.

Every problem with a file raises :class:`~mmcsa_sym.errors.DataError` with a one-line message
that names the file and, for text formats, the 1-based line number, e.g.
``points.csv:17: expected 3 columns, found 2``.

With ``drop_invalid=True`` the data rows that cannot be parsed, that hold NaN or inf in a
coordinate, or whose column count differs from the file's column count are skipped and counted
in :attr:`PointFile.n_dropped`. The file's column count is the header's when there is one, else
the most common column count of the data lines (the earliest one on a tie). For ``.ply`` and
``.npy`` only vertices/rows with NaN or inf coordinates can be dropped; a file that cannot be
decoded is an error in either mode.

New formats are added by registering a function ``loader(path: Path, *, drop_invalid: bool)
-> PointFile`` in :data:`LOADERS` under the lower-case extension (with the dot).
"""

from __future__ import annotations

import contextlib
import gc
import io
import math
import re
import stat
import warnings
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np

from mmcsa_sym.errors import DataError

__all__ = [
    "LOADERS",
    "PointFile",
    "load_csv",
    "load_npy",
    "load_ply",
    "load_points",
    "load_pts",
    "load_xyz",
    "read_points",
    "validate_points",
]

_BOM = b"\xef\xbb\xbf"
# The preamble (count line, header, first data line) is looked for in this many leading bytes
# before splitting the whole file, so the fast path does not pay for a full split.
_PREFIX_BYTES = 1 << 16
_MAX_TOKEN = 40  # longest token quoted verbatim in an error message
_PLURAL = {"vertex": "vertices", "row": "rows"}


@dataclass(frozen=True, eq=False)
class PointFile:
    """Points read from a file.

    Attributes
    ----------
    points : (n, d) float
        The coordinates, float64 and C-contiguous, ``d`` is 2 or 3, all finite, ``n >= 1``.
    path : Path
        The file as it was given.
    format : str
        ``"xyz"`` (also for ``.txt`` and ``.pts``), ``"csv"``, ``"ply"`` or ``"npy"``.
    n_dropped : int
        Number of rows skipped because of ``drop_invalid=True`` (0 otherwise).
    """

    points: np.ndarray
    path: Path
    format: str
    n_dropped: int = 0


# ----------------------------------------------------------------------------------------------
# Array validation (shared with the estimator)
# ----------------------------------------------------------------------------------------------


def validate_points(
    points,
    *,
    dim: int | None = None,
    name: str = "points",
    model_name: str | None = None,
    copy: bool = False,
) -> np.ndarray:
    """Check an array-like of points and return it as a float64 (n, d) array.

    Parameters
    ----------
    points : array_like, (n, d)
        Coordinates, ``d`` in (2, 3).
    dim : int, optional
        Required dimension ``d``.
    name : str
        What the array is called in error messages (a parameter name or a file name).
    model_name : str, optional
        Named in the message when ``d != dim``:
        ``points: model 'two-planes' expects 3-D points, got 2-D``.
    copy : bool
        Always return a new array. Otherwise the input itself is returned when it already is a
        C-contiguous float64 array.

    Returns
    -------
    points : (n, d) float
        C-contiguous float64.

    Raises
    ------
    DataError
        Not numeric, not 2-D, ``d`` not in (2, 3), no rows, NaN or inf, or ``d != dim``.
    """
    if isinstance(points, str | bytes):
        raise DataError(f"{name}: expected a numeric array of shape (n, d), got a string")
    try:
        arr = np.asarray(points)
    except (ValueError, TypeError) as exc:  # ragged nested sequences
        raise DataError(f"{name}: not a numeric array of shape (n, d) ({_one_line(exc)})") from exc
    if arr.dtype.kind not in "biuf":
        raise DataError(
            f"{name}: expected a real numeric array, got dtype {arr.dtype} of shape {arr.shape}"
        )
    if arr.ndim != 2:
        hint = "; a single point must be passed as shape (1, d)" if arr.ndim == 1 else ""
        raise DataError(
            f"{name}: expected a 2-D array of shape (n, d), got {arr.ndim}-D array of shape "
            f"{arr.shape}{hint}"
        )
    n, d = arr.shape
    if d not in (2, 3):
        raise DataError(f"{name}: expected 2 or 3 columns (2-D or 3-D points), got {d}")
    if n == 0:
        raise DataError(f"{name}: no points (array of shape {arr.shape})")
    if copy:
        arr = np.array(arr, dtype=np.float64, order="C")
    else:
        arr = np.ascontiguousarray(arr, dtype=np.float64)
    if dim is not None and d != dim:
        who = f"model '{model_name}' expects" if model_name else "expected"
        raise DataError(f"{name}: {who} {dim}-D points, got {d}-D")
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise DataError(
            f"{name}: {bad.size} row(s) hold NaN or inf, the first is row {bad[0]} (0-based)"
        )
    return arr


# ----------------------------------------------------------------------------------------------
# Registry and entry points
# ----------------------------------------------------------------------------------------------


def load_points(path: str | PathLike, *, drop_invalid: bool = False) -> PointFile:
    """Read a point cloud, choosing the reader by the file extension.

    Parameters
    ----------
    path : str or path-like
        A ``.xyz``, ``.txt``, ``.pts``, ``.csv``, ``.ply`` or ``.npy`` file (see the module
        docstring for the rules of each format). The extension is matched case-insensitively.
    drop_invalid : bool
        Skip bad rows instead of raising, and count them in ``n_dropped``.

    Returns
    -------
    PointFile
        ``points`` is (n, d) float64 with d in (2, 3).

    Raises
    ------
    DataError
        Unknown extension, missing or unreadable file, or invalid content; the message names
        the file (and the line, for text formats).
    """
    path = Path(path)
    ext = path.suffix.lower()
    loader = LOADERS.get(ext)
    if loader is None:
        supported = ", ".join(sorted(LOADERS))
        what = f"unsupported file extension '{path.suffix}'" if ext else "no file extension"
        raise DataError(f"{path}: {what}; supported: {supported}")
    result = loader(path, drop_invalid=drop_invalid)
    # Re-checked here so that a loader registered by a user obeys the same contract.
    points = validate_points(result.points, name=str(path))
    if points is not result.points:
        result = PointFile(points, result.path, result.format, result.n_dropped)
    return result


def read_points(path: str | PathLike, *, drop_invalid: bool = False) -> np.ndarray:
    """Read a point cloud and return its coordinates.

    Same as ``load_points(path, drop_invalid=drop_invalid).points``.

    Returns
    -------
    points : (n, d) float
    """
    return load_points(path, drop_invalid=drop_invalid).points


def load_xyz(path: Path, *, drop_invalid: bool = False) -> PointFile:
    """Read whitespace separated text (``.xyz``, ``.txt``)."""
    return _load_text(
        path, delimiter=None, allow_header=False, allow_count=False, drop_invalid=drop_invalid
    )


def load_pts(path: Path, *, drop_invalid: bool = False) -> PointFile:
    """Read whitespace separated text with an optional leading point-count line (``.pts``)."""
    return _load_text(
        path, delimiter=None, allow_header=False, allow_count=True, drop_invalid=drop_invalid
    )


def load_csv(path: Path, *, drop_invalid: bool = False) -> PointFile:
    """Read comma separated text with an optional header row (``.csv``)."""
    return _load_text(
        path, delimiter=",", allow_header=True, allow_count=False, drop_invalid=drop_invalid
    )


# ----------------------------------------------------------------------------------------------
# Reading bytes
# ----------------------------------------------------------------------------------------------


def _read_bytes(path: Path) -> bytes:
    """Whole content of a regular file, with every OS failure turned into a DataError."""
    try:
        st = path.stat()
    except (FileNotFoundError, NotADirectoryError) as exc:
        raise DataError(f"{path}: no such file") from exc
    except OSError as exc:
        raise DataError(f"{path}: cannot access: {_os_reason(exc)}") from exc
    if stat.S_ISDIR(st.st_mode):
        raise DataError(f"{path}: is a directory, not a point file")
    if not stat.S_ISREG(st.st_mode):
        # Opening a FIFO or a device could block forever or read without end.
        raise DataError(f"{path}: not a regular file")
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except OSError as exc:
        raise DataError(f"{path}: cannot read: {_os_reason(exc)}") from exc


def _os_reason(exc: OSError) -> str:
    return exc.strerror or _one_line(exc)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# ----------------------------------------------------------------------------------------------
# Text formats
# ----------------------------------------------------------------------------------------------

_Record = tuple[int, list[str]]  # (1-based line number, fields)


@dataclass
class _Preamble:
    count: int | None = None  # the .pts point count
    count_line: int = 0
    header: list[str] | None = None
    header_line: int = 0
    first: _Record | None = None  # first data record

    @property
    def skip(self) -> int:
        """Number of physical lines before the first data line that may be skipped blindly."""
        return max(self.count_line, self.header_line)


_COMMENT = re.compile(r"#[^\n]*")


def _text_lines(data: bytes) -> list[str]:
    """Decoded lines without comments, split at LF, CRLF and lone CR as an editor numbers them."""
    # surrogateescape keeps undecodable bytes as lone surrogates: harmless in a comment,
    # and in a field they make float() fail, which is then reported as "not UTF-8".
    text = data.decode("utf-8", "surrogateescape")
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    if "#" in text:
        text = _COMMENT.sub("", text)
    return text.split("\n")


def _records(lines: list[str], delimiter: str | None) -> Iterator[_Record]:
    """The data lines as (line number, fields); blank lines are left out.

    CSV fields keep their surrounding blanks: ``float()`` ignores them and the header names
    are stripped where they are compared.
    """
    # Comprehensions rather than a loop: this runs once per line of a big file.
    if delimiter is None:
        split = [line.split() for line in lines]
    else:
        split = [line.split(delimiter) if line and not line.isspace() else None for line in lines]
    return iter([(i, f) for i, f in enumerate(split, 1) if f])


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _preamble(records: Iterator[_Record], *, allow_header: bool, allow_count: bool) -> _Preamble:
    """Consume the count line, the header and the first data record from ``records``."""
    pre = _Preamble()
    rec = next(records, None)
    if rec is None:
        return pre
    if allow_count and len(rec[1]) == 1 and rec[1][0].isascii() and rec[1][0].isdigit():
        pre.count, pre.count_line = int(rec[1][0]), rec[0]
        rec = next(records, None)
        if rec is None:
            return pre
    if allow_header and not any(_is_number(f) for f in rec[1]):
        pre.header, pre.header_line = rec[1], rec[0]
        rec = next(records, None)
    pre.first = rec
    return pre


def _columns(header: list[str] | None, ncols: int) -> list[int]:
    """Indices of the coordinate columns."""
    if header is not None:
        names = [h.strip().strip("\"'").strip().lower() for h in header]
        if "x" in names and "y" in names:
            wanted = ["x", "y", "z"] if "z" in names else ["x", "y"]
            return [names.index(w) for w in wanted]
    return list(range(min(ncols, 3)))


def _quote(token: str) -> str:
    shown = token if len(token) <= _MAX_TOKEN else token[: _MAX_TOKEN - 3] + "..."
    return repr(shown)


def _field_problem(token: str) -> str | None:
    """Why ``token`` is not a finite coordinate, or None when it is one."""
    try:
        value = float(token)
    except ValueError:
        bad = [c for c in token if "\udc80" <= c <= "\udcff"]
        if bad:
            return f"not UTF-8 text (byte 0x{ord(bad[0]) - 0xDC00:02x})"
        if not token.strip():
            return "empty field"
        hint = "; looks like ';'-separated: use commas or spaces" if ";" in token else ""
        return f"cannot parse {_quote(token.strip())} as a number{hint}"
    if not math.isfinite(value):
        return f"non-finite value {_quote(token.strip())}"
    return None


def _no_rows(path: Path, pre: _Preamble) -> DataError:
    if pre.header is not None:
        return DataError(f"{path}: header only, no data rows")
    if pre.count is not None:
        return DataError(f"{path}: no data rows after the point count on line {pre.count_line}")
    return DataError(f"{path}: no data rows (only comments or blank lines)")


def _one_d(path: Path, lineno: int, fields: list[str] | None = None) -> DataError:
    hint = ""
    if fields is not None and len(fields) == 1:
        for sep in (";", "|"):
            # Two separators or more (a 2-D or 3-D point): a field separator, not a typo.
            if fields[0].count(sep) >= 1 and all(
                _is_number(f) for f in fields[0].split(sep) if f.strip()
            ):
                hint = f"; looks like '{sep}'-separated: use commas or spaces"
                break
    return DataError(f"{path}:{lineno}: 1-D data (one column); expected 2 or 3 columns{hint}")


def _check_count(path: Path, pre: _Preamble, nrows: int) -> None:
    if pre.count is not None and pre.count != nrows:
        raise DataError(
            f"{path}:{pre.count_line}: point count {pre.count} does not match the {nrows} data rows"
        )


def _load_text(
    path: Path,
    *,
    delimiter: str | None,
    allow_header: bool,
    allow_count: bool,
    drop_invalid: bool,
) -> PointFile:
    data = _read_bytes(path)
    if not data:
        raise DataError(f"{path}: empty file")
    if data.startswith(_BOM):
        data = data[len(_BOM) :]

    # The preamble from a prefix of the file; the last, possibly cut, line is left out.
    full = len(data) <= _PREFIX_BYTES
    lines = _text_lines(data) if full else _text_lines(data[:_PREFIX_BYTES])[:-1]
    pre = _preamble(_records(lines, delimiter), allow_header=allow_header, allow_count=allow_count)
    if pre.first is None and not full:
        pre = _preamble(
            _records(_text_lines(data), delimiter),
            allow_header=allow_header,
            allow_count=allow_count,
        )
    if pre.first is None:
        raise _no_rows(path, pre)

    fmt = "csv" if delimiter == "," else "xyz"
    points = _fast_parse(data, pre, delimiter)
    if points is not None:
        if not drop_invalid:
            _check_count(path, pre, len(points))
        return PointFile(points, path, fmt, 0)
    with _gc_paused():
        points, n_dropped = _slow_parse(
            path,
            data,
            delimiter,
            allow_header=allow_header,
            allow_count=allow_count,
            drop_invalid=drop_invalid,
        )
    return PointFile(points, path, fmt, n_dropped)


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector.

    The line scan creates millions of small lists and none of them cyclic; the collector
    would walk them again and again, which makes the scan about five times slower.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _fast_parse(data: bytes, pre: _Preamble, delimiter: str | None) -> np.ndarray | None:
    """Vectorised parse of a well-formed file; None when anything is unusual.

    ``np.loadtxt`` does not tell which line is at fault and differs from the line scan in
    small ways (lone CR line ends, non-numeric extra columns), so any failure or any
    non-finite coordinate sends the file to :func:`_slow_parse`, which defines the semantics
    and the messages. Only results equal to what the scan would return are returned here.
    """
    assert pre.first is not None
    # loadtxt counts lines at "\n" only; with lone "\r" line ends the line numbers differ.
    if b"\r" in data and data.count(b"\r") != data.count(b"\r\n"):
        return None
    ncols = len(pre.header) if pre.header is not None else len(pre.first[1])
    if ncols < 2:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arr = np.loadtxt(
                io.BytesIO(data),
                dtype=np.float64,
                comments="#",
                delimiter=delimiter,
                skiprows=pre.skip,
                ndmin=2,
                encoding="latin1",  # any byte decodes; non-ASCII can only fail to parse
            )
    except ValueError:
        return None
    if arr.ndim != 2 or arr.shape[1] != ncols or arr.shape[0] == 0:
        return None
    points = np.ascontiguousarray(arr[:, _columns(pre.header, ncols)])
    if not np.isfinite(points).all():
        return None
    return points


def _slow_parse(
    path: Path,
    data: bytes,
    delimiter: str | None,
    *,
    allow_header: bool,
    allow_count: bool,
    drop_invalid: bool,
) -> tuple[np.ndarray, int]:
    """Line-by-line parse that reports (or, with ``drop_invalid``, skips) the bad lines."""
    records = _records(_text_lines(data), delimiter)
    pre = _preamble(records, allow_header=allow_header, allow_count=allow_count)
    if pre.first is None:
        raise _no_rows(path, pre)
    rest = [pre.first, *records]
    if pre.header is not None:
        ncols = len(pre.header)
    elif drop_invalid:
        # Counter keeps first-insertion order, so most_common breaks ties by first line.
        ncols = Counter(len(f) for _, f in rest).most_common(1)[0][0]
    else:
        ncols = len(pre.first[1])
    if ncols == 1:
        raise _one_d(path, pre.first[0], pre.first[1])
    cols = _columns(pre.header, ncols)

    # Rows with the right column count, up to the first wrong one unless it is dropped.
    count_error: _Record | None = None
    kept: list[_Record] = []
    for rec in rest:
        if len(rec[1]) == ncols:
            kept.append(rec)
        elif not drop_invalid:
            count_error = rec
            break
    values, ok = _parse_columns([f for _, f in kept], cols)

    if not drop_invalid:
        bad = np.flatnonzero(~ok)
        if bad.size:  # earlier than count_error, which ends the kept rows
            lineno, fields = kept[bad[0]]
            for j in cols:
                problem = _field_problem(fields[j])
                if problem is not None:
                    raise DataError(f"{path}:{lineno}: column {j + 1}: {problem}")
            raise AssertionError("unreachable: a row failed but no field is at fault")
        if count_error is not None:
            where = " (as in the header)" if pre.header is not None else ""
            raise DataError(
                f"{path}:{count_error[0]}: expected {ncols} columns{where}, "
                f"found {len(count_error[1])}"
            )
        _check_count(path, pre, len(values))
        return values, 0
    n_dropped = len(rest) - int(ok.sum())
    if n_dropped == len(rest):
        raise DataError(f"{path}: no valid rows ({n_dropped} dropped)")
    return np.ascontiguousarray(values[ok]), n_dropped


_CHUNK_ROWS = 4096


def _parse_columns(rows: list[list[str]], cols: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Floats of the columns ``cols`` of every row, and which rows are all finite numbers.

    Chunks are converted by NumPy at once (same syntax as ``float()``); only a chunk that
    holds a bad token is redone row by row.
    """
    d = len(cols)
    values = np.full((len(rows), d), np.nan)
    for start in range(0, len(rows), _CHUNK_ROWS):
        chunk = rows[start : start + _CHUNK_ROWS]
        tokens = [f[j] for f in chunk for j in cols]
        try:
            values[start : start + len(chunk)] = np.array(tokens, dtype=np.float64).reshape(-1, d)
        except ValueError:
            for i, f in enumerate(chunk, start):
                try:
                    values[i] = [float(f[j]) for j in cols]
                except ValueError:
                    pass  # stays NaN, so it counts as bad below
    return values, np.isfinite(values).all(axis=1)


# ----------------------------------------------------------------------------------------------
# PLY
# ----------------------------------------------------------------------------------------------


def load_ply(path: Path, *, drop_invalid: bool = False) -> PointFile:
    """Read the ``x``, ``y``, ``z`` properties of the ``vertex`` element of a PLY file."""
    import plyfile  # only needed for this format

    data = _read_bytes(path)
    if not data:
        raise DataError(f"{path}: empty file")
    stream = io.BytesIO(data)
    try:
        ply = plyfile.PlyData.read(stream)
        end = None if ply.text else stream.tell()
    except plyfile.PlyHeaderParseError as exc:
        raise DataError(f"{path}:{exc.line}: invalid PLY header: {exc.message}") from exc
    except plyfile.PlyElementParseError as exc:
        raise DataError(_ply_element_error(path, data, exc)) from exc
    except (plyfile.PlyParseError, ValueError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: invalid PLY file: {_one_line(exc)}") from exc

    _check_ply_body(path, data, ply, end)
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise DataError(
            f"{path}: PLY file has no 'vertex' element (elements: {', '.join(names) or 'none'})"
        )
    vertex = ply["vertex"]
    props = {p.name: p for p in vertex.properties}
    missing = [c for c in "xyz" if c not in props]
    if missing:
        raise DataError(
            f"{path}: PLY 'vertex' element has no {'/'.join(missing)} "
            f"propert{'y' if len(missing) == 1 else 'ies'} "
            f"(properties: {', '.join(props) or 'none'})"
        )
    for c in "xyz":
        if isinstance(props[c], plyfile.PlyListProperty):
            raise DataError(f"{path}: PLY vertex property '{c}' is a list, expected a scalar")
    if vertex.count == 0:
        raise DataError(f"{path}: no points (the PLY vertex element is empty)")
    points = np.column_stack([np.asarray(vertex[c], dtype=np.float64) for c in "xyz"])
    points, n_dropped = _drop_nonfinite(path, points, drop_invalid, "vertex")
    return PointFile(points, path, "ply", n_dropped)


# Bytes of a text body: a binary body made only of these is text read as binary.
_TEXT_BYTES = frozenset(b"0123456789+-.eEinfaINFA \t\r\n")


def _check_ply_body(path: Path, data: bytes, ply, end: int | None) -> None:
    """The body must be exactly what the header declares: nothing left over, no text as binary.

    plyfile stops reading after the last declared element, so a body that does not match
    its header (a binary header over a text body, a wrong count) is otherwise read as
    garbage without an error.
    """
    mark = data.find(b"end_header")
    start = data.find(b"\n", mark) + 1 if mark >= 0 else 0
    body = data[start:]
    declared = sum(el.count for el in ply.elements)
    if ply.text:
        rows = sum(1 for line in body.splitlines() if line.strip())
        if rows > declared:
            raise DataError(
                f"{path}: the PLY body does not match the header: {rows - declared} text "
                f"line(s) left over after the {declared} declared element rows"
            )
        return
    if body and declared and set(body) <= _TEXT_BYTES:
        raise DataError(
            f"{path}: the PLY body does not match the header: the header says "
            f"'{_ply_format_line(ply)}' but the body is text "
            "(use 'format ascii 1.0')"
        )
    if end is not None and end != len(data):
        raise DataError(
            f"{path}: the PLY body does not match the header: {len(data) - end} byte(s) left "
            "over after the last element (a wrong element count or property type?)"
        )


def _ply_format_line(ply) -> str:
    lines = [line.strip() for line in ply.header.splitlines()]
    return next((line for line in lines if line.startswith("format ")), "format binary")


def _ply_element_error(path: Path, data: bytes, exc) -> str:
    """One-line message for a PLY body error, with the text line number for ASCII files."""
    name = exc.element.name if exc.element is not None else "?"
    what = exc.message
    if what == "early end-of-file":
        what = "file ends early (truncated?)"
    prop = f" property '{exc.prop.name}':" if exc.prop is not None else ""
    header_end = data.find(b"end_header")
    header = data[:header_end].decode("ascii", "replace").splitlines()
    if any(line.split()[:2] == ["format", "ascii"] for line in header) and exc.row is not None:
        # One text line per element instance: the header, then the earlier elements.
        before = 0
        for line in header:
            parts = line.split()
            if len(parts) == 3 and parts[0] == "element":
                if parts[1] == name:
                    break
                before += int(parts[2]) if parts[2].isdigit() else 0
        lineno = len(header) + 1 + before + exc.row + 1
        return f"{path}:{lineno}: PLY element '{name}' row {exc.row}:{prop} {what}"
    row = f" row {exc.row} (0-based)" if exc.row is not None else ""
    return f"{path}: PLY element '{name}'{row}:{prop} {what}"


def _drop_nonfinite(
    path: Path, points: np.ndarray, drop_invalid: bool, noun: str
) -> tuple[np.ndarray, int]:
    finite = np.isfinite(points).all(axis=1)
    if finite.all():
        return np.ascontiguousarray(points), 0
    bad = np.flatnonzero(~finite)
    if not drop_invalid:
        raise DataError(
            f"{path}: {noun} {bad[0]} (0-based) holds NaN or inf "
            f"({bad.size} such {noun if bad.size == 1 else _PLURAL[noun]})"
        )
    if bad.size == len(points):
        raise DataError(f"{path}: no valid rows ({bad.size} dropped)")
    return np.ascontiguousarray(points[finite]), int(bad.size)


# ----------------------------------------------------------------------------------------------
# NPY
# ----------------------------------------------------------------------------------------------


def load_npy(path: Path, *, drop_invalid: bool = False) -> PointFile:
    """Read a 2-D numeric ``.npy`` array with 2 or 3 columns (pickles are refused)."""
    data = _read_bytes(path)
    if not data:
        raise DataError(f"{path}: empty file")
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, EOFError, OSError) as exc:
        raise DataError(f"{path}: not a valid .npy file: {_one_line(exc)}") from exc
    if not isinstance(arr, np.ndarray):  # an .npz archive
        arr.close()
        raise DataError(f"{path}: is an .npz archive, expected a single .npy array")
    if arr.dtype.kind not in "iuf":
        raise DataError(f"{path}: expected an integer or float array, got dtype {arr.dtype}")
    if arr.ndim == 1:
        raise DataError(f"{path}: 1-D data (shape {arr.shape}); expected shape (n, 2) or (n, 3)")
    if arr.ndim != 2:
        raise DataError(
            f"{path}: expected a 2-D array of shape (n, 2) or (n, 3), got shape {arr.shape}"
        )
    if arr.shape[1] == 1:
        raise DataError(f"{path}: 1-D data (one column); expected 2 or 3 columns")
    if arr.shape[1] not in (2, 3):
        raise DataError(f"{path}: expected 2 or 3 columns, found {arr.shape[1]}")
    if arr.shape[0] == 0:
        raise DataError(f"{path}: no points (array of shape {arr.shape})")
    points, n_dropped = _drop_nonfinite(path, arr.astype(np.float64), drop_invalid, "row")
    return PointFile(points, path, "npy", n_dropped)


LOADERS: dict[str, Callable[..., PointFile]] = {
    ".xyz": load_xyz,
    ".txt": load_xyz,
    ".pts": load_pts,
    ".csv": load_csv,
    ".ply": load_ply,
    ".npy": load_npy,
}
"""Extension (lower case, with the dot) -> ``loader(path, *, drop_invalid) -> PointFile``."""
