"""Workers for the array work outside the local solves, set once per fit.

The local solves run in worker processes of their own (:mod:`mmcsa_sym.local.stage`). The rest
of a fit, pulling the reference points onto the wall, cutting the balls, blending the jets at
every input point and mesh vertex, labelling, is numpy and SciPy work over many small arrays.
Threads do not share that out: each numpy call is short and holds the GIL around it, so two
threads gave 1.2x on two cores (benchmarks/README.md). :func:`map_blocks` therefore forks:
``MMCSA(n_jobs=N)`` (``--workers N``) runs its blocks on the calling process and N − 1 forked
copies of it, which see the cloud and every array as they are at the fork (copy-on-write,
nothing is pickled on the way out) and send their blocks' results back through a pipe. A fork
copies page tables, not memory, so even beside a million-point fit it is cheap. Where the
platform does not fork safely (Windows, macOS), the blocks run on threads instead.

:func:`threads` sets the count for a fit and the writing of its files; the stages read it with
:func:`n_threads`. Every block is computed by the same code whatever worker runs it and comes
back as its own result, so results do not depend on the number of workers.
"""

from __future__ import annotations

import contextvars
import itertools
import os
import pickle
import signal
import sys
import traceback
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import numpy as np

__all__ = ["map_blocks", "map_rows", "n_threads", "threads"]

_THREADS: contextvars.ContextVar[int] = contextvars.ContextVar("mmcsa_sym_threads", default=1)

#: Blocks run in forked processes here (else on threads). Linux only: macOS can fork, but
#: its system libraries (Accelerate, the Objective-C runtime) are not safe in a forked child.
#: ``MMCSA_SYM_FORK=0`` asks for threads: a program that runs other threads of its own while
#: it fits (a fork copies only the calling thread, and a lock another thread holds stays held
#: in the copy) can take them.
FORK = (sys.platform.startswith("linux") and hasattr(os, "fork")
        and os.environ.get("MMCSA_SYM_FORK", "1") != "0")


@contextmanager
def threads(n: int) -> Iterator[None]:
    """Run the block loops of :func:`map_blocks` (and the KD-tree queries) on ``n`` workers.

    ``n`` is an estimator's ``n_jobs`` as given: anything but an integer >= 1 (not validated
    yet, or a bool) means one worker.
    """
    ok = isinstance(n, int | np.integer) and not isinstance(n, bool) and n >= 1
    token = _THREADS.set(int(n) if ok else 1)
    try:
        yield
    finally:
        _THREADS.reset(token)


def n_threads() -> int:
    """The worker count set by the innermost :func:`threads` (1 outside any)."""
    return _THREADS.get()


def map_blocks(fn: Callable[[slice], Any], n: int, block: int) -> list[Any]:
    """``fn`` of the consecutive slices of ``range(n)`` of length ``block``: results in order.

    On :func:`n_threads` workers when there is more than one block: forked processes where the
    platform forks (:data:`FORK`), threads elsewhere. ``fn`` must return what it computes:
    what a forked worker writes into shared arrays stays in that worker. Inside a block
    :func:`n_threads` is 1, so a block starts no workers of its own.
    """
    slices = [slice(start, min(start + block, n)) for start in range(0, n, block)]
    workers = min(n_threads(), len(slices))
    if workers <= 1:
        return [fn(sl) for sl in slices]
    if FORK:
        return _fork_map(fn, slices, workers)
    # The calling thread's context (numpy's error state, warning capture) holds in the
    # workers too.
    ctx = contextvars.copy_context()
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda sl: ctx.copy().run(_serial, fn, [sl])[0], slices))


def map_rows(fn: Callable[[int, int], None], n: int) -> None:
    """``fn(lo, hi)`` on :func:`n_threads` contiguous ranges of ``range(n)``, on threads.

    For loops that release the GIL (a C loop called through ctypes) and write their rows of
    a shared output in place: threads, not forks, so that the writes land in this process.
    """
    workers = max(1, min(n_threads(), n))
    bounds = np.linspace(0, n, workers + 1).round().astype(int)
    ranges = [(int(a), int(b)) for a, b in itertools.pairwise(bounds) if b > a]
    if len(ranges) <= 1:
        for a, b in ranges:
            fn(a, b)
        return
    with ThreadPoolExecutor(len(ranges)) as pool:
        list(pool.map(lambda r: fn(*r), ranges))


def _serial(fn: Callable[[slice], Any], slices: Sequence[slice]) -> list[Any]:
    _THREADS.set(1)
    return [fn(sl) for sl in slices]


def _fork_map(fn: Callable[[slice], Any], slices: list[slice], workers: int) -> list[Any]:
    # Contiguous shares of the blocks; this process runs the first while the forks run the rest.
    bounds = np.linspace(0, len(slices), workers + 1).round().astype(int)
    shares = [slices[a:b] for a, b in itertools.pairwise(bounds)]
    children: list[tuple[int, int]] = []
    try:
        with warnings.catch_warnings():
            # Python >= 3.12 warns on any fork of a process with threads (BLAS keeps some);
            # the child runs only this module's code and leaves by os._exit.
            warnings.filterwarnings("ignore", category=DeprecationWarning, message=".*fork")
            for share in shares[1:]:
                read, write = os.pipe()
                pid = os.fork()
                if pid == 0:  # pragma: no cover - runs in the child, reported through the pipe
                    os.close(read)
                    _child(fn, share, write)
                os.close(write)
                children.append((pid, read))
        # In a copy of the context: _serial sets the count to 1 for its blocks only.
        results = contextvars.copy_context().run(_serial, fn, shares[0])
        while children:
            pid, read = children.pop(0)
            results += _collect(pid, read)  # closes and reaps it, even when it raises
    except BaseException:
        for pid, read in children:
            _reap(pid, read)
        raise
    return results


def _child(fn: Callable[[slice], Any], share: list[slice], write: int) -> None:
    """Run ``share`` and send the results, its warnings or its exception; never returns."""
    status = 0
    try:
        with warnings.catch_warnings(record=True) as caught:
            out = _serial(fn, share)
        sent = [(w.message, w.category, w.filename, w.lineno) for w in caught]
        payload = ("ok", out, sent)
        data = pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL)
    except BaseException as exc:
        status = 1
        text = traceback.format_exc()
        try:
            data = pickle.dumps(("error", exc, text), protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:
            data = pickle.dumps(("error", None, text), protocol=pickle.HIGHEST_PROTOCOL)
    try:
        with os.fdopen(write, "wb") as pipe:
            pipe.write(data)
    finally:
        os._exit(status)


def _collect(pid: int, read: int) -> list[Any]:
    try:
        with os.fdopen(read, "rb") as pipe:
            data = pipe.read()
    finally:
        _, status = os.waitpid(pid, 0)
    if not data:
        sig = os.WTERMSIG(status) if os.WIFSIGNALED(status) else None
        how = f"was killed by signal {sig}" if sig else f"exited with status {status}"
        raise RuntimeError(f"a worker process {how} before it sent its results")
    kind, value, extra = pickle.loads(data)
    if kind == "error":
        if value is None:
            raise RuntimeError(f"a worker process failed:\n{extra}")
        raise value
    for message, category, filename, lineno in extra:
        warnings.warn_explicit(message, category, filename, lineno)
    return value


def _reap(pid: int, read: int) -> None:
    """Kill a worker whose results are no longer wanted, and wait for it."""
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        os.close(read)
    except OSError:
        pass
    try:
        os.waitpid(pid, 0)
    except ChildProcessError:
        pass
