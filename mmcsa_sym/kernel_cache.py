"""A disk cache of compiled libraries that verifies every entry before it is loaded.

A cache entry is a shared library ``<stem><suffix>`` and its manifest
``<stem>.json``. The manifest records the SHA-256 of the library file, its
size, the casadi version, the compiler and the cache key, and it is written
last, atomically (a temporary file renamed into place): an entry without a
manifest is unfinished, whatever state its library is in.

:func:`verified_library` is the only way to a path that may be loaded: it
returns the library only when its manifest matches the expected metadata and
the file's hash matches the manifest. A truncated or overwritten library (a
full disk, a killed copy, a network home folder) is never handed to
``dlopen``, where a short file ends in SIGBUS rather than an error.

:func:`build_entry` builds an entry under an exclusive lock, so that
concurrent processes build it once; the library is built in a temporary
folder and renamed into place before its manifest is written.

:func:`check_folder` refuses a cache folder that another user could write to:
anyone who can write there can plant a library that this process then
executes. A hash in a manifest next to it does not help, since the same
person can write the manifest.

This module is a leaf: it knows nothing of models or kernels.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import stat
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

from mmcsa_sym.errors import InputError

__all__ = [
    "MANIFEST_FORMAT",
    "SUFFIX",
    "CacheFolderError",
    "build_entry",
    "check_folder",
    "discard_entry",
    "file_sha256",
    "inspect_entry",
    "verified_library",
]

#: Version of the manifest layout (a different one is a mismatch: rebuilt).
MANIFEST_FORMAT = "mmcsa-cache-manifest-1"
SUFFIX = ".dll" if sys.platform == "win32" else ".so"


class CacheFolderError(InputError):
    """The cache folder is unsafe (writable by other users) or not a folder."""


def check_folder(folder: Path, env_name: str) -> None:
    """Refuse a cache folder that is not a private folder of this user.

    Parameters
    ----------
    folder : Path
        An existing folder.
    env_name : str
        The environment variable that chooses the folder (named in the error).

    Raises
    ------
    CacheFolderError
        The folder is writable by its group or by others (a shared ``/tmp``
        included, sticky bit or not: others can still create the entry's
        names first), or belongs to another user than this one or root.
    """
    if os.name != "posix":  # pragma: no cover - no POSIX modes to check
        return
    try:
        st = os.stat(folder)
    except OSError as exc:
        raise CacheFolderError(
            f"kernel cache {folder}: {exc.strerror}; set {env_name} to a private folder"
        ) from None
    if not stat.S_ISDIR(st.st_mode):
        raise CacheFolderError(
            f"kernel cache {folder}: not a folder; set {env_name} to a private folder"
        )
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise CacheFolderError(
            f"kernel cache {folder}: writable by other users (mode {stat.S_IMODE(st.st_mode):o}), "
            f"so a library planted there would be executed; set {env_name} to a private folder "
            "or chmod go-w it"
        )
    if st.st_uid not in (os.geteuid(), 0):  # root's folders are as trusted as root
        raise CacheFolderError(
            f"kernel cache {folder}: owned by another user (uid {st.st_uid}); "
            f"set {env_name} to a private folder"
        )


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _paths(folder: Path, stem: str) -> tuple[Path, Path]:
    return folder / f"{stem}{SUFFIX}", folder / f"{stem}.json"


# Files this process has verified, by identity: hashing once per process is enough
# while the file is not replaced (a rename gives a new inode, a rewrite a new mtime).
_VERIFIED: set[tuple[str, int, int, int, int]] = set()
_VERIFIED_LOCK = threading.Lock()


def _identity(path: Path) -> tuple[str, int, int, int, int]:
    st = os.stat(path)
    return (str(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def verified_library(folder: Path, stem: str, meta: Mapping[str, str]) -> Path | None:
    """The library of an entry if it is complete and intact, else None (:func:`inspect_entry`)."""
    return inspect_entry(folder, stem, meta)[0]


def inspect_entry(
    folder: Path, stem: str, meta: Mapping[str, str]
) -> tuple[Path | None, str | None]:
    """Verify an entry against its manifest.

    Parameters
    ----------
    folder : Path
    stem : str
        Entry name (the library is ``stem + SUFFIX``).
    meta : mapping of str to str
        Expected manifest fields (the key, the casadi version, the compiler...);
        every one must match.

    Returns
    -------
    library : Path or None
        The library, when it may be loaded.
    problem : str or None
        Why an existing library may not be loaded (None when it may, or when
        there is no library at all: an entry never built is not damaged).
    """
    library, manifest = _paths(folder, stem)
    try:
        ident = _identity(library)
    except OSError:
        return None, None
    try:
        record = json.loads(manifest.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None, "no valid manifest"
    if not isinstance(record, dict) or record.get("format") != MANIFEST_FORMAT:
        return None, "manifest of another format"
    for k, v in meta.items():
        if record.get(k) != v:
            return None, f"manifest {k} differs"
    if record.get("size") != ident[3]:
        return None, f"size {ident[3]} bytes, manifest says {record.get('size')}"
    with _VERIFIED_LOCK:
        if ident in _VERIFIED:
            return library, None
    try:
        digest = file_sha256(library)
        same = _identity(library) == ident  # not replaced while we read it
    except OSError as exc:
        return None, f"unreadable ({exc.strerror})"
    if not same:
        return None, "replaced while it was verified"
    if digest != record.get("sha256"):
        return None, "SHA-256 differs from the manifest"
    with _VERIFIED_LOCK:
        _VERIFIED.add(ident)
    return library, None


def discard_entry(folder: Path, stem: str) -> None:
    """Remove an entry, manifest first (so that no reader trusts a half-removed entry)."""
    library, manifest = _paths(folder, stem)
    for path in (manifest, library):
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    """Exclusive lock between processes (POSIX); elsewhere the final renames alone are atomic."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    with open(path, "a+b") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def build_entry(
    folder: Path,
    stem: str,
    meta: Mapping[str, str],
    build: Callable[[Path, Path], None],
    *,
    usable: Callable[[Path], bool] | None = None,
) -> tuple[Path, bool]:
    """The verified library of an entry, built now unless another process just did.

    Parameters
    ----------
    folder : Path
        The cache folder; created (mode 700) when missing. The caller checks
        it with :func:`check_folder`.
    stem : str
    meta : mapping of str to str
        Manifest fields (see :func:`verified_library`).
    build : callable ``(workdir, output) -> None``
        Writes the library to ``output`` inside the temporary folder ``workdir``.
    usable : callable ``(library) -> bool``, optional
        A load check of a verified library; an entry that fails it is rebuilt.

    Returns
    -------
    library : Path
    built : bool
        Whether this call ran ``build``.
    """
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    library, manifest = _paths(folder, stem)
    with _file_lock(folder / f".{stem}.lock"):
        found = verified_library(folder, stem, meta)
        if found is not None and (usable is None or usable(found)):
            return found, False  # another process built it while we waited
        discard_entry(folder, stem)
        work = Path(tempfile.mkdtemp(prefix=".build-", dir=folder))
        try:
            out = work / ("lib" + SUFFIX)
            build(work, out)
            record = {
                "format": MANIFEST_FORMAT,
                **meta,
                "size": out.stat().st_size,
                "sha256": file_sha256(out),
            }
            os.replace(out, library)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        # Last: the entry exists for readers only from here on.
        _write_atomic(manifest, json.dumps(record, indent=1, sort_keys=True) + "\n")
    found = verified_library(folder, stem, meta)
    if found is None:
        raise OSError(f"{library}: changed while the cache entry was written")
    return found, True
