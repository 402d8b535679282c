"""dask.distributed executor: same results as the serial run, chunks carry only their points."""

from __future__ import annotations

import json
import os
import pickle
import re
import signal
import sys
import threading
import time

import numpy as np
import pytest

import mmcsa_sym
from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.cli import main
from mmcsa_sym.distributed import MISSING_DASK, DistributedWarning, dask_map
from mmcsa_sym.errors import InputError
from mmcsa_sym.estimator import MMCSA


@pytest.fixture(scope="module")
def data():
    # Noise and a few outliers, so that some local models take fallback steps.
    return plane_pair(n=1500, noise_fraction=0.225, outliers=100, seed=3)


@pytest.fixture(scope="module")
def serial(data):
    return MMCSA("two-planes").fit(data.points)


@pytest.fixture(scope="module")
def scheduler():
    """The address of a 2-worker LocalCluster shared by this module's tests."""
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    )
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def _summary_text(est: MMCSA) -> str:
    summary = est.summary()
    del summary["run"]  # how the work ran (timings, executor), not what it computed
    return json.dumps(summary, sort_keys=True)


def _assert_same_fit(a: MMCSA, b: MMCSA) -> None:
    for name in ("references_", "targets_", "normals_", "success_", "status_", "nit_", "labels_"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name  # bit for bit, NaN where failed included
    assert a.messages_ == b.messages_
    assert _summary_text(a) == _summary_text(b)


def test_api_dask_local_cluster_matches_serial(data, serial):
    assert serial.step_.max() >= 1  # the data exercise the fallback chain too
    est = MMCSA("two-planes", executor="dask", n_jobs=2).fit(data.points)
    _assert_same_fit(serial, est)
    assert est.summary()["run"]["executor"] == "dask"


def test_cli_dask_outputs_identical_byte_for_byte(tmp_path, data, capsys):
    src = tmp_path / "cloud.npy"
    np.save(src, data.points)
    common = ["fit", str(src), "--model", "two-planes", "--quiet", "--no-preview"]
    assert main([*common, "--out", str(tmp_path / "serial")]) == 0, capsys.readouterr().err
    dask_args = ["--executor", "dask", "--workers", "2"]
    assert main([*common, "--out", str(tmp_path / "dask"), *dask_args]) == 0
    files = sorted(p.name for p in (tmp_path / "serial").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "dask").iterdir())
    assert {"targets.csv", "labels.csv", "summary.json", "sheet-0.ply"} <= set(files)
    summaries = []
    for name in files:
        a, b = ((tmp_path / run / name).read_bytes() for run in ("serial", "dask"))
        if name == "summary.json":
            summaries = [json.loads(a), json.loads(b)]
        else:
            assert a == b, name
    run = summaries[1].pop("run")
    summaries[0].pop("run")
    assert summaries[0] == summaries[1]
    assert run["executor"] == "dask"


def test_chunks_carry_only_the_points_of_their_neighbourhoods(data, serial, scheduler):
    shipped = []

    def spy(fn, args):
        args = list(args)
        shipped.extend(args)
        yield from dask_map(scheduler)(fn, args)

    est = MMCSA("two-planes", executor=spy).fit(data.points)
    _assert_same_fit(serial, est)

    m, n = len(serial.references_), len(data.points)
    chunks = [chunk for _, chunk, _, _ in shipped]
    assert len(chunks) == min(64, m)
    assert [c.start for c in chunks] == sorted(c.start for c in chunks)
    assert sum(len(c.references) for c in chunks) == m
    total = 0
    for chunk in chunks:
        # Every shipped point is a neighbour of one of the chunk's references,
        # each once: the chunk holds exactly the union of its neighbourhoods.
        used = np.unique(np.concatenate(chunk.index))
        np.testing.assert_array_equal(used, np.arange(len(chunk.points)))
        counts = serial.n_neighbours_[chunk.start : chunk.start + len(chunk.references)]
        assert [len(i) for i in chunk.index] == counts.tolist()
        assert len(chunk.points) <= counts.sum()
        total += len(chunk.points)
    # Neighbourhoods of neighbouring references overlap, so the chunks together
    # hold a few copies of the cloud, far from one copy per chunk.
    assert n <= total < 4 * n < len(chunks) * n / 10

    for arg in shipped:
        blob = pickle.dumps(arg)
        chunk = arg[1]
        payload = chunk.points.nbytes + chunk.references.nbytes
        payload += sum(i.nbytes for i in chunk.index) + chunk.scale.nbytes + chunk.normals.nbytes
        # Nothing beyond the chunk's own arrays and the small model spec.
        assert len(blob) < payload + 64 * 1024
        assert b"cKDTree" not in blob and b"KDTree" not in blob


def test_results_in_submission_order(scheduler):
    def slow_first(item):
        i, delay = item
        time.sleep(delay)
        return i

    items = [(0, 0.8), (1, 0.0), (2, 0.0), (3, 0.3), (4, 0.0)]
    assert list(dask_map(scheduler)(slow_first, items)) == [0, 1, 2, 3, 4]
    assert list(dask_map(scheduler)(slow_first, [])) == []


def test_task_error_reaches_the_caller_and_closes_the_local_cluster(monkeypatch):
    import distributed

    created = []

    class Recording(distributed.LocalCluster):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            created.append(self)

    monkeypatch.setattr(distributed, "LocalCluster", Recording)

    def fails_on_two(i):
        if i == 2:
            raise ValueError("chunk 2 is bad")
        return i

    results = []
    with pytest.raises(ValueError, match="chunk 2 is bad"):
        for r in dask_map(n_workers=1)(fails_on_two, range(5)):
            results.append(r)
    assert results == [0, 1]
    assert len(created) == 1
    assert created[0].status.name == "closed"
    assert len(created[0].workers) == 0


def test_interrupt_and_early_stop_close_the_client_not_the_cluster(monkeypatch, scheduler):
    import distributed

    clients = []

    class Recording(distributed.Client):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            clients.append(self)

    monkeypatch.setattr(distributed, "Client", Recording)

    def sleepy(delay):
        time.sleep(delay)
        return delay

    # Ctrl-C while waiting for a result.
    timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    t0 = time.perf_counter()
    with pytest.raises(KeyboardInterrupt):
        list(dask_map(scheduler)(sleepy, [1.5, 0.0, 0.0]))
    assert time.perf_counter() - t0 < 1.4  # did not wait for the task
    timer.join()
    # The consumer stops after the first result.
    gen = dask_map(scheduler)(sleepy, [0.0, 1.0])
    assert next(gen) == 0.0
    gen.close()

    assert len(clients) == 2
    assert all(c.status == "closed" for c in clients)
    # The cluster we only connected to still serves.
    assert list(dask_map(scheduler)(sleepy, [0.0, 0.0])) == [0.0, 0.0]


def test_workers_with_another_version_are_refused(monkeypatch, scheduler):
    real = mmcsa_sym.__version__
    monkeypatch.setattr(mmcsa_sym._version, "__version__", real + ".other")
    with pytest.raises(InputError, match=rf"dask worker tcp://\S+: mmcsa_sym is version {real};"):
        list(dask_map(scheduler)(abs, [-1]))


def test_workers_with_other_dependencies_are_warned_about(monkeypatch, scheduler):
    import casadi

    real = casadi.__version__
    monkeypatch.setattr(casadi, "__version__", "0.0.test")
    with pytest.warns(DistributedWarning) as record:
        assert list(dask_map(scheduler)(abs, [-1, 2])) == [1, 2]
    messages = [str(w.message) for w in record if w.category is DistributedWarning]
    assert len(messages) == 2  # one per worker
    for message in messages:
        assert re.fullmatch(
            rf"dask worker tcp://\S+: casadi {re.escape(real)} \(here 0\.0\.test\); its results "
            r"may differ from a serial run in the last bits \(see docs/distributed\.md\)",
            message,
        ), message


def test_unreachable_scheduler_is_an_input_error():
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        with pytest.raises(InputError, match=r"^dask scheduler tcp://127.0.0.1:1: cannot connect"):
            list(dask_map("tcp://127.0.0.1:1")(abs, [1]))
    with pytest.raises(InputError, match=r"dask scheduler file nowhere\.json: no such file"):
        list(dask_map("nowhere.json")(abs, [1]))


@pytest.mark.parametrize(
    "kwargs", [{"n_workers": 0}, {"n_workers": 1.5}, {"threads_per_worker": 0}]
)
def test_bad_worker_counts(kwargs):
    with pytest.raises(InputError, match=f"dask_map: {next(iter(kwargs))} must be a positive"):
        dask_map(**kwargs)


def test_without_dask_the_error_names_the_extra(monkeypatch, tmp_path, data, capsys):
    # A None entry makes `import distributed` raise ImportError, as when not installed.
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(InputError) as info:
        dask_map()
    assert str(info.value) == MISSING_DASK
    assert "pip install 'mmcsa_sym[dask]'" in MISSING_DASK
    with pytest.raises(InputError, match=r"pip install 'mmcsa_sym\[dask\]'"):
        MMCSA("two-planes", executor="dask").fit(data.points)

    src = tmp_path / "cloud.npy"
    np.save(src, data.points)
    argv = ["fit", str(src), "--model", "two-planes", "--out", str(tmp_path / "o")]
    assert main([*argv, "--quiet", "--executor", "dask"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'mmcsa_sym[dask]'" in err
    assert not (tmp_path / "o").exists()
