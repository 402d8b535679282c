"""Atomic writers for the outputs of a fit.

A reader never sees a half-written file: every writer goes through :func:`atomic_write`, which
writes a temporary file in the destination folder, flushes it to disk and renames it over the
destination in one step (``os.replace``). :func:`staged_output` extends this to a whole output
folder: the files of a run appear in it together at the end, or not at all.

Outputs are deterministic: CSV floats are written in the shortest form that parses back to the
same float64 (``repr``), JSON has sorted keys, PLY holds float64 as little-endian binary (or ASCII
with enough digits to round-trip), so the same results give byte-identical files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from os import PathLike
from pathlib import Path, PurePath
from typing import IO, Any

import numpy as np

from mmcsa_sym.errors import InputError

__all__ = [
    "MESH_WRITERS",
    "POINT_WRITERS",
    "atomic_write",
    "staged_output",
    "write_csv",
    "write_json",
    "write_mesh",
    "write_obj",
    "write_ply",
    "write_points",
    "write_xyz",
]


# ----------------------------------------------------------------------------------------------
# Single files
# ----------------------------------------------------------------------------------------------


@contextmanager
def atomic_write(path: str | PathLike, mode: str = "w", **kw) -> Iterator[IO]:
    """Open a file for writing so that it replaces ``path`` only when the block succeeds.

    The data go to a temporary file in the same folder (same filesystem, so the final rename
    is atomic); on normal exit it is flushed, ``fsync``-ed and renamed over ``path`` with
    ``os.replace``. On any exception, ``KeyboardInterrupt`` included, the temporary file is
    removed and ``path`` is untouched.

    Parameters
    ----------
    path : str or path-like
        Destination; its folder must exist.
    mode : str
        A write mode: ``"w"`` (text, the default), ``"wb"``, ``"w+"``, ...
    **kw
        Passed to :func:`open`. Text modes default to ``encoding="utf-8"`` and
        ``newline="\\n"`` so that the bytes do not depend on the platform.

    Yields
    ------
    file object
        The open temporary file.
    """
    path = Path(path)
    if "w" not in mode or any(c in mode for c in "arx"):
        raise ValueError(f"atomic_write: mode must be a write mode ('w', 'wb', ...), got {mode!r}")
    if "b" not in mode:
        kw.setdefault("encoding", "utf-8")
        kw.setdefault("newline", "\n")
    final_mode = _final_mode(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)  # reopened by name: open() owns its descriptor even when it fails
    try:
        fh = open(tmp, mode, **kw)
    except BaseException:
        os.unlink(tmp)
        raise
    try:
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp creates 0600; give the file the mode a plain open() would have given it.
        os.chmod(tmp, final_mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def write_csv(
    path: str | PathLike,
    header: Sequence[str],
    rows: np.ndarray | Iterable[Sequence[Any]],
    fmt: str | Sequence[str] | None = None,
) -> None:
    """Write a comma separated table with a header line, atomically.

    Parameters
    ----------
    path : str or path-like
    header : sequence of str
        Column names (no commas or line breaks).
    rows : (n, k) array_like or iterable of length-k sequences
        Values: floats, integers, booleans (written ``1``/``0``) or strings without commas.
    fmt : str or sequence of str, optional
        printf-style format for every value (e.g. ``"%.17g"``) or one per column. By default
        a float is written as its shortest exact representation (``repr``, with a trailing
        ``.0`` removed, so ``3.0`` -> ``3``, ``0.1`` -> ``0.1``, NaN -> ``nan``), which reads
        back to the identical float64; integers are written as integers.
    """
    names = [str(h) for h in header]
    if not names:
        raise ValueError("write_csv: header is empty")
    for name in names:
        _check_cell(name, "header")
    k = len(names)
    formatters = _formatters(fmt, k)
    if isinstance(rows, np.ndarray):
        if rows.ndim != 2:
            raise ValueError(f"write_csv: rows must be a 2-D array, got shape {rows.shape}")
        if fmt is None and rows.dtype.kind in "iu" and rows.shape[1] == k:
            # An integer table (labels.csv has a row per input point): one %-format per
            # block of rows, the same text as the row loop, many times faster.
            with atomic_write(path, "w") as fh:
                fh.write(",".join(names) + "\n")
                line = ",".join(["%d"] * k) + "\n"
                for start in range(0, len(rows), 1 << 16):  # bounded temporaries
                    block = rows[start:start + (1 << 16)]
                    fh.write((line * len(block)) % tuple(block.ravel().tolist()))
            return
        rows = rows.tolist()  # Python scalars format several times faster than numpy ones
    with atomic_write(path, "w") as fh:
        fh.write(",".join(names) + "\n")
        for i, row in enumerate(rows):
            values = list(row)
            if len(values) != k:
                raise ValueError(f"write_csv: row {i} has {len(values)} values, the header has {k}")
            fh.write(",".join(f(v) for f, v in zip(formatters, values, strict=True)) + "\n")


def write_ply(
    path: str | PathLike,
    points: np.ndarray,
    binary: bool = True,
    comments: Sequence[str] = (),
    *,
    properties: Mapping[str, np.ndarray] | None = None,
    faces: np.ndarray | None = None,
    edges: np.ndarray | None = None,
) -> None:
    """Write points (and optionally a mesh) as a PLY file, atomically.

    Parameters
    ----------
    path : str or path-like
    points : (n, 3) float
        Stored as ``double`` properties ``x, y, z`` (exact round trip).
    binary : bool
        Binary little endian (default) or ASCII.
    comments : sequence of str
        Header comment lines.
    properties : mapping of name -> (n,) float, optional
        More vertex properties, stored as ``float`` (e.g. ``nx, ny, nz``, scalar fields).
    faces : (f, 3) int, optional
        Triangles, as the ``face`` element's ``vertex_indices`` list (MeshLab's and
        CloudCompare's name).
    edges : (e, 2) int, optional
        Segments, as the ``edge`` element's ``vertex1, vertex2``.
    """
    import plyfile  # only needed here

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"write_ply: points must have shape (n, 3), got {pts.shape}")
    props = dict(properties or {})
    for name, values in props.items():
        if np.shape(values) != (len(pts),):
            raise ValueError(f"write_ply: property {name!r} must have shape ({len(pts)},)")
    dtype = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")] + [(n, "<f4") for n in props]
    vertex = np.empty(len(pts), dtype=dtype)
    vertex["x"], vertex["y"], vertex["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    for name, values in props.items():
        vertex[name] = values
    elements = [plyfile.PlyElement.describe(vertex, "vertex")]
    if faces is not None:
        f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        face = np.empty(len(f), dtype=[("vertex_indices", "<i4", (3,))])
        face["vertex_indices"] = f
        elements.append(plyfile.PlyElement.describe(face, "face"))
    if edges is not None:
        e = np.asarray(edges, dtype=np.int32).reshape(-1, 2)
        edge = np.empty(len(e), dtype=[("vertex1", "<i4"), ("vertex2", "<i4")])
        edge["vertex1"], edge["vertex2"] = e[:, 0], e[:, 1]
        elements.append(plyfile.PlyElement.describe(edge, "edge"))
    ply = plyfile.PlyData(
        elements,
        text=not binary,
        byte_order="<" if binary else "=",
        comments=[str(c) for c in comments],
    )
    with atomic_write(path, "wb") as fh:
        ply.write(fh)


def write_xyz(
    path: str | PathLike, points: np.ndarray, properties: Mapping[str, np.ndarray] | None = None
) -> None:
    """Write points as whitespace-separated text, one point per line, atomically.

    Parameters
    ----------
    path : str or path-like
    points : (n, d) float
    properties : mapping of name -> (n,) float, optional
        Extra columns after the coordinates (3-D points only: a reader takes the first three
        columns of an ``.xyz`` file as x, y, z). Their names go into a ``#`` comment line, which
        every ``.xyz`` reader (and this package's) skips.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"write_xyz: points must have shape (n, 2) or (n, 3), got {pts.shape}")
    cols = _property_columns("write_xyz", pts, properties)
    if cols and pts.shape[1] != 3:
        raise ValueError("write_xyz: extra columns after 2-D points would read back as z; "
                         "use .csv, whose header names the columns")
    names = [*"xyz"[: pts.shape[1]], *cols]
    rows = np.column_stack([pts, *cols.values()]).tolist()
    with atomic_write(path, "w") as fh:
        fh.write("# " + " ".join(names) + "\n")
        for row in rows:
            fh.write(" ".join(_format_value(v) for v in row) + "\n")


def write_obj(
    path: str | PathLike,
    vertices: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    faces: np.ndarray | None = None,
    edges: np.ndarray | None = None,
    comments: Sequence[str] = (),
) -> None:
    """Write a mesh as Wavefront OBJ, atomically.

    OBJ is the mesh format that almost every modelling and inspection tool opens. It has no
    per-vertex scalars, so a thickness or a standard error cannot travel with it: use PLY for
    those.

    Parameters
    ----------
    path : str or path-like
    vertices : (n, 3) float
        Written with 17 significant digits (an exact round trip of float64).
    normals : (n, 3) float, optional
        One normal per vertex (``vn``), referenced by the faces as ``v//vn``.
    faces : (f, 3) int, optional
        Triangles, 0-based here, 1-based in the file.
    edges : (e, 2) int, optional
        Segments, as ``l`` lines.
    comments : sequence of str
        ``#`` lines at the top.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"write_obj: vertices must have shape (n, 3), got {v.shape}")
    if normals is not None and np.shape(normals) != v.shape:
        raise ValueError(f"write_obj: normals must have shape {v.shape}")
    lines = [f"# {c}" for c in comments]
    lines += [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in v.tolist()]
    if normals is not None:
        lines += [f"vn {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(normals).tolist()]
    if faces is not None:
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3) + 1
        pat = "f {0}//{0} {1}//{1} {2}//{2}" if normals is not None else "f {0} {1} {2}"
        lines += [pat.format(*t) for t in f.tolist()]
    if edges is not None:
        lines += [f"l {a} {b}" for a, b in (np.asarray(edges, dtype=np.int64).reshape(-1, 2) + 1)
                  .tolist()]
    with atomic_write(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def _property_columns(
    who: str, points: np.ndarray, properties: Mapping[str, np.ndarray] | None
) -> dict[str, np.ndarray]:
    cols = {str(k): np.asarray(v, dtype=np.float64) for k, v in (properties or {}).items()}
    for name, values in cols.items():
        if values.shape != (len(points),):
            raise ValueError(f"{who}: property {name!r} must have shape ({len(points)},)")
    return cols


# ----------------------------------------------------------------------------------------------
# Registries by extension, like the readers' LOADERS
# ----------------------------------------------------------------------------------------------


def _points_ply(path: PathLike, points: np.ndarray, properties: Mapping | None) -> None:
    write_ply(path, points, properties=properties)


def _points_csv(path: PathLike, points: np.ndarray, properties: Mapping | None) -> None:
    cols = _property_columns("write_csv", points, properties)
    write_csv(path, [*"xyz"[: points.shape[1]], *cols], np.column_stack([points, *cols.values()]))


#: Point-set writers by lower-case extension: ``writer(path, points (n, d), properties)`` where
#: ``properties`` maps a name to one float per point. Each writes what the matching reader in
#: :data:`mmcsa_sym.io.LOADERS` reads back (the coordinates exactly).
POINT_WRITERS: dict[str, Callable[[PathLike, np.ndarray, Mapping | None], None]] = {
    ".ply": _points_ply,
    ".csv": _points_csv,
    ".xyz": write_xyz,
}

#: Point dimensions each point writer takes (PLY's vertices are 3-D).
POINT_DIMS: dict[str, tuple[int, ...]] = {".ply": (3,), ".csv": (2, 3), ".xyz": (2, 3)}


def _mesh_ply(path, vertices, faces, edges, properties) -> None:
    write_ply(path, vertices, properties=properties, faces=faces, edges=edges)


def _mesh_obj(path, vertices, faces, edges, properties) -> None:
    props = properties or {}
    normals = (np.column_stack([props["nx"], props["ny"], props["nz"]])
               if {"nx", "ny", "nz"} <= set(props) else None)
    write_obj(path, vertices, normals=normals, faces=faces, edges=edges)


#: 3-D mesh writers by lower-case extension: ``writer(path, vertices (n, 3), faces (f, 3) or
#: None, edges (e, 2) or None, properties)``. PLY keeps every per-vertex property; OBJ keeps the
#: normals (``nx, ny, nz``) only.
MESH_WRITERS: dict[str, Callable[..., None]] = {".ply": _mesh_ply, ".obj": _mesh_obj}


def _suffix(path: str | PathLike, registry: Mapping[str, Any], what: str) -> str:
    ext = PurePath(path).suffix.lower()
    if ext not in registry:
        raise ValueError(
            f"{path}: no {what} writer for '{ext or 'no extension'}'; "
            f"supported: {', '.join(sorted(registry))}"
        )
    return ext


def write_points(
    path: str | PathLike, points: np.ndarray, properties: Mapping[str, np.ndarray] | None = None
) -> None:
    """Write a point set with per-point properties, in the format of the path's extension.

    Parameters
    ----------
    path : str or path-like
        Its extension picks the writer in :data:`POINT_WRITERS`.
    points : (n, d) float
    properties : mapping of name -> (n,) float, optional
    """
    ext = _suffix(path, POINT_WRITERS, "point")
    pts = np.asarray(points, dtype=np.float64)
    dims = POINT_DIMS.get(ext)
    if dims is not None and (pts.ndim != 2 or pts.shape[1] not in dims):
        raise ValueError(f"{path}: '{ext}' holds {' or '.join(map(str, dims))}-D points, "
                         f"got shape {pts.shape}")
    POINT_WRITERS[ext](path, pts, properties)


def write_mesh(
    path: str | PathLike,
    vertices: np.ndarray,
    *,
    faces: np.ndarray | None = None,
    edges: np.ndarray | None = None,
    properties: Mapping[str, np.ndarray] | None = None,
) -> None:
    """Write a 3-D triangle or segment mesh in the format of the path's extension.

    Parameters
    ----------
    path : str or path-like
        Its extension picks the writer in :data:`MESH_WRITERS`.
    vertices : (n, 3) float
    faces : (f, 3) int, optional
    edges : (e, 2) int, optional
    properties : mapping of name -> (n,) float, optional
        Per-vertex values; ``nx, ny, nz`` are the normals.
    """
    MESH_WRITERS[_suffix(path, MESH_WRITERS, "mesh")](path, vertices, faces, edges, properties)


def write_json(path: str | PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON (sorted keys, indent 2, UTF-8, final newline), atomically.

    NumPy scalars and arrays become numbers and lists, paths become strings, sets become sorted
    lists, dataclasses become objects, and NaN or inf (which JSON cannot hold) become ``null``.
    """
    text = json.dumps(_jsonable(obj), sort_keys=True, indent=2, allow_nan=False, ensure_ascii=False)
    with atomic_write(path, "w") as fh:
        fh.write(text + "\n")


# ----------------------------------------------------------------------------------------------
# A whole output folder
# ----------------------------------------------------------------------------------------------


@contextmanager
def staged_output(out_dir: str | PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Write the files of one run into ``out_dir`` as a single transaction.

    The block receives a fresh, empty staging folder created next to ``out_dir`` (same
    filesystem) and writes its files there. On normal exit they are moved into ``out_dir``:

    * if ``out_dir`` does not exist, the staging folder is renamed to it, so the whole output
      appears in one atomic step;
    * otherwise every file is moved with ``os.replace`` (each move atomic). With
      ``overwrite=True``, files of an earlier run that the new run writes are replaced; files
      the new run does not write are left in place (they are not deleted).

    On any exception in the block, ``KeyboardInterrupt`` and ``SystemExit`` included, the
    staging folder is removed and ``out_dir`` is left exactly as it was (folders created for
    it are removed again). SIGINT, SIGTERM and SIGHUP that arrive while files are moved are
    delivered after the move (main thread only), so an interrupt cannot stop it half way.
    A process killed outright (SIGKILL, power loss) leaves ``out_dir`` untouched but may leave
    the hidden staging folder ``.<name>.*.tmp`` beside it. If moving fails half way (a disk
    error), the files moved so far stay in ``out_dir``.

    Parameters
    ----------
    out_dir : str or path-like
        Destination folder; missing parent folders are created.
    overwrite : bool
        Allow ``out_dir`` to hold files already.

    Yields
    ------
    Path
        The staging folder.

    Raises
    ------
    InputError
        ``out_dir`` is not a folder, or is not empty and ``overwrite`` is False, or cannot be
        created.
    """
    out = Path(out_dir)
    if os.path.lexists(out):
        if not out.is_dir():
            raise InputError(f"{out}: exists and is not a directory")
        try:
            nonempty = any(out.iterdir())
        except OSError as exc:
            raise InputError(f"{out}: cannot list: {exc.strerror or exc}") from exc
        if nonempty and not overwrite:
            raise InputError(f"{out}: exists and is not empty; pass --overwrite")
    # Absolute, so that "." or "runs/.." still get their staging folder beside them.
    where = Path(os.path.abspath(out))
    created = _make_dirs(where.parent, out)
    try:
        staging = Path(tempfile.mkdtemp(prefix=f".{where.name}.", suffix=".tmp", dir=where.parent))
    except OSError as exc:
        _remove_dirs(created)
        raise InputError(f"{out}: cannot create a staging folder: {exc.strerror or exc}") from exc
    try:
        yield staging
        with _signals_held():
            _commit(staging, where)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        if not os.path.lexists(where):
            _remove_dirs(created)
        raise


def _commit(staging: Path, out: Path) -> None:
    # Files written by the block without atomic_write (a figure, say) are not on disk yet.
    for root, _, files in os.walk(staging):
        for name in files:
            _fsync_file(os.path.join(root, name))
    if not os.path.lexists(out):
        os.chmod(staging, 0o777 & ~_umask())
        os.replace(staging, out)
        _fsync_dir(out.parent)
        return
    # Every conflict is found before the first move, so a refusal leaves out_dir as it was.
    new_dirs: list[Path] = []
    moves: list[tuple[str, Path]] = []
    for root, dirs, files in os.walk(staging):
        target_dir = out / Path(root).relative_to(staging)
        for name in dirs:
            target = target_dir / name
            if os.path.lexists(target) and not target.is_dir():
                raise InputError(f"{target}: exists and is not a directory")
            if not target.is_dir():
                new_dirs.append(target)
        for name in files:
            target = target_dir / name
            if target.is_dir() and not target.is_symlink():
                raise InputError(f"{target}: is a directory; cannot replace it with a file")
            moves.append((os.path.join(root, name), target))
    for d in new_dirs:  # os.walk is top-down, so parents come first
        d.mkdir()
    for src, target in moves:
        os.replace(src, target)
    for d in {out, *(target.parent for _, target in moves)}:
        _fsync_dir(d)
    shutil.rmtree(staging, ignore_errors=True)


@contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT/SIGTERM/SIGHUP back until the block ends, then deliver them.

    Only the main thread can set handlers; elsewhere the block runs unprotected. Blocking the
    signals with ``pthread_sigmask`` would not do: the kernel hands a process-directed signal
    to any thread that does not block it (BLAS pools have some), and Python then runs the
    handler in the main thread all the same.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []

    def hold(signum, frame):
        pending.append(signum)

    previous = {}
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        # None means a handler installed outside Python, which could not be put back.
        if sig is None or signal.getsignal(sig) is None:
            continue
        previous[sig] = signal.signal(sig, hold)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(pending):
            signal.raise_signal(sig)  # now handled as it would have been


def _make_dirs(parent: Path, out: Path) -> list[Path]:
    """Create ``parent`` and its missing ancestors; return those created, deepest last."""
    missing: list[Path] = []
    p = parent
    while not os.path.lexists(p) and p != p.parent:
        missing.append(p)
        p = p.parent
    created: list[Path] = []
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            _remove_dirs(created)
            raise InputError(f"{out}: cannot create folder {d}: {exc.strerror or exc}") from exc
        created.append(d)
    return created


def _remove_dirs(created: list[Path]) -> None:
    for d in reversed(created):
        with contextlib.suppress(OSError):
            d.rmdir()


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------


def _umask() -> int:
    # Reading the umask with os.umask() briefly changes it for every thread; Linux shows it.
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _final_mode(path: Path) -> int:
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        return 0o666 & ~_umask()


def _fsync_file(name: str) -> None:
    fd = os.open(name, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    """Make a rename durable; not possible on every platform or filesystem, so best effort."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _check_cell(text: str, what: str) -> None:
    if any(c in text for c in ",\n\r"):
        raise ValueError(f"write_csv: {what} value {text!r} holds a comma or a line break")


def _format_value(v: Any) -> str:
    if isinstance(v, bool | np.bool_):
        return "1" if v else "0"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        text = repr(float(v))
        return text[:-2] if text.endswith(".0") else text
    if isinstance(v, str):
        _check_cell(v, "cell")
        return v
    raise TypeError(f"write_csv: cannot write a value of type {type(v).__name__}")


def _formatters(fmt: str | Sequence[str] | None, k: int) -> list[Callable[[Any], str]]:
    if fmt is None:
        return [_format_value] * k
    if isinstance(fmt, str):
        fmts = [fmt] * k
    else:
        fmts = list(fmt)
        if len(fmts) != k:
            raise ValueError(f"write_csv: {len(fmts)} formats given for {k} columns")

    def make(f: str) -> Callable[[Any], str]:
        return lambda v: f % v

    return [make(f) for f in fmts]


def _jsonable(obj: Any) -> Any:
    """Plain JSON types for ``obj`` (recursively); non-finite floats become None."""
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, int):
        return int(obj)  # also turns IntEnum and other int subclasses into plain ints
    if isinstance(obj, float):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, dict):
        return {_json_key(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, set | frozenset):
        items = [_jsonable(v) for v in obj]
        try:
            return sorted(items)
        except TypeError:
            return sorted(items, key=repr)
    if isinstance(obj, PurePath):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
    raise TypeError(f"write_json: cannot write a value of type {type(obj).__name__}")


def _json_key(key: Any) -> str:
    if isinstance(key, str):
        return key
    value = _jsonable(key)
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, int | float):
        return str(value)
    if isinstance(value, str):
        return value
    raise TypeError(f"write_json: cannot use a key of type {type(key).__name__}")
