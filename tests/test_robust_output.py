"""Nothing lost (issue 6, part 5): atomic outputs of the command line under interruption.

A ``fit`` run in a subprocess is interrupted by SIGINT or SIGTERM at a chosen moment (a small
driver makes the process signal itself there, so the moment is exact): during the local
solves, half way through writing the outputs, and while the finished files are moved into
``--out``. The earlier outputs stay intact, the new ones are absent or complete, nothing is
half-written, no staging folder stays behind. A real asynchronous signal is tested too, and
re-running into a folder holding outputs needs ``--overwrite``.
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
OUTPUTS = {"targets.csv", "labels.csv", "sheet-0.ply", "sheet-1.ply", "points-0.ply",
           "points-1.ply", "summary.json"}

# Runs ``mmcsa-sym`` after arranging for the process to signal itself at one moment:
#   solve  - at the first call of the local solver backend;
#   write  - when the 3rd output file is about to be written (2 are staged);
#   commit - at the first file moved from the staging folder into --out;
#   none   - never.
DRIVER = r"""
import os, signal, sys
moment, signame = sys.argv[1], sys.argv[2]
sig = getattr(signal, signame)
counter = {"n": 0}

def shoot_at(n):
    counter["n"] += 1
    if counter["n"] == n:
        os.kill(os.getpid(), sig)

if moment == "solve":
    import mmcsa_sym.local.stage as stage
    real_call = stage._call_backend
    def call(*args, **kwargs):
        shoot_at(1)  # the local solves of a chunk are batched into few calls
        return real_call(*args, **kwargs)
    stage._call_backend = call
elif moment == "write":
    import mmcsa_sym.io.results as outputs
    for name in ("write_csv", "write_mesh", "write_points", "write_json"):
        real = getattr(outputs, name)
        def wrapped(*args, _real=real, **kwargs):
            shoot_at(3)
            return _real(*args, **kwargs)
        setattr(outputs, name, wrapped)
elif moment == "commit":
    import mmcsa_sym.io.writers as writers
    real_commit = writers._commit
    def commit(staging, out):
        real_replace = os.replace
        def replace(src, dst):
            shoot_at(1)
            return real_replace(src, dst)
        os.replace = replace
        try:
            return real_commit(staging, out)
        finally:
            os.replace = real_replace
    writers._commit = commit

from mmcsa_sym.cli import main
sys.exit(main(sys.argv[3:]))
"""


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A small cloud, its references, the driver, and one uninterrupted run to compare with."""
    root = tmp_path_factory.mktemp("robust-output")
    data = plane_pair(n=400, noise_fraction=0.1, grid=2, seed=12)
    np.save(root / "cloud.npy", data.points)
    np.savetxt(root / "refs.xyz", data.references)
    (root / "driver.py").write_text(DRIVER)
    shifted = data.points + np.array([0.0, 0.0, 0.001])  # a second input, other outputs
    np.save(root / "cloud2.npy", shifted)
    runs = {}
    for name in ("cloud", "cloud2"):
        out = root / f"reference-{name}"
        start = time.perf_counter()
        proc = _cli(root, name, out, "none", "SIGTERM")
        runs[f"{name}-seconds"] = time.perf_counter() - start
        assert proc.returncode == 0, proc.stderr
        runs[name] = _snapshot(out)
    return root, runs


def _cli(root: Path, cloud: str, out: Path, moment: str, sig: str, *extra: str):
    argv = ["fit", str(root / f"{cloud}.npy"), "--model", "two-planes", "--out", str(out),
            "--references", str(root / "refs.xyz"), "--quiet", "--no-preview", *extra]  # fmt: skip
    return subprocess.run(
        [sys.executable, str(root / "driver.py"), moment, sig, *argv],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=_env(),
        timeout=300,
    )


def _env() -> dict[str, str]:
    # Interpreted CasADi: the subprocesses do not depend on a compiler or a warm kernel cache.
    env = {**os.environ, "MMCSA_SYM_NO_COMPILE": "1", "PYTHONPATH": str(REPO)}
    env.pop("MMCSA_SYM_DEBUG", None)
    return env


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _comparable(files: dict[str, bytes]) -> dict[str, bytes]:
    # summary.json also holds the run's timings and the input path; the rest is byte-exact.
    return {k: v for k, v in files.items() if k != "summary.json"}


def _no_leftovers(parent: Path) -> None:
    leftovers = [p.name for p in parent.iterdir() if p.name.startswith(".")]
    assert leftovers == [], leftovers


def _earlier_run(root: Path, out: Path) -> dict[str, bytes]:
    """``out`` holding the outputs of an earlier, complete run."""
    shutil.copytree(root / "reference-cloud", out)
    return _snapshot(out)


@pytest.mark.parametrize(("moment", "sig"), [("solve", "SIGINT"), ("write", "SIGTERM")])
def test_interrupted_rerun_keeps_the_earlier_outputs(tmp_path, setup, moment, sig):
    root, runs = setup
    out = tmp_path / "out"
    before = _earlier_run(root, out)
    assert set(before) == OUTPUTS
    assert _comparable(before) == _comparable(runs["cloud"])
    # Another input into the same folder, interrupted: nothing of it may show.
    proc = _cli(root, "cloud2", out, moment, sig, "--overwrite")
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr == "mmcsa-sym: interrupted; no partial output was written\n"
    assert _snapshot(out) == before
    _no_leftovers(tmp_path)


def test_interrupted_first_run_leaves_no_folder(tmp_path, setup):
    root, _ = setup
    out = tmp_path / "deep" / "out"  # its parent is created for the run, and removed again
    proc = _cli(root, "cloud", out, "write", "SIGINT")
    assert proc.returncode == 130, proc.stderr
    assert not out.exists() and not out.parent.exists()
    _no_leftovers(tmp_path)


def test_signal_while_moving_files_completes_the_move(tmp_path, setup):
    # The signal is held while the staged files are moved into --out, then delivered: the new
    # outputs are complete (every file of the new run), not a mix of two runs.
    root, runs = setup
    out = tmp_path / "out"
    _earlier_run(root, out)
    proc = _cli(root, "cloud2", out, "commit", "SIGTERM", "--overwrite")
    assert proc.returncode == 130, proc.stderr
    after = _snapshot(out)
    assert set(after) == OUTPUTS
    assert _comparable(after) == _comparable(runs["cloud2"])
    _no_leftovers(tmp_path)


def test_rerun_needs_overwrite(tmp_path, setup):
    root, runs = setup
    out = tmp_path / "out"
    before = _earlier_run(root, out)
    proc = _cli(root, "cloud2", out, "none", "SIGTERM")
    assert proc.returncode == 2
    assert proc.stderr == f"mmcsa-sym: error: {out}: exists and is not empty; pass --overwrite\n"
    assert _snapshot(out) == before
    proc = _cli(root, "cloud2", out, "none", "SIGTERM", "--overwrite")
    assert proc.returncode == 0, proc.stderr
    assert _comparable(_snapshot(out)) == _comparable(runs["cloud2"])
    _no_leftovers(tmp_path)


@pytest.mark.parametrize(
    "sig", [signal.SIGTERM, pytest.param(signal.SIGINT, marks=pytest.mark.slow)]
)
def test_real_asynchronous_signal(tmp_path, setup, sig):
    # A signal from outside at an arbitrary moment: either the run finished first (complete new
    # outputs) or it was interrupted (the earlier outputs, untouched). Never anything between.
    root, runs = setup
    out = tmp_path / "out"
    before = _earlier_run(root, out)
    argv = ["fit", str(root / "cloud2.npy"), "--model", "two-planes", "--out", str(out),
            "--references", str(root / "refs.xyz"), "--quiet", "--no-preview",
            "--overwrite"]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "mmcsa_sym.cli", *argv],
        cwd=REPO,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # A test run in the background of a shell inherits SIGINT ignored: undo that.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    time.sleep(0.7 * runs["cloud2-seconds"])  # most of the time, during the local solves
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    # 0: done before the signal; 130: interrupted (or held until the files were moved);
    # -sig: killed before main() installed its handlers or after it put them back. (A
    # SIGTERM while main() was winding up used to end as -SIGINT: now 130, see cli.main.)
    assert proc.returncode in (0, 130, -sig), err
    after = _snapshot(out)
    if after != before:
        assert _comparable(after) == _comparable(runs["cloud2"])
        assert set(after) == OUTPUTS
    _no_leftovers(tmp_path)


# A SIGTERM at the last moment: while main() puts its handler back (exactly then, by a
# patched signal.signal). Before issue 12 its KeyboardInterrupt escaped main() and the
# process ended as if by SIGINT (exit -2), an outcome no test allowed.
LATE_SIGNAL = r"""
import os, signal, sys
real = signal.signal
def patched(sig, handler):
    if sig == signal.SIGTERM and handler is signal.SIG_DFL:
        os.kill(os.getpid(), signal.SIGTERM)  # the handler of main() runs now
    return real(sig, handler)
signal.signal = patched
from mmcsa_sym.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_signal_while_main_winds_up_is_an_interruption(tmp_path, setup):
    root, runs = setup
    out = tmp_path / "out"
    argv = ["fit", str(root / "cloud.npy"), "--model", "two-planes", "--out", str(out),
            "--references", str(root / "refs.xyz"), "--quiet", "--no-preview"]  # fmt: skip
    proc = subprocess.run(
        [sys.executable, "-c", LATE_SIGNAL, *argv],
        capture_output=True, text=True, cwd=REPO, env=_env(), timeout=300,
    )  # fmt: skip
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.splitlines() == ["mmcsa-sym: interrupted; no partial output was written"]
    assert _comparable(_snapshot(out)) == _comparable(runs["cloud"])  # the run had finished
    _no_leftovers(tmp_path)


# A signal that lands inside a string exec/eval (SymPy and dataclasses run such strings):
# CPython then flags the process as killed by SIGINT, and under `python -m` it used to exit
# -2 although main() had caught the interruption and returned 130 (seen once in CI).
SIGNAL_IN_EXEC = r"""
import os, signal, sys
import mmcsa_sym.estimator as estimator
def fit(self, *args, **kwargs):
    exec("os.kill(os.getpid(), SIG)\nimport time\ntime.sleep(30)",
         {"os": os, "SIG": int(os.environ["SIG"])})
estimator.MMCSA.fit = fit
from mmcsa_sym.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _signalled_fit(tmp_path, root, name: str, script: str, sig: int):
    """Run ``script`` (a fit with a patched step that signals itself) as module ``name``."""
    (tmp_path / f"{name}.py").write_text(script)
    out = tmp_path / "out"
    argv = ["fit", str(root / "cloud.npy"), "--model", "two-planes", "--out", str(out),
            "--quiet", "--no-preview"]  # fmt: skip
    env = _env()
    env["SIG"] = str(int(sig))
    proc = subprocess.run(
        [sys.executable, "-m", name, *argv],
        capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    return proc, out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_inside_a_string_exec_exits_130(tmp_path, setup, sig):
    proc, out = _signalled_fit(tmp_path, setup[0], "signal_in_exec", SIGNAL_IN_EXEC, sig)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.splitlines() == ["mmcsa-sym: interrupted; no partial output was written"]
    assert not out.exists()


# A signal inside the initialisation of a C extension module: the module's init fails and
# Python reports "ImportError: initialization failed", the Interrupted lost (seen once in 20
# SIGINTs under load, as exit 1). The run was interrupted all the same.
SIGNAL_IN_EXTENSION_INIT = r"""
import os, signal, sys, time
import mmcsa_sym.estimator as estimator
def fit(self, *args, **kwargs):
    try:
        os.kill(os.getpid(), int(os.environ["SIG"]))
        time.sleep(30)
    except BaseException:
        raise ImportError("initialization failed") from None
estimator.MMCSA.fit = fit
from mmcsa_sym.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_turned_into_another_error_exits_130(tmp_path, setup, sig):
    proc, out = _signalled_fit(tmp_path, setup[0], "signal_in_init", SIGNAL_IN_EXTENSION_INIT,
                               sig)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.splitlines() == ["mmcsa-sym: interrupted; no partial output was written"]
    assert not out.exists()


def test_an_internal_error_without_a_signal_is_still_exit_1(tmp_path, setup):
    script = SIGNAL_IN_EXTENSION_INIT.replace('os.kill(os.getpid(), int(os.environ["SIG"]))',
                                              "raise RuntimeError")
    proc, _ = _signalled_fit(tmp_path, setup[0], "no_signal", script, signal.SIGTERM)
    assert proc.returncode == 1, proc.stderr
    assert "internal error: ImportError: initialization failed" in proc.stderr
