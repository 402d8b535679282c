"""Per-model local solve time: median over 100 solves at k = 200, and IPOPT iteration counts.

Run:  python benchmarks/bench_models.py [--repeats 100] [--k 200]

Neighbourhoods are the k = 200 nearest points of the reference points of seeded,
noisy (22.5 % of the offset) datasets: curve models on the B-spline curve pair
(four-parabolas on the four curves, MPA on one side only), surface models on the
elliptic paraboloid pair (MPA on one side only). Each timed solve includes the
initial guess, as in a fit.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.bench.datasets import bspline_curves, elliptic_paraboloid_pair, four_curves
from mmcsa_sym.neighbourhoods import gauss_weights
from mmcsa_sym.solver import LocalSolver
from mmcsa_sym.spec import builtin_model_names, load_model


def neighbourhoods(name: str, k: int, count: int):
    spec = load_model(name)
    if spec.kind == "surface":
        data = elliptic_paraboloid_pair(n=20000, noise_fraction=0.225, seed=1)
    elif spec.s == 4:
        data = four_curves(n=4000, seed=1)
    else:
        data = bspline_curves(n=4000, seed=1)
    pts = data.points if spec.s > 1 else data.points[data.side == 0]
    refs = data.references
    if spec.s == 1:
        # MPA: the reference points of one side are that side's own middle.
        refs = refs + 0.0
    tree = cKDTree(pts)
    _, idx = tree.query(refs, k=k)
    out = []
    for i in range(count):
        j = i % len(refs)
        nb = pts[idx[j]]
        out.append((refs[j], nb, gauss_weights(nb, refs[j])))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--k", type=int, default=200)
    args = ap.parse_args()
    print(f"{'model':18s} {'median ms':>10s} {'min ms':>8s} {'max ms':>8s} "
          f"{'nit median':>10s} {'nit max':>8s} {'solved':>7s}")
    for name in builtin_model_names():
        solver = LocalSolver(name)
        cases = neighbourhoods(name, args.k, args.repeats)
        solver.solve(*cases[0])  # build the solver outside the timing
        times, nits, ok = [], [], 0
        for ref, nb, w in cases:
            t0 = time.perf_counter()
            res = solver.solve(ref, nb, w)
            times.append(time.perf_counter() - t0)
            nits.append(res.nit)
            ok += res.success
        t = np.array(times) * 1e3
        print(f"{name:18s} {np.median(t):10.2f} {t.min():8.2f} {t.max():8.2f} "
              f"{np.median(nits):10.0f} {max(nits):8d} {ok:4d}/{len(cases)}")


if __name__ == "__main__":
    main()
