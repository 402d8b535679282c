"""Compiled kernels: disk cache, one compilation per model, fallback without a compiler."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import exact_neighbourhood, match_targets

import mmcsa_sym.local.ipopt as solver_module
from mmcsa_sym.cli import main
from mmcsa_sym.local import LocalSolver
from mmcsa_sym.local import kernels as compiled
from mmcsa_sym.symbolic import build_model

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    """An empty cache folder, and no solvers or kernels remembered by this process."""
    cache = tmp_path / "cache"
    monkeypatch.setenv(compiled.CACHE_ENV, str(cache))
    monkeypatch.delenv(compiled.NO_COMPILE_ENV, raising=False)
    monkeypatch.setattr(compiled, "_KERNELS", {})
    monkeypatch.setattr(solver_module, "_SOLVERS", {})
    monkeypatch.setattr(compiled, "_WARNED", False)
    return cache


def _noisy(rng, families, noise=1e-3, **kwargs):
    nb = exact_neighbourhood(rng, families, **kwargs)
    nb.points = nb.points + rng.normal(scale=noise, size=nb.points.shape)
    return nb


def _run_python(code: str, cache: Path) -> str:
    env = {**os.environ, compiled.CACHE_ENV: str(cache), "PYTHONPATH": str(REPO)}
    env.pop(compiled.NO_COMPILE_ENV, None)
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True, text=True, env=env, cwd=REPO, timeout=300, check=True,
    )  # fmt: skip
    return out.stdout


def test_second_run_of_a_model_compiles_nothing(fresh_cache, rng):
    before = compiled.compilations
    path, now = compiled.kernel_library("two-lines")
    assert now and path.is_file() and path.parent == fresh_cache
    assert compiled.compilations == before + 1
    again, now = compiled.kernel_library("two-lines")
    assert (again, now) == (path, False)
    assert compiled.compilations == before + 1
    # A new process finds the library on disk: it solves without compiling.
    code = """
        import numpy as np
        from mmcsa_sym.local import kernels as compiled
        from mmcsa_sym.local import LocalSolver
        rng = np.random.default_rng(0)
        t = rng.uniform(-1, 1, 80)
        pts = np.column_stack([t, np.where(np.arange(80) % 2, 0.3, 0.0)])
        res = LocalSolver("two-lines").solve(np.array([0.0, 0.1]), pts, np.ones(80))
        print(res.success, compiled.compilations)
    """
    assert _run_python(code, fresh_cache).split() == ["True", "0"]
    assert sorted(p.name for p in fresh_cache.glob("*.so")) == [path.name]


def test_concurrent_processes_compile_a_model_once(fresh_cache):
    # Each process imports everything, then all ask for the library at the same moment.
    code = """
        import os, sys, time
        from pathlib import Path
        from mmcsa_sym.local import kernels as compiled
        from mmcsa_sym.symbolic import build_model
        build_model("mpa-curve")
        barrier = Path(sys.argv[1])
        (barrier / str(os.getpid())).touch()
        while len(list(barrier.iterdir())) < 3:
            time.sleep(0.01)
        path, now = compiled.kernel_library("mpa-curve")
        print(path, compiled.compilations)
    """
    env = {**os.environ, compiled.CACHE_ENV: str(fresh_cache), "PYTHONPATH": str(REPO)}
    barrier = fresh_cache.parent / "barrier"
    barrier.mkdir()
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", textwrap.dedent(code), str(barrier)],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd=REPO,
        )
        for _ in range(3)
    ]
    lines = [p.communicate(timeout=300)[0].split() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert len({path for path, _ in lines}) == 1
    assert sum(int(count) for _, count in lines) == 1
    assert not list(fresh_cache.glob(".build-*"))  # temporary build folders are gone


def test_cache_key_follows_model_flags_and_cache_variable(fresh_cache, tmp_path, monkeypatch):
    a, _ = compiled.kernel_library("two-lines")
    b, _ = compiled.kernel_library("two-parabolas")
    assert a != b
    monkeypatch.setattr(compiled, "COMPILE_FLAGS", ("-O1", "-fPIC", "-shared"))
    c, now = compiled.kernel_library("two-lines")
    assert now and c != a
    other = tmp_path / "elsewhere"
    monkeypatch.setenv(compiled.CACHE_ENV, str(other))
    d, now = compiled.kernel_library("two-lines")
    assert now and d.parent == other


def test_compiled_kernel_sums_equal_interpreted_ones(fresh_cache, rng):
    for name in ("two-planes", "four-parabolas"):
        model = build_model(name)
        fast = compiled.model_kernels(name)
        slow = compiled.Kernels(model, None)
        assert fast.compiled and not slow.compiled
        m, k = 4, 30
        lo = np.arange(m) * k + 2
        hi = lo + k - np.arange(m)  # unequal sizes, gaps between models
        x = rng.normal(size=(m, model.n_variables))
        x[:, model.dim - 1] = np.abs(x[:, model.dim - 1]) + 1.0  # away from n_d = -1
        x[:, : model.dim] /= np.linalg.norm(x[:, : model.dim], axis=1)[:, None]
        q = rng.uniform(-1, 1, (m * k + 5, model.dim))
        w = rng.uniform(0, 1, len(q))
        w[::5] = 0.0
        length = rng.uniform(0.5, 2.0, m)
        for objective, weights in (("product", w), ("refit", rng.uniform(0, 1, (len(q), model.s)))):
            for u, v in zip(
                fast.derivatives(lo, hi, x, q, weights, length, objective),
                slow.derivatives(lo, hi, x, q, weights, length, objective),
                strict=True,
            ):
                np.testing.assert_allclose(u, v, rtol=1e-13, atol=1e-300)
            np.testing.assert_allclose(
                fast.value(lo, hi, x, q, weights, length, objective),
                slow.value(lo, hi, x, q, weights, length, objective),
                rtol=1e-13,
            )
        np.testing.assert_allclose(
            fast.residuals(lo, hi, x, q, length), slow.residuals(lo, hi, x, q, length), rtol=1e-13
        )
        # The sums are those of the model's objective (3), point by point.
        f_ref = [
            float(np.sum(w[lo[j] : hi[j]] * np.prod(
                fast.residuals(lo[j : j + 1], hi[j : j + 1], x[j : j + 1], q, length[j : j + 1])
                ** 2, axis=1)))
            for j in range(m)
        ]  # fmt: skip
        np.testing.assert_allclose(fast.value(lo, hi, x, q, w, length), f_ref, rtol=1e-12)


@pytest.mark.parametrize(
    ("name", "families", "dim"),
    [
        ("two-planes", ["plane", "plane"], None),
        ("two-paraboloids", ["paraboloid", "paraboloid"], None),
        ("line-parabola", ["line", "parabola"], None),
        ("two-parabolas", ["parabola", "parabola"], 3),  # a space curve
    ],
)
def test_compiled_and_interpreted_ipopt_give_the_same_targets(name, families, dim, rng):
    fast = LocalSolver(name, compiled=True)
    slow = LocalSolver(name, compiled=False)
    assert fast.nlp(256) is not slow.nlp(256)
    slope = 0.0 if len(set(families)) == 1 else 0.15
    for k in (120, 200, 300):  # three padded sizes
        nb = _noisy(rng, families, k=k, slope=slope, dim=dim)
        a = fast.solve(nb.reference, nb.points, nb.weights)
        b = slow.solve(nb.reference, nb.points, nb.weights)
        assert a.success and b.success, (a.message, b.message)
        np.testing.assert_allclose(a.targets, b.targets, rtol=0, atol=1e-10)
        assert match_targets(a.targets, nb.targets) < 5e-3  # and they are right


def test_without_a_compiler_one_warning_and_the_same_results(fresh_cache, monkeypatch, rng):
    monkeypatch.setenv("CC", str(fresh_cache / "no-such-compiler"))
    assert compiled.find_compiler() is None
    nb = _noisy(rng, ["plane", "plane"], slope=0.0)
    other = _noisy(rng, ["plane", "plane"], slope=0.0, k=90)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        solver = LocalSolver("two-planes")
        res = solver.solve(nb.reference, nb.points, nb.weights)
        res2 = solver.solve(other.reference, other.points, other.weights)  # another size
        kern = compiled.model_kernels("two-paraboloids")
    mine = [w for w in caught if issubclass(w.category, compiled.CompilerWarning)]
    assert len(mine) == 1 and "no C compiler" in str(mine[0].message)
    assert not kern.compiled and not list(fresh_cache.glob("*.so"))
    ref = LocalSolver("two-planes", compiled=False)
    assert res.success and res2.success
    np.testing.assert_array_equal(
        res.targets, ref.solve(nb.reference, nb.points, nb.weights).targets
    )


def test_a_failing_compiler_warns_once_and_falls_back(fresh_cache, monkeypatch, rng):
    broken = fresh_cache.parent / "broken-cc"
    broken.write_text("#!/bin/sh\necho 'cc: internal error' >&2\nexit 1\n")
    broken.chmod(0o755)
    monkeypatch.setenv("CC", str(broken))
    nb = _noisy(rng, ["line", "line"], slope=0.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = LocalSolver("two-lines").solve(nb.reference, nb.points, nb.weights)
        assert compiled.kernel_library("two-lines") == (None, False)
    mine = [w for w in caught if issubclass(w.category, compiled.CompilerWarning)]
    assert len(mine) == 1 and "internal error" in str(mine[0].message)
    assert res.success and not list(fresh_cache.glob("*.so"))
    assert not list(fresh_cache.glob(".build-*"))


def test_no_compile_variable_disables_compilation_silently(fresh_cache, monkeypatch, rng):
    monkeypatch.setenv(compiled.NO_COMPILE_ENV, "1")
    before = compiled.compilations
    with warnings.catch_warnings():
        warnings.simplefilter("error", compiled.CompilerWarning)
        solver = LocalSolver("two-lines")
        nb = _noisy(rng, ["line", "line"], slope=0.0)
        assert solver.solve(nb.reference, nb.points, nb.weights).success
    assert not solver.compiled and compiled.compilations == before
    assert not fresh_cache.exists() or not list(fresh_cache.glob("*.so"))
    assert LocalSolver("two-lines", compiled=False).compiled is False


def test_compile_command_compiles_then_reports_cached(fresh_cache, capsys):
    assert main(["compile", "mpa-curve", "--sizes", "100"]) == 0
    first = capsys.readouterr().out.splitlines()
    assert first[0].startswith("mpa-curve: compiled in ") and str(fresh_cache) in first[0]
    assert first[1] == "mpa-curve K=128: IPOPT solver loads the library"
    assert main(["compile", "mpa-curve"]) == 0
    assert capsys.readouterr().out.startswith("mpa-curve: cached -> ")
    assert main(["compile", "no-such-model"]) == 2
