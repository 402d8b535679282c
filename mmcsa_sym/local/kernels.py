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
  :mod:`mmcsa_sym.local.newton`. Its derivatives go through small per-point
  moments and a per-model assembly (see "The accumulated kernels" below),
  which halves the arithmetic per point. The assignment refit of
  (:mod:`mmcsa_sym.local.stage`) has kernels of its own.

Why kernels and not ``nlpsol(...).generate_dependencies()``: the generated
code of a whole NLP unrolls every point, so its size grows with K, and gcc
takes 90-120 s to compile two-planes or two-paraboloids at K = 256. The
kernels do not depend on K; one library serves every neighbourhood size and
compiles in about a second.

The cache key is the SHA-256 of the serialized kernels, the driver source,
the casadi version, the compiler and its flags. The cache folder is
``platformdirs.user_cache_dir("mmcsa_sym")``, or ``$MMCSA_SYM_CACHE``; a
folder that other users can write to is refused. Every entry is verified
against its manifest (hash of the library, casadi version, compiler, key)
before it is loaded, and rebuilt when damaged or when it does not load (see
:mod:`mmcsa_sym.kernel_cache`); a lock file makes concurrent processes
compile it once. Set
``MMCSA_SYM_NO_COMPILE=1`` to never compile. Without a working C compiler
everything falls back to interpreted CasADi evaluation, with one warning per
process.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shlex
import shutil
import subprocess
import threading
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mmcsa_sym import kernel_cache
from mmcsa_sym.local.polynomial import MomentDefs, moment_functions
from mmcsa_sym.local.problem import DEFAULT_IPOPT_OPTIONS, padded_size
from mmcsa_sym.parallel import map_rows
from mmcsa_sym.spec import ModelSpec, load_model
from mmcsa_sym.symbolic import (
    LENGTH,
    SymbolicModel,
    build_model,
    frame_vectors,
    sympy_to_casadi,
)

__all__ = [
    "CACHE_ENV",
    "COMPILE_FLAGS",
    "NO_COMPILE_ENV",
    "BoundObjective",
    "CacheWarning",
    "CompilerWarning",
    "Kernels",
    "cache_dir",
    "check_cache",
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
#: -ffp-contract=off: no fused multiply-adds where the C loops mirror numpy's arithmetic
#: (the k-means gives numpy's centres only with the same roundings); x86-64 without -mfma
#: never fuses, aarch64 would.
COMPILE_FLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")
#: Bumped whenever the generated code changes meaning (part of the cache key).
_FORMAT = "mmcsa-kernels-2"
_SUFFIX = kernel_cache.SUFFIX

#: Number of compiler invocations in this process (tests count them).
compilations = 0


class CompilerWarning(UserWarning):
    """No usable C compiler: evaluation stays interpreted (slower, same results)."""


class CacheWarning(UserWarning):
    """A damaged entry of the kernel cache was found (and is rebuilt)."""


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
    acc: ca.Function  # (x, q, w, L, frame) -> moments of one point (see below)
    finish: ca.Function  # (x, frame, summed moments) -> (phi, grad, triu-Hessian nonzeros)
    n_weights: int  # entries of w per point
    rows: np.ndarray  # row of each Hessian nonzero (upper triangle, column-major order)
    cols: np.ndarray
    sparsity: ca.Sparsity  # of the upper triangle


@dataclass(frozen=True)
class _KernelDefs:
    objectives: dict[str, _Objective]
    residuals: ca.Function  # (x, q, L) -> (s,) residuals r_l of one point
    frame: ca.Function  # x -> the frame quantities of the chain kernels (one model)
    #: The objectives that are polynomials in q (mmcsa_sym.local.polynomial).
    moments: dict[str, MomentDefs]
    #: (x, q, L, frame) -> (r (s,), dr_l/dtheta_l of every sheet l, concatenated): the
    #: per-sheet least squares of the batched initial guess (``Kernels.linear_fit``).
    graph: ca.Function

    def functions(self) -> list[ca.Function]:
        """The functions of the compiled library."""
        out = []
        for name, obj in self.objectives.items():
            out += [obj.value, obj.acc, obj.finish]
            if name == "product":  # IPOPT's kernels (compiled_nlpsol)
                out.append(obj.derivatives)
        for mom in self.moments.values():
            out += [mom.acc, mom.value, mom.derivatives]
        return [*out, self.residuals, self.frame, self.graph]


#: The objectives with kernels: (3), and the assignment refit of
#: :func:`mmcsa_sym.local.ipopt.nlp_problem` (refit) (one weight per component).
OBJECTIVES = ("product", "refit")

_DEFS: dict[str, _KernelDefs] = {}


# The accumulated kernels. phi depends on n only through z = (h, c_1..c_{d-1})
# with h = q.n and c_j = q.t_j(n): linear in q, with the frame t_j(n) the same
# for every point of a model. Write psi(z, xi, theta) = phi and
# dz_a/dn = M_a^T q with M_0 = I and M_j = dt_j/dn. By the chain rule
#
#   grad_n f = sum_a M_a^T G_a,                  G_a = sum_i psi_a q_i
#   hess_nn f = sum_ab M_a^T P_ab M_b + sum_j sum_k G_jk hess_n t_jk,
#                                                P_ab = sum_i psi_ab q_i q_i^T
#   hess_n,r f = sum_a M_a^T R_a,                R_a = sum_i q_i psi_a,r
#
# (r: xi and theta, where phi and psi have the same derivatives). So every
# point contributes small moments of psi's derivatives (``acc``), and the
# frame and the products with M_a are done once per model (``finish``): about
# half the arithmetic per point of differentiating phi in x directly.


_CSE = {"cse": True}


def _dense(*outputs) -> list:
    """Outputs with every entry stored: the C driver reads the buffers as dense arrays."""
    return [ca.densify(ca.SX(o)) for o in outputs]


def _frame_quantities(n, d: int):
    """n, the tangents t_j(n), their Jacobians and the Hessians of their entries."""
    tangents = frame_vectors(n, module=ca)
    parts = [n]
    jac, hes = [], []
    for t in tangents:
        parts.append(t)
        jac.append(ca.jacobian(t, n))
        hes.append([ca.hessian(t[k], n)[0] for k in range(d)])
    for j in jac:
        parts.append(ca.vec(j))
    for hs in hes:
        parts += [ca.vec(h) for h in hs]
    return ca.vertcat(*parts)


def _unpack_frame(frame, d: int):
    nt = d - 1
    n = frame[0:d]
    tangents = [frame[d * (1 + j) : d * (2 + j)] for j in range(nt)]
    start = d * (1 + nt)
    jac = []
    for _ in range(nt):
        jac.append(ca.reshape(frame[start : start + d * d], d, d))
        start += d * d
    hes = []
    for _ in range(nt):
        row = []
        for _ in range(d):
            row.append(ca.reshape(frame[start : start + d * d], d, d))
            start += d * d
        hes.append(row)
    return n, tangents, jac, hes


def _accumulated_kernels(name, model, x, q, w, length, psi_of, rows, cols):
    """(acc, finish): per-point moments and per-model assembly (see above).

    ``psi_of(y, w, L)`` builds psi from y = (h, c_1.., xi, theta), laid out like x.
    """
    d, nv = model.dim, model.n_variables
    nr = nv - d
    frame = ca.SX.sym("frame", _frame_quantities(ca.SX.sym("n", d), d).numel())
    n, tangents, jac, hes = _unpack_frame(frame, d)
    y = ca.SX.sym("y", nv)
    psi = psi_of(y, w, length)
    hess_y, grad_y = ca.hessian(psi, y)
    y_val = ca.vertcat(ca.dot(q, n), *[ca.dot(q, t) for t in tangents], x[d:])
    psi, grad_y, hess_y = ca.substitute([psi, grad_y, hess_y], [y], [y_val])
    sym_kl = [(k, m) for m in range(d) for k in range(m + 1)]
    pairs = [(a, b) for b in range(d) for a in range(b + 1)]
    acc = [psi]
    acc += [grad_y[a] * q[k] for a in range(d) for k in range(d)]  # G
    acc += [grad_y[d + r] for r in range(nr)]
    acc += [hess_y[a, b] * (q[k] * q[m]) for a, b in pairs for k, m in sym_kl]  # P
    acc += [hess_y[a, d + r] * q[k] for a in range(d) for r in range(nr) for k in range(d)]  # R
    acc += [hess_y[d + r1, d + r2] for r2 in range(nr) for r1 in range(r2 + 1)]
    acc_fn = ca.Function(f"{name}_acc", [x, q, w, length, frame], _dense(ca.vertcat(*acc)), _CSE)
    # finish(x, frame, sums of acc) -> (f, grad, triu-Hessian nonzeros)
    total = ca.SX.sym("acc", len(acc))
    it = iter(range(len(acc)))
    f = total[next(it)]
    g_mom = [ca.vertcat(*[total[next(it)] for _ in range(d)]) for _ in range(d)]
    g_rest = ca.vertcat(*[total[next(it)] for _ in range(nr)])
    p_mom = {}
    for a, b in pairs:
        mat = ca.SX(d, d)
        for k, m in sym_kl:
            v = total[next(it)]
            mat[k, m] = v
            mat[m, k] = v
        p_mom[a, b] = mat
        p_mom[b, a] = mat
    r_mom = []
    for _ in range(d):
        mat = ca.SX(d, nr)
        for r in range(nr):
            for k in range(d):
                mat[k, r] = total[next(it)]
        r_mom.append(mat)
    h_rest = ca.SX(nr, nr)
    for r2 in range(nr):
        for r1 in range(r2 + 1):
            v = total[next(it)]
            h_rest[r1, r2] = v
            h_rest[r2, r1] = v
    mats = [ca.SX.eye(d), *jac]
    g_n = sum(ca.mtimes(mats[a].T, g_mom[a]) for a in range(d))
    h_nn = sum(ca.mtimes([mats[a].T, p_mom[a, b], mats[b]]) for a in range(d) for b in range(d))
    for j in range(d - 1):
        h_nn += sum(g_mom[1 + j][k] * hes[j][k] for k in range(d))
    h_nr = sum(ca.mtimes(mats[a].T, r_mom[a]) for a in range(d))
    hess = ca.vertcat(ca.horzcat(h_nn, h_nr), ca.horzcat(h_nr.T, h_rest))
    upper = ca.vertcat(*[hess[int(r), int(c)] for r, c in zip(rows, cols, strict=True)])
    finish = ca.Function(
        f"{name}_finish", [x, frame, total], _dense(f, ca.vertcat(g_n, g_rest), upper), _CSE
    )
    return acc_fn, finish


def _graph_residuals(model: SymbolicModel, y, length) -> list:
    """r_l = h - xi - g_l(c; theta_l) of y = (h, c_1.., xi, theta), as SymbolicModel.objective."""
    d = model.dim
    mapping = {c: y[1 + j] for j, c in enumerate(model.coords)}
    mapping[LENGTH] = length
    for sl, ps in zip(model.param_slices, model.params, strict=True):
        for j, p in enumerate(ps):
            mapping[p] = y[sl.start + j]
    return [y[0] - y[d] - sympy_to_casadi(g, mapping) for g in model.graphs]


def _graph_kernel(name, model: SymbolicModel, x, q, length) -> ca.Function:
    """(x, q, L, frame) -> (r, J): the residuals of one point and, for each sheet l, the
    derivatives of r_l in its own parameters theta_l, concatenated in the order of x.

    Like the accumulated kernels, it reads the tangents from the model's frame (computed once
    per model), not from n: a point costs its dot products and the graphs.
    """
    d = model.dim
    frame = ca.SX.sym("frame", _frame_quantities(ca.SX.sym("n", d), d).numel())
    n, tangents, _, _ = _unpack_frame(frame, d)
    y = ca.SX.sym("y", model.n_variables)
    res = _graph_residuals(model, y, length)
    own = [ca.jacobian(r, y[sl]) if sl.stop > sl.start else ca.SX(1, 0)
           for r, sl in zip(res, model.param_slices, strict=True)]  # fmt: skip
    outputs = [ca.vertcat(*res), ca.vertcat(*[ca.vec(j) for j in own])]
    y_val = ca.vertcat(ca.dot(q, n), *[ca.dot(q, t) for t in tangents], x[d:])
    outputs = ca.substitute(outputs, [y], [y_val])
    return ca.Function(name, [x, q, length, frame], _dense(*outputs), _CSE)


def _objective(name, model, x, q, w, length, f, psi_of, n_weights: int) -> _Objective:
    hess, grad = ca.hessian(f, x)
    upper = ca.triu(hess)
    sp = upper.sparsity()
    rows, cols = (np.asarray(a, dtype=np.int64) for a in sp.get_triplet())
    value = ca.Function(f"{name}_f", [x, q, w, length], _dense(f))
    deriv = ca.Function(
        f"{name}_fgh", [x, q, w, length], _dense(f, grad, ca.vertcat(*upper.nonzeros()))
    )
    acc, finish = _accumulated_kernels(name, model, x, q, w, length, psi_of, rows, cols)
    return _Objective(value, deriv, acc, finish, n_weights, rows, cols, sp)


def point_kernels(model: SymbolicModel) -> _KernelDefs:
    """Symbolic per-point kernels of a model (cached per model).

    ``product``: ``(x (n_var,), q (d,), w, L) -> w prod_l r_l^2``, objective (3).
    ``refit``: ``(x, q, w (s,), L) -> sum_l w_l r_l^2``, the assignment refit.
    Each derivative kernel adds the gradient (n_var,) and the nonzeros of the
    upper triangle of the Hessian in x, column by column. ``residuals`` is
    ``(x, q, L) -> (r_1 .. r_s)``. ``moments`` holds the moment kernels of the
    objectives that are polynomials in q (:mod:`mmcsa_sym.local.polynomial`).
    """
    key = model.spec.digest
    if key not in _DEFS:
        stored = _stored_defs(model)
        _DEFS[key] = stored if stored is not None else _store_defs(model, _build_defs(model))
    return _DEFS[key]


def _build_defs(model: SymbolicModel) -> _KernelDefs:
    """The symbolic kernels of :func:`point_kernels`, built (1.3 s for two-paraboloids)."""
    key = model.spec.digest
    nv, d, s = model.n_variables, model.dim, model.s
    x = ca.SX.sym("x", nv)
    q = ca.SX.sym("q", d)
    length = ca.SX.sym("L")
    w1 = ca.SX.sym("w")
    ws = ca.SX.sym("w", s)
    f, _, res = model.objective(x, q.T, w1, length)
    refit = sum(ws[j] * r * r for j, r in enumerate(res))

    def product_psi(y, w, length):
        out = w
        for r in _graph_residuals(model, y, length):
            out = out * r * r
        return out

    def refit_psi(y, w, length):
        return sum(w[j] * r * r for j, r in enumerate(_graph_residuals(model, y, length)))

    tag = f"mmcsa_{key[:12]}"
    objectives = {
        "product": _objective(f"{tag}_product", model, x, q, w1, length, f, product_psi, 1),
        "refit": _objective(f"{tag}_refit", model, x, q, ws, length, refit, refit_psi, s),
    }
    residuals = ca.Function(f"{tag}_res", [x, q, length], _dense(ca.vertcat(*res)))
    frame = ca.Function(f"{tag}_frame", [x], _dense(_frame_quantities(x[:d], d)))
    graph = _graph_kernel(f"{tag}_graph", model, x, q, length)
    moments = {}
    for name, obj in objectives.items():
        mom = moment_functions(f"{tag}_{name}", model, name, obj.rows, obj.cols,
                               obj.acc.n_instructions())  # fmt: skip
        if mom is not None:
            moments[name] = mom
    return _KernelDefs(objectives, residuals, frame, moments, graph)


# Every fresh process would rebuild the symbolic kernels only to find its compiled library
# (the library's key hashes them): 1.3 s of each two-paraboloids run, most of it the moment
# expansion, and as much in each spawned worker. They are kept in the cache folder beside the
# libraries, keyed by the spec, casadi and this package's source, and load in 0.09 s.


def _generator_digest() -> str:
    """SHA-256 of this package's Python source: the code that generates the kernels."""
    global _GENERATOR
    if _GENERATOR is None:
        root = Path(__file__).resolve().parents[1]
        h = hashlib.sha256()
        for path in sorted(root.rglob("*.py")):
            h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
        _GENERATOR = h.hexdigest()
    return _GENERATOR


_GENERATOR: str | None = None


def _defs_path(model: SymbolicModel) -> tuple[Path, str]:
    h = hashlib.sha256()
    for part in (_FORMAT, ca.__version__, model.spec.digest, _generator_digest()):
        h.update(part.encode() + b"\0")
    key = h.hexdigest()
    return cache_dir() / f"{_safe(model.spec.name)}-defs-{key[:24]}.pickle", key


def _stored_defs(model: SymbolicModel) -> _KernelDefs | None:
    """The definitions from the cache folder, or None (missing, damaged, another key)."""
    import pickle

    try:
        check_cache()  # a folder others can write is not read (see kernel_cache)
        path, key = _defs_path(model)
        with open(path, "rb") as fh:
            stored_key, defs = pickle.load(fh)
    except Exception:  # missing or unreadable: built again
        return None
    return defs if stored_key == key and isinstance(defs, _KernelDefs) else None


def _store_defs(model: SymbolicModel, defs: _KernelDefs) -> _KernelDefs:
    """Write the definitions to the cache folder, atomically; a failure only costs time."""
    import pickle
    import tempfile

    try:
        folder = check_cache()
        path, key = _defs_path(model)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".defs-", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                pickle.dump((key, defs), fh, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    except Exception:  # no cache folder, a full disk: the next process builds them again
        pass
    return defs


_DRIVER_HEAD = r"""
/* Sums of per-point kernels over the points of many models (mmcsa_sym). */
#include <math.h>
#include <string.h>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif
#if defined(__SSE2__) && defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#include <immintrin.h>
#define MMCSA_AVX2 1
#endif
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
#define NFRAME {nframe}
#define NACC_MAX {nacc_max}
#define NMOM_MAX {nmom_max}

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

int {frame}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

/* Derivatives by moments: per model, the frame once, the moments of every
   point summed in point order, then the per-model assembly. out[j] receives
   1 + NV + nh values. */
static int sum_moments(kernel_t acc, kernel_t finish, long long nw, long long nacc, long long nh,
                       long long m, const long long* lo, const long long* hi, const double* x,
                       const double* q, const double* w, const double* L, double* out) {{
  const casadi_real* arg[SZ_ARG];
  casadi_real* res[SZ_RES];
  casadi_int iw[SZ_IW];
  casadi_real work[SZ_W];
  casadi_real frame[NFRAME];
  casadi_real sums[NACC_MAX];
  casadi_real tmp[NACC_MAX];
  for (long long j = 0; j < m; ++j) {{
    arg[0] = x + j * NV;
    res[0] = frame;
    int status = {frame}(arg, res, iw, work, 0);
    if (status) return status;
    memset(sums, 0, sizeof(double) * nacc);
    arg[3] = L + j;
    arg[4] = frame;
    for (long long i = lo[j]; i < hi[j]; ++i) {{
      const double* wi = w + i * nw;
      int any = 0;
      for (long long c = 0; c < nw; ++c) any |= (wi[c] != 0.0);
      if (!any) continue;
      arg[1] = q + i * D;
      arg[2] = wi;
      res[0] = tmp;
      status = acc(arg, res, iw, work, 0);
      if (status) return status;
      for (long long c = 0; c < nacc; ++c) sums[c] += tmp[c];
    }}
    double* o = out + j * (1 + NV + nh);
    arg[1] = frame;
    arg[2] = sums;
    res[0] = o;
    res[1] = o + 1;
    res[2] = o + 1 + NV;
    status = finish(arg, res, iw, work, 0);
    if (status) return status;
  }}
  return 0;
}}

/* Moments: out[j] (nmom values) is the sum of kernel(q_i, w_i) over model j's
   points, in point order; points whose weights are all zero are padding. */
static int sum_points(kernel_t kernel, long long nw, long long nmom, long long m,
                      const long long* lo, const long long* hi, const double* q,
                      const double* w, double* out) {{
  const casadi_real* arg[SZ_ARG];
  casadi_real* res[SZ_RES];
  casadi_int iw[SZ_IW];
  casadi_real work[SZ_W];
  casadi_real tmp[NMOM_MAX];
  for (long long j = 0; j < m; ++j) {{
    double* o = out + j * nmom;
    memset(o, 0, sizeof(double) * nmom);
    for (long long i = lo[j]; i < hi[j]; ++i) {{
      const double* wi = w + i * nw;
      int any = 0;
      for (long long c = 0; c < nw; ++c) any |= (wi[c] != 0.0);
      if (!any) continue;
      arg[0] = q + i * D;
      arg[1] = wi;
      res[0] = tmp;
      int status = kernel(arg, res, iw, work, 0);
      if (status) return status;
      for (long long c = 0; c < nmom; ++c) o[c] += tmp[c];
    }}
  }}
  return 0;
}}

/* One evaluation per model from its moments: out[j] (nout values) holds the
   kernel's outputs one after the other, of sizes given by offsets. */
static int per_model(kernel_t kernel, long long nmom, long long nout, int nres,
                     const long long* offsets, long long m, const double* x, const double* L,
                     const double* M, double* out) {{
  const casadi_real* arg[SZ_ARG];
  casadi_real* res[SZ_RES];
  casadi_int iw[SZ_IW];
  casadi_real work[SZ_W];
  for (long long j = 0; j < m; ++j) {{
    arg[0] = x + j * NV;
    arg[1] = L + j;
    arg[2] = M + j * nmom;
    for (int r = 0; r < nres; ++r) res[r] = out + j * nout + offsets[r];
    int status = kernel(arg, res, iw, work, 0);
    if (status) return status;
  }}
  return 0;
}}

/* Half the mean pairwise distance of each of m zero-padded point sets (p: m x K x dim,
   set j its first count[j] points), the rho of the paper's weights (4); 0 below two
   points. Not a kernel of the model, but the same O(k^2) loop for every model. The
   coordinates go column-wise into soa (K dim entries) so that two distances share one
   SSE2 square root, and four partial sums per point break the chain of additions: the
   square roots, not the additions' latency, bound the loop (3x the plain loop). Where the
   processor has AVX2, one 4-wide square root does the work of two: its four lanes are the
   same four partial sums, added in the same order, so rho is the same to the last bit. */
static double mmcsa_rho_tail(long long i, long long l, long long K, long long dim,
                             const double* soa, double row) {{
  for (; l < i; ++l) {{
    double s = 0.0;
    for (long long c = 0; c < dim; ++c) {{
      double t = soa[c * K + i] - soa[c * K + l];
      s += t * t;
    }}
    row += sqrt(s);
  }}
  return row;
}}

static double mmcsa_rho_total(long long k, long long K, long long dim, const double* soa) {{
  double total = 0.0;
  for (long long i = 1; i < k; ++i) {{
    long long l = 0;
    double row = 0.0;
#if defined(__SSE2__)
    __m128d acc0 = _mm_setzero_pd(), acc1 = _mm_setzero_pd();
    for (; l + 4 <= i; l += 4) {{
      __m128d s0 = _mm_setzero_pd(), s1 = _mm_setzero_pd();
      for (long long c = 0; c < dim; ++c) {{
        const double* col = soa + c * K;
        __m128d at = _mm_set1_pd(col[i]);
        __m128d t0 = _mm_sub_pd(at, _mm_loadu_pd(col + l));
        __m128d t1 = _mm_sub_pd(at, _mm_loadu_pd(col + l + 2));
        s0 = _mm_add_pd(s0, _mm_mul_pd(t0, t0));
        s1 = _mm_add_pd(s1, _mm_mul_pd(t1, t1));
      }}
      acc0 = _mm_add_pd(acc0, _mm_sqrt_pd(s0));
      acc1 = _mm_add_pd(acc1, _mm_sqrt_pd(s1));
    }}
    double lanes[2];
    _mm_storeu_pd(lanes, _mm_add_pd(acc0, acc1));
    row = lanes[0] + lanes[1];
#endif
    total += mmcsa_rho_tail(i, l, K, dim, soa, row);
  }}
  return total;
}}

#if defined(MMCSA_AVX2)
__attribute__((target("avx2")))
static double mmcsa_rho_total_avx2(long long k, long long K, long long dim,
                                   const double* soa) {{
  double total = 0.0;
  for (long long i = 1; i < k; ++i) {{
    long long l = 0;
    /* lanes (l, l + 1) are acc0 of mmcsa_rho_total, (l + 2, l + 3) its acc1 */
    __m256d acc = _mm256_setzero_pd();
    for (; l + 4 <= i; l += 4) {{
      __m256d s = _mm256_setzero_pd();
      for (long long c = 0; c < dim; ++c) {{
        const double* col = soa + c * K;
        __m256d t = _mm256_sub_pd(_mm256_set1_pd(col[i]), _mm256_loadu_pd(col + l));
        s = _mm256_add_pd(s, _mm256_mul_pd(t, t));
      }}
      acc = _mm256_add_pd(acc, _mm256_sqrt_pd(s));
    }}
    double lanes[2];
    _mm_storeu_pd(lanes, _mm_add_pd(_mm256_castpd256_pd128(acc),
                                    _mm256_extractf128_pd(acc, 1)));
    total += mmcsa_rho_tail(i, l, K, dim, soa, lanes[0] + lanes[1]);
  }}
  return total;
}}
#endif

int mmcsa_half_mean_distance(long long m, long long K, long long dim, const long long* count,
                             const double* p, double* out, double* soa) {{
#if defined(MMCSA_AVX2)
  int avx2 = __builtin_cpu_supports("avx2");
#endif
  for (long long j = 0; j < m; ++j) {{
    const double* a = p + j * K * dim;
    long long k = count[j];
    for (long long i = 0; i < k; ++i)
      for (long long c = 0; c < dim; ++c) soa[c * K + i] = a[i * dim + c];
    double total;
#if defined(MMCSA_AVX2)
    if (avx2)
      total = mmcsa_rho_total_avx2(k, K, dim, soa);
    else
#endif
      total = mmcsa_rho_total(k, K, dim, soa);
    out[j] = k > 1 ? total / ((double)k * (double)(k - 1)) : 0.0;
  }}
  return 0;
}}

/* The Gauss weights (4) of m zero-padded point sets, as
   mmcsa_sym.neighbourhoods.padded_weights("gauss", ...) computes them: of (p - c) * scale
   (scale: m values, or NULL for 1), of the distance in the tangent plane where normals
   (m x dim, or NULL) has a finite row, shifted by the row's smallest squared distance, summed
   in point order; uniform where rho is not positive. out: m x K (0 on the padding); work: K. */
int mmcsa_gauss_weights(long long m, long long K, long long dim, const long long* count,
                        const double* p, const double* centers, const double* scale,
                        const double* rho, const double* normals, double* out, double* work) {{
  for (long long j = 0; j < m; ++j) {{
    const double* a = p + j * K * dim;
    const double* c = centers + j * dim;
    const double* n = normals ? normals + j * dim : 0;
    double f = scale ? scale[j] : 1.0;
    double* o = out + j * K;
    long long k = count[j];
    memset(o, 0, sizeof(double) * K);
    if (!(rho[j] > 0)) {{
      for (long long i = 0; i < k; ++i) o[i] = 1.0 / (double)k;
      continue;
    }}
    for (long long t = 0; n && t < dim; ++t)
      if (!isfinite(n[t])) n = 0;
    double low = INFINITY;
    for (long long i = 0; i < k; ++i) {{
      double d2 = 0.0, h = 0.0;
      for (long long t = 0; t < dim; ++t) {{
        double r = (scale ? a[i * dim + t] * f : a[i * dim + t]) - c[t];
        d2 += r * r;
        if (n) h += r * n[t];
      }}
      if (n) {{
        d2 -= h * h;
        if (d2 < 0.0) d2 = 0.0;
      }}
      work[i] = d2;
      if (d2 < low) low = d2; /* a NaN point: exp(NaN) makes the row's total, so the row, NaN */
    }}
    double r2 = rho[j] * rho[j], total = 0.0;
    for (long long i = 0; i < k; ++i) {{
      o[i] = exp(-(work[i] - low) / r2);
      total += o[i];
    }}
    for (long long i = 0; i < k; ++i) o[i] /= total;
  }}
  return 0;
}}

/* Newton's step of m small symmetric systems (mmcsa_sym.local.newton): a (m x k x k) is
   positive definite with a margin when every Cholesky pivot exceeds floor times its largest
   diagonal entry (and 1e-300); then ok[j] = 1 and x[j] = a[j]^-1 b[j], else ok[j] = 0 and
   x[j] is left as it is. work: k k. */
int mmcsa_cholesky_solve(long long m, long long k, const double* a, const double* b,
                         double floor, long long* ok, double* x, double* work) {{
  for (long long j = 0; j < m; ++j) {{
    const double* aj = a + j * k * k;
    double* low = work;
    double margin = 0.0;
    ok[j] = 1;
    for (long long i = 0; i < k; ++i) {{
      double v = fabs(aj[i * k + i]);
      if (isnan(v)) ok[j] = 0;
      else if (v > margin) margin = v;
    }}
    margin *= floor;
    if (margin < 1e-300) margin = 1e-300;
    for (long long c = 0; c < k && ok[j]; ++c) {{
      double pivot = aj[c * k + c];
      for (long long t = 0; t < c; ++t) pivot -= low[c * k + t] * low[c * k + t];
      if (!(pivot > margin)) {{ ok[j] = 0; break; }}
      double root = sqrt(pivot);
      low[c * k + c] = root;
      for (long long r = c + 1; r < k; ++r) {{
        double v = aj[r * k + c];
        for (long long t = 0; t < c; ++t) v -= low[r * k + t] * low[c * k + t];
        low[r * k + c] = v / root;
      }}
    }}
    if (!ok[j]) continue;
    double* xj = x + j * k;
    for (long long r = 0; r < k; ++r) {{
      double v = b[j * k + r];
      for (long long t = 0; t < r; ++t) v -= low[r * k + t] * xj[t];
      xj[r] = v / low[r * k + r];
    }}
    for (long long r = k - 1; r >= 0; --r) {{
      double v = xj[r];
      for (long long t = r + 1; t < k; ++t) v -= low[t * k + r] * xj[t];
      xj[r] = v / low[r * k + r];
    }}
  }}
  return 0;
}}

/* Weighted, centred second moments of m zero-padded point sets (q: m x K x dim, w: m x K,
   set j its first count[j] points): cov[j] = sum_i w_i (q_i - c)(q_i - c)^T with c the
   weighted centroid (the checks of mmcsa_sym.local.stage._checks). cov: m x dim x dim. */
int mmcsa_weighted_cov(long long m, long long K, long long dim, const long long* count,
                       const double* q, const double* w, double* cov) {{
  double c[8];
  if (dim > 8) return 1;
  for (long long j = 0; j < m; ++j) {{
    const double* a = q + j * K * dim;
    const double* wj = w + j * K;
    double* o = cov + j * dim * dim;
    long long k = count[j];
    double total = 0.0;
    for (long long t = 0; t < dim; ++t) c[t] = 0.0;
    for (long long i = 0; i < k; ++i) {{
      total += wj[i];
      for (long long t = 0; t < dim; ++t) c[t] += wj[i] * a[i * dim + t];
    }}
    for (long long t = 0; t < dim; ++t) c[t] /= total;
    memset(o, 0, sizeof(double) * dim * dim);
    for (long long i = 0; i < k; ++i) {{
      double r[8];
      for (long long t = 0; t < dim; ++t) r[t] = a[i * dim + t] - c[t];
      for (long long t = 0; t < dim; ++t)
        for (long long u = 0; u <= t; ++u) o[t * dim + u] += wj[i] * r[t] * r[u];
    }}
    for (long long t = 0; t < dim; ++t)
      for (long long u = 0; u < t; ++u) o[u * dim + t] = o[t * dim + u];
  }}
  return 0;
}}

/* The weighted centroid and covariance of each row, as initial.initial_guesses computes them
   in numpy (the weights over their running sum wn, the centroid sum_i wn_i q_i from the first
   point, then mmcsa_gram of q - centroid with wn over all K points), without the chunk-sized
   temporaries. centroid: m x dim, cov: m x dim x dim. */
int mmcsa_centred_cov(long long m, long long K, long long dim, const double* q,
                      const double* w, double* centroid, double* cov) {{
  double c[8], dq[8];
  if (dim > 8) return 1;
  for (long long j = 0; j < m; ++j) {{
    const double* qj = q + j * K * dim;
    const double* wj = w + j * K;
    double* o = cov + j * dim * dim;
    double wsum = wj[0];
    for (long long i = 1; i < K; ++i) wsum += wj[i];
    double den = wsum > 0 ? wsum : 1.0;
    for (long long t = 0; t < dim; ++t) c[t] = (wj[0] / den) * qj[t];
    for (long long i = 1; i < K; ++i) {{
      double wn = wj[i] / den;
      for (long long t = 0; t < dim; ++t) c[t] += wn * qj[i * dim + t];
    }}
    for (long long t = 0; t < dim; ++t) centroid[j * dim + t] = c[t];
    memset(o, 0, sizeof(double) * dim * dim);
    for (long long i = 0; i < K; ++i) {{
      double wn = wj[i] / den;
      for (long long t = 0; t < dim; ++t) dq[t] = qj[i * dim + t] - c[t];
      for (long long t = 0; t < dim; ++t) {{
        double at = dq[t] * wn;
        for (long long u = 0; u < dim; ++u) o[t * dim + u] += at * dq[u];
      }}
    }}
  }}
  return 0;
}}

/* out[j] = sum over i = 0..K-1 in order of (a[j, i, :] w[j, i]) b[j, i, :]^T, (p, r) per row:
   the weighted Gram matrices of mmcsa_sym.initial._gram. A running sum from the first point, so
   that neither the padded size K nor the batch changes a bit (BLAS blocks its sums by K). */
int mmcsa_gram(long long m, long long K, long long p, long long r, const double* a,
               const double* b, const double* w, double* out) {{
  for (long long j = 0; j < m; ++j) {{
    const double* aj = a + j * K * p;
    const double* bj = b + j * K * r;
    const double* wj = w + j * K;
    double* o = out + j * p * r;
    memset(o, 0, sizeof(double) * p * r);
    for (long long i = 0; i < K; ++i) {{
      const double* ai = aj + i * p;
      const double* bi = bj + i * r;
      for (long long t = 0; t < p; ++t) {{
        double at = ai[t] * wj[i];
        for (long long u = 0; u < r; ++u) o[t * r + u] += at * bi[u];
      }}
    }}
  }}
  return 0;
}}

/* out[j] = sum over the points lo[j] <= i < hi[j] of (sum_c w[i, c]) |q_i|^(2 power)
   (q: rows of dim, w: rows of nw): the scale of the objectives (mmcsa_sym.local.newton). */
int mmcsa_power_sums(long long m, long long dim, long long nw, long long power,
                     const long long* lo, const long long* hi, const double* q,
                     const double* w, double* out) {{
  for (long long j = 0; j < m; ++j) {{
    double total = 0.0;
    for (long long i = lo[j]; i < hi[j]; ++i) {{
      double ws = 0.0, sq = 0.0, term = 1.0;
      for (long long c = 0; c < nw; ++c) ws += w[i * nw + c];
      for (long long c = 0; c < dim; ++c) sq += q[i * dim + c] * q[i * dim + c];
      for (long long p = 0; p < power; ++p) term *= sq;
      total += ws * term;
    }}
    out[j] = total;
  }}
  return 0;
}}

/* The clustering steps of the "cluster" initial guess (mmcsa_sym.initial), row by row:
   the same algorithms as its numpy versions, which remain the reference without a compiler.
   Not kernels of the model either. */

/* The stable merge of two sorted runs of w keys each, ks[lo..lo+w) and ks[lo+w..lo+2w),
   into kd[lo..lo+2w) (the indices alongside): the w smallest from the front and the w
   largest from the back at once ("parity merge", as in quadsort). The two ends are
   independent chains of dependent loads, which the processor overlaps, and neither end
   reads past its runs: after w - 1 steps an end has taken at most w - 1 keys of either. */
static void parity_merge(long long lo, long long w, const double* ks, const long long* src,
                         double* kd, long long* dst) {{
  long long i = lo, j = lo + w, k = lo;  /* the front */
  long long ib = lo + w - 1, jb = lo + 2 * w - 1, kb = lo + 2 * w - 1;  /* the back */
  for (long long step = 0; step < w; ++step) {{
    long long t = ks[j] < ks[i];  /* ties: the left run's key first */
    long long pick = t ? j : i;
    kd[k] = ks[pick];
    dst[k] = src[pick];
    ++k;
    j += t;
    i += 1 - t;
    long long u = ks[jb] < ks[ib];  /* ties: the right run's key last */
    long long back = u ? ib : jb;
    kd[kb] = ks[back];
    dst[kb] = src[back];
    --kb;
    ib -= u;
    jb -= 1 - u;
  }}
}}

/* Stable merge sort of idx[0..n) by key (ties keep index order); tmp has n entries, ka and
   kb n doubles each. The keys travel with the indices and each merge step is branch-free (a
   data-dependent branch mispredicts on about every other step of a merge). */
static void sort_by_key(long long* idx, long long* tmp, long long n, const double* key,
                        double* ka, double* kb) {{
  long long *src = idx, *dst = tmp;
  double *ks = ka, *kd = kb;
  for (long long i = 0; i < n; ++i) ks[i] = key[idx[i]];
  for (long long width = 1; width < n; width *= 2) {{
    for (long long lo = 0; lo < n; lo += 2 * width) {{
      if (lo + 2 * width <= n) {{
        parity_merge(lo, width, ks, src, kd, dst);
        continue;
      }}
      long long mid = lo + width < n ? lo + width : n;
      long long hi = lo + 2 * width < n ? lo + 2 * width : n;
      long long i = lo, j = mid, k = lo;
      while (i < mid && j < hi) {{
        long long t = ks[j] < ks[i];
        long long pick = t ? j : i;  /* a conditional move, not a branch */
        kd[k] = ks[pick];
        dst[k] = src[pick];
        ++k;
        j += t;
        i += 1 - t;
      }}
      for (; i < mid; ++i, ++k) {{ kd[k] = ks[i]; dst[k] = src[i]; }}
      for (; j < hi; ++j, ++k) {{ kd[k] = ks[j]; dst[k] = src[j]; }}
    }}
    long long* t = src; src = dst; dst = t;
    double* u = ks; ks = kd; kd = u;
  }}
  if (src != idx) memcpy(idx, src, sizeof(long long) * n);
}}

static void sort_small(double* c, long long s) {{
  for (long long i = 1; i < s; ++i) {{
    double v = c[i];
    long long j = i - 1;
    while (j >= 0 && c[j] > v) {{ c[j + 1] = c[j]; --j; }}
    c[j + 1] = v;
  }}
}}

/* Weighted 1-D k-means (s >= 2) of one row of K values (zero weights are padding), as
   initial._kmeans_1d_batch: quantile start, then Lloyd steps on the sorted values by
   prefix sums until the intervals stop changing. c: s, sorted. work: 5 K + 2. */
/* How many of the n entries of the non-decreasing, NaN-free a are <= x (a binary search:
   the predicate holds on a prefix; 0 for a NaN x). */
static long long count_le(const double* a, long long n, double x) {{
  long long lo = 0, hi = n;
  while (lo < hi) {{
    long long mid = lo + (hi - lo) / 2;
    if (a[mid] <= x) lo = mid + 1;
    else hi = mid;
  }}
  return lo;
}}

static void kmeans_row(long long K, long long s, long long n_iter, const double* v,
                       const double* wr, double* c, double* work, long long* iwork) {{
  double* key = work;
  double* vs = key + K;
  double* ws = vs + K;
  double* cum_w = ws + K;
  double* cum_wv = cum_w + K + 1;
  long long* idx = iwork;
  long long* tmp = idx + K;
  long long* edges = tmp + K;
  long long* e = edges + s + 1;
  double mids[64];
  long long n_real = 0;
  /* Where every weighted value is finite and every weight >= 0, the sorted values and the
     cumulative weights are monotone, and the counts below are binary searches instead of
     passes over the row (the same counts: each predicate holds on a prefix). */
  int sorted = 1;
  for (long long i = 0; i < K; ++i) {{
    key[i] = wr[i] > 0 ? v[i] : INFINITY;
    n_real += wr[i] > 0;
    sorted &= (wr[i] >= 0) & (!(wr[i] > 0) || isfinite(v[i]));
  }}
  if (sorted) {{
    /* The stable sort of every key puts the padding's (infinite) keys last in index order:
       only the finite keys need sorting. */
    long long a = 0, b = n_real;
    for (long long i = 0; i < K; ++i) {{
      if (wr[i] > 0) idx[a++] = i;
      else idx[b++] = i;
    }}
    sort_by_key(idx, tmp, n_real, key, vs, ws);
  }} else {{
    for (long long i = 0; i < K; ++i) idx[i] = i;
    sort_by_key(idx, tmp, K, key, vs, ws);
  }}
  /* vs and ws are filled after the sort */
  cum_w[0] = 0.0;
  cum_wv[0] = 0.0;
  for (long long i = 0; i < K; ++i) {{
    vs[i] = v[idx[i]];
    ws[i] = wr[idx[i]];
    cum_w[i + 1] = cum_w[i] + ws[i];
    cum_wv[i + 1] = cum_wv[i] + ws[i] * (ws[i] > 0 ? vs[i] : 0.0);
  }}
  double total = cum_w[K] > 0 ? cum_w[K] : 1.0;
  for (long long j = 0; j < s; ++j) {{
    double t = (j + 0.5) / s;
    long long below = 0;
    if (sorted) {{
      long long lo = 0, hi = K;  /* the first i with cum_w[i + 1] / total >= t */
      while (lo < hi) {{
        long long mid = lo + (hi - lo) / 2;
        if (cum_w[mid + 1] / total < t) lo = mid + 1;
        else hi = mid;
      }}
      below = lo;
    }} else {{
      for (long long i = 0; i < K; ++i) below += cum_w[i + 1] / total < t;
    }}
    long long hi = below < K - 1 ? below : K - 1;
    long long lo = hi - 1 > 0 ? hi - 1 : 0;
    double c_lo = cum_w[lo + 1] / total, c_hi = cum_w[hi + 1] / total;
    double gap = c_hi - c_lo;
    double frac = gap > 0 ? (t - c_lo) / gap : 1.0;
    frac = frac < 0.0 ? 0.0 : (frac > 1.0 ? 1.0 : frac);
    c[j] = hi == 0 ? vs[hi] : vs[lo] + frac * (vs[hi] - vs[lo]);
  }}
  sort_small(c, s);
  for (long long j = 0; j <= s; ++j) edges[j] = -1;
  for (long long it = 0; it < n_iter; ++it) {{
    for (long long j = 0; j + 1 < s; ++j) mids[j] = 0.5 * (c[j] + c[j + 1]);
    e[0] = 0;
    e[s] = n_real;
    for (long long j = 0; j + 1 < s; ++j) {{
      long long cut = 0;
      if (sorted) {{
        cut = count_le(vs, n_real, mids[j]) + (mids[j] >= INFINITY ? K - n_real : 0);
      }} else {{
        for (long long i = 0; i < K; ++i) cut += key[i] <= mids[j];
      }}
      e[j + 1] = cut;
    }}
    int moved = 0;
    for (long long j = 0; j <= s; ++j) {{
      moved |= e[j] != edges[j];
      edges[j] = e[j];
    }}
    if (!moved) break;
    for (long long j = 0; j < s; ++j) {{
      double tot = cum_w[e[j + 1]] - cum_w[e[j]];
      if (tot > 0) c[j] = (cum_wv[e[j + 1]] - cum_wv[e[j]]) / tot;
    }}
    sort_small(c, s);
  }}
}}

/* kmeans_row of m rows. centres: m x s. */
int mmcsa_kmeans_1d(long long m, long long K, long long s, long long n_iter,
                    const double* values, const double* w, double* centres, double* work,
                    long long* iwork) {{
  if (s < 2 || s > 64) return 1;
  for (long long r = 0; r < m; ++r)
    kmeans_row(K, s, n_iter, values + r * K, w + r * K, centres + r * s, work, iwork);
  return 0;
}}

/* Gaussian elimination with partial pivoting of a (p x p, row-major, overwritten) x = b;
   returns 1 if a pivot is zero to rounding (below 1e-12 of the largest entry): LAPACK, with
   other rounding, may find that pivot exactly zero and numpy then takes the least-norm fit,
   which the caller's numpy path reproduces. */
static int solve_small(double* a, double* b, long long p) {{
  double scale = 0.0;
  for (long long i = 0; i < p * p; ++i) scale = fabs(a[i]) > scale ? fabs(a[i]) : scale;
  for (long long k = 0; k < p; ++k) {{
    long long piv = k;
    for (long long i = k + 1; i < p; ++i)
      if (fabs(a[i * p + k]) > fabs(a[piv * p + k])) piv = i;
    if (!(fabs(a[piv * p + k]) > 1e-12 * scale)) return 1;
    if (piv != k) {{
      for (long long j = 0; j < p; ++j) {{
        double t = a[k * p + j]; a[k * p + j] = a[piv * p + j]; a[piv * p + j] = t;
      }}
      double t = b[k]; b[k] = b[piv]; b[piv] = t;
    }}
    for (long long i = k + 1; i < p; ++i) {{
      double f = a[i * p + k] / a[k * p + k];
      for (long long j = k; j < p; ++j) a[i * p + j] -= f * a[k * p + j];
      b[i] -= f * b[k];
    }}
  }}
  for (long long k = p - 1; k >= 0; --k) {{
    double acc = b[k];
    for (long long j = k + 1; j < p; ++j) acc -= a[k * p + j] * b[j];
    b[k] = acc / a[k * p + k];
  }}
  return 0;
}}

/* The weighted normal equations a c = b (p x p, row-major) of the heights h ~ design . c over
   the K points of one row, in point order (h[i] read at h[i * hs]). With assign, only the
   points of cluster `cluster` count, or all of them where `all`. */
static inline __attribute__((always_inline)) void normal_equations_body(
    long long K, const long long p, const double* dr, const double* h, long long hs,
    const double* w, const long long* assign, long long cluster, int all, double* a,
    double* b) {{
  memset(a, 0, sizeof(double) * p * p);
  memset(b, 0, sizeof(double) * p);
  for (long long i = 0; i < K; ++i) {{
    double wi = (assign == 0 || all || assign[i] == cluster) ? w[i] : 0.0;
    if (wi == 0.0) continue;
    const double* di = dr + i * p;
    _Pragma("GCC unroll 8")
    for (long long j = 0; j < p; ++j) {{
      double wd = di[j] * wi;
      _Pragma("GCC unroll 8")
      for (long long l = 0; l < p; ++l) a[j * p + l] += wd * di[l];
      b[j] += wd * h[i * hs];
    }}
  }}
}}

static void normal_equations(long long K, long long p, const double* dr, const double* h,
                             long long hs, const double* w, const long long* assign,
                             long long cluster, int all, double* a, double* b) {{
  if (p == 3) normal_equations_body(K, 3, dr, h, hs, w, assign, cluster, all, a, b);
  else if (p == 2) normal_equations_body(K, 2, dr, h, hs, w, assign, cluster, all, a, b);
  else normal_equations_body(K, p, dr, h, hs, w, assign, cluster, all, a, b);
}}

/* k-planes of one row, as initial._cluster_sheets_batch: points reassigned to the nearest of
   s weighted least-squares fits h ~ design . coef until the assignment is stable. o: the
   clusters ranked by coef[.., 0]; returns 0, 1 (a cluster too small: o = init) or 2 (a
   singular fit: the caller redoes the row). cr: s x p; ar: K. */
static inline __attribute__((always_inline)) long long kplanes_body(
    long long K, const long long p, long long s, long long n_iter, const double* dr,
    const double* hr, const double* wr, const long long* ir, long long* o, double* cr,
    long long* ar) {{
  /* Every cluster's normal equations in one pass over the points (each in point order, as
     s passes would sum them): a branch on the cluster of each point mispredicts. */
  double a[64 * 64], b[64 * 8];
  long long n[64];
  long long status = 0;
  memcpy(ar, ir, sizeof(long long) * K);
  memset(cr, 0, sizeof(double) * s * p);
  for (long long it = 0; it < n_iter && status == 0; ++it) {{
    memset(a, 0, sizeof(double) * s * p * p);
    memset(b, 0, sizeof(double) * s * p);
    memset(n, 0, sizeof(long long) * s);
    for (long long i = 0; i < K; ++i) {{
      const double* di = dr + i * p;
      double* ac = a + ar[i] * p * p;
      double* bc = b + ar[i] * p;
      n[ar[i]] += wr[i] > 0;
      _Pragma("GCC unroll 8")
      for (long long j = 0; j < p; ++j) {{
        double wd = wr[i] * di[j];
        _Pragma("GCC unroll 8")
        for (long long l = 0; l < p; ++l) ac[j * p + l] += wd * di[l];
        bc[j] += wd * hr[i];
      }}
    }}
    for (long long c = 0; c < s; ++c)
      if (n[c] < p) status = 1;
    if (status) break;
    for (long long c = 0; c < s && status == 0; ++c) {{
      if (solve_small(a + c * p * p, b + c * p, p)) status = 2;
      else memcpy(cr + c * p, b + c * p, sizeof(double) * p);
    }}
    if (status) break;
    int same = 1;
    for (long long i = 0; i < K; ++i) {{  /* the new assignment in o; o is ranked last */
      const double* di = dr + i * p;
      long long best = 0;
      double best_r = INFINITY;
      for (long long c = 0; c < s; ++c) {{
        double fit = 0.0;
        _Pragma("GCC unroll 8")
        for (long long j = 0; j < p; ++j) fit += di[j] * cr[c * p + j];
        double res = fabs(hr[i] - fit);
        if (res < best_r) {{ best_r = res; best = c; }}
      }}
      o[i] = best;
      if (best != ar[i] && wr[i] != 0) same = 0;
    }}
    if (same) break;
    memcpy(ar, o, sizeof(long long) * K);
  }}
  if (status == 1) {{
    memcpy(o, ir, sizeof(long long) * K);
    return status;
  }}
  long long order[64], rank[64];
  double k0[64];
  for (long long c = 0; c < s; ++c) {{ order[c] = c; k0[c] = cr[c * p]; }}
  for (long long i = 1; i < s; ++i) {{
    long long v = order[i], j = i - 1;
    while (j >= 0 && k0[order[j]] > k0[v]) {{ order[j + 1] = order[j]; --j; }}
    order[j + 1] = v;
  }}
  for (long long c = 0; c < s; ++c) rank[order[c]] = c;
  for (long long i = 0; i < K; ++i) o[i] = rank[ar[i]];
  return status;
}}

/* kplanes_body with the design's width a constant for planes and lines, so that the compiler
   unrolls its loops (the same operations in the same order: the same bits). */
static long long kplanes_row(long long K, long long p, long long s, long long n_iter,
                             const double* dr, const double* hr, const double* wr,
                             const long long* ir, long long* o, double* cr, long long* ar) {{
  if (p == 3) return kplanes_body(K, 3, s, n_iter, dr, hr, wr, ir, o, cr, ar);
  if (p == 2) return kplanes_body(K, 2, s, n_iter, dr, hr, wr, ir, o, cr, ar);
  return kplanes_body(K, p, s, n_iter, dr, hr, wr, ir, o, cr, ar);
}}

/* kplanes_row of m rows: out and assign m x K, coef m x s x p, status m. */
int mmcsa_kplanes(long long m, long long K, long long p, long long s, long long n_iter,
                  const double* design, const double* heights, const double* w,
                  const long long* init, long long* out, double* coef, long long* status,
                  long long* assign) {{
  if (p > 8 || s > 64) return 1;
  for (long long r = 0; r < m; ++r)
    status[r] = kplanes_row(K, p, s, n_iter, design + r * K * p, heights + r * K, w + r * K,
                            init + r * K, out + r * K, coef + r * s * p, assign + r * K);
  return 0;
}}

/* The normalised neighbourhoods of local.stage._prepare_padded, one pass over each row
   instead of numpy's dozen over the chunk (each a temporary of the chunk's size): rel = P_i -
   X on the row's first count[j] points (0 on the padding), L = the largest |rel| (NaN if any
   is: numpy's max) or scales[j] where scales is given, w = the weights on the points, divided
   by their running sum in point order where it is > 0, q = rel / L where L > 0. The sums
   are numpy's: |rel|^2 left to right, the weights' from the first point on. */
int mmcsa_prepare(long long m, long long K, long long dim, const long long* count,
                  const double* points, const double* refs, const double* weights,
                  const double* scales, double* q, double* w, double* length) {{
  for (long long j = 0; j < m; ++j) {{
    const double* pj = points + j * K * dim;
    const double* rj = refs + j * dim;
    const double* wj = weights + j * K;
    double* qj = q + j * K * dim;
    double* wo = w + j * K;
    long long n = count[j] < K ? count[j] : K;
    double big = 0.0;
    for (long long i = 0; i < K; ++i) {{
      double d2 = 0.0;
      for (long long t = 0; t < dim; ++t) {{
        double r = i < n ? pj[i * dim + t] - rj[t] : 0.0;
        qj[i * dim + t] = r;
        d2 = t == 0 ? r * r : d2 + r * r;
      }}
      double d = sqrt(d2);
      if (isnan(d) || d > big) big = isnan(big) ? big : d;
    }}
    double L = scales ? scales[j] : big;
    length[j] = L;
    double sum = 0.0;
    for (long long i = 0; i < K; ++i) {{
      wo[i] = i < n ? wj[i] : 0.0;
      sum = i == 0 ? wo[i] : sum + wo[i];
    }}
    if (sum > 0)
      for (long long i = 0; i < K; ++i) wo[i] = wo[i] / sum;
    if (L > 0)
      for (long long i = 0; i < K * dim; ++i) qj[i] = qj[i] / L;
  }}
  return 0;
}}

/* The weights of each sheet's own points: wz[j, i, c] = w[j, i] where assign[j, i] == c,
   else 0 (the refit's weights; -1 assigns nothing). */
int mmcsa_sheet_weights(long long n, long long s, const long long* assign, const double* w,
                        double* wz) {{
  for (long long i = 0; i < n; ++i) {{
    double* out = wz + i * s;
    for (long long c = 0; c < s; ++c) out[c] = 0.0;
    if (assign[i] >= 0 && assign[i] < s) out[assign[i]] = w[i];
  }}
  return 0;
}}

/* initial.nearest_column of one point: the index of the smallest |r[c]| of s, the first of
   ties, the first NaN. Branch-free: on a wall which sheet is nearer is a coin flip, and a
   branch on it mispredicts half the time. */
static inline long long nearest_abs(const double* r, long long s) {{
  long long best = 0;
  double best_r = fabs(r[0]);
  for (long long c = 1; c < s; ++c) {{
    double col = fabs(r[c]);
    long long better = (col < best_r) | (isnan(col) & !isnan(best_r));
    best += better * (c - best);
    best_r = better ? col : best_r;
  }}
  return best;
}}

/* One row of mmcsa_linear_split (d = p: the width of the design), always inlined so that
   the loops over d unroll where d is a constant. */
static inline __attribute__((always_inline)) void split_row(
    long long K, const long long d, long long s, long long n_kmeans, long long n_kplanes,
    const double* qj, const double* wr, const double* rj, const double* frame, double* qo,
    double* dr, long long* out, long long* status, double* work, long long* iwork) {{
  double a[64], b[8], centres[64];
  const long long p = d;
  double* values = work + 5 * K + 2;  /* after kmeans_row's 5 K + 2 */
  double* coef = values + 2 * K;  /* values, then the residuals */
  long long* init = iwork + 2 * K + 2 * (s + 1);
  long long* ar = init + K;
  for (long long i = 0; i < K; ++i) {{
    _Pragma("GCC unroll 8")
    for (long long t = 0; t < d; ++t) {{
      double acc = 0.0;
      _Pragma("GCC unroll 8")
      for (long long u = 0; u < d; ++u) acc += qj[i * d + u] * rj[t * d + u];
      qo[i * d + t] = acc;
    }}
    dr[i * p] = 1.0;
    _Pragma("GCC unroll 8")
    for (long long t = 0; t + 1 < d; ++t) {{
      double acc = 0.0;
      _Pragma("GCC unroll 8")
      for (long long u = 0; u < d; ++u) acc += qo[i * d + u] * frame[t * d + u];
      dr[i * p + 1 + t] = acc;
    }}
  }}
  normal_equations_body(K, p, dr, qo + d - 1, d, wr, 0, 0, 1, a, b);
  if (solve_small(a, b, p)) {{
    *status = 3;
    return;
  }}
  double* resid = values + K;
  for (long long i = 0; i < K; ++i) {{
    double fit = 0.0;
    _Pragma("GCC unroll 8")
    for (long long j = 0; j < p; ++j) fit += dr[i * p + j] * b[j];
    resid[i] = qo[i * d + d - 1] - fit;
    values[i] = wr[i] > 0 ? resid[i] : 0.0;
  }}
  kmeans_row(K, s, n_kmeans, values, wr, centres, work, iwork);
  for (long long i = 0; i < K; ++i) {{
    /* nearest_column of (resid - centre), of every point (the padding's is its own) */
    double off[64];
    for (long long c = 0; c < s; ++c) off[c] = resid[i] - centres[c];
    init[i] = nearest_abs(off, s);
  }}
  double* heights = values;  /* the values are not needed any more */
  for (long long i = 0; i < K; ++i) heights[i] = qo[i * d + d - 1];
  *status = kplanes_body(K, p, s, n_kplanes, dr, heights, wr, init, out, coef, ar);
}}

/* The sheet split of the batched "cluster" guess (initial.initial_guesses), row by row: the
   rotated points qr = q rot^T, the design [1, c] of the tangent coordinates c = qr frame^T
   (frame: d - 1 rows of d), the plane fit of the heights qr[.., d - 1] over all weighted
   points, the 1-D k-means of its residuals, each point to its nearest centre (the first of
   ties), then the k-planes refinement. qr: m x K x d, design: m x K x d, assign: m x K.
   status: as kplanes_row, or 3 where the plane fit of all points is singular; the caller
   redoes a row of status 2 or 3 with numpy. work: 7 K + 2 + s d doubles, iwork: 4 K +
   2 (s + 1). */
int mmcsa_linear_split(long long m, long long K, long long d, long long s, long long n_kmeans,
                       long long n_kplanes, const double* q, const double* w,
                       const double* rot, const double* frame, double* qr, double* design,
                       long long* assign, long long* status, double* work,
                       long long* iwork) {{
  if (d < 2 || d > 8 || s < 2 || s > 64) return 1;
  for (long long r = 0; r < m; ++r) {{
    const double* qj = q + r * K * d;
    const double* wr = w + r * K;
    const double* rj = rot + r * d * d;
    double* qo = qr + r * K * d;
    double* dr = design + r * K * d;
    if (d == 3)
      split_row(K, 3, s, n_kmeans, n_kplanes, qj, wr, rj, frame, qo, dr, assign + r * K,
                status + r, work, iwork);
    else if (d == 2)
      split_row(K, 2, s, n_kmeans, n_kplanes, qj, wr, rj, frame, qo, dr, assign + r * K,
                status + r, work, iwork);
    else
      split_row(K, d, s, n_kmeans, n_kplanes, qj, wr, rj, frame, qo, dr, assign + r * K,
                status + r, work, iwork);
  }}
  return 0;
}}

int {res}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

/* The S residuals r of the point qi under the model xj, Lj (the model's residual kernel; its
   work arrays are on the stack and need no initialising). */
static inline int residuals_at(const double* xj, const double* qi, const double* Lj,
                               double* r) {{
  const casadi_real* arg[SZ_ARG];
  casadi_real* res[SZ_RES];
  casadi_int iw[SZ_IW];
  casadi_real work[SZ_W];
  arg[0] = xj;
  arg[1] = qi;
  arg[2] = Lj;
  res[0] = r;
  return {res}(arg, res, iw, work, 0);
}}

/* Residuals of every point of every model, rows in model order. */
int {res}_eval(long long m, const long long* lo, const long long* hi, const double* x,
               const double* q, const double* L, double* out) {{
  long long row = 0;
  for (long long j = 0; j < m; ++j)
    for (long long i = lo[j]; i < hi[j]; ++i, ++row) {{
      int status = residuals_at(x + j * NV, q + i * D, L + j, out + row * S);
      if (status) return status;
    }}
  return 0;
}}

/* The nearest sheet of every point (initial.nearest_column of its residuals: the first of
   ties, the first NaN) into a padded m x K table, -1 past each row's points. */
int {res}_nearest(long long m, const long long* lo, const long long* hi, const double* x,
                  const double* q, const double* L, long long K, long long* assign) {{
  double r[S];
  for (long long j = 0; j < m; ++j) {{
    long long* aj = assign + j * K;
    long long n = hi[j] - lo[j];
    for (long long i = 0; i < n; ++i) {{
      int status = residuals_at(x + j * NV, q + (lo[j] + i) * D, L + j, r);
      if (status) return status;
      aj[i] = nearest_abs(r, S);
    }}
    for (long long i = n; i < K; ++i) aj[i] = -1;
  }}
  return 0;
}}

/* How many weighted points of each model are nearest to each sheet (local.stage._thin_sheets):
   a point counts for every sheet whose |residual| is within tol of its smallest (NaN, as
   numpy's minimum, counts for none); live[j] = whether model j has a weighted point. */
int {res}_sheet_counts(long long m, const long long* lo, const long long* hi,
                       const double* x, const double* q, const double* L, const double* w,
                       double tol, long long* counts, long long* live) {{
  double r[S];
  for (long long j = 0; j < m; ++j) {{
    long long* cj = counts + j * S;
    for (long long c = 0; c < S; ++c) cj[c] = 0;
    live[j] = 0;
    for (long long i = lo[j]; i < hi[j]; ++i) {{
      if (!(w[i] > 0)) continue;
      live[j] = 1;
      int status = residuals_at(x + j * NV, q + i * D, L + j, r);
      if (status) return status;
      double low = fabs(r[0]);
      for (long long c = 1; c < S; ++c) {{
        double a = fabs(r[c]);
        low = (isnan(low) || isnan(a)) ? NAN : (a < low ? a : low);
      }}
      double cut = low + tol;
      for (long long c = 0; c < S; ++c) cj[c] += fabs(r[c]) <= cut;
    }}
  }}
  return 0;
}}

int {graph}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

/* The per-sheet least squares of the batched "cluster" guess (initial.initial_guesses) of a
   model linear in its parameters, row by row. Sheet l's points are those of cluster order[l]
   (all points where that cluster has no weight). The plane fit h ~ design . c of the
   anchored sheet's points gives n = e_d - sum_t c[1 + t] frame_e[t] and xi (normalised by
   |n|); then each sheet's graph g_l(c; theta) = g_l(c; 0) + J_l theta is fitted to its
   points by ridge-regularised Gauss-Newton steps from theta = 0 (initial._ridge_solve), with
   J_l = -dr_l/dtheta_l from the graph kernel. design, q: m x K x D (q rotated, normalised),
   w, assign: m x K, start/stop: the S parameter slices of x. x: m x NV (out). status: 0, or 1
   where a fit is singular (the caller redoes the row with numpy). */
int {res}_linear_fit(long long m, long long K, const long long* order, long long anchor,
                     const long long* start, const long long* stop, const double* frame_e,
                     const double* design, const double* q, const double* w,
                     const long long* assign, const double* L, double ridge, long long n_iter,
                     double* x, long long* status) {{
  const casadi_real* arg[SZ_ARG];
  casadi_real* res[SZ_RES];
  casadi_int iw[SZ_IW];
  casadi_real work[SZ_W];
  casadi_real frame[NFRAME];
  double r0[S], dr[NV], wsum[S], g[S * 72], a[64], plain[64], rhs[8], theta[8], n[D];
  int empty[S];
  long long off[S];
  for (long long l = 0; l < S; ++l) {{
    if (stop[l] - start[l] > 8) return 1;
    off[l] = l == 0 ? 0 : off[l - 1] + (stop[l - 1] - start[l - 1]);
  }}
  for (long long j = 0; j < m; ++j) {{
    const double* dj = design + j * K * D;
    const double* qj = q + j * K * D;
    const double* wj = w + j * K;
    const long long* aj = assign + j * K;
    double* xj = x + j * NV;
    status[j] = 0;
    for (long long c = 0; c < S; ++c) wsum[c] = 0.0;
    for (long long i = 0; i < K; ++i) wsum[aj[i]] += wj[i];
    for (long long c = 0; c < S; ++c) empty[c] = !(wsum[c] > 0);
    long long ca = order[anchor];
    normal_equations(K, D, dj, qj + D - 1, D, wj, aj, ca, empty[ca], a, rhs);
    if (solve_small(a, rhs, D)) {{
      status[j] = 1;
      continue;
    }}
    double norm2 = 0.0;
    for (long long u = 0; u < D; ++u) {{
      double acc = rhs[1] * frame_e[u];
      for (long long t = 1; t + 1 < D; ++t) acc += rhs[1 + t] * frame_e[t * D + u];
      n[u] = (u == D - 1 ? 1.0 : 0.0) - acc;
      norm2 += n[u] * n[u];
    }}
    double norm = sqrt(norm2);
    memset(xj, 0, sizeof(double) * NV);
    for (long long u = 0; u < D; ++u) xj[u] = n[u] / norm;
    xj[D] = rhs[0] / norm;
    arg[0] = xj;
    res[0] = frame;
    int code = {frame}(arg, res, iw, work, 0);
    if (code) return code;
    memset(g, 0, sizeof(double) * S * 72);
    arg[2] = L + j;
    arg[3] = frame;
    for (long long i = 0; i < K; ++i) {{
      if (wj[i] == 0.0) continue;
      arg[1] = qj + i * D;
      res[0] = r0;
      res[1] = dr;
      code = {graph}(arg, res, iw, work, 0);
      if (code) return code;
      for (long long l = 0; l < S; ++l) {{
        long long p = stop[l] - start[l];
        if (p == 0 || !(aj[i] == order[l] || empty[order[l]])) continue;
        const double* jl = dr + off[l];
        double* gl = g + l * 72;
        for (long long t = 0; t < p; ++t) {{
          double at = -jl[t] * wj[i];
          for (long long u = 0; u < p; ++u) gl[t * (p + 1) + u] += at * -jl[u];
          gl[t * (p + 1) + p] += at * r0[l];
        }}
      }}
    }}
    for (long long l = 0; l < S && status[j] == 0; ++l) {{
      long long p = stop[l] - start[l];
      if (p == 0) continue;
      const double* gl = g + l * 72;
      for (long long t = 0; t < p; ++t) {{
        theta[t] = 0.0;
        for (long long u = 0; u < p; ++u) {{
          double v = gl[t * (p + 1) + u] + (t == u ? ridge : 0.0);
          plain[t * p + u] = v - (t == u ? ridge : 0.0);
        }}
      }}
      for (long long it = 0; it < n_iter; ++it) {{
        double big = 0.0;
        for (long long t = 0; t < p; ++t) {{
          double acc = theta[0] * plain[t * p];
          for (long long u = 1; u < p; ++u) acc += theta[u] * plain[t * p + u];
          rhs[t] = gl[t * (p + 1) + p] - acc;
          for (long long u = 0; u < p; ++u)
            a[t * p + u] = gl[t * (p + 1) + u] + (t == u ? ridge : 0.0);
        }}
        if (solve_small(a, rhs, p)) {{
          status[j] = 1;
          break;
        }}
        for (long long t = 0; t < p; ++t) {{
          theta[t] += rhs[t];
          big = fabs(rhs[t]) > big ? fabs(rhs[t]) : big;
        }}
        if (big < 1e-12) break;
      }}
      for (long long t = 0; t < p; ++t) xj[start[l] + t] = theta[t];
    }}
  }}
  return 0;
}}
"""

_DRIVER_OBJECTIVE = r"""
int {f}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int {acc}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int {finish}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

int {f}_sum(long long m, const long long* lo, const long long* hi, const double* x,
            const double* q, const double* w, const double* L, double* out) {{
  return sum_kernel({f}, {nw}, {nh}, 0, m, lo, hi, x, q, w, L, out);
}}

int {fgh}_sum(long long m, const long long* lo, const long long* hi, const double* x,
              const double* q, const double* w, const double* L, double* out) {{
  return sum_moments({acc}, {finish}, {nw}, {nacc}, {nh}, m, lo, hi, x, q, w, L, out);
}}
"""


_DRIVER_MOMENTS = r"""
int {acc}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int {f}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int {fgh}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

int {acc}_sum(long long m, const long long* lo, const long long* hi, const double* q,
              const double* w, double* out) {{
  return sum_points({acc}, {nw}, {nmom}, m, lo, hi, q, w, out);
}}

int {f}_eval(long long m, const double* x, const double* L, const double* M, double* out) {{
  static const long long offsets[2] = {{0, 1}};
  return per_model({f}, {nmom}, 2, 2, offsets, m, x, L, M, out);
}}

int {fgh}_eval(long long m, const double* x, const double* L, const double* M, double* out) {{
  static const long long offsets[4] = {{0, 1, 1 + NV, 1 + NV + {nh}}};
  return per_model({fgh}, {nmom}, 2 + NV + {nh}, 4, offsets, m, x, L, M, out);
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
        frame=defs.frame.name(),
        graph=defs.graph.name(),
        nframe=defs.frame.numel_out(0),
        nacc_max=max(o.acc.numel_out(0) for o in defs.objectives.values()),
        nmom_max=max([1, *(mom.n_moments for mom in defs.moments.values())]),
        sz_arg=max(max(fn.sz_arg() for fn in fns), 5),
        sz_res=max(max(fn.sz_res() for fn in fns), 4),
        sz_iw=max(max(fn.sz_iw() for fn in fns), 1),
        sz_w=max(max(fn.sz_w() for fn in fns), 1),
        nout_max=max(1 + nv + len(o.rows) for o in defs.objectives.values()),
    )
    for obj in defs.objectives.values():
        text += _DRIVER_OBJECTIVE.format(
            f=obj.value.name(),
            fgh=obj.derivatives.name(),
            acc=obj.acc.name(),
            finish=obj.finish.name(),
            nw=obj.n_weights,
            nh=len(obj.rows),
            nacc=obj.acc.numel_out(0),
        )
    for name, mom in defs.moments.items():
        text += _DRIVER_MOMENTS.format(
            acc=mom.acc.name(),
            f=mom.value.name(),
            fgh=mom.derivatives.name(),
            nw=defs.objectives[name].n_weights,
            nmom=mom.n_moments,
            nh=len(defs.objectives[name].rows),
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


def _build(defs: _KernelDefs, driver: str, compiler: list[str], build: Path, out: Path) -> None:
    """Generate and compile the library into ``out`` inside the temporary folder ``build``."""
    gen = ca.CodeGenerator("kernels.c", {"with_header": False})
    for fn in defs.functions():
        gen.add(fn)
    # CasADi differentiates the value kernel through the NLP oracle when it
    # builds IPOPT's auxiliary functions; its Jacobian makes that possible.
    gen.add(defs.objectives["product"].value.jacobian())
    gen.generate(str(build) + os.sep)
    (build / "driver.c").write_text(driver)
    _run_compiler(
        [*compiler, *COMPILE_FLAGS, "kernels.c", "driver.c", "-o", out.name, "-lm"], build
    )


def _loads(library: Path, symbol: str) -> bool:
    """Whether a verified library loads and has the driver's entry points."""
    try:
        return hasattr(ctypes.CDLL(str(library)), symbol)
    except OSError:
        return False


def check_cache() -> Path:
    """The cache folder, created private (mode 700) if missing; refused if others can write it.

    Raises
    ------
    mmcsa_sym.kernel_cache.CacheFolderError
        One line naming ``MMCSA_SYM_CACHE`` (an :class:`~mmcsa_sym.errors.InputError`).
    """
    folder = cache_dir()
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    kernel_cache.check_folder(folder, CACHE_ENV)
    return folder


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
    stem = f"{_safe(model.spec.name)}-{key[:24]}"
    meta = {
        "key": key,
        "casadi": ca.__version__,
        "compiler": _compiler_id(compiler),
        "flags": " ".join(COMPILE_FLAGS),
    }
    symbol = defs.residuals.name() + "_eval"
    try:
        check_cache()
    except OSError as exc:  # cannot be created: interpreted, as without a compiler
        _warn_once(
            f"mmcsa_sym: kernel cache {folder} unusable ({exc}); "
            "using interpreted CasADi evaluation (slower, same results)"
        )
        return None, False
    # Only a verified library reaches dlopen: a damaged one is rebuilt.
    found, problem = kernel_cache.inspect_entry(folder, stem, meta)
    if found is not None:
        if _loads(found, symbol):
            return found, False
        problem = "does not load"
    try:
        target, built = kernel_cache.build_entry(
            folder,
            stem,
            meta,
            lambda work, out: _build(defs, driver, compiler, work, out),
            usable=lambda path: _loads(path, symbol),
        )
        if not _loads(target, symbol):
            raise OSError(f"{target.name} was rebuilt but does not load")
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        damaged = f"cached library {problem}, " if problem else ""
        _warn_once(
            f"mmcsa_sym: compiling the kernels of model '{model.spec.name}' in {folder} "
            f"failed ({damaged}{exc}); using interpreted CasADi evaluation (slower, same results)"
        )
        return None, False
    if problem is not None and built:
        warnings.warn(
            f"mmcsa_sym: cached kernels {folder / (stem + _SUFFIX)}: {problem}; rebuilt",
            CacheWarning,
            stacklevel=2,
        )
    return target, built


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)[:40] or "model"


# ---------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------

_ARGTYPES_SUM = [ctypes.c_longlong] + [ctypes.c_void_p] * 7
_ARGTYPES_EVAL = [ctypes.c_longlong] + [ctypes.c_void_p] * 6
_ARGTYPES_MOMENTS = [ctypes.c_longlong] + [ctypes.c_void_p] * 5
_ARGTYPES_RHO = [ctypes.c_longlong] * 3 + [ctypes.c_void_p] * 4
_ARGTYPES_GAUSS = [ctypes.c_longlong] * 3 + [ctypes.c_void_p] * 8
_ARGTYPES_CHOLESKY = [ctypes.c_longlong] * 2 + [ctypes.c_void_p] * 2 + [ctypes.c_double] + \
    [ctypes.c_void_p] * 3
_ARGTYPES_COV = [ctypes.c_longlong] * 3 + [ctypes.c_void_p] * 4
_ARGTYPES_GRAM = [ctypes.c_longlong] * 4 + [ctypes.c_void_p] * 4
_ARGTYPES_POWER = [ctypes.c_longlong] * 4 + [ctypes.c_void_p] * 5
_ARGTYPES_KMEANS = [ctypes.c_longlong] * 4 + [ctypes.c_void_p] * 5
_ARGTYPES_KPLANES = [ctypes.c_longlong] * 5 + [ctypes.c_void_p] * 8
_ARGTYPES_SPLIT = [ctypes.c_longlong] * 6 + [ctypes.c_void_p] * 10
_ARGTYPES_LINEAR_FIT = [ctypes.c_longlong] * 2 + [ctypes.c_void_p] + [ctypes.c_longlong] + \
    [ctypes.c_void_p] * 8 + [ctypes.c_double, ctypes.c_longlong] + [ctypes.c_void_p] * 2
_ARGTYPES_PER_MODEL = [ctypes.c_longlong] + [ctypes.c_void_p] * 4
_ARGTYPES_NEAREST = [ctypes.c_longlong] + [ctypes.c_void_p] * 5 + [ctypes.c_longlong,
                                                               ctypes.c_void_p]
_ARGTYPES_SHEET_WEIGHTS = [ctypes.c_longlong] * 2 + [ctypes.c_void_p] * 3
_ARGTYPES_PREPARE = [ctypes.c_longlong] * 3 + [ctypes.c_void_p] * 8
_ARGTYPES_CENTRED = [ctypes.c_longlong] * 3 + [ctypes.c_void_p] * 4
_ARGTYPES_SHEET_COUNTS = [ctypes.c_longlong] + [ctypes.c_void_p] * 6 + [ctypes.c_double] + \
    [ctypes.c_void_p] * 2
#: The C loops of the library that are not kernels of the model: key, symbol, argument types.
_LOOPS = {
    "rho": ("mmcsa_half_mean_distance", _ARGTYPES_RHO),
    "gauss": ("mmcsa_gauss_weights", _ARGTYPES_GAUSS),
    "cholesky": ("mmcsa_cholesky_solve", _ARGTYPES_CHOLESKY),
    "cov": ("mmcsa_weighted_cov", _ARGTYPES_COV),
    "gram": ("mmcsa_gram", _ARGTYPES_GRAM),
    "power": ("mmcsa_power_sums", _ARGTYPES_POWER),
    "kmeans": ("mmcsa_kmeans_1d", _ARGTYPES_KMEANS),
    "kplanes": ("mmcsa_kplanes", _ARGTYPES_KPLANES),
    "split": ("mmcsa_linear_split", _ARGTYPES_SPLIT),
    "sheet_weights": ("mmcsa_sheet_weights", _ARGTYPES_SHEET_WEIGHTS),
    "prepare": ("mmcsa_prepare", _ARGTYPES_PREPARE),
    "centred": ("mmcsa_centred_cov", _ARGTYPES_CENTRED),
}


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
            cfn = getattr(lib, self.defs.residuals.name() + "_nearest")
            cfn.argtypes, cfn.restype = _ARGTYPES_NEAREST, ctypes.c_int
            self._c["nearest", False] = cfn
            cfn = getattr(lib, self.defs.residuals.name() + "_sheet_counts")
            cfn.argtypes, cfn.restype = _ARGTYPES_SHEET_COUNTS, ctypes.c_int
            self._c["sheet_counts", False] = cfn
            cfn = getattr(lib, self.defs.residuals.name() + "_linear_fit")
            cfn.argtypes, cfn.restype = _ARGTYPES_LINEAR_FIT, ctypes.c_int
            self._c["linear_fit", False] = cfn
            for key, (symbol, argtypes) in _LOOPS.items():
                cfn = getattr(lib, symbol)
                cfn.argtypes, cfn.restype = argtypes, ctypes.c_int
                self._c[key, False] = cfn
            for name, mom in self.defs.moments.items():
                cfn = getattr(lib, mom.acc.name() + "_sum")
                cfn.argtypes, cfn.restype = _ARGTYPES_MOMENTS, ctypes.c_int
                self._c[name, "moments"] = cfn
                for full, fn in ((False, mom.value), (True, mom.derivatives)):
                    cfn = getattr(lib, fn.name() + "_eval")
                    cfn.argtypes, cfn.restype = _ARGTYPES_PER_MODEL, ctypes.c_int
                    self._c[name, "moments", full] = cfn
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
            _raise_on(status)
            return out
        owner = np.repeat(np.arange(len(lo)), hi - lo)
        fn = self._map("residuals", len(idx), self.defs.residuals)
        return np.asarray(fn(x[owner].T, q[idx].T, length[owner][None, :])).T.copy()

    def prepare(self, points: np.ndarray, references: np.ndarray, weights: np.ndarray,
                count: np.ndarray, scales: np.ndarray | None = None) -> tuple | None:
        """The normalised, zero-padded neighbourhoods of m rows in C, or None.

        Parameters
        ----------
        points : (m, K, dim) float
            Row j holds its first ``count[j]`` points (the rest is ignored).
        references : (m, dim) float
        weights : (m, K) float
        count : (m,) int
        scales : (m,) float, optional
            The lengths L; default the largest distance of a row's points to its reference.

        Returns
        -------
        q : (m, K, dim) float
            ``(P_i - X) / L`` (``P_i - X`` where L is not > 0), 0 on the padding.
        w : (m, K) float
            The weights divided by their sum where it is > 0, 0 on the padding.
        length : (m,) float
        """
        if self._lib is None:
            return None
        points, references, weights = (np.ascontiguousarray(a, dtype=float)
                                       for a in (points, references, weights))  # fmt: skip
        count = np.ascontiguousarray(count, dtype=np.int64)
        m, size, dim = points.shape
        if references.shape != (m, dim) or weights.shape != (m, size):
            raise ValueError(f"prepare: references must be ({m}, {dim}) and weights "
                             f"({m}, {size})")  # fmt: skip
        _check_counts(count, m, size, "prepare")
        if scales is not None:
            scales = np.ascontiguousarray(scales, dtype=float)
        q = np.empty((m, size, dim))
        w = np.empty((m, size))
        length = np.empty(m)
        _raise_on(self._c["prepare", False](
            m, size, dim, count.ctypes.data, points.ctypes.data, references.ctypes.data,
            weights.ctypes.data, None if scales is None else scales.ctypes.data, q.ctypes.data,
            w.ctypes.data, length.ctypes.data,
        ))  # fmt: skip
        return q, w, length

    def nearest_sheets(self, lo, hi, x, q, length, size: int) -> np.ndarray:
        """The nearest sheet of every point, laid out padded.

        Parameters
        ----------
        lo, hi : (m,) int
            Model j owns the points ``q[lo[j]:hi[j]]``; ``hi - lo <= size``.
        x : (m, n_var) float
        q : (N, d) float
        length : (m,) float
        size : int

        Returns
        -------
        (m, size) int
            :func:`mmcsa_sym.initial.nearest_column` of the residuals of model j's i-th point
            at ``[j, i]`` (the first of ties, the first NaN); -1 past its points.
        """
        lo, hi, x, q, length = _contiguous(lo, hi, x, q, length)
        m = len(lo)
        if np.any(hi - lo > size):
            raise ValueError(f"nearest_sheets: a model has more than size={size} points")
        out = np.full((m, size), -1, dtype=np.int64)
        if m == 0 or size == 0:
            return out
        if self._lib is not None:
            args = (lo, hi, x, q, length)
            _raise_on(self._c["nearest", False](m, *(a.ctypes.data for a in args), size,
                                                out.ctypes.data))  # fmt: skip
            return out
        from mmcsa_sym.initial import nearest_column  # initial imports this module

        mask = np.arange(size)[None, :] < (hi - lo)[:, None]
        out[mask] = nearest_column(self.residuals(lo, hi, x, q, length))
        return out

    def sheet_counts(self, lo, hi, x, q, w, length, tol: float) -> tuple[np.ndarray, np.ndarray]:
        """The weighted points nearest to each sheet, per model.

        Parameters
        ----------
        lo, hi : (m,) int
            Model j owns the points ``q[lo[j]:hi[j]]`` and weights ``w[lo[j]:hi[j]]``.
        x : (m, n_var) float
        q : (N, d) float
        w : (N,) float
        length : (m,) float
        tol : float
            Residual magnitudes within ``tol`` of a point's smallest are ties: the point
            counts for each of those sheets (a NaN residual: for none).

        Returns
        -------
        counts : (m, s) int
        live : (m,) bool
            Whether the model has a point of positive weight.
        """
        lo, hi, x, q, w, length = _contiguous(lo, hi, x, q, w, length)
        m, s = len(lo), self.model.s
        if self._lib is None:
            r = np.abs(self.residuals(lo, hi, x, q, length))
            owner = np.repeat(np.arange(m), hi - lo)
            weighted = w[_ranges(lo, hi)] > 0
            low = functools.reduce(np.minimum, r.T)  # columnwise: .min(axis=1) is 5x slower
            near = (r <= (low + tol)[:, None]) & weighted[:, None]
            counts = np.stack([np.bincount(owner[near[:, c]], minlength=m) for c in range(s)],
                              axis=1).reshape(m, s)  # fmt: skip
            return counts, np.bincount(owner[weighted], minlength=m) > 0
        counts = np.zeros((m, s), dtype=np.int64)
        live = np.zeros(m, dtype=np.int64)
        if m:
            args = (lo, hi, x, q, length, w)
            _raise_on(self._c["sheet_counts", False](m, *(a.ctypes.data for a in args),
                                                     float(tol), counts.ctypes.data,
                                                     live.ctypes.data))  # fmt: skip
        return counts, live.astype(bool)

    def sheet_weights(self, assign: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Each sheet's weights of its own points.

        Parameters
        ----------
        assign : (m, K) int
            The sheet of each point, -1 for none.
        w : (m, K) float

        Returns
        -------
        (m, K, s) float
            ``w`` where ``assign`` is the sheet, else 0.
        """
        s = self.model.s
        if self._lib is None:
            return np.where(assign[:, :, None] == np.arange(s), w[:, :, None], 0.0)
        assign = np.ascontiguousarray(assign, dtype=np.int64)
        w = np.ascontiguousarray(w, dtype=float)
        if assign.shape != w.shape:
            raise ValueError(f"sheet_weights: assign {assign.shape} and w {w.shape} differ")
        out = np.empty((*w.shape, s))
        _raise_on(self._c["sheet_weights", False](w.size, s, assign.ctypes.data, w.ctypes.data,
                                                  out.ctypes.data))  # fmt: skip
        return out

    def half_mean_distance(self, points: np.ndarray, count: np.ndarray) -> np.ndarray | None:
        """Half the mean pairwise distance of m zero-padded point sets (rho of (4)), in C.

        Parameters
        ----------
        points : (m, K, dim) float
            Set j holds its first ``count[j]`` rows.
        count : (m,) int

        Returns
        -------
        (m,) float or None
            0 below two points; None without the compiled library (the caller
            then takes :func:`mmcsa_sym.neighbourhoods.padded_rho`).
        """
        if self._lib is None:
            return None
        points = np.ascontiguousarray(points, dtype=float)
        count = np.ascontiguousarray(count, dtype=np.int64)
        m, size, dim = points.shape
        _check_counts(count, m, size, "half_mean_distance")
        out = np.zeros(m)
        if not (m and size):
            return out

        def rows(lo: int, hi: int) -> None:
            soa = np.empty(size * dim)
            self._c["rho", False](hi - lo, size, dim, count[lo:].ctypes.data,
                                  points[lo:].ctypes.data, out[lo:].ctypes.data,
                                  soa.ctypes.data)  # fmt: skip

        # O(K^2) per set: the fit's threads share the sets (ctypes releases the GIL), each
        # set summed by the same loop wherever it runs.
        map_rows(rows, m)
        return out

    def gauss_weights(self, points: np.ndarray, centers: np.ndarray, count: np.ndarray,
                      rho: np.ndarray, normals: np.ndarray | None = None,
                      scale: np.ndarray | None = None) -> np.ndarray | None:  # fmt: skip
        """:func:`~mmcsa_sym.neighbourhoods.padded_weights` ("gauss") in C, or None.

        Parameters
        ----------
        points : (m, K, dim) float
            Row j holds its first ``count[j]`` points.
        centers : (m, dim) float
        count : (m,) int
        rho : (m,) float
        normals : (m, dim) float, optional
            Weights of the distance in the tangent plane (rows not finite: the 3-D distance).
        scale : (m,) float, optional
            The points are ``points[j] * scale[j]`` (normalised neighbourhoods).

        Returns
        -------
        (m, K) float or None
            The same weights to rounding (the C library's exp, not numpy's); None without
            the compiled library.
        """
        if self._lib is None:
            return None
        points = np.ascontiguousarray(points, dtype=float)
        m, size, dim = points.shape
        count = np.ascontiguousarray(count, dtype=np.int64)
        args = [count, points, np.ascontiguousarray(centers, dtype=float)]
        opt = [None if a is None else np.ascontiguousarray(a, dtype=float)
               for a in (scale, rho, normals)]  # fmt: skip
        # The C loop reads these shapes as given: no broadcasting, and rho is not optional.
        _check_counts(count, m, size, "gauss_weights")
        shapes = {"centers": (args[2], (m, dim)), "scale": (opt[0], (m,)),
                  "rho": (opt[1], (m,)), "normals": (opt[2], (m, dim))}  # fmt: skip
        for name, (a, shape) in shapes.items():
            if (a is None and name in ("centers", "rho")) or (
                    a is not None and a.shape != shape):  # fmt: skip
                raise ValueError(f"gauss_weights: {name} must have shape {shape}")
        out = np.zeros((m, size))
        work = np.empty(max(size, 1))
        ptr = [a.ctypes.data for a in args] + [None if a is None else a.ctypes.data for a in opt]
        if m and size:
            _raise_on(self._c["gauss", False](m, size, dim, *ptr, out.ctypes.data,
                                              work.ctypes.data))  # fmt: skip
        return out

    def power_sums(self, lo: np.ndarray, hi: np.ndarray, q: np.ndarray, w: np.ndarray,
                   power: int) -> np.ndarray | None:  # fmt: skip
        """(m,) float: sum of (sum of w's row) |q|^(2 power) over each model's points, in C;
        or None.

        Parameters
        ----------
        lo, hi : (m,) int
        q : (N, dim) float
        w : (N,) or (N, nw) float
        power : int
        """
        if self._lib is None:
            return None
        lo, hi = (np.ascontiguousarray(a, dtype=np.int64) for a in (lo, hi))
        q = np.ascontiguousarray(q, dtype=float)
        w = np.ascontiguousarray(w, dtype=float)
        nw = 1 if w.ndim == 1 else w.shape[1]
        out = np.zeros(len(lo))
        if len(lo):
            _raise_on(self._c["power", False](len(lo), q.shape[1], nw, int(power), lo.ctypes.data,
                                              hi.ctypes.data, q.ctypes.data, w.ctypes.data,
                                              out.ctypes.data))  # fmt: skip
        return out

    def weighted_cov(self, q: np.ndarray, w: np.ndarray, count: np.ndarray) -> np.ndarray | None:
        """Weighted centred second moments of m zero-padded point sets in C, or None.

        Parameters
        ----------
        q : (m, K, dim) float
            Set j holds its first ``count[j]`` rows.
        w : (m, K) float
        count : (m,) int

        Returns
        -------
        (m, dim, dim) float or None
            sum_i w_i (q_i - c)(q_i - c)^T, c the weighted centroid (not divided by sum w).
        """
        q = np.ascontiguousarray(q, dtype=float)
        m, size, dim = q.shape
        if self._lib is None or dim > 8:  # the C loop's fixed buffers hold 8 coordinates
            return None
        w = np.ascontiguousarray(w, dtype=float)
        count = np.ascontiguousarray(count, dtype=np.int64)
        _check_counts(count, m, size, "weighted_cov")
        if w.shape != (m, size):
            raise ValueError(f"weighted_cov: w must have shape {(m, size)}")
        out = np.zeros((m, dim, dim))
        if m and size:
            _raise_on(self._c["cov", False](m, size, dim, count.ctypes.data, q.ctypes.data,
                                            w.ctypes.data, out.ctypes.data))  # fmt: skip
        return out

    def centred_cov(self, q: np.ndarray, w: np.ndarray) -> tuple | None:
        """Weighted centroids and covariances of m padded rows in C, or None.

        Parameters
        ----------
        q : (m, K, d) float
        w : (m, K) float
            Zero on the padding; normalised here by their sum in point order.

        Returns
        -------
        centroid : (m, d) float
        cov : (m, d, d) float
            ``sum_i wn_i (q_i - c)(q_i - c)^T``, the bits of the numpy passes of
            :func:`mmcsa_sym.initial.initial_guesses`.
        """
        if self._lib is None:
            return None
        q = np.ascontiguousarray(q, dtype=float)
        w = np.ascontiguousarray(w, dtype=float)
        m, size, d = q.shape
        if w.shape != (m, size) or d > 8:
            return None
        centroid = np.zeros((m, d))
        cov = np.zeros((m, d, d))
        if m and size:
            _raise_on(self._c["centred", False](m, size, d, q.ctypes.data, w.ctypes.data,
                                                centroid.ctypes.data, cov.ctypes.data))
        return centroid, cov

    def gram(self, a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray | None:
        """Weighted Gram matrices of m padded point sets in C, or None (not compiled).

        Parameters
        ----------
        a : (m, K, p) float
        b : (m, K, r) float
        w : (m, K) float

        Returns
        -------
        (m, p, r) float or None
            ``sum_k (a[:, k, :] w[:, k])[:, None] * b[:, k, None, :]``, summed in point order
            (:func:`mmcsa_sym.initial._gram` gives the same bits without the library).
        """
        if self._lib is None:
            return None
        a = np.ascontiguousarray(a, dtype=float)
        b = np.ascontiguousarray(b, dtype=float)
        w = np.ascontiguousarray(w, dtype=float)
        m, size, p = a.shape
        if b.shape[:2] != (m, size) or w.shape != (m, size):
            raise ValueError(f"gram: b must be ({m}, {size}, r) and w ({m}, {size})")
        r = b.shape[2]
        out = np.zeros((m, p, r))
        if m and size and p and r:
            _raise_on(self._c["gram", False](m, size, p, r, a.ctypes.data, b.ctypes.data,
                                             w.ctypes.data, out.ctypes.data))  # fmt: skip
        return out

    def cholesky_solve(self, a: np.ndarray, b: np.ndarray,
                       floor: float) -> tuple[np.ndarray, np.ndarray] | None:  # fmt: skip
        """Which of m symmetric systems are positive definite with a margin, and their
        solutions, in C; or None (see :func:`mmcsa_sym.local.newton._positive_definite`).

        Parameters
        ----------
        a : (m, k, k) float
        b : (m, k) float
        floor : float
            Every Cholesky pivot must exceed ``floor`` times the largest |diagonal entry|.

        Returns
        -------
        ok : (m,) bool
        x : (m, k) float
            a^-1 b where ok, else NaN.
        """
        if self._lib is None:
            return None
        a = np.ascontiguousarray(a, dtype=float)
        b = np.ascontiguousarray(b, dtype=float)
        m, k = b.shape
        ok = np.zeros(m, dtype=np.int64)
        x = np.full((m, k), np.nan)
        work = np.empty(max(k * k, 1))
        if m and k:
            _raise_on(self._c["cholesky", False](m, k, a.ctypes.data, b.ctypes.data, floor,
                                                 ok.ctypes.data, x.ctypes.data,
                                                 work.ctypes.data))  # fmt: skip
        return ok.astype(bool), x

    def kmeans_1d(self, values: np.ndarray, w: np.ndarray, s: int,
                  n_iter: int) -> np.ndarray | None:  # fmt: skip
        """:func:`mmcsa_sym.initial._kmeans_1d_batch` (s >= 2) row by row in C, or None.

        Parameters
        ----------
        values, w : (m, K) float
            Zero weights are padding.
        s, n_iter : int

        Returns
        -------
        (m, s) float or None
            Sorted centres; None without the compiled library or for s outside 2..64.
        """
        if self._lib is None or not 2 <= s <= 64:
            return None
        values = np.ascontiguousarray(values, dtype=float)
        w = np.ascontiguousarray(w, dtype=float)
        m, size = values.shape
        out = np.zeros((m, s))
        if m == 0 or size == 0:
            return out
        work = np.empty(5 * size + 2)
        iwork = np.empty(2 * size + 2 * (s + 1), dtype=np.int64)
        status = self._c["kmeans", False](m, size, s, n_iter, values.ctypes.data, w.ctypes.data,
                                          out.ctypes.data, work.ctypes.data, iwork.ctypes.data)
        return out if status == 0 else None

    def kplanes(self, design: np.ndarray, heights: np.ndarray, w: np.ndarray, init: np.ndarray,
                s: int, n_iter: int) -> tuple[np.ndarray, np.ndarray] | None:
        """:func:`mmcsa_sym.initial._cluster_sheets_batch` row by row in C, or None.

        Parameters
        ----------
        design : (m, K, p) float
        heights, w : (m, K) float
        init : (m, K) int
        s, n_iter : int

        Returns
        -------
        clusters : (m, K) int
        singular : (m,) bool
            Rows with a singular fit, which the caller redoes (numpy's least-norm fit).
            None without the compiled library, or for p > 8 or s > 64.
        """
        m, size, p = design.shape
        if self._lib is None or p > 8 or s > 64:
            return None
        design = np.ascontiguousarray(design, dtype=float)
        heights = np.ascontiguousarray(heights, dtype=float)
        w = np.ascontiguousarray(w, dtype=float)
        init = np.ascontiguousarray(init, dtype=np.int64)
        if init.shape != (m, size):
            raise ValueError(f"kplanes: init must have shape {(m, size)}")
        if init.size and (init.min() < 0 or init.max() >= s):
            # The C loop sums each point into its cluster's normal equations by that index.
            raise ValueError(f"kplanes: init must hold clusters 0..{s - 1}")
        out = np.zeros((m, size), dtype=np.int64)
        status = np.zeros(m, dtype=np.int64)
        if m == 0 or size == 0:
            return out, status == 2
        coef = np.empty((m, s, p))
        assign = np.empty((m, size), dtype=np.int64)
        args = (design, heights, w, init, out, coef, status, assign)
        code = self._c["kplanes", False](m, size, p, s, n_iter, *(a.ctypes.data for a in args))
        return (out, status == 2) if code == 0 else None

    def linear_split(self, q: np.ndarray, w: np.ndarray, rot: np.ndarray, frame: np.ndarray,
                     s: int, n_kmeans: int, n_kplanes: int) -> tuple | None:  # fmt: skip
        """The sheet split of :func:`mmcsa_sym.initial.initial_guesses` row by row in C, or None.

        The rotated points, the plane fit of all of them, the 1-D k-means of its residuals,
        each point to its nearest centre and the k-planes refinement
        (:func:`mmcsa_sym.initial._split_rows` in numpy), in one pass over each row.

        Parameters
        ----------
        q : (m, K, d) float
        w : (m, K) float
            Zero weights are padding.
        rot : (m, d, d) float
        frame : (d - 1, d) float
            The tangent vectors of e_d (:func:`mmcsa_sym.symbolic.frame_vectors`).
        s, n_kmeans, n_kplanes : int

        Returns
        -------
        qr : (m, K, d) float
            ``q @ rot.T``.
        design : (m, K, d) float
            [1, tangent coordinates].
        assign : (m, K) int
        redo : (m,) bool
            Rows with a singular fit, which the caller redoes with numpy.
            None without the compiled library, or for d outside 2..8 or s outside 2..64.
        """
        q = np.ascontiguousarray(q, dtype=float)
        m, size, d = q.shape
        if self._lib is None or not (2 <= d <= 8 and 2 <= s <= 64):
            return None
        w = np.ascontiguousarray(w, dtype=float)
        rot = np.ascontiguousarray(rot, dtype=float)
        frame = np.ascontiguousarray(frame, dtype=float)
        if w.shape != (m, size) or rot.shape != (m, d, d) or frame.shape != (d - 1, d):
            raise ValueError(f"linear_split: w must be ({m}, {size}), rot ({m}, {d}, {d}) and "
                             f"frame ({d - 1}, {d})")  # fmt: skip
        qr = np.zeros((m, size, d))
        design = np.zeros((m, size, d))
        assign = np.zeros((m, size), dtype=np.int64)
        status = np.zeros(m, dtype=np.int64)
        if m == 0 or size == 0:
            return qr, design, assign, status >= 2
        work = np.empty(7 * size + 2 + s * d)
        iwork = np.empty(4 * size + 2 * (s + 1), dtype=np.int64)
        args = (q, w, rot, frame, qr, design, assign, status, work, iwork)
        code = self._c["split", False](m, size, d, s, n_kmeans, n_kplanes,
                                       *(a.ctypes.data for a in args))  # fmt: skip
        return (qr, design, assign, status >= 2) if code == 0 else None

    def linear_fit(self, design: np.ndarray, qr: np.ndarray, w: np.ndarray, assign: np.ndarray,
                   order: np.ndarray, frame: np.ndarray, length: np.ndarray, ridge: float,
                   n_iter: int) -> tuple[np.ndarray, np.ndarray] | None:  # fmt: skip
        """The per-sheet least squares of :func:`mmcsa_sym.initial.initial_guesses` in C, or None.

        For a model linear in its parameters: the plane fit of the anchored sheet's points
        (n and xi), then each sheet's graph fitted to its points by the ridge-regularised
        Gauss-Newton steps of :func:`mmcsa_sym.initial._ridge_solve`, its Jacobian from the
        graph kernel (one evaluation per point, the frame once per row).

        Parameters
        ----------
        design : (m, K, d) float
            [1, tangent coordinates] of the rotated points.
        qr : (m, K, d) float
            The rotated, normalised points.
        w : (m, K) float
        assign : (m, K) int
            Cluster of each point, 0..s-1.
        order : (s,) int
            Sheet l fits the points of cluster ``order[l]``.
        frame : (d - 1, d) float
            The tangent vectors of e_d.
        length : (m,) float
        ridge : float
        n_iter : int

        Returns
        -------
        x0 : (m, n_variables) float
        redo : (m,) bool
            Rows with a singular fit, which the caller redoes with numpy.
            None without the compiled library or for a sheet of more than 8 parameters.
        """
        model = self.model
        if self._lib is None or max(sl.stop - sl.start for sl in model.param_slices) > 8:
            return None
        design, qr, w, frame, length = (np.ascontiguousarray(a, dtype=float)
                                        for a in (design, qr, w, frame, length))  # fmt: skip
        assign = np.ascontiguousarray(assign, dtype=np.int64)
        order = np.ascontiguousarray(order, dtype=np.int64)
        m, size, d = qr.shape
        s = model.s
        if (design.shape != (m, size, d) or w.shape != (m, size) or assign.shape != (m, size)
                or order.shape != (s,) or length.shape != (m,) or frame.shape != (d - 1, d)
                or d != model.dim):  # fmt: skip
            raise ValueError("linear_fit: the shapes of the arguments do not agree")
        if m and size and (assign.min() < 0 or assign.max() >= s):
            raise ValueError(f"linear_fit: assign must hold clusters 0..{s - 1}")
        start = np.array([sl.start for sl in model.param_slices], dtype=np.int64)
        stop = np.array([sl.stop for sl in model.param_slices], dtype=np.int64)
        x = np.zeros((m, model.n_variables))
        status = np.zeros(m, dtype=np.int64)
        if m == 0:
            return x, status > 0
        _raise_on(self._c["linear_fit", False](
            m, size, order.ctypes.data, int(model.spec.anchor), start.ctypes.data,
            stop.ctypes.data, frame.ctypes.data, design.ctypes.data, qr.ctypes.data,
            w.ctypes.data, assign.ctypes.data, length.ctypes.data, float(ridge), int(n_iter),
            x.ctypes.data, status.ctypes.data,
        ))  # fmt: skip
        return x, status > 0

    def moment_defs(self, objective: str = "product") -> MomentDefs | None:
        """The moment kernels of an objective, or None where it is not a polynomial in q."""
        return self.defs.moments.get(objective)

    def moments(self, lo, hi, q, w, objective: str = "product") -> np.ndarray:
        """Moments ``M_alpha = sum_i w_i q_i^alpha`` of each model's points.

        Parameters
        ----------
        lo, hi : (m,) int
        q : (N, d) float
        w : (N,) or (N, s) float
        objective : {"product", "refit"}

        Returns
        -------
        (m, n_moments) float
            Summed in point order (see :mod:`mmcsa_sym.local.polynomial`).

        Raises
        ------
        KeyError
            If the objective has no moment kernels.
        """
        mom = self.defs.moments[objective]
        lo, hi, q, w = _contiguous(lo, hi, q, w)
        m = len(lo)
        out = np.zeros((m, mom.n_moments))
        if m == 0:
            return out
        if self._lib is not None:
            args = (lo, hi, q, w, out)
            _raise_on(self._c[objective, "moments"](m, *(a.ctypes.data for a in args)))
            return out
        n_weights = self.defs.objectives[objective].n_weights
        return self._point_sums(mom.acc, lo, hi, w, n_weights, mom.n_moments,
                                lambda i, j, wi: [q[i].T, wi.T])  # fmt: skip

    def from_moments(self, x, length, moments, objective: str = "product", full: bool = True):
        """Objective and rounding scale (and derivatives if ``full``) of m models from moments.

        Parameters
        ----------
        x : (m, n_var) float
        length : (m,) float
        moments : (m, n_moments) float
            From :meth:`moments`.

        Returns
        -------
        f (m,), gradient (m, n_var), Hessian upper-triangle nonzeros (m, nh), rounding (m,)
            Without ``full``: f and rounding only. The rounding scale bounds the
            absolute rounding error of f in units of eps (see
            :mod:`mmcsa_sym.local.polynomial`).
        """
        mom = self.defs.moments[objective]
        x, length, moments = (np.ascontiguousarray(a, dtype=float) for a in (x, length, moments))
        m, nv = len(x), self.n_variables
        nh = len(self.defs.objectives[objective].rows)
        nout = 2 + nv + nh if full else 2
        fn = mom.derivatives if full else mom.value
        if self._lib is not None:
            out = np.empty((m, nout))
            if m:
                args = (x, length, moments, out)
                _raise_on(self._c[objective, "moments", full](m, *(a.ctypes.data for a in args)))
        elif m:
            res = self._map(fn.name(), m, fn)(x.T, length[None, :], moments.T)
            res = res if isinstance(res, (list, tuple)) else [res]
            out = np.vstack([np.asarray(r).reshape(-1, m) for r in res]).T.copy()
        else:
            out = np.empty((0, nout))
        if not full:
            return out[:, 0], out[:, 1]
        return out[:, 0], out[:, 1 : 1 + nv], out[:, 1 + nv : 1 + nv + nh], out[:, -1]

    def bind(self, lo, hi, q, w, length, objective: str = "product") -> BoundObjective:
        """The objective of m models on these points and weights, to evaluate at any x."""
        return BoundObjective(self, lo, hi, q, w, length, objective)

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
        _raise_on(self._c[objective, full](m, *(a.ctypes.data for a in args)))
        return out

    def _sum_interpreted(self, obj, full, lo, hi, x, q, w, length, nout) -> np.ndarray:
        """The C loops of the driver, with interpreted CasADi."""
        m = len(lo)
        if full:
            frame = np.asarray(self._map("frame", m, self.defs.frame)(x.T)).reshape(-1, m).T
            fn, extra = obj.acc, (frame,)
        else:
            fn, extra = obj.value, ()
        sums = self._point_sums(
            fn, lo, hi, w, obj.n_weights, fn.numel_out(0),
            lambda i, j, wi: [x[j].T, q[i].T, wi.T, length[j][None, :]] + [e[j].T for e in extra],
        )  # fmt: skip
        if not full:
            return sums
        finish = self._map(obj.finish.name(), m, obj.finish)
        res = finish(x.T, frame.T, sums.T)
        return np.vstack([np.asarray(r).reshape(-1, m) for r in res]).T.copy()

    def _point_sums(self, fn, lo, hi, w, n_weights, nout, args_of) -> np.ndarray:
        """(m, nout): each model's sum of the interpreted kernel ``fn`` over its points.

        ``args_of(i, j, w_i)`` gives fn's inputs for the points i of the models j. As the C
        loops: points whose weights are all zero are padding, and the sums run in point order.
        """
        m = len(lo)
        idx = _ranges(lo, hi)
        owner = np.repeat(np.arange(m), hi - lo)
        w = w.reshape(len(w), n_weights)
        keep = np.any(w[idx] != 0.0, axis=1)
        idx, owner = idx[keep], owner[keep]
        sums = np.zeros((m, nout))
        block = 4096  # bounds the temporaries (outputs x block doubles)
        for s in range(0, len(idx), block):
            i, j = idx[s : s + block], owner[s : s + block]
            mapped = self._map(fn.name(), len(i), fn)
            vals = np.asarray(mapped(*args_of(i, j, w[i]))).reshape(-1, len(i))
            # Unbuffered, in point order: the same sequential sums as the C loop.
            np.add.at(sums, j, vals.T)
        return sums

    def _map(self, name: str, n: int, fn: ca.Function) -> ca.Function:
        key = (name, n)
        if key not in self._maps:
            if len(self._maps) > 64:
                self._maps.clear()
            self._maps[key] = fn.map(n)
        return self._maps[key]


class BoundObjective:
    """One objective of m models whose points and weights are fixed (one solve).

    Rows whose objective is a polynomial in q and whose balls hold enough points
    for the moments to pay (:meth:`MomentDefs.pays`, decided per row so that a
    row's result does not depend on the rows solved with it) are evaluated from
    moments summed once here; the others sum the per-point kernels at every call.

    Parameters
    ----------
    kernels : Kernels
    lo, hi : (m,) int
    q : (N, d) float
    w : (N,) or (N, s) float
    length : (m,) float
    objective : {"product", "refit"}
    """

    def __init__(self, kernels: Kernels, lo, hi, q, w, length, objective: str = "product"):
        self.kernels = kernels
        self.objective = objective
        self.lo = np.asarray(lo, dtype=np.int64)
        self.hi = np.asarray(hi, dtype=np.int64)
        self.q, self.w = q, w
        self.length = np.asarray(length, dtype=float)
        mom = kernels.moment_defs(objective)
        counts = self.hi - self.lo
        self.poly = np.zeros(len(counts), dtype=bool) if mom is None else mom.pays(counts)
        self.moments = np.zeros((len(counts), 0 if mom is None else mom.n_moments))
        if np.any(self.poly):
            self.moments[self.poly] = kernels.moments(
                self.lo[self.poly], self.hi[self.poly], q, w, objective
            )

    def value(self, rows: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """f (r,) and its rounding scale (r,) at x (r, n_var) for the models ``rows``."""
        f, scale = self._evaluate(rows, x, full=False)
        return f, scale

    def derivatives(self, rows: np.ndarray, x: np.ndarray):
        """f (r,), gradient (r, n_var), Hessian nonzeros (r, nh) and rounding scale (r,)."""
        return self._evaluate(rows, x, full=True)

    def _evaluate(self, rows: np.ndarray, x: np.ndarray, full: bool) -> tuple:
        kern, r = self.kernels, len(rows)
        nh = len(kern.structure(self.objective)[0])
        shapes = [(r,), (r, kern.n_variables), (r, nh)] if full else [(r,)]
        out = [np.empty(shape) for shape in [*shapes, (r,)]]  # ..., the rounding scale
        poly = self.poly[rows]
        if np.any(poly):
            sel = rows[poly]
            got = kern.from_moments(x[poly], self.length[sel], self.moments[sel],
                                    self.objective, full=full)  # fmt: skip
            for o, v in zip(out, got, strict=True):
                o[poly] = v
        if not np.all(poly):
            sel = rows[~poly]
            args = (self.lo[sel], self.hi[sel], x[~poly], self.q, self.w, self.length[sel],
                    self.objective)  # fmt: skip
            got = kern.derivatives(*args) if full else (kern.value(*args),)
            for o, v in zip(out[:-1], got, strict=True):
                o[~poly] = v
            out[-1][~poly] = np.abs(out[0][~poly])  # a sum of nonnegative terms
        return tuple(out)


def _check_counts(count: np.ndarray, m: int, size: int, who: str) -> None:
    """The C loops read ``count[j]`` points of row j of a padded (m, size, ...) array."""
    if count.shape != (m,) or (m and (count.min() < 0 or count.max() > size)):
        raise ValueError(f"{who}: count must be (m,) = ({m},) with entries within 0..{size}")


def _raise_on(status: int) -> None:
    if status:
        raise RuntimeError(f"kernel evaluation failed with status {status}")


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
    :func:`mmcsa_sym.local.ipopt.nlp_problem`: ``p = [vec(q) (column-major,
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
