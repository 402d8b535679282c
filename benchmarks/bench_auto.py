"""model="auto" against the fixed model on the same cloud: CPU time of the whole fit, one process.

Run:  python benchmarks/bench_auto.py [--repeat N] [--exhaustive] [plane] [pair-clean] [three]

Clouds (automatic reference points): ``plane`` a single noisy sheet
(:func:`~mmcsa_sym.bench.datasets.single_sheet`), ``pair-clean`` a clean plane pair,
``three`` three layers. The fixed model is two-planes. Kernels are compiled (or found in the
cache) by a first, untimed fit of each. Every repeat times auto and then the fixed model in
the same process; the ratio is reported as the median and the range over the repeats.
``--exhaustive`` also fits auto once with every candidate solved at every reference point
(``selection={"screen": 0}``) and reports its time and how many reference points and labels
the default (screened) fit shares with it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mmcsa_sym import MMCSA
from mmcsa_sym.bench import datasets

CASES = {
    "plane": (lambda: datasets.single_sheet(n=2000, grid=5, seed=7), 1),
    "pair-clean": (lambda: datasets.plane_pair(n=2000, noise_fraction=0.0, grid=5, seed=8), 2),
    "three": (lambda: datasets.three_layers(n=2000, grid=5, seed=9), 3),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cases", nargs="*", help=f"any of {', '.join(CASES)} (default all)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--exhaustive", action="store_true",
                        help="also fit without screening and compare the choices")
    args = parser.parse_args()
    unknown = sorted(set(args.cases) - set(CASES))
    if unknown:
        parser.error(f"unknown case {unknown[0]!r} (choose from {', '.join(CASES)})")
    for name in args.cases or list(CASES):
        make, want = CASES[name]
        ds = make()
        MMCSA("auto", fit_sheets=False).fit(ds.points[:400])  # compile every candidate
        MMCSA("two-planes", fit_sheets=False).fit(ds.points[:400])
        t_auto, t_fixed = [], []
        for _ in range(args.repeat):
            t0 = time.process_time()
            auto = MMCSA("auto", fit_sheets=False).fit(ds.points)
            t_auto.append(time.process_time() - t0)
            t0 = time.process_time()
            MMCSA("two-planes", fit_sheets=False).fit(ds.points)
            t_fixed.append(time.process_time() - t0)
        ratio = np.array(t_auto) / np.array(t_fixed)
        counts = np.bincount(auto.n_sheets_[auto.success_])
        print(f"{name}: want {want} sheets, chosen per reference {counts.tolist()} "
              f"({len(auto.n_sheets_)} references); auto median {np.median(t_auto):.1f} s, "
              f"fixed median {np.median(t_fixed):.1f} s; ratio median {np.median(ratio):.1f}x "
              f"(range {ratio.min():.1f}-{ratio.max():.1f}x, {args.repeat} repeats)",
              flush=True)  # fmt: skip
        if args.exhaustive:
            t0 = time.process_time()
            full = MMCSA("auto", fit_sheets=False, selection={"screen": 0}).fit(ds.points)
            t_full = time.process_time() - t0
            same = np.mean(np.array(full.models_) == np.array(auto.models_))
            print(f"  without screening: {t_full:.1f} s ({t_full / np.median(t_fixed):.1f}x the "
                  f"fixed fit); chosen per reference "
                  f"{np.bincount(full.n_sheets_[full.success_]).tolist()}; the same model at "
                  f"{same:.1%} of the references, the same label at "
                  f"{np.mean(full.labels_ == auto.labels_):.2%} of the points", flush=True)


if __name__ == "__main__":
    main()
