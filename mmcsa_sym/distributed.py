"""Local solves on a dask.distributed cluster (issue 7, part 2).

:func:`dask_map` returns the executor hook ``map_chunks(fn, args)`` of
:func:`mmcsa_sym.local.solve_local_models`: one dask task per chunk of
reference points, results yielded in chunk order. A chunk carries only the
points its own neighbourhoods need (:func:`mmcsa_sym.local.stage.make_chunks`), so
nothing is scattered and neither the whole cloud nor a KD-tree travels with
a task. Every worker keeps its IPOPT solvers in memory between tasks and its
compiled kernels in its own on-disk cache (``$MMCSA_SYM_CACHE``), so a
model is compiled at most once per worker machine, not once per task.

Results do not depend on the executor: each reference point is solved from
the same data with the same start wherever it runs (see :mod:`mmcsa_sym.local`).

dask is an optional dependency: ``pip install 'mmcsa_sym[dask]'``. See
``docs/distributed.md`` for running on a real cluster.
"""

from __future__ import annotations

import uuid
import warnings
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from mmcsa_sym.errors import InputError

__all__ = ["MISSING_DASK", "DistributedWarning", "dask_map"]

#: Message of the error raised when dask.distributed is not installed.
MISSING_DASK = "--executor dask needs the optional dependency: pip install 'mmcsa_sym[dask]'"


class DistributedWarning(UserWarning):
    """A dask worker's environment differs from this process's (results may differ)."""


def dask_map(
    scheduler: str | None = None,
    *,
    n_workers: int | None = None,
    threads_per_worker: int = 1,
) -> Callable[[Callable, Iterable], Iterator]:
    """An executor hook that runs the chunks of the local solves as dask tasks.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``) or the path of
        its ``--scheduler-file`` (``.json``). Default: dask's configured
        ``scheduler-address`` (``$DASK_SCHEDULER_ADDRESS``) if set, otherwise
        a fresh ``LocalCluster`` of worker processes.
    n_workers : int, optional
        Worker processes of the ``LocalCluster`` (default: one per core).
        Ignored when connecting to a scheduler: its workers are what they are.
    threads_per_worker : int, default 1
        Threads of each ``LocalCluster`` worker. One, because CasADi solvers
        are cached per process and IPOPT gains nothing from sharing one.

    Returns
    -------
    callable
        ``map_chunks(fn, args) -> iterator of fn(a) for a in args``, in order.
        Each call opens its own client (and cluster, without an address) when
        the iteration starts and closes what it opened when the iteration
        ends, fails or is interrupted. It runs in the driver and need not be
        picklable. Its ``__name__`` is ``"dask"`` (as recorded in
        ``summary.json``).

    Raises
    ------
    InputError
        If dask.distributed is not installed, or the worker counts are not
        positive integers.
    """
    try:
        import distributed  # noqa: F401  (fail here, before any work, if it is missing)
    except ImportError:
        raise InputError(MISSING_DASK) from None
    for name, value in (("n_workers", n_workers), ("threads_per_worker", threads_per_worker)):
        if value is None and name == "n_workers":
            continue
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            raise InputError(f"dask_map: {name} must be a positive integer, got {value!r}")

    def run(fn: Callable, args: Iterable) -> Iterator:
        client, cluster = _open(scheduler, n_workers, threads_per_worker)
        futures: list[Any] = []
        try:
            _check_workers(client)
            # Explicit keys, unique per run: readable on the dashboard, and
            # no hashing of every chunk's arrays as pure=True would do.
            run_id = uuid.uuid4().hex[:12]
            items = list(args)
            for i, item in enumerate(items):
                # submit per chunk, not map: each message then holds one chunk,
                # so the scheduler never receives the whole set in one graph.
                # Earlier chunks first, as they are consumed first.
                futures.append(
                    client.submit(fn, item, key=f"mmcsa-solve-{run_id}-{i}", priority=-i)
                )
            del items
            for i in range(len(futures)):
                future, futures[i] = futures[i], None  # dropped: the worker may forget it
                result = future.result()
                del future
                yield result
        finally:
            _close(client, cluster, [f for f in futures if f is not None])

    run.__name__ = run.__qualname__ = "dask"
    return run


def _open(scheduler: str | None, n_workers: int | None, threads_per_worker: int):
    """Client (and the LocalCluster it runs on, or None) for one run."""
    import dask
    import distributed

    address = scheduler or dask.config.get("scheduler-address", None)
    if address is None:
        cluster = distributed.LocalCluster(
            n_workers=n_workers,
            threads_per_worker=threads_per_worker,
            # CasADi/IPOPT objects live in their process: no thread sharing.
            processes=True,
            # Any free port: a fixed one (8787) may be taken by another cluster.
            dashboard_address=":0",
        )
        try:
            return distributed.Client(cluster, set_as_default=False), cluster
        except BaseException:
            cluster.close()
            raise
    address = str(address)
    if address.endswith(".json") and not Path(address).is_file():
        raise InputError(f"dask scheduler file {address}: no such file")
    try:
        if address.endswith(".json"):
            client = distributed.Client(scheduler_file=address, set_as_default=False)
        else:
            client = distributed.Client(address, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"dask scheduler {address}: cannot connect ({reason})") from None
    return client, None


def _environment() -> dict[str, Any]:
    """What decides the last bits of a local solve, in this process.

    A local function in :func:`_check_workers` runs the same on the workers.
    """
    import casadi
    import numpy

    from mmcsa_sym import _version
    from mmcsa_sym.local.kernels import compile_enabled, find_compiler

    return {
        "mmcsa_sym": str(_version.__version__),
        "casadi": casadi.__version__,
        "numpy": numpy.__version__,
        # Compiled kernels and interpreted CasADi agree to ~1e-9, not bit for bit.
        "compiled": compile_enabled() and find_compiler() is not None,
    }


def _check_workers(client) -> None:
    """Fail with one line if a worker lacks mmcsa_sym or has another version.

    Otherwise the first task would fail deep inside unpickling, and a worker
    with another version could silently compute other results. A worker whose
    casadi, numpy or compiled kernels differ from this process's gets a
    warning: its results may differ from a serial run in the last bits.
    """

    def probe() -> dict[str, Any] | None:
        # A local function is pickled by value, so a worker without
        # mmcsa_sym can still run it.
        try:
            from mmcsa_sym.distributed import _environment
        except ImportError:
            return None
        return _environment()

    here = _environment()
    for worker, there in sorted(client.run(probe).items()):
        version = None if there is None else there["mmcsa_sym"]
        if version != here["mmcsa_sym"]:
            have = "is not installed" if version is None else f"is version {version}"
            raise InputError(
                f"dask worker {worker}: mmcsa_sym {have}; every worker needs "
                f"mmcsa_sym {here['mmcsa_sym']} like this process (see docs/distributed.md)"
            )
        differ = [f"{k} {there[k]} (here {here[k]})" for k in here if there[k] != here[k]]
        if differ:
            warnings.warn(
                f"dask worker {worker}: {', '.join(differ)}; its results may differ "
                "from a serial run in the last bits (see docs/distributed.md)",
                DistributedWarning,
                stacklevel=4,
            )


def _close(client, cluster, pending: list) -> None:
    """Cancel what is still running, then close what :func:`_open` opened."""
    try:
        if pending and client.status == "running":
            client.cancel(pending)
    finally:
        try:
            client.close()
        finally:
            if cluster is not None:
                cluster.close()
