"""Workers outside the local solves (mmcsa_sym.parallel): the same results on any number of them."""

from __future__ import annotations

import os
import pickle
import signal
import threading
import time
import warnings

import numpy as np
import pytest

from mmcsa_sym import MMCSA, parallel
from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.parallel import map_blocks, n_threads, threads
from mmcsa_sym.sheets import label_points


def _where(sl):
    assert n_threads() == 1  # a block starts no workers of its own
    return (sl.start, sl.stop, os.getpid(), threading.get_ident())


def _meeting(folder, n, timeout=30.0):
    """A block that waits until ``n`` workers each hold one, then says where it ran."""

    def block(sl):
        (folder / f"{os.getpid()}-{threading.get_ident()}").touch()
        deadline = time.monotonic() + timeout
        while len(list(folder.iterdir())) < n and time.monotonic() < deadline:
            time.sleep(0.005)
        return _where(sl)

    return block


@pytest.mark.parametrize("fork", [True, False], ids=["processes", "threads"])
def test_map_blocks_runs_every_slice_once_in_order_on_the_workers_asked_for(
    monkeypatch, fork, tmp_path
):
    if fork and not parallel.FORK:
        pytest.skip("this platform runs the blocks on threads")
    monkeypatch.setattr(parallel, "FORK", fork)
    assert n_threads() == 1
    with threads(3):
        assert n_threads() == 3
        # Each of the first three blocks waits for the other two: they can only finish on
        # three workers at once, so three workers must be running.
        got = map_blocks(_meeting(tmp_path, 3), 10, 3)
        assert n_threads() == 3  # the calling process's own blocks did not reset it
    assert n_threads() == 1
    assert [g[:2] for g in got] == [(0, 3), (3, 6), (6, 9), (9, 10)]
    if fork:
        # The calling process and two forks, whichever took which block.
        assert len({g[2] for g in got[:3]}) == 3
        assert {g[2] for g in got} <= {g[2] for g in got[:3]}
    else:
        assert len({g[3] for g in got[:3]}) == 3
        assert threading.get_ident() not in {g[3] for g in got}
    assert map_blocks(_where, 0, 4) == []
    for bad in (0, -2, True, "2", None):  # n_jobs before validation: one worker
        with threads(bad):
            assert n_threads() == 1


class _Odd(ValueError):
    pass


def _fails_on_blocks(folder, *starts, only_in_fork=False):
    """A block that fails on ``starts``; the first blocks wait until two workers hold one."""
    caller = os.getpid()
    meet = _meeting(folder, 2)

    def block(sl):
        meet(sl)
        time.sleep(0.01 * (sl.start % 3))  # the blocks end out of order
        if sl.start in starts and not (only_in_fork and os.getpid() == caller):
            raise _Odd(f"block {sl.start} in {'the fork' if os.getpid() != caller else 'me'}")
        warnings.warn(f"seen in block {sl.start}", RuntimeWarning, stacklevel=1)
        return sl.start

    return block


@pytest.mark.skipif(not parallel.FORK, reason="this platform runs the blocks on threads")
def test_a_forked_block_sends_back_its_exception_and_its_warnings(tmp_path):
    def folder():
        f = tmp_path / str(len(list(tmp_path.iterdir())))
        f.mkdir()
        return f

    with threads(2):
        for starts in [(8,), (4, 8), (2, 4, 6, 8)]:
            with pytest.raises(_Odd, match=f"block {starts[0]} in "), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                # The first failure, as in order, whichever worker ran it.
                map_blocks(_fails_on_blocks(folder(), *starts), 10, 2)
        # Every block fails but in the calling process: the fork, which took some, reports.
        with pytest.raises(_Odd, match=r"in the fork$"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            map_blocks(_fails_on_blocks(folder(), *range(0, 10, 2), only_in_fork=True), 10, 2)
        with pytest.warns(RuntimeWarning) as seen:
            assert map_blocks(_fails_on_blocks(folder()), 8, 2) == [0, 2, 4, 6]
    # In block order, whichever process ran each block.
    assert [str(w.message) for w in seen] == [f"seen in block {i}" for i in (0, 2, 4, 6)]


@pytest.mark.skipif(not parallel.FORK, reason="this platform runs the blocks on threads")
def test_more_blocks_than_the_ticket_pipe_holds_go_out_in_runs(monkeypatch):
    # A pipe of one page holds 1,024 tickets; here it is made to hold 3 (or 4: 2 tickets and
    # the 2 end marks of a call of workers).
    real = parallel._ticket_pipe

    def small(capacity):
        return lambda: (*real()[:2], capacity)

    with threads(2):
        monkeypatch.setattr(parallel, "_ticket_pipe", small(3))
        assert map_blocks(_where, 20, 1)[-1][:2] == (19, 20)
        assert [g[:2] for g in map_blocks(_where, 20, 1)] == [(i, i + 1) for i in range(20)]
        monkeypatch.setattr(parallel, "_ticket_pipe", small(4))
        with parallel.workers(lambda state, sl: (state, sl.start)) as pool:
            for call in range(3):
                assert pool.map(0, 11, 1, state=call) == [(call, i) for i in range(11)]


@pytest.mark.skipif(not parallel.FORK, reason="this platform runs the blocks on threads")
def test_a_fork_that_dies_is_an_error_not_a_hang(tmp_path):
    caller = os.getpid()
    died = tmp_path / "died"

    def die(sl):
        if os.getpid() != caller:
            died.touch()
            os.kill(os.getpid(), signal.SIGKILL)
        deadline = time.monotonic() + 30.0
        while not died.exists() and time.monotonic() < deadline:  # until the fork has a block
            time.sleep(0.005)
        return sl.start

    with threads(2), pytest.raises(RuntimeError, match="killed by signal 9"):
        map_blocks(die, 4, 2)


@pytest.mark.parametrize("fork", [True, False], ids=["processes", "threads"])
def test_blends_and_labels_do_not_depend_on_the_workers(monkeypatch, fork):
    monkeypatch.setattr(parallel, "FORK", fork and parallel.FORK)
    data = plane_pair(n=4000, noise_fraction=0.2, grid=4, seed=5)
    est = MMCSA("two-planes").fit(data.points)
    sheet = est.sheets_[0]
    jets = sheet._jets
    rng = np.random.default_rng(0)
    # Query points in many blocks of the blend (16384 points each).
    query = np.concatenate([(data.points - sheet._center) / sheet._scale] * 10)
    query += rng.normal(scale=1e-3, size=query.shape)
    one = jets.blend(query)
    plan1 = jets.plan(query)
    off1 = jets.offsets(plan1)
    lab1 = label_points(data.points, est.references_, est.normals_, est.targets_, chunk=512)
    with threads(2):
        two = jets.blend(query)
        plan2 = jets.plan(query)
        off2 = jets.offsets(plan2)
        lab2 = label_points(data.points, est.references_, est.normals_, est.targets_, chunk=512)
    for key in one:
        assert np.array_equal(one[key], two[key], equal_nan=True), key
    for a, b in zip(vars(plan1).values(), vars(plan2).values(), strict=True):
        assert np.array_equal(a, b)
    assert np.array_equal(off1, off2, equal_nan=True)
    assert np.array_equal(off1, one["offset"], equal_nan=True)  # the plan is the blend's
    assert np.array_equal(lab1, lab2)


@pytest.mark.parametrize("fork", [True, False], ids=["processes", "threads"])
def test_a_fit_in_small_blocks_on_three_workers_equals_the_fit_on_one(monkeypatch, fork):
    from mmcsa_sym import neighbourhoods, surfaces

    monkeypatch.setattr(parallel, "FORK", fork and parallel.FORK)
    # Small blocks, so that every stage that shares blocks out has several on this cloud:
    # the thickness scan and ball fits, the balls, the labels in one pass and in rounds.
    monkeypatch.setattr(neighbourhoods, "FIT_CHUNK", 8)
    monkeypatch.setattr(neighbourhoods, "SCAN_CHUNK", 8)
    monkeypatch.setattr(neighbourhoods, "BALL_CHUNK_ROWS", 4)
    monkeypatch.setattr(surfaces, "LABEL_BLOCK", 512)
    data = plane_pair(n=3000, noise_fraction=0.2, grid=4, seed=8)
    one = MMCSA("two-paraboloids", n_jobs=1).fit(data.points)
    three = MMCSA("two-paraboloids", n_jobs=3).fit(data.points)
    assert len(one.references_) > 64  # several blocks of the jets' fits (32 rows) too
    _assert_same_fit(one, three)


def _assert_same_fit(one: MMCSA, other: MMCSA) -> None:
    assert np.array_equal(one.references_, other.references_)
    assert np.array_equal(one.labels_, other.labels_)
    assert np.array_equal(one.targets_, other.targets_, equal_nan=True)
    assert np.array_equal(one.thickness_, other.thickness_, equal_nan=True)
    for a, b in zip(one.sheets_, other.sheets_, strict=True):
        assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
        assert np.array_equal(a.mesh.faces, b.mesh.faces)


@pytest.mark.slow
def test_a_fit_on_two_workers_equals_the_fit_on_one():
    data = plane_pair(n=20000, noise_fraction=0.2, grid=4, seed=6)
    one = MMCSA("two-planes", n_jobs=1).fit(data.points)
    two = MMCSA("two-planes", n_jobs=2).fit(data.points)
    _assert_same_fit(one, two)


def test_few_reference_points_are_solved_without_a_pool(monkeypatch):
    from mmcsa_sym.local import stage

    data = plane_pair(n=1500, noise_fraction=0.2, grid=4, seed=7)
    monkeypatch.delenv("MMCSA_SYM_POOL_MIN_MODELS", raising=False)
    assert stage.pool_min_models() == stage.POOL_MIN_MODELS

    def no_pool(n_jobs):
        raise AssertionError("a pool was started for fewer than POOL_MIN_MODELS models")

    monkeypatch.setattr(stage, "process_map", no_pool)
    two = MMCSA("two-planes", n_jobs=2).fit(data.points)
    assert len(two.references_) < stage.POOL_MIN_MODELS
    one = MMCSA("two-planes", n_jobs=1).fit(data.points)
    assert np.array_equal(one.targets_, two.targets_, equal_nan=True)
    assert np.array_equal(one.labels_, two.labels_)
    # Above the threshold the pool is asked for (here: refused, so the fit fails loudly).
    monkeypatch.setenv("MMCSA_SYM_POOL_MIN_MODELS", "1")
    with pytest.raises(AssertionError, match="a pool was started"):
        MMCSA("two-planes", n_jobs=2).fit(data.points)


def _block_and_pid(state, sl):
    assert n_threads() == 1
    call, folder = state
    if folder is not None:
        _meeting(folder, 2)(sl)
    return (call, sl.start, sl.stop, os.getpid())


@pytest.mark.parametrize("fork", [True, False], ids=["processes", "threads"])
def test_workers_forked_once_serve_every_call_with_its_own_state(monkeypatch, fork, tmp_path):
    if fork and not parallel.FORK:
        pytest.skip("this platform runs the blocks on threads")
    monkeypatch.setattr(parallel, "FORK", fork)

    def square(state, sl):
        return [state * i * i for i in range(sl.start, sl.stop)]

    with threads(2), parallel.workers(square, _block_and_pid) as pool:
        for call in range(5):
            got = pool.map(0, 23, 4, state=call + 1)
            assert [v for part in got for v in part] == [(call + 1) * i * i for i in range(23)]
        seen = set()
        for call in range(20):
            # Each call's first blocks wait for each other: both workers take part in it.
            folder = tmp_path / str(call)
            folder.mkdir()
            got = pool.map(1, 12, 1, state=(call, folder))
            assert [g[:3] for g in got] == [(call, i, i + 1) for i in range(12)]
            seen |= {g[3] for g in got}
        assert pool.map(0, 0, 4, state=0) == []
    if fork:
        # The same two processes served every call: no fork per call.
        assert len(seen) == 2 and os.getpid() in seen
    with threads(1), parallel.workers(_block_and_pid) as pool:
        assert [g[3] for g in pool.map(0, 3, 1, state=(0, None))] == [os.getpid()] * 3


class _Stop(BaseException):
    pass


def stops(state, sl):
    raise _Stop


@pytest.mark.skipif(not parallel.FORK, reason="this platform runs the blocks on threads")
def test_workers_report_the_first_failing_block_and_a_dead_worker():
    def fails(starts, sl):
        time.sleep(0.01 * (sl.start % 3))
        if sl.start in starts:
            raise _Odd(f"block {sl.start}")
        return sl.start

    with threads(2), parallel.workers(fails) as pool:
        assert pool.map(0, 10, 2, state=()) == [0, 2, 4, 6, 8]
        for starts in [(8,), (4, 8), (2, 4, 6, 8)]:
            with pytest.raises(_Odd, match=f"block {starts[0]}$"):
                with parallel.workers(fails) as inner:
                    inner.map(0, 10, 2, state=starts)
        # A block's own error leaves the workers clean: they serve the next call.
        with pytest.raises(_Odd, match=r"block 4$"):
            pool.map(0, 10, 2, state=(4,))
        assert pool.map(0, 6, 2, state=()) == [0, 2, 4]
        # A state that cannot be sent is refused before any ticket is written.
        with pytest.raises((TypeError, AttributeError, pickle.PicklingError)):
            pool.map(0, 6, 2, state=lambda: None)
        assert pool.map(0, 6, 2, state=()) == [0, 2, 4]
    with threads(2), parallel.workers(stops) as pool:
        # A worker that stops for a reason not its block's (a KeyboardInterrupt, say) may
        # leave tickets and results behind: the workers end and say so.
        with pytest.raises(_Stop):
            pool.map(0, 6, 2)
        with pytest.raises(RuntimeError, match="closed after an earlier call failed"):
            pool.map(0, 6, 2)
    caller = os.getpid()

    def die(state, sl):
        if os.getpid() != caller:
            os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(0.05)
        return sl.start

    with threads(2), pytest.raises(RuntimeError, match="killed by signal 9"):
        with parallel.workers(die) as pool:
            for _ in range(50):  # until the fork takes a block
                pool.map(0, 4, 1)
