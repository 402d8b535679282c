"""Threads for the array work after the local solves, set once per fit.

The local solves run in worker processes (:mod:`mmcsa_sym.local.stage`). What comes after them,
blending the jets at every input point, labelling and the KD-tree queries, is numpy and SciPy
work on large arrays that releases the GIL, so threads share it out without copying the cloud.
``MMCSA(n_jobs=N)`` (``--workers N``) runs it on N threads: :func:`threads` sets the count for
the fit and the writing of its files, and the stages read it with :func:`n_threads`.

Every block is computed by the same code whatever thread runs it and lands in its own slice of
the output, so results do not depend on the number of threads.
"""

from __future__ import annotations

import contextvars
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import numpy as np

__all__ = ["map_blocks", "n_threads", "threads"]

_THREADS: contextvars.ContextVar[int] = contextvars.ContextVar("mmcsa_sym_threads", default=1)


@contextmanager
def threads(n: int) -> Iterator[None]:
    """Run the block loops of :func:`map_blocks` (and the KD-tree queries) on ``n`` threads.

    ``n`` is an estimator's ``n_jobs`` as given: anything but an integer >= 1 (not validated
    yet, or a bool) means one thread.
    """
    ok = isinstance(n, int | np.integer) and not isinstance(n, bool) and n >= 1
    token = _THREADS.set(int(n) if ok else 1)
    try:
        yield
    finally:
        _THREADS.reset(token)


def n_threads() -> int:
    """The thread count set by the innermost :func:`threads` (1 outside any)."""
    return _THREADS.get()


def map_blocks(fn: Callable[[slice], Any], n: int, block: int) -> list[Any]:
    """``fn`` of the consecutive slices of ``range(n)`` of length ``block``, in order.

    On :func:`n_threads` threads when there is more than one block; ``fn`` must write only
    to its own slice of any shared output.
    """
    slices = [slice(start, min(start + block, n)) for start in range(0, n, block)]
    workers = min(n_threads(), len(slices))
    if workers <= 1:
        return [fn(sl) for sl in slices]
    # The calling thread's context (numpy's error state, warning capture) holds in the
    # workers too, with one thread each: a block does not start threads of its own.
    ctx = contextvars.copy_context()
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda sl: ctx.copy().run(_serial, fn, sl), slices))


def _serial(fn: Callable[[slice], Any], sl: slice) -> Any:
    _THREADS.set(1)
    return fn(sl)
