"""Sheet meshes and thickness maps on generated walls of every shape: the surfaces report.

For each wall (sphere shell, tube, bent sheet, bowl whose rim folds over, wall thickening
linearly from d to 2d) this fits the default two-paraboloids model (two-planes for the flat
wall) and measures, per sheet: the mesh topology (Euler characteristic, boundary loops,
non-manifold edges), its median and 95th-percentile distance to the true side in units of the
noise σ, the share of the true side within 1.5 mesh spacings of the mesh, the share of faces
that cross the wall; and for the wall: the RMS relative error and median bias of the thickness
at the reference points, and the RMS of error/std.

Run:  python benchmarks/surface_report.py [--out reports/surfaces] [--seed 0]
Writes results.json, README.md and the bowl's preview.png and thickness.png into --out.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym import MMCSA
from mmcsa_sym.bench import walls
from mmcsa_sym.meshing import boundary_loops, edge_counts, euler_characteristic

CASES = {
    "sphere shell": (lambda s: walls.sphere_shell(n=60000, seed=s), "two-paraboloids"),
    "tube": (lambda s: walls.tube(n=60000, seed=s), "two-paraboloids"),
    "bent sheet": (lambda s: walls.bent_sheet(seed=s), "two-paraboloids"),
    "bowl": (lambda s: walls.bowl(seed=s), "two-paraboloids"),
    "linear wall": (lambda s: walls.linear_wall(seed=s), "two-planes"),
}


def measure(wall: walls.Wall, est: MMCSA) -> dict:
    rows = []
    for sh in est.sheets_:
        side = int(np.bincount(wall.side[est.labels_ == sh.index]).argmax())
        m = sh.mesh
        own = wall.distance(m.vertices, side)
        on_side = wall.side_of(m.vertices) == side
        true = wall.sample_side(side, 20000, seed=99)
        gap, _ = cKDTree(m.vertices).query(true)
        rows.append({
            "sheet": sh.index,
            "true_side": side,
            "vertices": m.n_vertices,
            "faces": len(m.faces),
            "euler": euler_characteristic(m.vertices, m.faces),
            "boundary_loops": boundary_loops(m.faces),
            "non_manifold_edges": int(np.count_nonzero(edge_counts(m.faces) > 2)),
            "median_dist_sigma": float(np.median(own) / wall.noise),
            "p95_dist_sigma": float(np.percentile(own, 95) / wall.noise),
            "coverage_1.5h": float(np.mean(gap <= 1.5 * est.mesh_spacing_)),
            "faces_crossing": float(np.mean(~on_side[m.faces].all(axis=1))),
        })
    t = est.thickness_[:, 0]
    true_t = wall.true_thickness(est.references_)
    rel = (t - true_t) / true_t
    return {
        "points": len(wall.points),
        "noise_over_d": wall.noise / wall.thickness,
        "references": len(est.references_),
        "mesh_spacing": est.mesh_spacing_,
        "labels_correct": float(np.max([np.mean(est.labels_ == wall.side),
                                        np.mean(est.labels_ == 1 - wall.side)])),
        "sheets": rows,
        "thickness_rms_rel": float(np.sqrt(np.nanmean(rel**2))),
        "thickness_median_bias": float(np.nanmedian(rel)),
        "thickness_rms_z": float(np.sqrt(np.nanmean(((t - true_t) / est.thickness_std_[:, 0])
                                                    ** 2))),
        "timings": {k: round(v, 3) for k, v in est.timings_.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="reports/surfaces")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name, (make, model) in CASES.items():
        wall = make(args.seed)
        t0 = time.perf_counter()
        est = MMCSA(model).fit(wall.points)
        r = measure(wall, est)
        r["model"] = model
        r["seconds"] = time.perf_counter() - t0
        results[name] = r
        print(f"{name}: {json.dumps(r['sheets'])}")
        if name == "bowl":
            from mmcsa_sym.plotting import plot_fit, plot_thickness

            plot_fit(est, wall.points, out / "bowl-preview.png",
                     title="bowl: 60,000 points, 3x more on the inside, noise 0.15 d")
            plot_thickness(est, out / "bowl-thickness.png")
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    lines = [
        "# Sheet meshes and thickness maps on generated walls",
        "",
        f"`python benchmarks/surface_report.py --seed {args.seed}` (one seed). Distances are to",
        "the exact sides, in units of the noise σ; coverage is the share of the true side within",
        "1.5 mesh spacings of the mesh; χ the Euler characteristic.",
        "",
        "| wall | model | points | refs | sheet | χ | loops | non-manifold | median / σ | "
        "p95 / σ | coverage | crossing | labels | thickness RMS rel. | bias | RMS z |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        for s in r["sheets"]:
            lines.append(
                f"| {name} | {r['model']} | {r['points']} | {r['references']} | {s['sheet']} | "
                f"{s['euler']} | {s['boundary_loops']} | {s['non_manifold_edges']} | "
                f"{s['median_dist_sigma']:.3f} | {s['p95_dist_sigma']:.2f} | "
                f"{s['coverage_1.5h']:.4f} | {s['faces_crossing']:.4f} | "
                f"{r['labels_correct']:.4f} | {r['thickness_rms_rel']:.2%} | "
                f"{r['thickness_median_bias']:+.2%} | {r['thickness_rms_z']:.2f} |")
    lines += ["", "![bowl](bowl-preview.png)", "", "![bowl thickness](bowl-thickness.png)", ""]
    (out / "README.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
