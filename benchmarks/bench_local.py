"""Time per local model: SciPy SLSQP (FD and exact gradients), IPOPT (interpreted, compiled), batch.

Run:  python benchmarks/bench_local.py [--grid 16] [--k 200] [--repeats 3]

One process, one core, the same neighbourhoods and the same starting points
for every method. The data are the paper's noisy thin walls (noise 22.5 % of
the offset, seed 1): the plane pair (two-planes) and the elliptic paraboloid
pair (two-paraboloids), with grid x grid reference points on the middle
surface. Each neighbourhood is a KD-tree ball around its reference point
whose radius holds about k points on average; Gauss weights (4).

Every method solves the normalised, rotated problem of
:meth:`mmcsa_sym.solver.LocalSolver.prepare` from the initial guess of
:func:`mmcsa_sym.initial.initial_guess` (computed once, timed separately) and
its result goes through ``LocalSolver._result`` (target points). Methods:

slsqp-fd     ``scipy.optimize.minimize(method="SLSQP")`` on objective (3) and
             n.n = 1 written in numpy as in the paper (Sect. 3.3), gradients
             by finite differences (SciPy's default);
slsqp-exact  the same with exact gradients of the CasADi objective;
ipopt        the reused IPOPT solver, interpreted CasADi (``compiled=False``);
ipopt-cc     the reused IPOPT solver on compiled kernels (``compiled=True``);
batch        :mod:`mmcsa_sym.batch`: all reference points in one vectorised
             Newton solve (time per model = total / number of models).

Times are CPU time of the process (``time.process_time``), so that other load
on the machine does not count. Per method: median and min-max time per local
model (for the per-model methods: each model's best of ``repeats`` runs,
spread over the models; for the batch: the spread over repeats), the ratio of
the median to slsqp-fd, the err (14) of the target points, their largest
distance to IPOPT's, and the ratio to slsqp-fd once the initial guess (the
same for every method) is counted in.
"""

from __future__ import annotations

import os

# One core: no BLAS or OpenMP threads.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from itertools import permutations  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import minimize  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from mmcsa_sym import batch  # noqa: E402
from mmcsa_sym.bench.datasets import elliptic_paraboloid_pair, plane_pair  # noqa: E402
from mmcsa_sym.compiled import model_kernels  # noqa: E402
from mmcsa_sym.initial import initial_guess  # noqa: E402
from mmcsa_sym.neighbourhoods import gauss_weights  # noqa: E402
from mmcsa_sym.solver import STATUS_MESSAGES, LocalSolver, padded_size  # noqa: E402

#: CPU time of this process: other load on the machine does not count.
_clock = time.process_time

DATASETS = {"two-planes": plane_pair, "two-paraboloids": elliptic_paraboloid_pair}
#: SLSQP's ftol is absolute on f; f is divided by f(x0) so that ftol is relative.
SLSQP_FTOL = 1e-12
SLSQP_MAXITER = 200
INIT = "cluster"


# -- the paper's objective in numpy ---------------------------------------------


def paper_objective(model_name: str, q: np.ndarray, w: np.ndarray):
    """f(x) = sum_i w_i prod_l (q_i.n - xi - g_l(u_i, v_i))^2 with u(n), v(n) of Sect. 3.3.

    Variables in the order of ``SymbolicModel.variable_names``:
    two-planes (n, xi, a2, b2, c2); two-paraboloids (n, xi, a1, b1, c1, a2 .. f2).
    """

    def frame(n):
        n1, n2, n3 = n
        den = 1.0 + n3
        u = np.array([n1 * n1 / den - 1.0, n1 * n2 / den, n1])
        v = np.array([n1 * n2 / den, n2 * n2 / den - 1.0, n2])
        return u, v

    def f(x):
        n, xi = x[:3], x[3]
        u_dir, v_dir = frame(n)
        h = q @ n - xi
        u, v = q @ u_dir, q @ v_dir
        if model_name == "two-planes":
            a2, b2, c2 = x[4:7]
            r1 = h
            r2 = h - (a2 * u + b2 * v + c2)
        else:
            a1, b1, c1, a2, b2, c2, d2, e2, f2 = x[4:13]
            r1 = h - (a1 * u * u / 2 + b1 * u * v + c1 * v * v / 2)
            r2 = h - (a2 * u * u / 2 + b2 * u * v + c2 * v * v / 2 + d2 * u + e2 * v + f2)
        return float(np.sum(w * r1 * r1 * r2 * r2))

    return f


# -- problems ---------------------------------------------------------------------


def neighbourhoods(name: str, grid: int, k: int):
    """Reference points, their ball neighbourhoods (about k points) and the dataset."""
    data = DATASETS[name](n=20000, noise_fraction=0.225, grid=grid, seed=1)
    tree = cKDTree(data.points)
    refs = data.references
    radius = float(np.median(tree.query(refs, k=k)[0][:, -1]))
    balls = tree.query_ball_point(refs, radius)
    return data, refs, [np.asarray(b) for b in balls]


def prepare(local: LocalSolver, data, refs, balls):
    problems, t_guess = [], []
    for ref, ball in zip(refs, balls, strict=True):
        nb = data.points[ball]
        w = gauss_weights(nb, ref)
        q, wn, length, origin, basis = local.prepare(ref, nb, w)
        t0 = _clock()
        guess = initial_guess(local.model, q, wn, length=length, scheme=INIT)
        t_guess.append(_clock() - t0)
        problems.append(
            batch._Prepared(
                index=len(problems), q=q, w=wn, length=length, guess=guess, origin=origin,
                basis=basis,
            )
        )  # fmt: skip
    return problems, np.array(t_guess)


# -- methods ----------------------------------------------------------------------


def _finish(local, x, fun, nit, ok, p):
    status = 0 if ok else 3
    return local._result(
        x, fun, nit, status, STATUS_MESSAGES[status], p.length, p.guess.rotation, p.origin,
        p.basis,
    )  # fmt: skip


def slsqp_fd(local, p, model_name):
    qr = p.q @ p.guess.rotation.T
    f = paper_objective(model_name, qr, p.w)
    scale = 1.0 / max(f(p.guess.x0), 1e-300)
    cons = {"type": "eq", "fun": lambda x: x[:3] @ x[:3] - 1.0}
    res = minimize(
        lambda x: f(x) * scale, p.guess.x0, method="SLSQP", constraints=cons,
        options={"ftol": SLSQP_FTOL, "maxiter": SLSQP_MAXITER},
    )  # fmt: skip
    return _finish(local, res.x, f(res.x), res.nit, res.success, p)


class ExactGradient:
    """f and grad f of LocalSolver.problem(K) as one CasADi Function per padded size."""

    def __init__(self, local: LocalSolver) -> None:
        self.local = local
        self.functions: dict[int, ca.Function] = {}

    def __call__(self, p):
        k, d = p.q.shape
        size = padded_size(k)
        if size not in self.functions:
            prob = self.local.problem(size)
            self.functions[size] = ca.Function(
                "fg", [prob["x"], prob["p"]], [prob["f"], ca.gradient(prob["f"], prob["x"])]
            )
        fn = self.functions[size]
        qr = np.zeros((size, d))
        qr[:k] = p.q @ p.guess.rotation.T
        wp = np.zeros(size)
        wp[:k] = p.w
        par = ca.DM(np.concatenate([qr.ravel(order="F"), wp, [p.length]]))
        return lambda x: fn(x, par)


def slsqp_exact(local, p, gradient: ExactGradient):
    fg = gradient(p)
    f0 = float(fg(p.guess.x0)[0])
    scale = 1.0 / max(f0, 1e-300)

    def fun(x):
        f, g = fg(x)
        return float(f) * scale, np.asarray(g).ravel() * scale

    cons = {
        "type": "eq",
        "fun": lambda x: x[:3] @ x[:3] - 1.0,
        "jac": lambda x: np.concatenate([2.0 * x[:3], np.zeros(len(x) - 3)]),
    }
    res = minimize(
        fun, p.guess.x0, jac=True, method="SLSQP", constraints=cons,
        options={"ftol": SLSQP_FTOL, "maxiter": SLSQP_MAXITER},
    )  # fmt: skip
    return _finish(local, res.x, float(fg(res.x)[0]), res.nit, res.success, p)


def ipopt(local, p):
    return local.solve_normalised(p.q, p.w, p.length, p.guess, origin=p.origin, basis=p.basis)


# -- measures ---------------------------------------------------------------------


def target_err(data, targets: np.ndarray) -> float:
    """err (14), each reference point's targets matched to the sheets it is nearest to."""
    total = 0.0
    for t in targets:
        d = np.array([[data.distance(t[j : j + 1], s)[0] for s in range(2)] for j in range(2)])
        total += min(sum(d[j, perm[j]] ** 2 for j in range(2)) for perm in permutations(range(2)))
    return float(np.sqrt(total / len(targets)))


def set_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance between two target sets of one reference point (best matching)."""
    return min(
        float(np.max(np.linalg.norm(a[list(perm)] - b, axis=1)))
        for perm in permutations(range(len(b)))
    )


def per_model_times(solve, problems, repeats):
    """Best of ``repeats`` runs of every model, and the results of the last run."""
    best = np.full(len(problems), np.inf)
    results = []
    for _ in range(repeats):
        results = []
        for i, p in enumerate(problems):
            t0 = _clock()
            results.append(solve(p))
            best[i] = min(best[i], _clock() - t0)
    return best, results


def run(name: str, grid: int, k: int, repeats: int) -> None:
    data, refs, balls = neighbourhoods(name, grid, k)
    sizes = np.array([len(b) for b in balls])
    interp = LocalSolver(name, compiled=False)
    fast = LocalSolver(name, compiled=True)
    problems, t_guess = prepare(interp, data, refs, balls)
    # Build every solver and compiled library outside the timings.
    t0 = _clock()
    kern = model_kernels(name)
    t_lib = _clock() - t0
    for size in sorted({padded_size(len(p.q)) for p in problems}):
        interp.nlp(size)
        fast.nlp(size)
    gradient = ExactGradient(interp)
    for p in problems:
        gradient(p)
    p0 = problems[0]
    f_np = paper_objective(name, p0.q @ p0.guess.rotation.T, p0.w)(p0.guess.x0)
    f_ca = float(gradient(p0)(p0.guess.x0)[0])
    assert abs(f_np - f_ca) <= 1e-12 * abs(f_ca), (f_np, f_ca)  # the same objective

    methods = {
        "slsqp-fd": lambda p: slsqp_fd(interp, p, name),
        "slsqp-exact": lambda p: slsqp_exact(interp, p, gradient),
        "ipopt": lambda p: ipopt(interp, p),
        "ipopt-cc": lambda p: ipopt(fast, p),
    }
    times, results = {}, {}
    for label, solve in methods.items():
        times[label], results[label] = per_model_times(solve, problems, repeats)
    per_run = []
    for _ in range(repeats):
        t0 = _clock()
        out = batch._solve_prepared(fast, kern, problems, batch.DEFAULT_TOL, batch.MAX_ITER)
        per_run.append((_clock() - t0) / len(problems))
    times["batch"] = np.array(per_run)
    handed = [i for i, r in enumerate(out) if r is None]
    # What the batch hands back is solved by IPOPT, as solver="batch" does.
    results["batch"] = [r if r is not None else ipopt(fast, problems[i]) for i, r in enumerate(out)]

    ok = np.array([all(results[m][i].success for m in results) for i in range(len(problems))])
    reference = np.array([r.targets for r in results["ipopt"]])
    base = np.median(times["slsqp-fd"])
    print(
        f"\n{name}: {len(problems)} reference points, k = {int(np.median(sizes))} "
        f"(min {sizes.min()}, max {sizes.max()}); solved by all: {ok.sum()}; "
        f"initial guess {np.median(t_guess) * 1e3:.2f} ms/model (not in the times below); "
        f"kernel library {t_lib:.2f} s"
    )
    print(
        f"{'method':12s} {'median ms':>10s} {'min-max ms':>16s} {'vs slsqp-fd':>12s} "
        f"{'err (14)':>12s} {'max |T - T_ipopt|':>18s} {'failed':>7s} {'incl. guess':>12s}"
    )
    guess = np.median(t_guess)
    for label in times:
        t = times[label] * 1e3
        targets = np.array([r.targets for r in results[label]])
        diff = max(set_distance(targets[i], reference[i]) for i in np.flatnonzero(ok))
        failed = sum(not r.success for r in results[label])
        extra = f"  ({len(handed)} handed to IPOPT)" if label == "batch" else ""
        print(
            f"{label:12s} {np.median(t):10.3f} {t.min():7.3f}-{t.max():<8.3f} "
            f"{base / np.median(times[label]):11.1f}x {target_err(data, targets[ok]):12.4e} "
            f"{diff:18.1e} {failed:7d} {(guess + base) / (guess + np.median(times[label])):11.1f}x"
            f"{extra}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=16, help="grid x grid reference points")
    ap.add_argument("--k", type=int, default=200, help="mean neighbourhood size")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--models", nargs="+", default=list(DATASETS), choices=list(DATASETS))
    ap.add_argument(
        "--init",
        default="cluster",
        choices=["cluster", "paper"],
        help="initial guess of every method (default: the library's)",
    )
    args = ap.parse_args()
    global INIT
    INIT = args.init
    for name in args.models:
        run(name, args.grid, args.k, args.repeats)


if __name__ == "__main__":
    main()
