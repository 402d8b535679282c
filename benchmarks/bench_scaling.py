"""Scaling of the local-solve stage: time against the number of reference points and against k.

Run:  python benchmarks/bench_scaling.py [--solvers ipopt batch] [--refine 0] [--quick]

Every configuration runs in a fresh process (so that its peak memory is its
own) on one core. The stage timed is :func:`mmcsa_sym.local.solve_local_models`
with ``n_jobs=1``: weights (4), initial guesses, the local solves and the
fallback chain, i.e. the ``local_solve`` stage of a fit. Data: the paper's
plane pair with 22.5 % noise (two-planes), m reference points on the middle
plane, and for each a KD-tree ball holding about k points on average.

Columns: the stage's CPU time, the time per reference point, the peak
resident memory of the process (``ru_maxrss``) and its growth during the
stage, and the fraction of local models solved.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

REFERENCE_COUNTS = (100, 1000, 10000)
NEIGHBOURHOOD_SIZES = (50, 100, 200, 400, 800)


def _rss_mib() -> float:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def one(solver: str, m: int, k: int, refine: int) -> dict:
    """One configuration, in this process."""
    from scipy.spatial import cKDTree

    from mmcsa_sym.bench.datasets import plane_pair
    from mmcsa_sym.local import solve_local_models
    from mmcsa_sym.solver import LocalSolver, padded_size

    grid = round(np.sqrt(m))
    # Enough points for k neighbours well inside the square at every size.
    data = plane_pair(n=max(20000, 40 * k), noise_fraction=0.225, grid=grid, seed=1)
    refs = data.references
    tree = cKDTree(data.points)
    radius = float(np.median(tree.query(refs, k=k)[0][:, -1]))
    index = [np.asarray(b) for b in tree.query_ball_point(refs, radius)]
    scale = np.array(
        [
            np.max(np.linalg.norm(data.points[i] - r, axis=1))
            for i, r in zip(index, refs, strict=True)
        ]
    )
    # Solvers and compiled kernels are built outside the timing, as a warm cache would.
    warm = solve_local_models("two-planes", data.points, refs[:2], index[:2], scale[:2],
                              solver=solver, refine=refine)  # fmt: skip
    assert warm.success.all()
    local = LocalSolver("two-planes")
    for size in {padded_size(len(i)) for i in index}:
        local.nlp(size)
    before = _rss_mib()
    t0 = time.process_time()
    out = solve_local_models(
        "two-planes", data.points, refs, index, scale, solver=solver, refine=refine
    )
    seconds = time.process_time() - t0
    return {
        "solver": solver,
        "m": len(refs),
        "k": int(np.median([len(i) for i in index])),
        "seconds": seconds,
        "ms_per_model": 1e3 * seconds / len(refs),
        "peak_mib": _rss_mib(),
        "growth_mib": _rss_mib() - before,
        "solved": float(np.mean(out.success)),
    }


def run_child(solver: str, m: int, k: int, refine: int) -> dict:
    cmd = [sys.executable, __file__, "--one", solver, str(m), str(k), "--refine", str(refine)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def table(rows: list[dict], title: str) -> None:
    print(f"\n{title}")
    print(f"{'solver':7s} {'m':>6s} {'k':>5s} {'CPU s':>8s} {'ms/model':>9s} "
          f"{'peak MiB':>9s} {'growth MiB':>11s} {'solved':>7s}")  # fmt: skip
    for r in rows:
        print(f"{r['solver']:7s} {r['m']:6d} {r['k']:5d} {r['seconds']:8.2f} "
              f"{r['ms_per_model']:9.3f} {r['peak_mib']:9.0f} {r['growth_mib']:11.1f} "
              f"{r['solved']:7.3f}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solvers", nargs="+", default=["ipopt", "batch"])
    ap.add_argument("--refine", type=int, default=0, help="assignment refit rounds (0: paper)")
    ap.add_argument("--quick", action="store_true", help="m up to 1000, k up to 400")
    ap.add_argument("--one", nargs=3, metavar=("SOLVER", "M", "K"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        solver, m, k = args.one
        print(json.dumps(one(solver, int(m), int(k), args.refine)))
        return
    counts = REFERENCE_COUNTS[:-1] if args.quick else REFERENCE_COUNTS
    sizes = NEIGHBOURHOOD_SIZES[:-1] if args.quick else NEIGHBOURHOOD_SIZES
    rows = [run_child(s, m, 200, args.refine) for m in counts for s in args.solvers]
    table(rows, f"time against the number of reference points (k = 200, refine = {args.refine})")
    rows = [run_child(s, 256, k, args.refine) for k in sizes for s in args.solvers]
    table(rows, f"time against k (m = 256, refine = {args.refine})")


if __name__ == "__main__":
    main()
