"""Speed-up of the local solves on dask.distributed: serial vs 1 and 2 LocalCluster workers.

Run:  python benchmarks/bench_dask.py [--n 20000] [--grid 20] [--repeats 3]

The cloud is the noisy plane pair (22.5 % of the offset, ``n`` points per
sheet) with a ``grid`` x ``grid`` grid of reference points (400 by default).
Each configuration is timed ``repeats`` times; the median is reported:

* ``serial``: in this process (its solvers are built once, in the first repeat);
* ``dask, new cluster``: ``MMCSA(executor="dask", n_jobs=w)``, which starts a
  LocalCluster of w workers for every fit and closes it afterwards, so every
  repeat pays the start-up and builds the solvers in fresh workers;
* ``dask, running cluster``: ``executor=dask_map(address)`` on a LocalCluster
  of w workers started once, as with a real cluster: after the first repeat
  the workers' solvers are built.

"fit" is the whole fit, "local" its local-solve stage (where the dask work
runs, cluster start-up included). Every run's targets and labels are checked
bit for bit against the serial run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.distributed import dask_map
from mmcsa_sym.estimator import MMCSA


def _time(make, points, references, repeats):
    fits, local, est = [], [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        est = make().fit(points, references=references)
        fits.append(time.perf_counter() - t0)
        local.append(est.timings_["local_solve"])
    return statistics.median(fits), statistics.median(local), est


def main() -> None:
    import distributed

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="points per sheet")
    ap.add_argument("--grid", type=int, default=20, help="grid x grid reference points")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--solver", default="batch", choices=["batch", "ipopt"])
    args = ap.parse_args()

    data = plane_pair(n=args.n, noise_fraction=0.225, grid=args.grid, seed=0)
    pts, refs = data.points, data.references
    print(
        f"plane pair, {len(pts)} points, {len(refs)} reference points, "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start, "
        f"median of {args.repeats}"
    )
    rows = []
    base_fit, base_local, base = _time(
        lambda: MMCSA("two-planes", solver=args.solver), pts, refs, args.repeats
    )
    rows.append(("serial", base_fit, base_local))

    def check(est):
        assert est.targets_.tobytes() == base.targets_.tobytes()
        assert est.labels_.tobytes() == base.labels_.tobytes()

    for w in args.workers:
        fit, local, est = _time(
            lambda w=w: MMCSA("two-planes", solver=args.solver, executor="dask", n_jobs=w),
            pts,
            refs,
            args.repeats,
        )
        check(est)
        rows.append((f"dask, new cluster, {w} worker{'s' * (w > 1)}", fit, local))
    for w in args.workers:
        with distributed.LocalCluster(
            n_workers=w, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster:
            hook = dask_map(cluster.scheduler_address)
            fit, local, est = _time(
                lambda hook=hook: MMCSA("two-planes", solver=args.solver, executor=hook),
                pts,
                refs,
                args.repeats,
            )
        check(est)
        rows.append((f"dask, running cluster, {w} worker{'s' * (w > 1)}", fit, local))

    print(f"{'executor':34s} {'fit s':>7s} {'local s':>8s} {'speed-up fit':>13s} {'local':>7s}")
    for name, fit, local in rows:
        print(
            f"{name:34s} {fit:7.2f} {local:8.2f} {base_fit / fit:12.2f}x {base_local / local:6.2f}x"
        )
    print(f"load average {os.getloadavg()[0]:.1f} at the end; all results identical to serial")


if __name__ == "__main__":
    main()
