"""Asynchronous SIGTERM/SIGINT under CPU load, 20 times in a row (issue 12).

``test_real_asynchronous_signal`` of test_robust_output.py once failed under load. Here a
busy loop runs in another process while ``mmcsa-sym fit`` gets a signal from outside, 10
times, at moments spread over the whole run: during start-up (imports), the solves, the
writing, and after the end. Every run must end in one of the documented outcomes:

* ``0``: the run finished before the signal; the new outputs are complete;
* ``130``: interrupted, one line on stderr; the earlier outputs in ``--out`` are untouched
  (or, when the signal was held while the files were moved, the new ones are complete);
* ``-SIGTERM`` / ``-SIGINT``: the signal came before ``main()`` installed its handlers
  (during the imports) or after it put them back; the outputs are the earlier or the new ones.

and in every case no mixture of the two and no staging folder is left behind. Before the
fix in ``cli.main``, a SIGTERM while the run was being wound up ended it as if by SIGINT
(exit -2), which no outcome allows. Once more in CI after that: a signal that lands inside a
string ``exec``/``eval`` (SymPy) makes CPython exit -2 under ``python -m`` whatever main()
returns; ``cli.Interrupted`` avoids it, and test_robust_output.py checks that case on purpose.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mmcsa_sym.bench.datasets import plane_pair

REPO = Path(__file__).resolve().parent.parent
RUNS = 20


def _env() -> dict[str, str]:
    env = {**os.environ, "MMCSA_SYM_NO_COMPILE": "1", "PYTHONPATH": str(REPO)}
    env.pop("MMCSA_SYM_DEBUG", None)
    return env


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())} if folder.is_dir() else {}


def _comparable(files: dict[str, bytes]) -> dict[str, bytes]:
    return {k: v for k, v in files.items() if k != "summary.json"}  # timings, paths


def _default_sigint() -> None:
    # A test started in the background of a shell inherits SIGINT ignored, and so would
    # the CLI: it would never see the SIGINT this test sends.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.fixture
def busy():
    """A busy loop in another process for the duration of the test."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.slow
def test_asynchronous_signals_under_load_20_times(tmp_path, busy):
    data = plane_pair(n=300, noise_fraction=0.1, grid=2, seed=12)
    np.save(tmp_path / "a.npy", data.points)
    np.save(tmp_path / "b.npy", data.points + np.array([0.0, 0.0, 0.001]))  # other outputs
    np.savetxt(tmp_path / "refs.xyz", data.references)

    def start(cloud: str, out: Path) -> subprocess.Popen:
        argv = ["fit", str(tmp_path / f"{cloud}.npy"), "--model", "two-planes", "--out",
                str(out), "--references", str(tmp_path / "refs.xyz"), "--quiet",
                "--no-preview", "--overwrite"]  # fmt: skip
        return subprocess.Popen(
            [sys.executable, "-m", "mmcsa_sym.cli", *argv], cwd=REPO, env=_env(),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            preexec_fn=_default_sigint,
        )  # fmt: skip

    # The uninterrupted outputs, and how long a run takes under this load (the second run,
    # once the bytecode caches are warm).
    ref = {}
    seconds = 0.0
    for cloud in ("a", "b"):
        t0 = time.perf_counter()
        proc = start(cloud, tmp_path / f"ref-{cloud}")
        _, err = proc.communicate(timeout=600)
        seconds = time.perf_counter() - t0
        assert proc.returncode == 0, err
        ref[cloud] = _comparable(_snapshot(tmp_path / f"ref-{cloud}"))

    outcomes = []
    work = tmp_path / "runs"
    work.mkdir()
    for i in range(RUNS):
        sig = signal.SIGTERM if i % 2 == 0 else signal.SIGINT
        # Moments spread evenly from the start to past the end of a run.
        delay = (i // 2 + 0.5) / (RUNS // 2) * 1.15 * seconds
        out = work / f"out-{i}"
        shutil.copytree(tmp_path / "ref-a", out)  # an earlier run's outputs
        before = _snapshot(out)
        proc = start("b", out)
        time.sleep(delay)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=600)
        after = _snapshot(out)
        outcomes.append((sig.name, round(delay / seconds, 2), proc.returncode))
        context = f"run {i}: {sig.name} at {delay:.2f} s of {seconds:.2f} s: {proc.returncode}"
        assert proc.returncode in (0, 130, -sig), (context, err)
        if proc.returncode == 0:
            assert _comparable(after) == ref["b"], context
        else:
            # Interrupted, or held until the files were moved: the earlier outputs or the new
            # ones, complete; never a mixture.
            assert after == before or _comparable(after) == ref["b"], context
        if proc.returncode == 130:
            assert err.splitlines() == ["mmcsa-sym: interrupted; no partial output was written"], (
                context
            )
        leftovers = [p.name for p in work.iterdir() if p.name.startswith(".")]
        assert leftovers == [], context
    # The moments did reach the work, not only the start-up and the end.
    assert any(rc == 130 for _, _, rc in outcomes), outcomes


def test_a_signal_while_the_command_line_loads_its_modules_exits_130():
    # SIGINT sent just before numpy's import, deterministically: held until main() runs,
    # where it exits 130 (raised inside numpy's C initialisation it was an ImportError).
    code = (
        "import importlib.abc, os, runpy, signal, sys\n"
        "class Hook(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path, target=None):\n"
        "        if name == 'numpy':\n"
        "            sys.meta_path.remove(self)\n"
        "            os.kill(os.getpid(), signal.SIGINT)\n"
        "        return None\n"
        "sys.meta_path.insert(0, Hook())\n"
        "sys.argv = ['mmcsa-sym', 'models']\n"
        "runpy.run_module('mmcsa_sym.cli', run_name='__main__', alter_sys=True)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=_env(),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "mmcsa-sym: interrupted; no partial output was written"]
    assert proc.stdout == ""  # the command never ran


def test_a_signal_that_a_solver_swallowed_still_interrupts_the_run(tmp_path, monkeypatch):
    # CasADi catches the Interrupted that the handler raises while IPOPT runs, and ends that
    # solve as failed: the fit returns. The command line must still stop, writing nothing.
    from mmcsa_sym import cli
    from mmcsa_sym.estimator import MMCSA

    data = plane_pair(n=300, noise_fraction=0.1, grid=2, seed=12)
    np.save(tmp_path / "a.npy", data.points)
    fit = MMCSA.fit

    def swallowed(self, *args, **kwargs):
        out = fit(self, *args, **kwargs)
        cli._signalled["hit"] = True  # what cli._terminate records before raising
        return out

    monkeypatch.setattr(MMCSA, "fit", swallowed)
    out = tmp_path / "out"
    status = cli.main(["fit", str(tmp_path / "a.npy"), "--model", "two-planes", "--out",
                       str(out), "--quiet", "--no-preview"])
    assert status == 130
    assert not out.exists()


def test_a_signal_swallowed_where_python_cannot_raise_prints_one_line(tmp_path, monkeypatch,
                                                                      capfd):
    # Raised inside a weakref callback of the import lock (a lazy import under load), the
    # Interrupted is "ignored" and its traceback printed by sys.unraisablehook; the run then
    # stops as above, and stderr must hold the one line of an interrupted run only.
    import types

    from mmcsa_sym import cli
    from mmcsa_sym.estimator import MMCSA

    data = plane_pair(n=300, noise_fraction=0.1, grid=2, seed=12)
    np.save(tmp_path / "a.npy", data.points)
    fit = MMCSA.fit

    class Dies:
        def __del__(self):
            raise cli.Interrupted  # where Python cannot raise: sys.unraisablehook

    def swallowed(self, *args, **kwargs):
        out = fit(self, *args, **kwargs)
        cli._signalled["hit"] = True
        Dies()
        return out

    monkeypatch.setattr(MMCSA, "fit", swallowed)
    # Python's own hook, which prints (pytest's collects instead).
    monkeypatch.setattr(sys, "unraisablehook", sys.__unraisablehook__)
    out = tmp_path / "out"
    capfd.readouterr()
    before = sys.unraisablehook
    status = cli.main(["fit", str(tmp_path / "a.npy"), "--model", "two-planes", "--out",
                       str(out), "--quiet", "--no-preview"])
    _, err = capfd.readouterr()
    assert status == 130 and not out.exists()
    assert err.splitlines() == ["mmcsa-sym: interrupted; no partial output was written"]
    # The hook is put back, and any other unraisable exception is still reported.
    assert sys.unraisablehook is before
    hook = cli._quiet_unraisable(lambda u: print("reported", type(u.exc_value).__name__,
                                                 file=sys.stderr))
    hook(types.SimpleNamespace(exc_value=ValueError("x")))
    assert "reported ValueError" in capfd.readouterr().err
