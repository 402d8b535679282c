"""model="auto" against the fixed model on the same cloud: CPU time of the whole fit, one process.

Run:  python benchmarks/bench_auto.py [plane] [pair-clean] [three]

Clouds (automatic reference points): ``plane`` a single noisy sheet
(:func:`~mmcsa_sym.bench.datasets.single_sheet`), ``pair-clean`` a clean plane pair,
``three`` three layers. The fixed model is two-planes. Kernels are compiled (or found in the
cache) by a first, untimed fit of each.
"""

from __future__ import annotations

import sys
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
    names = sys.argv[1:] or list(CASES)
    for name in names:
        make, want = CASES[name]
        ds = make()
        MMCSA("auto", fit_sheets=False).fit(ds.points[:400])  # compile every candidate
        t0 = time.process_time()
        auto = MMCSA("auto", fit_sheets=False).fit(ds.points)
        t_auto = time.process_time() - t0
        t0 = time.process_time()
        MMCSA("two-planes", fit_sheets=False).fit(ds.points)
        t_fixed = time.process_time() - t0
        counts = np.bincount(auto.n_sheets_[auto.success_])
        print(f"{name}: want {want} sheets, chosen per reference {counts.tolist()} "
              f"({len(auto.n_sheets_)} references); auto {t_auto:.1f} s, fixed {t_fixed:.1f} s, "
              f"ratio {t_auto / t_fixed:.1f}x", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
