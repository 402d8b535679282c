"""The end-to-end cases of the issue-3 closing note: accuracy and label rate with the defaults.

Run:  python benchmarks/pipeline_cases.py

Prints one Markdown row per case: points, reference points, solved, err (14), RMS distance of
the automatic reference points to the true middle, labels correct, undecided, seconds.
"""

from __future__ import annotations

import time

import numpy as np

from mmcsa_sym import MMCSA
from mmcsa_sym.bench import datasets as D
from mmcsa_sym.bench.metrics import label_accuracy, target_error

CASES = [
    ("plane pair clean", lambda: D.plane_pair(n=20000, noise_fraction=0.0, seed=0), "two-planes"),
    ("plane pair 22.5%", lambda: D.plane_pair(n=20000, noise_fraction=0.225, seed=0), "two-planes"),
    (
        "sphere shell clean",
        lambda: D.sphere_shell(n=20000, noise_fraction=0.0, seed=0),
        "two-paraboloids",
    ),
    (
        "sphere shell 22.5%",
        lambda: D.sphere_shell(n=20000, noise_fraction=0.225, seed=0),
        "two-paraboloids",
    ),
    ("sine 22.5% two-lines", lambda: D.sine_curves(n=2000, seed=0), "two-lines"),
    ("double helix 22.5%", lambda: D.double_helix(n=3000, seed=0), "two-parabolas"),
    ("four curves 22.5%", lambda: D.four_curves(n=1000, seed=0), "four-parabolas"),
    (
        "four curves clean",
        lambda: D.four_curves(n=1000, noise_fraction=0.0, seed=0),
        "four-parabolas",
    ),
]


def main() -> None:
    for name, gen, model in CASES:
        d = gen()
        t = time.perf_counter()
        est = MMCSA(model).fit(d.points)
        err = target_error(est.targets_, d, success=est.success_)
        mid = (
            np.sqrt(np.mean(d.middle_distance(est.references_) ** 2)) / d.offset
            if d.n_sheets == 2
            else float("nan")
        )
        labels = 100 * label_accuracy(est.labels_, d.side)
        cells = [
            name,
            model,
            len(d.points),
            len(est.references_),
            f"{est.success_.sum()}/{len(est.success_)}",
            f"{err:.3g} ({err / d.offset:.3g} d)",
            f"{mid:.3f} d",
            f"{labels:.2f} %",
            f"{100 * (est.labels_ < 0).mean():.2f} %",
            f"{time.perf_counter() - t:.1f} s",
        ]
        print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)


if __name__ == "__main__":
    main()
