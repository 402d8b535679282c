"""The experiments of the paper (Sect. 5) and beyond it: protocol, runs and scores.

Every run is a plain function of a :class:`Protocol`; the numbers it returns are JSON-able
dicts, and the fitted objects needed by the figures are kept in :class:`Artifacts`.

Scores (all against the exact geometry of :mod:`mmcsa_sym.bench.datasets`)
--------------------------------------------------------------------
``err``
    The paper's err (14): sqrt(sum_i sum_j d_ij^2 / m) over the solved reference points, d_ij the
    distance of target point j of reference i to its true sheet (sheets matched by the
    permutation with the least total squared distance). A one-sheet method (MPA) has one target
    per reference; it stands in for every true sheet, d_ij being the distance of that target to
    true sheet j.
``sheet_err``
    The same sum for the fitted B-spline sheets: sqrt(sum_j mean_q dist(q, true sheet j)^2), q the
    points of a regular parameter grid on fitted sheet j (see :func:`sheet_points`) over the
    region spanned by the reference points; for MPA its one sheet against every true sheet.
``label_accuracy``
    Fraction of input points labelled with their true side (up to a relabelling of the sheets).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import permutations
from typing import Any

import numpy as np

from mmcsa_sym.bench.datasets import DATASETS, PAPER_NOISE_FRACTION, PAPER_OFFSET, Dataset
from mmcsa_sym.bench.metrics import label_accuracy
from mmcsa_sym.sheet import single_patches

__all__ = [
    "COMPARISON_DATA",
    "COMPARISON_METHODS",
    "CURVE_EXPERIMENTS",
    "EXPERIMENTS",
    "FULL",
    "QUICK",
    "SWEEP_METHODS",
    "TABLE_EXPERIMENTS",
    "Artifacts",
    "Experiment",
    "Protocol",
    "Runner",
    "outward_errors",
    "over_references",
    "score",
    "sheet_points",
    "true_offsets",
    "wall_coordinates",
    "wall_offset",
    "wall_position",
]

#: Paper objective as is (refine=0) and ours (assignment refit, the estimator's default).
VARIANTS = {"paper": 0, "ours": 3}


# --------------------------------------------------------------------------- protocol


@dataclass(frozen=True)
class Protocol:
    """Every parameter of a reproduction run.

    Attributes
    ----------
    name : {"full", "quick"}
    seeds : tuple of int
        Seeds of every experiment with a table row or a figure.
    n_per_sheet : int
        Points per sheet of the surface experiments (per scan for the cylinder scan).
    grid : int
        The surface experiments use the grid x grid cell centres of the domain, on the true
        middle surface, as reference points (the paper's 64 = 8 x 8).
    offset : float
        Wall thickness d of the surface experiments.
    noise_fraction : float
        Noise std / d of the noisy experiments.
    radius_factor : float
        Radius of B_x / estimated thickness.
    curve_scale : float
        Point counts of the curve experiments, relative to the generators' defaults.
    sweep_seeds : tuple of int
        Seeds of the noise and density sweeps and of the init and reference comparisons.
    noise_levels : tuple of float
        Noise std / d of the noise sweep.
    densities : tuple of int
        Points per sheet of the density sweep.
    init_cases : tuple of str
        Experiments of the initial-guess comparison.
    reference_rows : tuple of str
        Table rows re-run with reference points found from the data.
    figure_points : int
        At most this many points are drawn per panel.
    dpi : int
    """

    name: str
    seeds: tuple[int, ...]
    n_per_sheet: int
    grid: int
    offset: float
    noise_fraction: float
    radius_factor: float
    curve_scale: float
    sweep_seeds: tuple[int, ...]
    noise_levels: tuple[float, ...]
    densities: tuple[int, ...]
    init_cases: tuple[str, ...]
    reference_rows: tuple[str, ...]
    figure_points: int
    dpi: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "seeds": list(self.seeds),
            "n_per_sheet": self.n_per_sheet,
            "grid": self.grid,
            "references": self.grid**2,
            "offset": self.offset,
            "noise_fraction": self.noise_fraction,
            "noise_std": self.noise_fraction * self.offset,
            "noise_model": "isotropic Gaussian, std = noise_fraction * offset, added after the "
            "offset (cylinder scan: along the viewing rays, see its dataset parameters)",
            "radius_factor": self.radius_factor,
            "thickness": "estimated from the data, one global value per cloud",
            "weight": "gauss",
            "init": "cluster",
            "refine": VARIANTS,
            "curve_scale": self.curve_scale,
            "sweep_seeds": list(self.sweep_seeds),
            "noise_levels": list(self.noise_levels),
            "densities": list(self.densities),
            "init_cases": list(self.init_cases),
            "reference_rows": list(self.reference_rows),
            "n_jobs": 1,
        }


FULL = Protocol(
    name="full",
    seeds=(0, 1, 2, 3, 4),
    n_per_sheet=20000,
    grid=8,
    offset=PAPER_OFFSET,
    noise_fraction=PAPER_NOISE_FRACTION,
    radius_factor=2.5,
    curve_scale=1.0,
    sweep_seeds=(0, 1, 2),
    noise_levels=(0.0, 0.05, 0.1, 0.15, 0.225, 0.3, 0.4),
    densities=(2000, 5000, 10000, 20000, 40000),
    init_cases=("fig10-plane-noisy", "fig12-sphere-noisy", "fig14-elliptic-noisy",
                "fig16-hyperbolic-noisy", "fig07-four-curves"),
    reference_rows=tuple(f"fig{k:02d}" for k in range(9, 17)),
    figure_points=12000,
    dpi=100,
)

QUICK = Protocol(
    name="quick",
    seeds=(0,),
    n_per_sheet=2000,
    grid=4,
    offset=PAPER_OFFSET,
    noise_fraction=PAPER_NOISE_FRACTION,
    radius_factor=2.5,
    curve_scale=0.5,
    sweep_seeds=(0,),
    noise_levels=(0.0, 0.4),
    densities=(1000, 2000),
    init_cases=("fig10-plane-noisy",),
    reference_rows=("fig10",),
    figure_points=3000,
    dpi=50,
)


# --------------------------------------------------------------------------- experiments


@dataclass(frozen=True)
class Experiment:
    """One experiment of the paper: a dataset, a model, and where it appears.

    Attributes
    ----------
    key : str
        File stem of its figure, e.g. ``"fig10-plane-noisy"``.
    figure : str
        The paper's figure, e.g. ``"Fig. 10"``.
    title : str
    dataset : str
        A key of :data:`mmcsa_sym.bench.datasets.DATASETS`.
    model : str
        A built-in model.
    noisy : bool
        Noise std = protocol noise fraction x offset (else clean).
    table : str, optional
        ``"1"`` or ``"2"`` for the rows of the paper's tables.
    row : str, optional
        The row's label in the paper.
    paper : float, optional
        The paper's err (14).
    """

    key: str
    figure: str
    title: str
    dataset: str
    model: str
    noisy: bool = True
    table: str | None = None
    row: str | None = None
    paper: float | None = None

    @property
    def kind(self) -> str:
        return "curve" if self.dataset in CURVE_DATASETS else "surface"

    def dataset_kwargs(self, protocol: Protocol, seed: int) -> dict[str, Any]:
        """Generator arguments of this experiment under `protocol`."""
        noise = protocol.noise_fraction if self.noisy else 0.0
        if self.kind == "curve":
            n = max(50, round(CURVE_DATASETS[self.dataset] * protocol.curve_scale))
            return {"n": n, "noise_fraction": noise, "seed": seed}
        return {
            "n": protocol.n_per_sheet,
            "offset": protocol.offset,
            "noise_fraction": noise,
            "grid": protocol.grid,
            "seed": seed,
        }


# Default points per curve of the curve generators (their offsets and references are kept).
CURVE_DATASETS = {"sine": 1000, "bspline": 1000, "four-curves": 500, "double-helix": 2000}

TABLE_EXPERIMENTS = (
    Experiment("fig09-plane-clean", "Fig. 9", "Plane, clean data, two planes", "plane",
               "two-planes", False, "1", "Plane (clean data)", 6.3738e-7),
    Experiment("fig10-plane-noisy", "Fig. 10", "Plane, 22.5 % noise, two planes", "plane",
               "two-planes", True, "1", "Plane (with 22.5 % noise)", 8.9128e-4),
    Experiment("fig11-sphere-clean", "Fig. 11", "Sphere, clean data, two planes", "sphere",
               "two-planes", False, "1", "Sphere (clean data)", 9.6911e-4),
    Experiment("fig12-sphere-noisy", "Fig. 12", "Sphere, 22.5 % noise, two planes", "sphere",
               "two-planes", True, "1", "Sphere (with 22.5 % noise)", 0.0039),
    Experiment("fig13-elliptic-clean", "Fig. 13", "Elliptic paraboloid, clean data, two "
               "paraboloids", "elliptic-paraboloid", "two-paraboloids", False, "2",
               "Elliptical paraboloid (clean data)", 1.1033e-4),
    Experiment("fig14-elliptic-noisy", "Fig. 14", "Elliptic paraboloid, 22.5 % noise, two "
               "paraboloids", "elliptic-paraboloid", "two-paraboloids", True, "2",
               "Elliptical paraboloid (22.5 % noise)", 0.0051),
    Experiment("fig15-hyperbolic-clean", "Fig. 15", "Hyperbolic paraboloid, clean data, two "
               "paraboloids", "hyperbolic-paraboloid", "two-paraboloids", False, "2",
               "Hyperbolic paraboloid (clean data)", 1.0736e-4),
    Experiment("fig16-hyperbolic-noisy", "Fig. 16", "Hyperbolic paraboloid, 22.5 % noise, two "
               "paraboloids", "hyperbolic-paraboloid", "two-paraboloids", True, "2",
               "Hyperbolic paraboloid (22.5 % noise)", 0.0062),
)

CURVE_EXPERIMENTS = (
    Experiment("fig03-sine", "Fig. 3", "Sine curve and its offset, two lines", "sine",
               "two-lines"),
    Experiment("fig05-bspline", "Fig. 5", "Quadratic B-spline and its offset, two parabolas",
               "bspline", "two-parabolas"),
    Experiment("fig07-four-curves", "Fig. 7", "Four curves, four parabolas", "four-curves",
               "four-parabolas"),
    Experiment("fig08-double-helix", "Fig. 8", "Double helix (space curves), two parabolas",
               "double-helix", "two-parabolas"),
)

OTHER_SURFACE_EXPERIMENTS = (
    Experiment("fig17-parabolic-cylinder", "Fig. 17", "Parabolic cylinder, non-uniform "
               "sampling, 22.5 % noise, two paraboloids", "parabolic-cylinder",
               "two-paraboloids"),
    Experiment("fig18-cylinder-scan", "Fig. 18", "Simulated scan of a cylindrical part, two "
               "planes", "cylinder-scan", "two-planes"),
)

EXPERIMENTS = CURVE_EXPERIMENTS + TABLE_EXPERIMENTS + OTHER_SURFACE_EXPERIMENTS

#: Methods of the noise and density sweeps: label -> (model or baseline, refine).
SWEEP_METHODS = {
    "MMSA two planes (ours)": ("two-planes", 3),
    "MMSA two planes (paper objective)": ("two-planes", 0),
    "MMSA two paraboloids (ours)": ("two-paraboloids", 3),
    "MPA (s = 1)": ("mpa-surface", 3),
    "cluster baseline": ("cluster", None),
    "boundary approximation": ("boundary", None),
}

#: Data of the Fig. 19 comparison: the scan (as the paper), the noisy sphere, and the noisy plane
#: (a flat wall, where each cluster's plane is the exact model).
COMPARISON_DATA = ("fig18-cylinder-scan", "fig12-sphere-noisy", "fig10-plane-noisy")

#: Fig. 19 methods, in the paper's order (a)-(c), then the practitioner's baseline (d).
COMPARISON_METHODS = {
    "(a) MPA + surface fitting": ("mpa-surface", 3),
    "(b) boundary approximation": ("boundary", None),
    "(c) MMSA + surface fitting (paper objective)": ("two-planes", 0),
    "(c) MMSA + surface fitting (ours)": ("two-planes", 3),
    "(d) cluster split + plane fits": ("cluster", None),
}


# ----------------------------------------------------------------- scores and wall geometry


def over_references(ds: Dataset, points: np.ndarray) -> np.ndarray:
    """(p,) bool: the position along the wall lies in the box spanned by the reference points."""
    ref_pos = wall_position(ds, ds.references)
    pos = wall_position(ds, points)
    lo, hi = ref_pos.min(axis=0), ref_pos.max(axis=0)
    tol = 1e-9 * (hi - lo)
    return np.all((pos >= lo - tol) & (pos <= hi + tol), axis=1)


def sheet_points(sheet: Any, ds: Dataset) -> np.ndarray:
    """(q, d) points of a fitted sheet over the region spanned by the reference points.

    The points of a regular parameter grid on the supported part of the sheet (120 x 120 for
    surfaces, 2000 for curves), of which those over the reference points' box (see
    :func:`over_references`) are kept: beyond it the spline only extrapolates.
    """
    if hasattr(sheet, "support"):
        g = sheet.support.shape[0]
        q = sheet.sample(g, g)[sheet.support]
    else:
        q = sheet.sample(2000)
    return q[over_references(ds, q)]


def wall_position(ds: Dataset, points: np.ndarray) -> np.ndarray:
    """(p, 2) position along the wall of points (p, d).

    (x, y) for graphs z = f(x, y), (arc length, z) on the middle cylinder of the scan, (x, 0)
    for plane curves and (t, 0), t = z / rise, for the helix.
    """
    points = np.asarray(points, dtype=float)
    if ds.name == "cylinder-scan":
        r = ds.params["radius"] + ds.offset / 2
        return np.column_stack([r * np.arctan2(points[:, 1], points[:, 0]), points[:, 2]])
    if ds.name == "double-helix":
        return np.column_stack([points[:, 2] / ds.params["rise"], np.zeros(len(points))])
    if points.shape[1] == 2:
        return np.column_stack([points[:, 0], np.zeros(len(points))])
    return points[:, :2].copy()


def wall_offset(ds: Dataset, points: np.ndarray) -> np.ndarray:
    """(p,) signed offset of points (p, d) from the true middle sheet, in units of d.

    Only the exact distances to the first and last sheet are used: for a point on a normal line
    shared by offset sheets at 0 and L = (s - 1) d, o = (d_0^2 - d_L^2 + L^2) / (2 L) is its
    height above sheet 0, so o - L / 2 is its height above the middle.
    """
    points = np.asarray(points, dtype=float)
    big = (ds.n_sheets - 1) * ds.offset
    d0 = ds.distance(points, 0)
    d1 = ds.distance(points, ds.n_sheets - 1)
    return ((d0**2 - d1**2 + big**2) / (2 * big) - big / 2) / ds.offset


def wall_coordinates(ds: Dataset, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`wall_position` and :func:`wall_offset` of the same points."""
    return wall_position(ds, points), wall_offset(ds, points)


def true_offsets(ds: Dataset) -> np.ndarray:
    """Offsets of the true sheets from the middle, in units of d: (j - (s - 1) / 2)."""
    return np.arange(ds.n_sheets) - (ds.n_sheets - 1) / 2


def outward_errors(ds: Dataset, targets: np.ndarray) -> np.ndarray:
    """Signed error along the normal of every valid target, in units of d, outward positive."""
    t = targets[np.all(np.isfinite(targets), axis=(1, 2))].reshape(-1, targets.shape[2])
    if len(t) == 0:
        return np.zeros(0)
    o = wall_offset(ds, t)
    true = true_offsets(ds)
    nearest = true[np.argmin(np.abs(o[:, None] - true[None, :]), axis=1)]
    return (o - nearest) * np.sign(nearest)



def _match(dist2: np.ndarray) -> tuple[int, ...]:
    """Permutation p minimising sum_j dist2[j, p[j]] (s found sheets, s true ones)."""
    s = dist2.shape[0]
    return min(permutations(range(s)), key=lambda p: sum(dist2[j, p[j]] for j in range(s)))


def score(
    targets: np.ndarray,
    success: np.ndarray,
    sheets: list,
    ds: Dataset,
) -> dict[str, Any]:
    """err (14), per-sheet RMS and the fitted sheets' error against the exact sheets.

    Parameters
    ----------
    targets : (m, s, d) float
        s == ds.n_sheets, or s == 1 (one sheet standing in for all, as MPA).
    success : (m,) bool
    sheets : list of fitted sheets (or SheetFitError), possibly empty
    ds : Dataset

    Returns
    -------
    dict with ``err``, ``rms`` (per true sheet), ``solved``, ``references``, ``sheet_err``,
    ``sheet_rms`` (per true sheet) and ``sheet_errors`` (messages of sheets that could not be
    fitted).
    """
    s, n_true = targets.shape[1], ds.n_sheets
    if s not in (1, n_true):
        raise ValueError(f"{s} sheets found, the truth has {n_true}")
    ok = np.asarray(success, dtype=bool) & np.all(np.isfinite(targets), axis=(1, 2))
    t = targets[ok]
    # dist[j, k]: distances of found sheet j's targets to true sheet k.
    dist = np.array([[ds.distance(t[:, j], k) for k in range(n_true)] for j in range(s)])
    if s == 1:
        per = dist[0]
    else:
        p = _match(np.sum(dist**2, axis=2))
        per = np.array([dist[p.index(k), k] for k in range(n_true)])
    out: dict[str, Any] = {
        "references": len(targets),
        "solved": int(np.count_nonzero(ok)),
        "err": float(np.sqrt(np.sum(per**2) / len(t))) if len(t) else None,
        "rms": [float(np.sqrt(np.mean(v**2))) for v in per] if len(t) else None,
    }
    if s == n_true and len(t) and n_true > 1:
        out["bias"] = float(np.mean(outward_errors(ds, targets[ok])))
    fitted = [(j, sh) for j, sh in enumerate(sheets) if not isinstance(sh, Exception)]
    out["sheet_errors"] = [str(sh) for sh in sheets if isinstance(sh, Exception)]
    ms = None
    if sheets and len(fitted) == len(sheets):
        samples = [sheet_points(sh, ds) for _, sh in fitted]
        ms = np.array([[np.mean(ds.distance(q, k) ** 2) if len(q) else np.nan
                        for k in range(n_true)] for q in samples])
        if not np.all(np.isfinite(ms)):
            out["sheet_errors"].append("a fitted sheet has no finite distance to the truth "
                                       "over the references' region")
            ms = None
    if ms is not None:
        if s == 1:
            sheet_ms = ms[0]
        else:
            p = _match(ms)
            sheet_ms = np.array([ms[p.index(k), k] for k in range(n_true)])
        out["sheet_err"] = float(np.sqrt(np.sum(sheet_ms)))
        out["sheet_rms"] = [float(np.sqrt(v)) for v in sheet_ms]
    else:
        out["sheet_err"] = None
        out["sheet_rms"] = None
    return out


def summarise(values: list[float | None]) -> dict[str, Any]:
    """Mean, std (ddof 0), min and max over seeds of the finite values."""
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if len(v) == 0:
        return {"mean": None, "std": None, "min": None, "max": None, "n": 0}
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "min": float(v.min()),
        "max": float(v.max()),
        "n": len(v),
    }


# --------------------------------------------------------------------------- runner


@dataclass
class Artifacts:
    """Fitted objects for the figures (seed 0 only)."""

    datasets: dict[str, Dataset] = field(default_factory=dict)
    estimators: dict[tuple[str, int], Any] = field(default_factory=dict)
    comparison: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)


@dataclass
class _Run:
    scores: dict[str, Any]
    radius: np.ndarray
    targets: np.ndarray
    normals: np.ndarray
    sheets: list


class Runner:
    """Runs fits once: a fit is keyed by (dataset, its arguments, model, refine, init, refs).

    Parameters
    ----------
    protocol : Protocol
    log : callable, optional
        Called with one progress line per fit.
    """

    def __init__(self, protocol: Protocol, log: Callable[[str], None] | None = None) -> None:
        self.protocol = protocol
        self.log = log or (lambda line: None)
        self.artifacts = Artifacts()
        self.seconds: dict[str, float] = {}
        self._cache: dict[tuple, _Run] = {}
        self._t0 = time.perf_counter()
        self.n_fits = 0

    # -- primitives --------------------------------------------------------

    def dataset(self, name: str, kwargs: dict[str, Any]) -> Dataset:
        return DATASETS[name](**kwargs)

    def fit(
        self,
        name: str,
        kwargs: dict[str, Any],
        model: str,
        *,
        refine: int = 3,
        init: str = "cluster",
        auto_references: bool = False,
        keep: str | None = None,
        labels: bool = True,
    ) -> _Run:
        """Fit MMCSA (or score a cached fit) and return its scores.

        ``keep`` names the fit in the artifacts (the estimator and the dataset are kept).
        """
        from mmcsa_sym.estimator import MMCSA

        key = (name, tuple(sorted(kwargs.items())), model, refine, init, auto_references)
        if key in self._cache and (keep is None or (keep, refine) in self.artifacts.estimators):
            return self._cache[key]
        ds = self.dataset(name, kwargs)
        # The paper's pipeline ends in one B-spline per sheet, fitted to the target points:
        # that is what is scored and drawn. The sheet meshes (beyond the paper) would take half
        # of the run on these thin walls and are not scored, so they are not built.
        est = MMCSA(
            model,
            radius_factor=self.protocol.radius_factor,
            refine=refine,
            init=init,
            n_jobs=1,
            mesh=False,
        )
        t0 = time.perf_counter()
        est.fit(ds.points, None if auto_references else ds.references)
        seconds = time.perf_counter() - t0
        self.n_fits += 1
        bsplines = single_patches(est.sheets_)
        sc = score(est.targets_, est.success_, bsplines, ds)
        sc["seconds"] = seconds
        sc["radius"] = float(np.median(est.radius_))
        if auto_references:
            # Border references have half balls; the grid's box holds the interior ones.
            inner = over_references(ds, est.references_)
            sc["err_interior"] = score(est.targets_[inner], est.success_[inner], [], ds)["err"]
            sc["interior"] = int(np.count_nonzero(inner))
        if labels and est.targets_.shape[1] == ds.n_sheets:
            sc["label_accuracy"] = label_accuracy(est.labels_, ds.side)
        run = _Run(sc, est.radius_, est.targets_, est.normals_, bsplines)
        self._cache[key] = run
        if keep is not None:
            self.artifacts.datasets[keep] = ds
            self.artifacts.estimators[(keep, refine)] = est
        self.log(
            f"[{time.perf_counter() - self._t0:7.1f} s] {name} {model} refine={refine} "
            f"init={init}{' auto-refs' if auto_references else ''} seed={kwargs.get('seed')}: "
            f"err {_fmt(sc['err'])}, {sc['solved']}/{sc['references']} solved, {seconds:.1f} s"
        )
        return run

    def baseline(
        self, method: str, name: str, kwargs: dict[str, Any], radius: np.ndarray
    ) -> tuple[dict[str, Any], np.ndarray, list, Dataset]:
        """Score the boundary or cluster baseline on the balls of radius ``radius``."""
        from mmcsa_sym.bench.reproduce.baselines import boundary_targets, cluster_targets
        from mmcsa_sym.fitting import fit_sheets
        from mmcsa_sym.sheets import label_points

        ds = self.dataset(name, kwargs)
        t0 = time.perf_counter()
        if method == "boundary":
            targets, normals = boundary_targets(ds.points, ds.references, radius)
        elif method == "cluster":
            targets, normals = cluster_targets(ds.points, ds.references, radius,
                                               n_sheets=ds.n_sheets)
        else:
            raise ValueError(f"unknown baseline {method!r}")
        sheets = fit_sheets(targets, kind=ds.kind)
        seconds = time.perf_counter() - t0
        ok = np.all(np.isfinite(targets), axis=(1, 2))
        sc = score(targets, ok, sheets, ds)
        sc["seconds"] = seconds
        labels = label_points(ds.points, ds.references, normals, targets)
        sc["label_accuracy"] = label_accuracy(labels, ds.side)
        return sc, targets, sheets, ds

    def timed(self, section: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        out = fn()
        self.seconds[section] = time.perf_counter() - t0
        return out

    # -- experiments ---------------------------------------------------------

    def experiment(self, exp: Experiment) -> dict[str, Any]:
        """Both variants over the protocol's seeds; seed 0 is kept for the figures."""
        out: dict[str, Any] = {
            "figure": exp.figure,
            "title": exp.title,
            "dataset": exp.dataset,
            "model": exp.model,
            "noise_fraction": self.protocol.noise_fraction if exp.noisy else 0.0,
            "table": exp.table,
            "row": exp.row,
            "paper_value": exp.paper,
        }
        first = self.protocol.seeds[0]
        for variant, refine in VARIANTS.items():
            per_seed = []
            for seed in self.protocol.seeds:
                kw = exp.dataset_kwargs(self.protocol, seed)
                keep = exp.key if seed == first else None
                per_seed.append(self.fit(exp.dataset, kw, exp.model, refine=refine,
                                         keep=keep).scores)
            out[variant] = _aggregate(per_seed, self.protocol.seeds)
        ds = self.artifacts.datasets[exp.key]
        out["dataset_params"] = _jsonable(ds.params)
        return out

    def comparison(self, exp: Experiment) -> dict[str, Any]:
        """Fig. 19 methods on the data of `exp`, over the protocol's seeds."""
        out: dict[str, Any] = {"dataset": exp.dataset, "figure": exp.figure, "methods": {}}
        first = self.protocol.seeds[0]
        per_method: dict[str, list[dict[str, Any]]] = {m: [] for m in COMPARISON_METHODS}
        kept: dict[str, dict[str, Any]] = {}
        for seed in self.protocol.seeds:
            kw = exp.dataset_kwargs(self.protocol, seed)
            ours = self.fit(exp.dataset, kw, "two-planes", refine=3)
            for label, (method, refine) in COMPARISON_METHODS.items():
                if method in ("boundary", "cluster"):
                    sc, targets, sheets, _ = self.baseline(method, exp.dataset, kw, ours.radius)
                else:
                    run = self.fit(exp.dataset, kw, method, refine=refine)
                    sc, targets, sheets = run.scores, run.targets, run.sheets
                per_method[label].append(sc)
                if seed == first:
                    kept[label] = {"targets": targets, "sheets": sheets}
        for label, runs in per_method.items():
            out["methods"][label] = _aggregate(runs, self.protocol.seeds)
        self.artifacts.comparison[exp.key] = kept
        return out

    def sweep(self, axis: str) -> dict[str, Any]:
        """err (14) against noise level or points per sheet on the sphere pair."""
        p = self.protocol
        values = p.noise_levels if axis == "noise" else p.densities
        out: dict[str, Any] = {
            "axis": axis,
            "dataset": "sphere",
            "values": list(values),
            "fixed": (
                {"n_per_sheet": p.n_per_sheet}
                if axis == "noise"
                else {"noise_fraction": p.noise_fraction}
            ),
            "seeds": list(p.sweep_seeds),
            "methods": {},
        }
        for label, (method, refine) in SWEEP_METHODS.items():
            rows = []
            for v in values:
                runs = []
                for seed in p.sweep_seeds:
                    kw = {
                        "n": p.n_per_sheet if axis == "noise" else int(v),
                        "offset": p.offset,
                        "noise_fraction": float(v) if axis == "noise" else p.noise_fraction,
                        "grid": p.grid,
                        "seed": seed,
                    }
                    if method in ("boundary", "cluster"):
                        radius = self.fit("sphere", kw, "two-planes", refine=3).radius
                        runs.append(self.baseline(method, "sphere", kw, radius)[0])
                    else:
                        runs.append(self.fit("sphere", kw, method, refine=refine).scores)
                rows.append(_aggregate(runs, p.sweep_seeds))
            out["methods"][label] = rows
        return out

    def init_comparison(self) -> list[dict[str, Any]]:
        """init="paper" against init="cluster", each with both objectives, on noisy cases."""
        cases = [e for e in EXPERIMENTS if e.key in self.protocol.init_cases]
        rows = []
        for exp in cases:
            row: dict[str, Any] = {"experiment": exp.key, "figure": exp.figure,
                                   "model": exp.model, "results": {}}
            for init in ("paper", "cluster"):
                for variant, refine in VARIANTS.items():
                    runs = [
                        self.fit(exp.dataset, exp.dataset_kwargs(self.protocol, seed), exp.model,
                                 refine=refine, init=init).scores
                        for seed in self.protocol.sweep_seeds
                    ]
                    row["results"][f"init={init}, {variant}"] = _aggregate(
                        runs, self.protocol.sweep_seeds
                    )
            rows.append(row)
        return rows

    def reference_comparison(self) -> list[dict[str, Any]]:
        """The table rows with reference points found from the data instead of the true grid."""
        rows = []
        for exp in TABLE_EXPERIMENTS:
            if not exp.key.startswith(self.protocol.reference_rows):
                continue
            runs = [
                self.fit(exp.dataset, exp.dataset_kwargs(self.protocol, seed), exp.model,
                         refine=3, auto_references=True).scores
                for seed in self.protocol.sweep_seeds
            ]
            rows.append({"experiment": exp.key, "row": exp.row, "table": exp.table,
                         "paper_value": exp.paper,
                         "auto": _aggregate(runs, self.protocol.sweep_seeds)})
        return rows


def _aggregate(runs: list[dict[str, Any]], seeds: tuple[int, ...]) -> dict[str, Any]:
    out: dict[str, Any] = {"seeds": list(seeds)}
    for key in ("err", "sheet_err", "label_accuracy", "bias", "radius", "err_interior",
                "interior", "seconds"):
        vals = [r.get(key) for r in runs]
        if any(v is not None for v in vals):
            out[key] = summarise(vals)
            out[key]["values"] = [None if v is None else float(v) for v in vals]
    out["solved"] = [r["solved"] for r in runs]
    out["references"] = [r["references"] for r in runs]
    for key in ("rms", "sheet_rms"):
        vals = [r.get(key) for r in runs if r.get(key) is not None]
        if vals:
            out[key] = [float(v) for v in np.mean(np.array(vals), axis=0)]
    errors = sorted({e for r in runs for e in r.get("sheet_errors", [])})
    if errors:
        out["sheet_errors"] = errors
    return out


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3e}"

