"""Workers for the array work outside the local solves, set once per fit.

The local solves run in worker processes of their own (:mod:`mmcsa_sym.local.stage`). The rest
of a fit, pulling the reference points onto the wall, cutting the balls, blending the jets at
every input point and mesh vertex, labelling, is numpy and SciPy work over many small arrays.
Threads do not share that out: each numpy call is short and holds the GIL around it, so two
threads gave 1.2x on two cores (benchmarks/README.md). :func:`map_blocks` therefore forks:
``MMCSA(n_jobs=N)`` (``--workers N``) runs its blocks on the calling process and N − 1 forked
copies of it, which see the cloud and every array as they are at the fork (copy-on-write,
nothing is pickled on the way out) and send their blocks' results back through a pipe. A fork
copies page tables, not memory, so even beside a million-point fit it is cheap to make; what
it costs is a fault on every page written while it lives, which a loop of many short calls on
the same data avoids by forking its :func:`workers` once. Where the platform does not fork
safely (Windows, macOS), the blocks run on threads instead.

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
import struct
import sys
import traceback
import warnings
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import numpy as np

__all__ = ["Workers", "block_slices", "map_blocks", "map_each", "map_rows", "n_threads",
           "threads", "workers"]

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
        _reap_exited(wait=True)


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
    slices = block_slices(n, block)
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


def block_slices(n: int, block: int) -> list[slice]:
    """The consecutive slices of ``range(n)`` of length ``block`` (the last one shorter): the
    blocks of :func:`map_blocks` and :meth:`Workers.map`, for joining their results."""
    return [slice(start, min(start + block, n)) for start in range(0, n, block)]


def map_each(fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
    """``[fn(item) for item in items]`` with each item a block of :func:`map_blocks`: for a
    few large pieces of work (one per sheet, per file, per grid block)."""
    return [out for part in map_blocks(lambda sl: [fn(item) for item in items[sl]],
                                       len(items), 1) for out in part]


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


@contextmanager
def workers(*fns: Callable[[Any, slice], Any]) -> Iterator[Workers]:
    """Workers forked once for a loop of :meth:`Workers.map` calls of ``fns``.

    :func:`map_blocks` forks for every call, and each fork costs the caller a copy of its
    page tables and then a fault on every page it writes while the fork lives: tens of
    milliseconds on a large cloud. A loop that shares out many short calls on the same data
    (the rounds of a relabelling) forks once here instead. ``fns[k](state, slice)`` must
    exist before the workers are forked, since a worker runs its own copy of them; what
    changes between calls is sent as ``state``.
    """
    pool = Workers(fns)
    try:
        yield pool
    except BaseException:
        pool.close(kill=True)
        raise
    pool.close()


class Workers:
    """The workers of :func:`workers`: on :func:`n_threads` processes, or serial on one.

    Where the platform does not fork (:data:`FORK`), the calls run on threads as
    :func:`map_blocks` does.
    """

    def __init__(self, fns: Sequence[Callable[[Any, slice], Any]]) -> None:
        self.fns = list(fns)
        self.n = n_threads()
        # (pid, command pipe, result pipe) of every forked worker
        self._children: list[tuple[int, int, int]] = []
        self._tickets: tuple[int, int] | None = None
        self._capacity = 1
        self._broken = False
        if FORK and self.n > 1:
            self._fork()

    def _fork(self) -> None:
        _reap_exited()
        read, write, self._capacity = _ticket_pipe()
        self._tickets = (read, write)
        try:
            self._fork_workers()
        except BaseException:
            self.close(kill=True)
            raise

    def _fork_workers(self) -> None:
        assert self._tickets is not None
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=DeprecationWarning, message=".*fork")
            for _ in range(self.n - 1):
                cmd_read, cmd_write = os.pipe()
                res_read, res_write = os.pipe()
                try:
                    pid = os.fork()
                except BaseException:
                    for fd in (cmd_read, cmd_write, res_read, res_write):
                        os.close(fd)
                    raise
                if pid == 0:  # pragma: no cover - runs in the child, reported through the pipe
                    for _, c, r in self._children:  # the other workers' ends
                        os.close(c)
                        os.close(r)
                    os.close(cmd_write)
                    os.close(res_read)
                    os.close(self._tickets[1])
                    _serve(self.fns, self._tickets[0], cmd_read, res_write)
                os.close(cmd_read)
                os.close(res_write)
                _widen(cmd_write)
                self._children.append((pid, cmd_write, res_read))

    def map(self, k: int, n: int, block: int, state: Any = None) -> list[Any]:
        """``fns[k](state, sl)`` of the consecutive slices ``sl`` of ``range(n)`` of length
        ``block``, results in order, as :func:`map_blocks` gives them."""
        if self._broken:
            raise RuntimeError("these workers were closed after an earlier call failed")
        fn = self.fns[k]
        slices = block_slices(n, block)
        if not self._children:
            if self.n > 1 and not FORK:
                with threads(self.n):
                    return map_blocks(lambda sl: fn(state, sl), n, block)
            return [fn(state, sl) for sl in slices]
        if not slices:
            return []
        runs = _runs(slices, self._capacity - len(self._children) - 1)  # room for the marks
        # Before any ticket is written: a state that does not pickle leaves the pipes clean.
        message = _dumps(("call", k, runs, state))
        try:
            done = self._run(fn, state, runs, message)
        except BaseException:
            # Tickets, end marks or results of this call may be left in the pipes, which the
            # next call would read: these workers are done.
            self._broken = True
            self.close(kill=True)
            raise
        # A block's own exception leaves the pipes clean (every worker read its end mark).
        return _in_order(done, len(runs))

    def _run(self, fn: Callable[[Any, slice], Any], state: Any, runs: list[list[slice]],
             message: list[Any]) -> dict:
        assert self._tickets is not None
        # The tickets, then one end mark per worker: each stops at the first it reads.
        marks = np.concatenate([np.arange(len(runs)), np.full(len(self._children) + 1, -1)])
        _write_all(self._tickets[1], marks.astype("<i4").tobytes())
        try:
            for _, cmd, _ in self._children:
                _send(cmd, message)
        except OSError:
            raise RuntimeError("a worker process ended before it was given its work") from None
        done = contextvars.copy_context().run(_take, lambda sl: fn(state, sl), runs,
                                              self._tickets[0])
        for child in list(self._children):
            pid, cmd, res = child
            try:
                done.update(_unpack(_receive(res)))
            except EOFError:
                self._children.remove(child)
                os.close(cmd)
                os.close(res)
                status = os.waitpid(pid, 0)[1]
                raise _died(status) from None
        return done

    def close(self, kill: bool = False) -> None:
        """Let the workers go (or kill them); they are reaped without waiting."""
        for pid, cmd, res in self._children:
            if kill:
                _reap(pid, res)
            else:
                try:
                    _send(cmd, _dumps(("stop",)))
                except OSError:
                    pass
                os.close(res)
                _EXITING.append(pid)
            os.close(cmd)
        self._children = []
        if self._tickets is not None:
            for fd in self._tickets:
                os.close(fd)
            self._tickets = None


def _serve(fns: list[Callable[[Any, slice], Any]], tickets: int, cmd: int, res: int) -> None:
    """A worker of :class:`Workers`: run every call it is given until told to stop."""
    status = 0
    _widen(res)
    try:
        while True:
            message = _receive(cmd)
            if message[0] == "stop":
                break
            _, k, runs, state = message
            fn = fns[k]
            _send(res, _results(_take(lambda sl, fn=fn, state=state: fn(state, sl), runs,
                                      tickets)))
    except EOFError:
        pass  # the caller is gone
    except BaseException as exc:
        status = 1
        try:
            _send(res, _failure(exc))
        except OSError:
            pass
    finally:
        os._exit(status)


def _serial(fn: Callable[[slice], Any], slices: Sequence[slice]) -> list[Any]:
    _THREADS.set(1)
    return [fn(sl) for sl in slices]


def _ticket_pipe() -> tuple[int, int, int]:
    """A pipe for tickets and how many it holds: ``(read, write, capacity in tickets)``.

    Every ticket of a call is written before a worker reads one, so a call's tickets must fit
    in the pipe; more blocks than that are handed out in runs of consecutive ones. A pipe holds
    64 KiB, or as little as one page once a user has many large pipes (Linux's
    ``pipe-user-pages-soft``), so the capacity is read, not assumed.
    """
    read, write = os.pipe()
    _widen(write)
    size = 4096
    try:
        import fcntl

        size = fcntl.fcntl(write, fcntl.F_GETPIPE_SZ)
    except (ImportError, AttributeError, OSError):
        pass
    return read, write, max(size // 4, 1)


def _runs(slices: list[slice], tickets: int) -> list[list[slice]]:
    """The slices in at most ``tickets`` runs of consecutive ones, one ticket each."""
    run = -(-len(slices) // max(tickets, 1))
    return [slices[i : i + run] for i in range(0, len(slices), run)]


def _write_all(fd: int, data: Any) -> None:
    """All of ``data`` (bytes or any buffer) to ``fd``: a write to a pipe may take part."""
    view = memoryview(data).cast("B")
    while view.nbytes:
        view = view[os.write(fd, view):]


def _fork_map(fn: Callable[[slice], Any], slices: list[slice], workers: int) -> list[Any]:
    # Whoever is free takes the next block: its index is read from a pipe that holds them all,
    # and a read of 4 bytes from a pipe is atomic, so no block is taken twice. Static shares
    # left one worker idle while another still ran its slower blocks.
    _reap_exited()
    tickets, fill, capacity = _ticket_pipe()
    runs = _runs(slices, capacity)
    try:
        _write_all(fill, np.arange(len(runs), dtype="<i4").tobytes())
    finally:
        os.close(fill)  # once the tickets are gone, a read returns b"": no more work
    children: list[tuple[int, int]] = []
    try:
        with warnings.catch_warnings():
            # Python >= 3.12 warns on any fork of a process with threads (BLAS keeps some);
            # the child runs only this module's code and leaves by os._exit.
            warnings.filterwarnings("ignore", category=DeprecationWarning, message=".*fork")
            for _ in range(workers - 1):
                read, write = os.pipe()
                try:
                    pid = os.fork()
                except BaseException:
                    os.close(read)
                    os.close(write)
                    raise
                if pid == 0:  # pragma: no cover - runs in the child, reported through the pipe
                    os.close(read)
                    _child(fn, runs, tickets, write)
                os.close(write)
                children.append((pid, read))
        # In a copy of the context: the blocks run with a count of 1, this process keeps its own.
        done = contextvars.copy_context().run(_take, fn, runs, tickets)
        while children:
            pid, read = children.pop(0)
            done.update(_collect(pid, read))  # closes and reaps it, even when it raises
    except BaseException:
        for pid, read in children:
            _reap(pid, read)
        raise
    finally:
        os.close(tickets)
    return _in_order(done, len(runs))


def _take(fn: Callable[[slice], Any], runs: list[list[slice]], tickets: int) -> dict:
    """Run the blocks whose tickets this worker reads, until none are left or one fails.

    Returns ``{index: (results, warnings, error)}``: what each block of the run ``index``
    returned (or raised) and the warnings it gave, recorded to be given again in block order,
    so that which worker ran a block changes neither their order nor which error is raised.
    """
    _THREADS.set(1)
    done: dict[int, tuple[list[Any], list[tuple], BaseException | None]] = {}
    while True:
        index = _ticket(tickets)
        if index is None:
            return done
        out: list[Any] = []
        error = None
        with warnings.catch_warnings(record=True) as caught:
            try:
                for sl in runs[index]:
                    out.append(fn(sl))
            except Exception as exc:  # a KeyboardInterrupt is not a block's result
                error = exc
        sent = [(w.message, w.category, w.filename, w.lineno) for w in caught]
        done[index] = (out, sent, error)
        if error is not None:
            # The blocks after a failed one are never wanted: take their tickets, so that
            # every worker stops after its current block.
            while _ticket(tickets) is not None:
                pass
            return done


def _ticket(tickets: int) -> int | None:
    """The next block's index, or None at the end of the call's tickets.

    The end is the pipe's end (:func:`_fork_map`) or an end mark, one per worker, after the
    tickets of a call of :class:`Workers`, whose pipe stays open for the next call.
    """
    raw = os.read(tickets, 4)
    if len(raw) not in (0, 4):  # pragma: no cover - a pipe's read of 4 written bytes is whole
        raise RuntimeError(f"a ticket read {len(raw)} of its 4 bytes")
    index = int.from_bytes(raw, "little", signed=True) if raw else -1
    return None if index < 0 else index


def _in_order(done: dict, n_runs: int) -> list[Any]:
    """The results of the runs in order, their warnings given again, the first error raised.

    Every run below the first that failed was taken before it and finished: a worker stops
    only after a failure of its own, and takes its tickets in order.
    """
    registry: dict = {}  # a warning seen in many blocks is shown once, as in one process
    results: list[Any] = []
    for index in range(n_runs):
        if index not in done:
            raise RuntimeError(f"block {index} of {n_runs} was never run")  # pragma: no cover
        out, sent, error = done[index]
        for message, category, filename, lineno in sent:
            warnings.warn_explicit(message, category, filename, lineno, registry=registry)
        if error is not None:
            raise error
        results += out
    return results


def _child(fn: Callable[[slice], Any], runs: list[list[slice]], tickets: int, write: int) -> None:
    """Run blocks until the tickets run out and send what they gave; never returns."""
    status = 0
    try:
        parts = _results(_take(fn, runs, tickets))
    except BaseException as exc:
        status = 1
        parts = _failure(exc)
    try:
        _widen(write)
        _send(write, parts)
        os.close(write)
    finally:
        os._exit(status)


def _results(done: dict) -> list[Any]:
    try:
        return _dumps(("ok", done, None))
    except Exception:
        # An exception that does not pickle still reaches the caller, as its repr.
        done = {i: (out, sent, None if err is None else RuntimeError(
            f"a worker process failed: {err!r}")) for i, (out, sent, err) in done.items()}
        return _dumps(("ok", done, None))


def _failure(exc: BaseException) -> list[Any]:
    text = traceback.format_exc()
    try:
        return _dumps(("error", exc, text))
    except Exception:
        return _dumps(("error", None, text))


def _send(fd: int, parts: list[Any]) -> None:
    for part in parts:
        _write_all(fd, part)


def _receive(fd: int) -> Any:
    """One message of :func:`_dumps` read from ``fd``; raises EOFError if it ends first."""
    count = _read(fd, 8)
    head = None if count is None else _read(fd, 8 * struct.unpack("<Q", count)[0])
    sizes = None if head is None else struct.unpack(f"<{len(head) // 8}Q", head)
    parts = None if sizes is None else [_read(fd, n) for n in sizes]
    if parts is None or any(p is None for p in parts):
        raise EOFError
    return pickle.loads(parts[0], buffers=parts[1:])


def _dumps(payload: Any) -> list[Any]:
    """``payload`` as a header, its pickle and the raw buffers of its arrays.

    Pickle protocol 5 leaves the arrays' memory out of the pickle: it is written to the pipe as
    it is and read into buffers the arrays then use, instead of being copied into the pickle
    and out of it again (a block's plan of 16,384 blends is megabytes; a pipe of the default
    size and a pickle of it cost more than computing it).
    """
    buffers: list[pickle.PickleBuffer] = []
    head = pickle.dumps(payload, protocol=5, buffer_callback=buffers.append)
    raws = [b.raw() for b in buffers]
    sizes = [len(head), *(r.nbytes for r in raws)]
    return [struct.pack(f"<Q{len(sizes)}Q", len(sizes), *sizes), head, *raws]


def _read(fd: int, n: int) -> bytearray | None:
    """Exactly ``n`` bytes from ``fd``, or None if it ends first."""
    buf = bytearray(n)
    view = memoryview(buf)
    while view.nbytes:
        got = os.readv(fd, [view])
        if got == 0:
            return None
        view = view[got:]
    return buf


def _widen(fd: int) -> None:
    # A pipe of 1 MiB instead of 64 KiB: 16 times fewer switches between writer and reader.
    try:
        import fcntl

        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, 1 << 20)
    except (ImportError, AttributeError, OSError):
        pass


#: Workers whose results have been read but that may still be exiting: tearing down a copy
#: of a large process takes milliseconds that the caller need not wait for.
_EXITING: list[int] = []


def _reap_exited(wait: bool = False) -> None:
    for pid in list(_EXITING):
        try:
            done, _ = os.waitpid(pid, 0 if wait else os.WNOHANG)
        except ChildProcessError:
            done = pid
        if done:
            _EXITING.remove(pid)


def _collect(pid: int, read: int) -> dict:
    try:
        message = _receive(read)
    except EOFError:
        _, status = os.waitpid(pid, 0)
        raise _died(status) from None
    finally:
        os.close(read)
    _EXITING.append(pid)
    return _unpack(message)


def _died(status: int) -> RuntimeError:
    sig = os.WTERMSIG(status) if os.WIFSIGNALED(status) else None
    how = (f"was killed by signal {sig}" if sig
           else f"exited with status {os.waitstatus_to_exitcode(status)}")
    return RuntimeError(f"a worker process {how} before it sent its results")


def _unpack(message: tuple) -> dict:
    kind, value, extra = message
    if kind == "error":
        if value is None:
            raise RuntimeError(f"a worker process failed:\n{extra}")
        raise value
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
