"""Time per local model: the whole local stage, and SLSQP, IPOPT and Newton solves alone.

Run:  python benchmarks/bench_local.py [--grid 16] [--k 200] [--repeats 3] [--paired 16]

One process, one core, the same neighbourhoods for every method. The data are
the paper's noisy thin walls (noise 22.5 % of the offset, seed 1): the plane
pair (two-planes) and the elliptic paraboloid pair (two-paraboloids), with
grid x grid reference points on the middle surface. Each neighbourhood is a
KD-tree ball around its reference point whose radius holds about k points on
average; Gauss weights (4).

Solves alone: every method solves the normalised, rotated problem of
:func:`mmcsa_sym.local.stage.prepare_neighbourhood` from the initial guess of
:func:`mmcsa_sym.initial.initial_guess` (computed once, timed separately):

slsqp-fd     ``scipy.optimize.minimize(method="SLSQP")`` on objective (3) and
             n.n = 1 written in numpy as in the paper (Sect. 3.3), gradients
             by finite differences (SciPy's default): the baseline;
slsqp-exact  the same with exact gradients of the CasADi objective;
ipopt        the reused IPOPT solver, interpreted CasADi (``compiled=False``);
ipopt-cc     the reused IPOPT solver on compiled kernels (``compiled=True``);
ipopt-block  one block-diagonal IPOPT NLP per chunk of 256 models
             (:mod:`mmcsa_sym.local.ipopt_block`), time per model = total / models;
newton       the Newton backend (:mod:`mmcsa_sym.local.newton`) on all models at
             once, time per model = total / models.

The whole stage: :func:`mmcsa_sym.local.solve_local_models` on the same balls
(weights, normalisation and checks, the batched initial guess, the solve, the
assignment refit, the fallback chain, the target points): ``stage-newton``
with the estimator's defaults (refine = 3), ``stage-newton-r0`` without the
refit (the paper's method, like the baseline), ``stage-ipopt`` the reference
backend with refine = 3. Its own profile (prepare, guess, solve, refit,
targets) follows the table.

A solve's time is the solver's call alone, for every method: the objective's
closure (SLSQP) or the padded problem (IPOPT, the batched backends) is built
before the clock starts, and the target points are made after it stops.

Times are CPU time of the process (``time.process_time``), so that other load
on the machine does not count. Per method: median and min-max time per local
model (per-model methods: each model's best of ``repeats`` runs, spread over
the models; batched ones: the spread over repeats), the ratio of the median to
slsqp-fd, the err (14) of the target points, and their largest distance to
IPOPT's (the stage rows against stage-ipopt).

Last, ``--paired`` rounds (default 16; 0 leaves them out) time slsqp-fd on an eighth of
the models and then the whole default stage, alternately (:func:`paired_ratios`): the median
and p10-p90 of those ratios do not move with the machine's speed between the table's rows.
"""

from __future__ import annotations

import os

# One core: no BLAS or OpenMP threads.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from itertools import permutations  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import minimize  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from mmcsa_sym.bench.datasets import elliptic_paraboloid_pair, plane_pair  # noqa: E402
from mmcsa_sym.initial import InitialGuess, initial_guess  # noqa: E402
from mmcsa_sym.local import LocalProblem, LocalSolver, padded_size, solve_local_models  # noqa: E402
from mmcsa_sym.local.ipopt import ipopt_backend  # noqa: E402
from mmcsa_sym.local.kernels import model_kernels  # noqa: E402
from mmcsa_sym.local.newton import newton_backend  # noqa: E402
from mmcsa_sym.local.stage import _offsets_table  # noqa: E402
from mmcsa_sym.neighbourhoods import gauss_weights  # noqa: E402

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


@dataclass
class Prepared:
    """One normalised neighbourhood and its initial guess."""

    q: np.ndarray
    w: np.ndarray
    length: float
    guess: InitialGuess
    origin: np.ndarray


@dataclass
class Result:
    targets: np.ndarray
    success: bool


def prepare(local: LocalSolver, data, refs, balls):
    problems, t_guess = [], []
    for ref, ball in zip(refs, balls, strict=True):
        nb = data.points[ball]
        w = gauss_weights(nb, ref)
        q, wn, length, origin, _ = local.prepare(ref, nb, w)
        t0 = _clock()
        guess = initial_guess(local.model, q, wn, length=length, scheme=INIT)
        t_guess.append(_clock() - t0)
        problems.append(Prepared(q=q, w=wn, length=length, guess=guess, origin=origin))
    return problems, np.array(t_guess)


def as_problem(local: LocalSolver, problems) -> LocalProblem:
    """All prepared neighbourhoods as one padded LocalProblem."""
    size = max(len(p.q) for p in problems)
    m, d = len(problems), local.model.dim
    q = np.zeros((m, size, d))
    w = np.zeros((m, size))
    for j, p in enumerate(problems):
        q[j, : len(p.q)] = p.q @ p.guess.rotation.T
        w[j, : len(p.w)] = p.w
    return LocalProblem(
        model=local.model, q=q, w=w, length=np.array([p.length for p in problems]),
        x0=np.stack([p.guess.x0 for p in problems]),
        count=np.array([len(p.q) for p in problems]), options={"compiled": True},
    )  # fmt: skip


# -- methods ----------------------------------------------------------------------


def _finish(local, x, fun, nit, ok, p) -> Result:
    """Target points of a solution x of the rotated problem (as the stage makes them)."""
    d = local.model.dim
    n = p.guess.rotation.T @ (x[:d] / np.linalg.norm(x[:d]))
    offsets = _offsets_table(local.model, x[None], np.array([p.length]))[0]
    heights = (x[d] + offsets) * p.length
    return Result(targets=p.origin + heights[:, None] * n[None, :], success=bool(ok))


def slsqp_fd(local, p, model_name):
    qr = p.q @ p.guess.rotation.T
    f = paper_objective(model_name, qr, p.w)
    t0 = _clock()
    scale = 1.0 / max(f(p.guess.x0), 1e-300)
    cons = {"type": "eq", "fun": lambda x: x[:3] @ x[:3] - 1.0}
    res = minimize(
        lambda x: f(x) * scale, p.guess.x0, method="SLSQP", constraints=cons,
        options={"ftol": SLSQP_FTOL, "maxiter": SLSQP_MAXITER},
    )  # fmt: skip
    elapsed = _clock() - t0
    return _finish(local, res.x, f(res.x), res.nit, res.success, p), elapsed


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
    t0 = _clock()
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
    elapsed = _clock() - t0
    return _finish(local, res.x, float(fg(res.x)[0]), res.nit, res.success, p), elapsed


def ipopt(local, p):
    prob = as_problem(local, [p])
    prob.options = {"compiled": local.compiled}
    t0 = _clock()
    res = ipopt_backend(prob)
    elapsed = _clock() - t0
    return _finish(local, res.x[0], res.fun[0], res.nit[0], res.success[0], p), elapsed


def batched(local, problems, backend, block: int = 256):
    """Results of a batched backend on chunks of ``block`` models, and the time of the solves
    (the padded problems are built, and the targets made, outside it)."""
    out, elapsed = [], 0.0
    for start in range(0, len(problems), block):
        part = problems[start : start + block]
        prob = as_problem(local, part)
        t0 = _clock()
        res = backend(prob)
        elapsed += _clock() - t0
        out += [_finish(local, res.x[j], res.fun[j], res.nit[j], res.success[j], p)
                for j, p in enumerate(part)]  # fmt: skip
    return out, elapsed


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
    """Best of ``repeats`` runs of every model (the solve's own time), and the results of
    the last run."""
    best = np.full(len(problems), np.inf)
    results = []
    for _ in range(repeats):
        results = []
        for i, p in enumerate(problems):
            result, elapsed = solve(p)
            results.append(result)
            best[i] = min(best[i], elapsed)
    return best, results


def run(name: str, grid: int, k: int, repeats: int, block_ipopt: bool,
        paired: int = 0) -> None:
    data, refs, balls = neighbourhoods(name, grid, k)
    sizes = np.array([len(b) for b in balls])
    interp = LocalSolver(name, compiled=False)
    fast = LocalSolver(name, compiled=True)
    problems, t_guess = prepare(interp, data, refs, balls)
    # Build every solver and compiled library outside the timings.
    t0 = _clock()
    model_kernels(name)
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
    backends = {"newton": newton_backend}
    if block_ipopt:
        from mmcsa_sym.local.ipopt_block import ipopt_block_backend

        batched(fast, problems[:4], ipopt_block_backend)  # build the NLP outside the timings
        backends["ipopt-block"] = ipopt_block_backend
    for label, backend in backends.items():
        per_run = []
        for _ in range(repeats):
            out, elapsed = batched(fast, problems, backend)
            per_run.append(elapsed / len(problems))
        times[label], results[label] = np.array(per_run), out
    # The whole stage on the same balls.
    radius = np.array([np.max(np.linalg.norm(data.points[b] - r, axis=1))
                       for r, b in zip(refs, balls, strict=True)])  # fmt: skip
    stages = {"stage-newton": ("newton", 3), "stage-newton-r0": ("newton", 0),
              "stage-ipopt": ("ipopt", 3)}  # fmt: skip
    profiles = {}
    for label, (solver, refine) in stages.items():
        solve_local_models(name, data.points, refs, balls, radius, solver=solver, refine=refine)
        per_run = []
        for _ in range(repeats):
            t0 = _clock()
            sol = solve_local_models(
                name, data.points, refs, balls, radius, solver=solver, refine=refine
            )
            per_run.append((_clock() - t0) / len(refs))
        times[label] = np.array(per_run)
        results[label] = [Result(t, ok) for t, ok in zip(sol.targets, sol.success, strict=True)]
        profiles[label] = {key: v / len(refs) for key, v in sol.timings.items()}

    ok = np.array([all(results[m][i].success for m in results) for i in range(len(problems))])
    base = np.median(times["slsqp-fd"])
    print(
        f"\n{name}: {len(problems)} reference points, k = {int(np.median(sizes))} "
        f"(min {sizes.min()}, max {sizes.max()}); solved by all: {ok.sum()}; "
        f"per-model initial guess {np.median(t_guess) * 1e3:.2f} ms/model (not in the solve "
        f"times); kernel library {t_lib:.2f} s"
    )
    print(
        f"{'method':16s} {'median ms':>10s} {'min-max ms':>16s} {'vs slsqp-fd':>12s} "
        f"{'err (14)':>12s} {'max |T - T_ref|':>16s} {'failed':>7s}"
    )
    for label in times:
        t = times[label] * 1e3
        targets = np.array([r.targets for r in results[label]])
        ref_label = "stage-ipopt" if label.startswith("stage") else "ipopt"
        reference = np.array([r.targets for r in results[ref_label]])
        diff = max(set_distance(targets[i], reference[i]) for i in np.flatnonzero(ok))
        failed = sum(not r.success for r in results[label])
        print(
            f"{label:16s} {np.median(t):10.3f} {t.min():7.3f}-{t.max():<8.3f} "
            f"{base / np.median(times[label]):11.1f}x {target_err(data, targets[ok]):12.4e} "
            f"{diff:16.1e} {failed:7d}"
        )
    print("stage profile, ms per model (last repeat):")
    for label, prof in profiles.items():
        parts = "  ".join(f"{key} {v * 1e3:.3f}" for key, v in prof.items())
        print(f"  {label:16s} {parts}")
    if paired:
        stage = lambda: solve_local_models(name, data.points, refs, balls, radius,  # noqa: E731
                                           solver="newton", refine=3)  # fmt: skip
        ratios = paired_ratios(lambda p: slsqp_fd(interp, p, name), stage, problems, paired)
        lo, hi = np.percentile(ratios, [10, 90])
        print(f"paired, stage-newton vs slsqp-fd over {len(ratios)} interleaved rounds: median "
              f"{np.median(ratios):.1f}x (p10-p90 {lo:.1f}-{hi:.1f}x)")  # fmt: skip


def paired_ratios(per_model, stage, problems, rounds: int, slices: int = 8) -> np.ndarray:
    """Ratios of SLSQP-FD's time per model to the whole stage's, timed in alternation.

    Each round times SLSQP-FD on one of ``slices`` interleaved slices of the models (a
    fraction of a second) and then the whole stage once on all of them, so that both see the
    machine at the same speed; a shared VM whose speed drifts by 2x over a minute moves the
    table's ratio (its methods run one after the other) but not these. Returns (rounds,) of
    (SLSQP-FD's mean time per model of the slice) / (the stage's time per model).
    """
    stage()  # warm: the kernel library and the solvers built outside the clock
    out = []
    for r in range(rounds):
        part = problems[r % slices :: slices]
        t_fd = sum(per_model(p)[1] for p in part) / len(part)
        t0 = _clock()
        stage()
        out.append(t_fd / ((_clock() - t0) / len(problems)))
    return np.array(out)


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
    ap.add_argument("--no-block", action="store_true", help="leave out ipopt-block")
    ap.add_argument("--paired", type=int, default=16, metavar="ROUNDS",
                    help="rounds of the interleaved stage-newton vs slsqp-fd ratio (0: none)")
    args = ap.parse_args()
    global INIT
    INIT = args.init
    for name in args.models:
        run(name, args.grid, args.k, args.repeats, not args.no_block, args.paired)


if __name__ == "__main__":
    main()
