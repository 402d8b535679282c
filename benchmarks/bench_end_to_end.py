"""End to end: `mmcsa-sym fit` on generated two-sheet clouds of 0.25, 0.5 and 1 million points.

Run:  python benchmarks/bench_end_to_end.py [--sizes 250000,500000,1000000] [--workers 1]
      python benchmarks/bench_end_to_end.py --sizes 1000000 --workers 2 --paired 3

Each size is the noisy plane pair of the paper (d = 0.02, noise 22.5 % of d, (x, y) in
[-0.5, 0.5]^2), written to a .npy file and fitted by the command line in a fresh process
with automatic reference points; the peak resident memory of that process is read from
getrusage. Prints seconds per stage (from summary.json), the rest of the command (reading,
writing every output file, start-up), the total, the peak memory and the time ratio between
consecutive sizes (linear cost: doubling n costs <= 2.2x).

The floor of issue 11 is timed in this process right before each fit: ``np.load`` of the
cloud, ``cKDTree`` of its points and a k = 16 query of all of them (one thread), the least
any method that looks at every point's neighbours must spend; ``vs floor`` is the fit's wall
time over it.
"""

from __future__ import annotations

import argparse
import itertools
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.bench.metrics import label_accuracy, target_error


def run(n_points: int, workers: int, tmp: Path) -> dict:
    data = plane_pair(n=n_points // 2, noise_fraction=0.225, seed=0)
    src = tmp / f"cloud-{n_points}.npy"
    np.save(src, data.points)
    out = tmp / f"out-{n_points}"
    t0 = time.perf_counter()
    pts = np.load(src)
    cKDTree(pts).query(pts, k=16)
    floor = time.perf_counter() - t0
    del pts
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "mmcsa_sym.cli",
            "fit",
            str(src),
            "--model",
            "two-planes",
            "--out",
            str(out),
            "--quiet",
            "--no-preview",
            "--overwrite",
            "--workers",
            str(workers),
        ],
        check=True,
    )
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # KiB, max over children
    summary = json.loads((out / "summary.json").read_text())
    targets = np.loadtxt(out / "targets.csv", delimiter=",", skiprows=1)
    m = summary["counts"]["references"]
    t = targets[:, 2:5].reshape(m, 2, 3)
    labels = np.loadtxt(out / "labels.csv", delimiter=",", skiprows=1, dtype=int)[:, 1]
    return {
        "n": n_points,
        "wall": wall,
        "floor": floor,
        "peak_gib": max(peak, before) / 2**20,
        "stages": summary["run"]["timings"],
        "references": m,
        "err_over_d": target_error(t, data) / data.offset,
        "labels": label_accuracy(labels, data.side),
    }


def paired_workers(sizes: list[int], workers: int, rounds: int) -> None:
    """The speed-up of ``--workers`` from fits that alternate with one-worker fits.

    A shared VM's speed drifts by up to 2x over minutes, so a one-worker run and a
    many-worker run minutes apart say little; alternating them, each round's ratio of wall
    times sees both at nearly the same speed. Prints every pair and the median ratio.
    """
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            ratios = []
            for r in range(rounds):
                one = run(n, 1, Path(tmp))
                many = run(n, workers, Path(tmp))
                ratios.append(one["wall"] / many["wall"])
                print(f"n={n:>8d}  round {r}: workers 1 {one['wall']:.1f} s, workers {workers} "
                      f"{many['wall']:.1f} s, x{ratios[-1]:.2f}", flush=True)  # fmt: skip
            print(f"n={n:>8d}  --workers {workers} vs 1 over {rounds} alternating rounds: "
                  f"median x{np.median(ratios):.2f} (min {min(ratios):.2f}, max "
                  f"{max(ratios):.2f})")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="250000,500000,1000000")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--paired", type=int, default=0, metavar="ROUNDS",
                    help="instead: ROUNDS of one fit with --workers 1 then one with --workers "
                         "N (N from --workers), alternately, for each size")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    if args.paired:
        paired_workers(sizes, args.workers, args.paired)
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            rows.append(run(n, args.workers, Path(tmp)))
            r = rows[-1]
            stages = "  ".join(f"{k} {v:.2f}" for k, v in r["stages"].items())
            rest = r["wall"] - sum(r["stages"].values())
            print(
                f"n={n:>8d}  wall {r['wall']:.1f} s  floor {r['floor']:.1f} s  "
                f"vs floor {r['wall'] / r['floor']:.1f}x  peak {r['peak_gib']:.2f} GiB  "
                f"refs {r['references']}  err/d {r['err_over_d']:.3f}  "
                f"labels {100 * r['labels']:.2f} %  | {stages}  rest {rest:.2f}",
                flush=True,
            )
    for a, b in itertools.pairwise(rows):
        print(f"n {a['n']} -> {b['n']}: time x{b['wall'] / a['wall']:.2f}")


if __name__ == "__main__":
    main()
