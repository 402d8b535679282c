"""The kernel cache heals itself: damaged entries are detected before dlopen and rebuilt."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import exact_neighbourhood

import mmcsa_sym.local.ipopt as solver_module
import mmcsa_sym.local.kernels as compiled
from mmcsa_sym import kernel_cache
from mmcsa_sym.errors import InputError
from mmcsa_sym.local import LocalSolver

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv(compiled.CACHE_ENV, str(cache))
    monkeypatch.delenv(compiled.NO_COMPILE_ENV, raising=False)
    monkeypatch.setattr(compiled, "_KERNELS", {})
    monkeypatch.setattr(solver_module, "_SOLVERS", {})
    monkeypatch.setattr(compiled, "_WARNED", False)
    return cache


# A solve in a new process: what a second `mmcsa-sym fit` does with the cache.
_SOLVE = """
    import json, warnings
    import numpy as np
    from mmcsa_sym.local import kernels as compiled
    from mmcsa_sym.local import LocalSolver
    warnings.simplefilter("always")
    with warnings.catch_warnings(record=True) as caught:
        t = np.linspace(-1, 1, 80)
        pts = np.column_stack([t, np.where(np.arange(80) % 2, 0.3, 0.0) + 0.05 * t])
        res = LocalSolver("two-lines").solve(np.array([0.0, 0.1]), pts, np.ones(80))
    print(json.dumps({
        "success": bool(res.success),
        "targets": res.targets.tolist(),
        "compilations": compiled.compilations,
        "warnings": [f"{w.category.__name__}: {w.message}" for w in caught],
    }))
"""


def _solve_in_new_process(cache: Path, **env_extra) -> tuple[int, dict | None, str]:
    env = {**os.environ, compiled.CACHE_ENV: str(cache), "PYTHONPATH": str(REPO), **env_extra}
    env.pop(compiled.NO_COMPILE_ENV, None)
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(_SOLVE)],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=300, check=False,
    )  # fmt: skip
    out = json.loads(proc.stdout) if proc.returncode == 0 else None
    return proc.returncode, out, proc.stderr


def _library(cache: Path) -> Path:
    (lib,) = cache.glob("two-lines-*" + kernel_cache.SUFFIX)
    return lib


def _replace(lib: Path, data: bytes) -> None:
    # A new file in place of the old one (a copy, a restore), never a rewrite of the
    # inode this process may have mapped: that would crash the test process itself.
    tmp = lib.with_name(lib.name + ".new")
    tmp.write_bytes(data)
    os.replace(tmp, lib)


def _truncate(lib: Path) -> None:
    data = lib.read_bytes()
    _replace(lib, data[: len(data) // 3])


def _garbage(lib: Path) -> None:
    size = lib.stat().st_size
    _replace(lib, np.random.default_rng(0).bytes(size))  # same size: only the hash tells


@pytest.mark.parametrize("damage", [_truncate, _garbage], ids=["truncated", "garbage"])
def test_a_damaged_library_is_rebuilt_with_the_same_results(fresh_cache, damage):
    rc, first, err = _solve_in_new_process(fresh_cache)
    assert rc == 0, err
    assert first["success"] and first["compilations"] == 1 and first["warnings"] == []
    lib = _library(fresh_cache)
    manifest = json.loads(lib.with_suffix(".json").read_text())
    assert manifest["sha256"] == kernel_cache.file_sha256(lib)
    damage(lib)
    # Before: a bus error (truncated) or "file too short" on every later run.
    rc, second, err = _solve_in_new_process(fresh_cache)
    assert rc == 0, err
    assert second["compilations"] == 1  # rebuilt
    (warning,) = second["warnings"]
    assert warning.startswith("CacheWarning:") and "rebuilt" in warning and str(lib) in warning
    assert second["targets"] == first["targets"]
    assert kernel_cache.file_sha256(lib) == manifest["sha256"]  # the same library again
    rc, third, err = _solve_in_new_process(fresh_cache)
    assert rc == 0 and third["compilations"] == 0 and third["warnings"] == [], err


def test_damaged_and_cannot_rebuild_runs_interpreted_with_one_warning(fresh_cache, tmp_path, rng):
    compiled.kernel_library("two-lines")
    lib = _library(fresh_cache)
    _truncate(lib)
    broken = tmp_path / "broken-cc"
    broken.write_text("#!/bin/sh\necho 'cc: no space left on device' >&2\nexit 1\n")
    broken.chmod(0o755)
    # The compiler's banner is part of the key: keep the key, break only the compilation.
    key_compiler = compiled.find_compiler()
    compiled._COMPILER_IDS[(str(broken),)] = compiled._compiler_id(key_compiler)
    os.environ["CC"] = str(broken)
    try:
        compiled._KERNELS.clear()
        nb = exact_neighbourhood(rng, ["line", "line"], slope=0.1)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            kern = compiled.model_kernels("two-lines")
            res = LocalSolver("two-lines").solve(nb.reference, nb.points, nb.weights)
    finally:
        del os.environ["CC"]
        compiled._COMPILER_IDS.pop((str(broken),), None)
    mine = [w for w in caught if issubclass(w.category, compiled.CompilerWarning)]
    assert len(mine) == 1 and "no space left" in str(mine[0].message)
    assert not kern.compiled and res.success
    ref = LocalSolver("two-lines", compiled=False).solve(nb.reference, nb.points, nb.weights)
    np.testing.assert_array_equal(res.targets, ref.targets)


def test_nothing_unverified_reaches_dlopen(fresh_cache, monkeypatch):
    path, _ = compiled.kernel_library("two-lines")
    loaded = []
    real = compiled._loads

    def spy(library, symbol):
        loaded.append((library, kernel_cache.file_sha256(library)))
        return real(library, symbol)

    monkeypatch.setattr(compiled, "_loads", spy)
    _truncate(path)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        again, now = compiled.kernel_library("two-lines")
    assert now and again == path
    record = json.loads(path.with_suffix(".json").read_text())
    assert loaded and all(digest == record["sha256"] for _, digest in loaded)


def test_a_verified_library_that_does_not_load_is_rebuilt(fresh_cache):
    rc, first, err = _solve_in_new_process(fresh_cache)
    assert rc == 0, err
    path = _library(fresh_cache)
    # Garbage with a matching manifest: the hash passes, the load fails.
    _replace(path, b"\0" * path.stat().st_size)
    manifest = path.with_suffix(".json")
    record = json.loads(manifest.read_text())
    record["sha256"] = kernel_cache.file_sha256(path)
    manifest.write_text(json.dumps(record))
    # In a new process: this one keeps the good library mapped under the same name.
    rc, second, err = _solve_in_new_process(fresh_cache)
    assert rc == 0, err
    assert second["compilations"] == 1 and second["targets"] == first["targets"]
    (warning,) = second["warnings"]
    assert "does not load; rebuilt" in warning


def test_an_entry_without_manifest_is_not_trusted(fresh_cache):
    path, _ = compiled.kernel_library("two-lines")
    path.with_suffix(".json").unlink()  # a build killed before its manifest was written
    before = compiled.compilations
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        _, now = compiled.kernel_library("two-lines")
    assert now and compiled.compilations == before + 1
    assert path.with_suffix(".json").is_file()


@pytest.mark.parametrize("mode", [0o777, 0o1777, 0o770])
def test_a_cache_folder_others_can_write_is_refused(fresh_cache, tmp_path, mode):
    fresh_cache.mkdir()
    fresh_cache.chmod(mode)
    with pytest.raises(InputError) as info:
        compiled.kernel_library("two-lines")
    message = str(info.value)
    assert "MMCSA_SYM_CACHE" in message and "\n" not in message and str(fresh_cache) in message
    assert not list(fresh_cache.iterdir())  # nothing was built there
    from mmcsa_sym.bench.datasets import plane_pair
    from mmcsa_sym.estimator import MMCSA

    with pytest.raises(InputError, match="MMCSA_SYM_CACHE"):  # the library refuses it too
        MMCSA("two-planes").fit(plane_pair(n=200, grid=1, seed=1).points)
    # The command line refuses it before reading any point.
    pts = tmp_path / "pts.xyz"
    pts.write_text("0 0 0\n")  # would be refused as too small, were it read
    env = {**os.environ, compiled.CACHE_ENV: str(fresh_cache), "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-m", "mmcsa_sym.cli", "fit", str(pts), "--model", "two-planes",
         "--out", str(tmp_path / "out")],
        capture_output=True, text=True, env=env, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 2
    (line,) = proc.stderr.splitlines()
    assert "MMCSA_SYM_CACHE" in line and "writable by other users" in line
    assert not (tmp_path / "out").exists()


def test_a_new_cache_folder_is_private(fresh_cache):
    compiled.kernel_library("two-lines")
    assert fresh_cache.stat().st_mode & 0o777 == 0o700


def test_four_concurrent_processes_on_an_empty_cache(fresh_cache):
    code = """
        import os, sys, time
        from pathlib import Path
        from mmcsa_sym.local import kernels as compiled
        from mmcsa_sym.symbolic import build_model
        build_model("two-lines")
        barrier = Path(sys.argv[1])
        (barrier / str(os.getpid())).touch()
        while len(list(barrier.iterdir())) < 4:
            time.sleep(0.01)
        path, now = compiled.kernel_library("two-lines")
        kern = compiled.model_kernels("two-lines")
        print(path, compiled.compilations, kern.compiled)
    """
    env = {**os.environ, compiled.CACHE_ENV: str(fresh_cache), "PYTHONPATH": str(REPO)}
    barrier = fresh_cache.parent / "barrier"
    barrier.mkdir()
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", textwrap.dedent(code), str(barrier)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=REPO,
        )
        for _ in range(4)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in outs]
    assert all(err == "" for _, err in outs)  # no warning: nobody saw a half-written entry
    lines = [o.split() for o, _ in outs]
    assert len({path for path, _, _ in lines}) == 1
    assert sum(int(count) for _, count, _ in lines) == 1
    assert all(flag == "True" for _, _, flag in lines)
    assert kernel_cache.verified_library(fresh_cache, Path(lines[0][0]).stem, {}) == Path(
        lines[0][0]
    )
    assert not list(fresh_cache.glob(".build-*"))


def test_fit_over_a_truncated_kernel_is_healed_with_one_warning(fresh_cache, tmp_path):
    # The row of issue 12 as a user meets it: `mmcsa-sym fit` twice, the cache damaged between.
    from mmcsa_sym.bench.datasets import plane_pair

    data = plane_pair(n=300, noise_fraction=0.1, grid=2, seed=5)
    cloud = tmp_path / "cloud.npy"
    np.save(cloud, data.points)
    env = {**os.environ, compiled.CACHE_ENV: str(fresh_cache), "PYTHONPATH": str(REPO)}
    env.pop(compiled.NO_COMPILE_ENV, None)

    def fit(out: Path) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "mmcsa_sym.cli", "fit", str(cloud), "--model", "two-planes",
             "--out", str(out), "--no-preview", "--quiet"],
            capture_output=True, text=True, env=env, cwd=REPO, timeout=600, check=False,
        )  # fmt: skip

    first = fit(tmp_path / "first")
    assert first.returncode == 0 and first.stderr == "", first.stderr
    (lib,) = fresh_cache.glob("two-planes-*" + kernel_cache.SUFFIX)
    _truncate(lib)
    second = fit(tmp_path / "second")  # before: Bus error, exit 135
    assert second.returncode == 0, second.stderr
    (line,) = second.stderr.splitlines()
    assert line.startswith("mmcsa-sym: warning: mmcsa_sym: cached kernels ") and "rebuilt" in line
    for name in ("targets.csv", "labels.csv"):
        assert (tmp_path / "second" / name).read_text() == (tmp_path / "first" / name).read_text()
    counts = json.loads((tmp_path / "second" / "summary.json").read_text())["warnings"]
    assert counts["by_category"] == {"CacheWarning": 1}


def _serialized(defs):
    return [fn.serialize() for fn in defs.functions()]


def test_kernel_definitions_are_kept_in_the_cache(fresh_cache, monkeypatch):
    from mmcsa_sym.symbolic import build_model

    model = build_model("two-paraboloids")
    built = []
    real = compiled._build_defs

    def counting(m):
        built.append(m.spec.name)
        return real(m)

    monkeypatch.setattr(compiled, "_build_defs", counting)
    monkeypatch.setattr(compiled, "_DEFS", {})
    first = compiled.point_kernels(model)
    path, _ = compiled._defs_path(model)
    assert built == ["two-paraboloids"] and path.exists()
    # A new process (an empty in-memory cache) loads them instead of building them.
    monkeypatch.setattr(compiled, "_DEFS", {})
    again = compiled.point_kernels(model)
    assert built == ["two-paraboloids"]
    assert _serialized(again) == _serialized(first)
    assert {k: m.n_moments for k, m in again.moments.items()} == \
        {k: m.n_moments for k, m in first.moments.items()}
    # A damaged file is built again and replaced.
    path.write_bytes(path.read_bytes()[:100])
    monkeypatch.setattr(compiled, "_DEFS", {})
    healed = compiled.point_kernels(model)
    assert len(built) == 2 and _serialized(healed) == _serialized(first)
    monkeypatch.setattr(compiled, "_DEFS", {})
    compiled.point_kernels(model)
    assert len(built) == 2
    # Another version of the generating code has another file.
    monkeypatch.setattr(compiled, "_GENERATOR", "another source")
    monkeypatch.setattr(compiled, "_DEFS", {})
    compiled.point_kernels(model)
    assert len(built) == 3 and compiled._defs_path(model)[0] != path


def test_kernel_definitions_without_a_usable_cache_are_built(fresh_cache, monkeypatch):
    from mmcsa_sym.symbolic import build_model

    blocker = fresh_cache.parent / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(compiled.CACHE_ENV, str(blocker))
    monkeypatch.setattr(compiled, "_DEFS", {})
    defs = compiled.point_kernels(build_model("two-planes"))
    assert "product" in defs.objectives
