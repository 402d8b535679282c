"""Compiled per-point kernels of the local problem, cached on disk.

Objective (3) is a sum over the neighbours of one small expression,
``phi(x; q_i, w_i, L) = w_i prod_l r_il(x)^2``. This module generates C code
for ``phi`` and for its gradient and exact Hessian in ``x`` (the *kernels*),
compiles it once per model with the system C compiler and keeps the shared
library in a cache folder. Everything that needs fast evaluation sums the
kernels over the points:

* :func:`compiled_nlpsol` builds the IPOPT solver of a padded size K from the
  kernels mapped over K points, with the exact Hessian of the Lagrangian
  supplied to IPOPT;
* :class:`Kernels` sums the kernels over the points of many models at once
  (a C loop called through ctypes), for the batched solver of
  :mod:`mmcsa_sym.batch`.

Why kernels and not ``nlpsol(...).generate_dependencies()``: the generated
code of a whole NLP unrolls every point, so its size grows with K, and gcc
takes 90-120 s to compile two-planes or two-paraboloids at K = 256. The
kernels do not depend on K; one library of a few hundred lines serves every
neighbourhood size and compiles in about a second.

The cache key is the SHA-256 of the serialized kernels, the driver source,
the casadi version, the compiler and its flags. The cache folder is
``platformdirs.user_cache_dir("mmcsa_sym")``, or ``$MMCSA_SYM_CACHE``. Set
``MMCSA_SYM_NO_COMPILE=1`` to never compile. Without a working C compiler
everything falls back to interpreted CasADi evaluation, with one warning per
process.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mmcsa_sym.spec import ModelSpec, load_model
from mmcsa_sym.symbolic import SymbolicModel, build_model

__all__ = [
    "CACHE_ENV",
    "COMPILE_FLAGS",
    "NO_COMPILE_ENV",
    "CompilerWarning",
    "Kernels",
    "cache_dir",
    "compile_enabled",
    "compiled_nlpsol",
    "find_compiler",
    "kernel_library",
    "model_kernels",
    "point_kernels",
    "precompile",
]

CACHE_ENV = "MMCSA_SYM_CACHE"
NO_COMPILE_ENV = "MMCSA_SYM_NO_COMPILE"
#: Flags of every compilation (part of the cache key).
COMPILE_FLAGS = ("-O2", "-fPIC", "-shared")
#: Bumped whenever the generated code changes meaning (part of the cache key).
_FORMAT = "mmcsa-kernels-1"
_SUFFIX = ".dll" if sys.platform == "win32" else ".so"

#: Number of compiler invocations in this process (tests count them).
compilations = 0


class CompilerWarning(UserWarning):
    """No usable C compiler: evaluation stays interpreted (slower, same results)."""


_WARNED = False
_LOCK = threading.Lock()


def _warn_once(message: str) -> None:
    global _WARNED
    with _LOCK:
        if _WARNED:
            return
        _WARNED = True
    warnings.warn(message, CompilerWarning, stacklevel=3)


# ---------------------------------------------------------------------------
# Environment
# ---------------------------------------------------------------------------


def cache_dir() -> Path:
    """Folder of the compiled libraries: ``$MMCSA_SYM_CACHE`` or the user cache folder."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("mmcsa_sym"))


def find_compiler() -> list[str] | None:
    """The C compiler command: ``$CC`` if set, else the first of cc, gcc, clang on PATH."""
    env = os.environ.get("CC")
    if env:
        cmd = shlex.split(env)
        exe = shutil.which(cmd[0]) if cmd else None
        return [exe, *cmd[1:]] if exe else None
    for name in ("cc", "gcc", "clang"):
        exe = shutil.which(name)
        if exe:
            return [exe]
    return None


def _disabled_by_env() -> bool:
    return os.environ.get(NO_COMPILE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def compile_enabled(compiled: bool | None = None) -> bool:
    """Whether to use compiled kernels.

    Parameters
    ----------
    compiled : bool or None
        None (auto) or True: compile, falling back to interpreted evaluation
        with one :class:`CompilerWarning` per process when no C compiler
        works. False: never compile. ``MMCSA_SYM_NO_COMPILE=1`` turns
        compilation off in every case, without a warning.
    """
    return compiled is not False and not _disabled_by_env()


_COMPILER_IDS: dict[tuple[str, ...], str] = {}


def _compiler_id(cmd: list[str]) -> str:
    """Path and version banner of the compiler (part of the cache key)."""
    key = tuple(cmd)
    if key not in _COMPILER_IDS:
        try:
            out = subprocess.run(
                [*cmd, "--version"], capture_output=True, text=True, timeout=30, check=False
            ).stdout
        except (OSError, subprocess.SubprocessError):
            out = ""
        _COMPILER_IDS[key] = " ".join(cmd) + "\n" + (out.splitlines() or [""])[0]
    return _COMPILER_IDS[key]


# ---------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _Objective:
    """Per-point kernels of one objective: a weighted sum over the points."""

    value: ca.Function  # (x, q, w, L) -> phi
    derivatives: ca.Function  # (x, q, w, L) -> (phi, grad, triu-Hessian nonzeros)
    n_weights: int  # entries of w per point
    rows: np.ndarray  # row of each Hessian nonzero (upper triangle, column-major order)
    cols: np.ndarray
    sparsity: ca.Sparsity  # of the upper triangle


@dataclass(frozen=True)
class _KernelDefs:
    objectives: dict[str, _Objective]
    residuals: ca.Function  # (x, q, L) -> (s,) residuals r_l of one point

    def functions(self) -> list[ca.Function]:
        out = []
        for obj in self.objectives.values():
            out += [obj.value, obj.derivatives]
        return [*out, self.residuals]


#: The objectives with kernels: (3), and the assignment refit of
#: :meth:`mmcsa_sym.solver.LocalSolver.refit_problem` (one weight per component).
OBJECTIVES = ("product", "refit")

_DEFS: dict[str, _KernelDefs] = {}


def _objective(name: str, x, q, w, length, f, n_weights: int) -> _Objective:
    hess, grad = ca.hessian(f, x)
    upper = ca.triu(hess)
    sp = upper.sparsity()
    rows, cols = (np.asarray(a, dtype=np.int64) for a in sp.get_triplet())
    value = ca.Function(f"{name}_f", [x, q, w, length], [f])
    deriv = ca.Function(f"{name}_fgh", [x, q, w, length], [f, grad, ca.vertcat(*upper.nonzeros())])
    return _Objective(value, deriv, n_weights, rows, cols, sp)


def point_kernels(model: SymbolicModel) -> _KernelDefs:
    """Symbolic per-point kernels of a model (cached per model).

    ``product``: ``(x (n_var,), q (d,), w, L) -> w prod_l r_l^2``, objective (3).
    ``refit``: ``(x, q, w (s,), L) -> sum_l w_l r_l^2``, the assignment refit.
    Each derivative kernel adds the gradient (n_var,) and the nonzeros of the
    upper triangle of the Hessian in x, column by column. ``residuals`` is
    ``(x, q, L) -> (r_1 .. r_s)``.
    """
    key = model.spec.digest
    if key not in _DEFS:
        nv, d, s = model.n_variables, model.dim, model.s
        x = ca.SX.sym("x", nv)
        q = ca.SX.sym("q", d)
        length = ca.SX.sym("L")
        w1 = ca.SX.sym("w")
        ws = ca.SX.sym("w", s)
        f, _, res = model.objective(x, q.T, w1, length)
        refit = sum(ws[j] * r * r for j, r in enumerate(res))
        tag = f"mmcsa_{key[:12]}"
        objectives = {
            "product": _objective(f"{tag}_product", x, q, w1, length, f, 1),
            "refit": _objective(f"{tag}_refit", x, q, ws, length, refit, s),
        }
        residuals = ca.Function(f"{tag}_res", [x, q, length], [ca.vertcat(*res)])
        _DEFS[key] = _KernelDefs(objectives, residuals)
    return _DEFS[key]


_DRIVER_HEAD = r"""
/* Sums of per-point kernels over the points of many models (mmcsa_sym). */
#include <string.h>
#ifndef casadi_real
#define casadi_real double
#endif
#ifndef casadi_int
#define casadi_int long long int
#endif
typedef int (*kernel_t)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
#define NV {nv}
#define D {d}
#define S {s}
#define SZ_ARG {sz_arg}
#define SZ_RES {sz_res}
#define SZ_IW {sz_iw}
#define SZ_W {sz_w}
#define NOUT_MAX {nout_max}

/* Model j owns points lo[j] <= i < hi[j] of q (row i: D coordinates) and of w
   (row i: nw weights). out[j] (nout values) receives the sum of the kernel
   over them, in point order. Points whose weights are all zero are padding. */
static int sum_kernel(kernel_t kernel, long long nw, long long nh, int full, long long m,
                      const long long* lo, const long long* hi, const double* x,
                      const double* q, const double* w, const double* L, double* out) {{
  const casadi_real* arg[SZ_ARG];
  casadi_real* res[SZ_RES];
  casadi_int iw[SZ_IW];
  casadi_real work[SZ_W];
  casadi_real tmp[NOUT_MAX];
  long long nout = full ? 1 + NV + nh : 1;
  for (long long j = 0; j < m; ++j) {{
    double* o = out + j * nout;
    memset(o, 0, sizeof(double) * nout);
    arg[0] = x + j * NV;
    arg[3] = L + j;
    for (long long i = lo[j]; i < hi[j]; ++i) {{
      const double* wi = w + i * nw;
      int any = 0;
      for (long long c = 0; c < nw; ++c) any |= (wi[c] != 0.0);
      if (!any) continue;
      arg[1] = q + i * D;
      arg[2] = wi;
      res[0] = tmp;
      res[1] = tmp + 1;
      res[2] = tmp + 1 + NV;
      int status = kernel(arg, res, iw, work, 0);
      if (status) return status;
      for (long long c = 0; c < nout; ++c) o[c] += tmp[c];
    }}
  }}
  return 0;
}}

int {res}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

/* Residuals of every point of every model, rows in model order. */
int {res}_eval(long long m, const long long* lo, const long long* hi, const double* x,
               const double* q, const double* L, double* out) {{
  const casadi_real* arg[SZ_ARG];
  casadi_real* res[SZ_RES];
  casadi_int iw[SZ_IW];
  casadi_real work[SZ_W];
  long long row = 0;
  for (long long j = 0; j < m; ++j) {{
    arg[0] = x + j * NV;
    arg[2] = L + j;
    for (long long i = lo[j]; i < hi[j]; ++i, ++row) {{
      arg[1] = q + i * D;
      res[0] = out + row * S;
      int status = {res}(arg, res, iw, work, 0);
      if (status) return status;
    }}
  }}
  return 0;
}}
"""

_DRIVER_OBJECTIVE = r"""
int {f}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int {fgh}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

int {f}_sum(long long m, const long long* lo, const long long* hi, const double* x,
            const double* q, const double* w, const double* L, double* out) {{
  return sum_kernel({f}, {nw}, {nh}, 0, m, lo, hi, x, q, w, L, out);
}}

int {fgh}_sum(long long m, const long long* lo, const long long* hi, const double* x,
              const double* q, const double* w, const double* L, double* out) {{
  return sum_kernel({fgh}, {nw}, {nh}, 1, m, lo, hi, x, q, w, L, out);
}}
"""


def _driver_source(defs: _KernelDefs, model: SymbolicModel) -> str:
    fns = defs.functions()
    nv = model.n_variables
    text = _DRIVER_HEAD.format(
        nv=nv,
        d=model.dim,
        s=model.s,
        res=defs.residuals.name(),
        sz_arg=max(max(fn.sz_arg() for fn in fns), 4),
        sz_res=max(max(fn.sz_res() for fn in fns), 3),
        sz_iw=max(max(fn.sz_iw() for fn in fns), 1),
        sz_w=max(max(fn.sz_w() for fn in fns), 1),
        nout_max=max(1 + nv + len(o.rows) for o in defs.objectives.values()),
    )
    for obj in defs.objectives.values():
        text += _DRIVER_OBJECTIVE.format(
            f=obj.value.name(), fgh=obj.derivatives.name(), nw=obj.n_weights, nh=len(obj.rows)
        )
    return text


# ---------------------------------------------------------------------------
# Compilation and the disk cache
# ---------------------------------------------------------------------------


def _run_compiler(cmd: list[str], cwd: Path) -> None:
    """Run one compilation (the only place the compiler is invoked)."""
    global compilations
    compilations += 1
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=900, check=False)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise RuntimeError(f"{cmd[0]} exited with status {proc.returncode}: " + " | ".join(tail))


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    """Exclusive lock between processes (POSIX); elsewhere the final rename alone is atomic."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    with open(path, "a+b") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _library_key(defs: _KernelDefs, driver: str, compiler: list[str]) -> str:
    h = hashlib.sha256()
    for part in (
        _FORMAT,
        ca.__version__,
        _compiler_id(compiler),
        " ".join(COMPILE_FLAGS),
        *(fn.serialize() for fn in defs.functions()),
        driver,
    ):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def _build(defs: _KernelDefs, driver: str, compiler: list[str], target: Path) -> None:
    """Generate and compile the library into ``target`` atomically."""
    folder = target.parent
    build = Path(tempfile.mkdtemp(prefix=".build-", dir=folder))
    try:
        gen = ca.CodeGenerator("kernels.c", {"with_header": False})
        for fn in defs.functions():
            gen.add(fn)
        # CasADi differentiates the value kernel through the NLP oracle when it
        # builds IPOPT's auxiliary functions; its Jacobian makes that possible.
        gen.add(defs.objectives["product"].value.jacobian())
        gen.generate(str(build) + os.sep)
        (build / "driver.c").write_text(driver)
        tmp = build / ("lib" + _SUFFIX)
        _run_compiler(
            [*compiler, *COMPILE_FLAGS, "kernels.c", "driver.c", "-o", tmp.name, "-lm"], build
        )
        os.replace(tmp, target)
    finally:
        shutil.rmtree(build, ignore_errors=True)


def kernel_library(
    model: ModelSpec | SymbolicModel | str,
) -> tuple[Path | None, bool]:
    """The compiled kernel library of a model, from the cache or compiled now.

    Returns
    -------
    path : Path or None
        None when no C compiler is usable (one :class:`CompilerWarning` per process).
    compiled_now : bool
        Whether this call ran the compiler.
    """
    model = model if isinstance(model, SymbolicModel) else build_model(model)
    compiler = find_compiler()
    if compiler is None:
        _warn_once(
            "mmcsa_sym: no C compiler found (set CC or install cc); "
            "local problems are evaluated by interpreted CasADi (slower, same results)"
        )
        return None, False
    defs = point_kernels(model)
    driver = _driver_source(defs, model)
    key = _library_key(defs, driver, compiler)
    folder = cache_dir()
    target = folder / f"{_safe(model.spec.name)}-{key[:24]}{_SUFFIX}"
    if target.is_file():
        return target, False
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with _file_lock(folder / f".{target.stem}.lock"):
            if target.is_file():  # another process compiled it while we waited
                return target, False
            _build(defs, driver, compiler, target)
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        _warn_once(
            f"mmcsa_sym: compiling the kernels of model '{model.spec.name}' in {folder} "
            f"failed ({exc}); using interpreted CasADi evaluation (slower, same results)"
        )
        return None, False
    return target, True


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)[:40] or "model"


# ---------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------

_ARGTYPES_SUM = [ctypes.c_longlong] + [ctypes.c_void_p] * 7
_ARGTYPES_EVAL = [ctypes.c_longlong] + [ctypes.c_void_p] * 6


def _ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Concatenated ``arange(lo[j], hi[j])``."""
    counts = hi - lo
    if counts.sum() == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    return starts + np.arange(counts.sum())


class Kernels:
    """Sums of the per-point kernels over the points of many models.

    Parameters
    ----------
    model : SymbolicModel
    library : Path or None
        The compiled library (:func:`kernel_library`); None evaluates the
        same kernels with interpreted CasADi.

    Notes
    -----
    Model j owns the points ``lo[j] <= i < hi[j]`` of ``q`` and ``w``. Points
    are summed in order, so results do not depend on how models are grouped.
    The weights ``w`` are (N,) for ``"product"`` and (N, s) for ``"refit"``.
    """

    def __init__(self, model: SymbolicModel, library: Path | None = None) -> None:
        self.model = model
        self.defs = point_kernels(model)
        self.n_variables = model.n_variables
        self.dim = model.dim
        self.library = library
        self._lib = None
        self._c: dict[tuple[str, bool], Any] = {}
        if library is not None:
            lib = ctypes.CDLL(str(library))
            for name, obj in self.defs.objectives.items():
                for full, fn in ((False, obj.value), (True, obj.derivatives)):
                    cfn = getattr(lib, fn.name() + "_sum")
                    cfn.argtypes, cfn.restype = _ARGTYPES_SUM, ctypes.c_int
                    self._c[name, full] = cfn
            cfn = getattr(lib, self.defs.residuals.name() + "_eval")
            cfn.argtypes, cfn.restype = _ARGTYPES_EVAL, ctypes.c_int
            self._c["residuals", False] = cfn
            self._lib = lib
        self._maps: dict[tuple[str, int], ca.Function] = {}

    @property
    def compiled(self) -> bool:
        """Whether the kernels run compiled (else interpreted CasADi)."""
        return self._lib is not None

    def structure(self, objective: str = "product") -> tuple[np.ndarray, np.ndarray]:
        """Rows and columns of the Hessian upper-triangle nonzeros."""
        obj = self.defs.objectives[objective]
        return obj.rows, obj.cols

    def value(self, lo, hi, x, q, w, length, objective: str = "product") -> np.ndarray:
        """The objective of each model.

        Parameters
        ----------
        lo, hi : (m,) int
        x : (m, n_var) float
        q : (N, d) float      normalised, rotated coordinates of all points
        w : (N,) or (N, s) float
        length : (m,) float
        objective : {"product", "refit"}

        Returns
        -------
        (m,) float
        """
        return self._sum(objective, False, lo, hi, x, q, w, length)[:, 0]

    def derivatives(
        self, lo, hi, x, q, w, length, objective: str = "product"
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Objective (m,), gradient (m, n_var) and Hessian upper-triangle nonzeros (m, nh)."""
        out = self._sum(objective, True, lo, hi, x, q, w, length)
        nv = self.n_variables
        return out[:, 0], out[:, 1 : 1 + nv], out[:, 1 + nv :]

    def dense_hessian(self, h: np.ndarray, objective: str = "product") -> np.ndarray:
        """(m, n_var, n_var) symmetric Hessians from upper-triangle nonzeros (m, nh)."""
        rows, cols = self.structure(objective)
        nv = self.n_variables
        out = np.zeros((h.shape[0], nv, nv))
        out[:, rows, cols] = h
        out[:, cols, rows] = h
        return out

    def residuals(self, lo, hi, x, q, length) -> np.ndarray:
        """Residuals r_l of every point of every model.

        Returns
        -------
        (sum(hi - lo), s) float
            Rows of model 0's points, then model 1's, ...
        """
        lo, hi, x, q, length = _contiguous(lo, hi, x, q, length)
        s = self.model.s
        idx = _ranges(lo, hi)
        out = np.empty((len(idx), s))
        if len(idx) == 0:
            return out
        if self._lib is not None:
            args = (lo, hi, x, q, length, out)
            status = self._c["residuals", False](len(lo), *(a.ctypes.data for a in args))
            if status:
                raise RuntimeError(f"kernel evaluation failed with status {status}")
            return out
        owner = np.repeat(np.arange(len(lo)), hi - lo)
        fn = self._map("residuals", len(idx), self.defs.residuals)
        return np.asarray(fn(x[owner].T, q[idx].T, length[owner][None, :])).T.copy()

    def _sum(self, objective, full, lo, hi, x, q, w, length) -> np.ndarray:
        lo, hi, x, q, w, length = _contiguous(lo, hi, x, q, w, length)
        obj = self.defs.objectives[objective]
        m = len(lo)
        nout = 1 + self.n_variables + len(obj.rows) if full else 1
        if m == 0:
            return np.zeros((0, nout))
        if self._lib is None:
            return self._sum_interpreted(obj, full, lo, hi, x, q, w, length, nout)
        out = np.empty((m, nout))
        args = (lo, hi, x, q, w, length, out)
        status = self._c[objective, full](m, *(a.ctypes.data for a in args))
        if status:
            raise RuntimeError(f"kernel evaluation failed with status {status}")
        return out

    def _sum_interpreted(self, obj, full, lo, hi, x, q, w, length, nout) -> np.ndarray:
        out = np.zeros((len(lo), nout))
        idx = _ranges(lo, hi)
        owner = np.repeat(np.arange(len(lo)), hi - lo)
        w = w.reshape(len(w), obj.n_weights)
        keep = np.any(w[idx] != 0.0, axis=1)  # as the C loop: zero weights are padding
        idx, owner = idx[keep], owner[keep]
        fn = obj.derivatives if full else obj.value
        block = 4096  # bounds the temporaries (nh x block doubles)
        for s in range(0, len(idx), block):
            i, j = idx[s : s + block], owner[s : s + block]
            n = len(i)
            mapped = self._map(fn.name(), n, fn)
            res = mapped(x[j].T, q[i].T, w[i].T, length[j][None, :])
            res = res if isinstance(res, tuple | list) else [res]
            vals = np.vstack([np.asarray(r).reshape(-1, n) for r in res])
            # Unbuffered, in point order: the same sequential sums as the C loop.
            np.add.at(out, j, vals.T)
        return out

    def _map(self, name: str, n: int, fn: ca.Function) -> ca.Function:
        key = (name, n)
        if key not in self._maps:
            if len(self._maps) > 64:
                self._maps.clear()
            self._maps[key] = fn.map(n)
        return self._maps[key]


def _contiguous(*arrays):
    return tuple(
        np.ascontiguousarray(a, dtype=np.int64 if i < 2 else float) for i, a in enumerate(arrays)
    )


_KERNELS: dict[tuple[str, bool], Kernels] = {}


def model_kernels(model: ModelSpec | SymbolicModel | str, compiled: bool | None = None) -> Kernels:
    """The (cached) :class:`Kernels` of a model, compiled when possible.

    Parameters
    ----------
    model : ModelSpec, SymbolicModel or str
    compiled : bool or None
        See :func:`compile_enabled`.
    """
    model = model if isinstance(model, SymbolicModel) else build_model(model)
    use = compile_enabled(compiled)
    key = (model.spec.digest, use)
    with _LOCK:
        kern = _KERNELS.get(key)
    if kern is None:
        library = kernel_library(model)[0] if use else None
        kern = Kernels(model, library)
        with _LOCK:
            kern = _KERNELS.setdefault(key, kern)
    return kern


# ---------------------------------------------------------------------------
# IPOPT on compiled kernels
# ---------------------------------------------------------------------------


def compiled_nlpsol(
    model: ModelSpec | SymbolicModel | str,
    size: int,
    options: Mapping[str, Any],
    *,
    name: str | None = None,
) -> ca.Function | None:
    """IPOPT solver of a padded neighbourhood of ``size`` points on the compiled kernels.

    The problem and its parameter layout are those of
    :meth:`mmcsa_sym.solver.LocalSolver.problem`: ``p = [vec(q) (column-major,
    size x d), w (size), L]``. Returns None when no compiled library is
    available (the caller then builds the interpreted solver).
    """
    model = model if isinstance(model, SymbolicModel) else build_model(model)
    library, _ = kernel_library(model)
    if library is None:
        return None
    obj = point_kernels(model).objectives["product"]
    value = ca.external(obj.value.name(), str(library))
    deriv = ca.external(obj.derivatives.name(), str(library))
    nv, d = model.n_variables, model.dim
    x = ca.MX.sym("x", nv)
    p = ca.MX.sym("p", size * d + size + 1)
    q = ca.reshape(p[: size * d], size, d).T
    w = p[size * d : size * (d + 1)].T
    length = p[size * (d + 1)]
    f = ca.sum2(value.map(size)(x, q, w, length))
    n = x[:d]
    g = ca.dot(n, n) - 1
    fk, gk, hk = deriv.map(size)(x, q, w, length)
    grad_f = ca.Function(
        "nlp_grad_f", [x, p], [ca.sum2(fk), ca.sum2(gk)], ["x", "p"], ["f", "grad_f_x"]
    )
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g")
    constraint = ca.DM(nv, nv)
    for i in range(d):
        constraint[i, i] = 2.0  # Hessian of n.n - 1
    hess = lam_f * ca.MX(obj.sparsity, ca.sum2(hk)) + lam_g * ca.MX(constraint)
    hess_lag = ca.Function(
        "nlp_hess_l",
        [x, p, lam_f, lam_g],
        [ca.triu(hess)],
        ["x", "p", "lam_f", "lam_g"],
        ["triu_hess_gamma_x_x"],
    )
    opts = dict(options)
    opts.update({"grad_f": grad_f, "hess_lag": hess_lag, "calc_lam_p": False})
    return ca.nlpsol(name or f"mmcsa_c{size}", "ipopt", {"x": x, "p": p, "f": f, "g": g}, opts)


# ---------------------------------------------------------------------------
# Precompilation (mmcsa-sym compile)
# ---------------------------------------------------------------------------


def precompile(
    models: Iterable[str | ModelSpec], sizes: Iterable[int] | None = None
) -> Iterator[str]:
    """Compile the kernels of each model into the cache; yield one line per model.

    Parameters
    ----------
    models : iterable of str or ModelSpec
        Built-in names or TOML paths.
    sizes : iterable of int, optional
        Padded neighbourhood sizes to build IPOPT solvers for as a check. The
        compiled code itself does not depend on the size.

    Yields
    ------
    str
        e.g. ``"two-planes: compiled in 1.1 s -> /path.so"`` or ``"... cached -> ..."``.
    """
    from mmcsa_sym.solver import DEFAULT_IPOPT_OPTIONS, padded_size

    size_list = sorted({padded_size(int(k)) for k in sizes}) if sizes is not None else []
    for item in models:
        spec = load_model(item)
        model = build_model(spec)
        t0 = time.perf_counter()
        if _disabled_by_env():
            yield f"{spec.name}: not compiled ({NO_COMPILE_ENV} is set)"
            continue
        path, now = kernel_library(model)
        dt = time.perf_counter() - t0
        if path is None:
            yield f"{spec.name}: not compiled (no usable C compiler; interpreted evaluation)"
            continue
        state = f"compiled in {dt:.1f} s" if now else "cached"
        yield f"{spec.name}: {state} -> {path}"
        for size in size_list:
            compiled_nlpsol(model, size, DEFAULT_IPOPT_OPTIONS)
            yield f"{spec.name} K={size}: IPOPT solver loads the library"
