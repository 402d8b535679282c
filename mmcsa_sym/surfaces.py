"""The surface stage: from labelled points and ordered targets to sheets, thickness and errors.

points, labels, oriented normals, ordered targets
    ─► jets of every sheet at every reference point (:mod:`mmcsa_sym.jets`)
    ─► standard error of every target, wall thickness at every reference point and its error
    ─► middle mesh (:mod:`mmcsa_sym.meshing`) ─► one mesh per sheet (:mod:`mmcsa_sym.sheet`)
    ─► B-spline patches where a sheet is a height field (:mod:`mmcsa_sym.fitting`)

Standard errors
---------------
The target of sheet j at X_i is the height of sheet j on the normal line of X_i. After the
assignment refit the local solve is, for each component, a weighted least-squares fit of its
family to the points nearest to it; so the covariance of that height is the one of the intercept
of the same fit, with the family's polynomial degree (1 for lines and planes, 2 for parabolas,
paraboloids and custom families, for which a quadratic is the local second-order model), the
refit's weights (Gauss weights of the distance in the tangent plane) and the points labelled j
in the ball (:func:`~mmcsa_sym.jets.wls_intercepts`).
Thickness
---------
The thickness is the distance between adjacent sheets on the normal line, |T_{j+1} − T_j|. It
is estimated by one joint fit of all sheets in the ball with an intercept and a slope per sheet
and one shared curvature (:func:`~mmcsa_sym.jets.fit_wall_thickness`): the sides of a thin
wall are parallel to second order, so the curvature's error cancels from the difference of the
intercepts. On a bowl whose wall thickens from d to 1.7 d (3× uneven density, noise 0.15 d)
this gave an RMS relative error of 1.4 % where the difference of the targets gave 2.4 % (and
M3C2 on the same split, 1.8 %). Where the joint fit cannot be made (too few points of a sheet),
the difference of the targets is used, with the root sum of squares of their errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.jets import JET_BLOCK, JetFitter, SheetJets, fit_jets, fit_wall_thickness
from mmcsa_sym.meshing import grid_spacing, mesh_middle
from mmcsa_sym.parallel import map_blocks, n_threads
from mmcsa_sym.sheet import Sheet, build_sheets
from mmcsa_sym.spec import ModelSpec

__all__ = [
    "LABEL_MARGIN",
    "SurfaceStage",
    "default_spacing",
    "family_degree",
    "jet_labels",
    "sheet_noise",
    "sheet_surfaces",
]

_DEGREE = {"line": 1, "plane": 1, "parabola": 2, "paraboloid": 2}


def family_degree(spec: ModelSpec | None) -> int:
    """Polynomial degree of the model's families (2 for custom families or ``model="auto"``)."""
    if spec is None:
        return 2
    return max(_DEGREE.get(c.family, 2) for c in spec.components)


@dataclass
class SurfaceStage:
    """What the surface stage computed, in the estimator's normalised coordinates.

    Attributes
    ----------
    jets : SheetJets
    labels : (n,) int
        Sheet of every point from the jets (−1 undecided).
    target_std : (m, s) float
        Standard error of every target along its normal.
    thickness : (m, s - 1) float
        Distance between adjacent sheets on the normal line of every reference point.
    thickness_std : (m, s - 1) float
    spacing : float
        Vertex spacing of the meshes.
    sheets : list of Sheet
        In world units.
    crossed : (m, s - 1) bool
        Where adjacent sheets cross on the normal line (their thickness is NaN).
    """

    jets: SheetJets
    labels: np.ndarray
    target_std: np.ndarray
    thickness: np.ndarray
    thickness_std: np.ndarray
    spacing: float
    sheets: list[Sheet]
    crossed: np.ndarray


def default_spacing(thickness: np.ndarray, slab: np.ndarray,
                    references: np.ndarray | None = None) -> float:
    """Half the median wall thickness; half the median slab width where there is no wall.

    Never finer than a tenth of the median spacing of the reference points: the mesh is a
    blend of their quadratic jets, and ten vertices per reference spacing and direction
    sample each jet's part of the surface finely. On a wall as estimated here the bound does
    not bind: the references are 0.7 ball radii = 1.75 slab widths apart (the slab is the
    wall d plus about 3.3 σ), so a tenth of that is below d / 2 unless σ exceeds 0.56 d. It
    stops a wall thickness that came out near 0 (a solid thicker than the balls, both sheets
    on one face of it: 0.005 on a CT blade 2 thick) from asking for 10⁷ vertices.
    """
    t = thickness[np.isfinite(thickness) & (thickness > 0)]
    h = 0.5 * float(np.median(t)) if t.size else 0.5 * float(np.median(slab))
    if references is not None and len(references) > 1:
        gap = cKDTree(references).query(references, k=2)[0][:, 1]
        gap = gap[np.isfinite(gap) & (gap > 0)]
        if gap.size:
            h = max(h, 0.1 * float(np.median(gap)))
    return h


#: A point is undecided when its two most likely sheets explain it within this log-likelihood
#: ratio: log(1.1), the chosen side less than 10 % more likely than the other (a posterior
#: below 52.4 % with equal priors).
LABEL_MARGIN = float(np.log(1.1))
#: Points per block of a one-pass labelling (the blocks of the fit's workers).
LABEL_BLOCK = 1 << 14


def sheet_noise(jets: SheetJets) -> np.ndarray:
    """Noise σ_j of every sheet along the normal: the median residual level of its jets.

    Scans rarely see both sides of a wall alike (range, incidence, reflectance), so each side
    keeps its own σ. Returns (s,) float; NaN where a sheet has no jet.
    """
    out = np.full(jets.sigma.shape[1], np.nan)
    have = np.isfinite(jets.sigma).any(axis=0)
    out[have] = np.nanmedian(jets.sigma[:, have], axis=0)
    return out


def jet_labels(jets: SheetJets, points: np.ndarray, labels: np.ndarray, radius: np.ndarray, *,
               margin: float = LABEL_MARGIN, max_offset: float = np.inf,
               cache: dict | None = None) -> np.ndarray:
    """Label every point by the sheet of the largest likelihood under the blended jets.

    Point P at offset D_j from the blended jet of sheet j has log-likelihood
    ℓ_j = −D_j² / (2 σ_j²) − log σ_j, with σ_j the sheet's noise (:func:`sheet_noise`); where
    the σ_j are equal this is the nearest sheet. P is undecided (−1) where the two largest ℓ_j
    are within ``margin`` (:data:`LABEL_MARGIN`), where no jet is near, and where the nearest
    sheet is farther than ``max_offset`` (an outlier). A jet describes its sheet inside its
    reference point's ball only, so a point in no ball keeps its earlier label. Without a
    noise level (a clean cloud, σ_j = 0) the nearest sheet wins and only exact ties are
    undecided.

    Parameters
    ----------
    jets : SheetJets
    points : (n, d) float
    labels : (n,) int
        The earlier labels.
    radius : (m,) float
        Ball radius of every reference point.
    margin : float
        Log-likelihood margin of an undecided point.
    max_offset : float
    cache : dict, optional
        Filled with the blend plan of the points, in blocks (:meth:`SheetJets.plan_blocks`),
        and reused by the next call with jets of the same references, points and valid set
        (the rounds of a relabelling).

    Returns
    -------
    (n,) int
    """
    tree, ok = jets._tree()
    if len(ok) == 0:
        return np.array(labels, copy=True)
    sigma = sheet_noise(jets)
    radius = np.asarray(radius)[ok]
    if cache is None:
        # One pass: every block of points goes from its nearest reference to its labels on
        # one worker, and only the labels come back.
        def block(sl: slice) -> np.ndarray:
            P = points[sl]
            out = np.array(labels[sl], copy=True)
            dist_ref, near = tree.query(P)
            inside = dist_ref <= radius[near]
            if inside.any():
                out[inside] = _likeliest_sheet(jets, jets.plan(P[inside]), sigma, margin,
                                               max_offset)  # fmt: skip
            return out

        jets._prepared  # built once here, not by every worker  # noqa: B018
        return np.concatenate([np.array(labels[:0]),
                               *map_blocks(block, len(points), LABEL_BLOCK)])
    key = (ok.tobytes(), jets.k, len(points))
    if cache.get("key") == key:
        inside, plans = cache["inside"], cache["plans"]
    else:
        dist_ref, near = tree.query(points, workers=n_threads())
        inside = dist_ref <= radius[near]
        plans = jets.plan_blocks(points[inside], LABEL_BLOCK)
        cache.update(key=key, inside=inside, plans=plans)
    out = np.array(labels, copy=True)
    if not inside.any():
        return out
    jets._prepared  # built once here, not by every worker  # noqa: B018
    # A block of labels per block of the plan, as it was computed (blocks of LABEL_BLOCK).
    out[inside] = np.concatenate(map_blocks(
        lambda sl: _likeliest_sheet(jets, plans[sl.start], sigma, margin, max_offset),
        len(plans), 1))
    return out


def _likeliest_sheet(jets: SheetJets, plan, sigma: np.ndarray, margin: float,
                     max_offset: float) -> np.ndarray:
    off = np.abs(jets.offsets(plan))
    have = np.isfinite(off)
    dist = np.where(have, off, np.inf)
    sig = np.where(np.isfinite(sigma) & (sigma > 0), sigma, np.nan)
    if np.isfinite(sig).all():
        score = -0.5 * (dist / sig) ** 2 - np.log(sig)
    else:
        # No noise level for some sheet: compare distances, in units of the largest σ known.
        unit = np.nanmax(sig) if np.isfinite(sig).any() else 1.0
        score = -0.5 * (dist / unit) ** 2
        margin = 0.0
    out = np.argmax(score, axis=1)
    if score.shape[1] > 1:
        two = -np.partition(-score, 1, axis=1)[:, :2]
        with np.errstate(invalid="ignore"):
            tie = (two[:, 0] - two[:, 1] <= margin) if margin > 0 else (two[:, 0] == two[:, 1])
        out[tie & np.isfinite(two[:, 0])] = -1
    out[~have.any(axis=1) | (dist.min(axis=1) > max_offset)] = -1
    return out


def _relabel(fitter: JetFitter, jets: SheetJets, labels: np.ndarray, sub: np.ndarray,
             radius: np.ndarray, wall: float, rounds: int) -> tuple:
    """Up to ``rounds`` of :func:`jet_labels` of the points ``sub`` and :func:`fit_jets`.

    Stops at the fixed point, where no label changes. The rounds are short calls on the same
    data, so their blocks go to workers forked once (:func:`~mmcsa_sym.parallel.workers`),
    sent the jets and the labels of each round; the same labels and jets as
    ``jet_labels(..., cache=...)`` and ``fit_jets`` in turn. Returns the labels, the last jets
    and ``(jets, max_offset)`` of the last labelling (None without a round).
    """
    from mmcsa_sym.parallel import workers

    labels = np.array(labels, copy=True)
    P = fitter.points[sub]
    m = len(fitter.references)
    # The jets read labels as sheet numbers only: sent to the workers as bytes where they fit.
    small = np.int8 if fitter.s < 127 else labels.dtype
    last = None
    done = 0
    while done < rounds:
        # The blend plan holds while the references with a jet stay the same; where they
        # change, it is made again for the new ones, with new workers.
        tree, ok = jets._tree()
        if len(ok) == 0:
            sigma = float(np.nanmedian(jets.sigma)) if np.isfinite(jets.sigma).any() else 0.0
            return labels, jets, (jets, 0.5 * wall + 4.0 * sigma)
        dist_ref, near = tree.query(P, workers=n_threads())
        inside = dist_ref <= np.asarray(radius)[ok][near]
        plans = jets.plan_blocks(P[inside], LABEL_BLOCK)

        def label_block(state: tuple, sl: slice, plans: list = plans) -> np.ndarray:
            jets_r, sigma_r, max_offset = state
            return _likeliest_sheet(jets_r, plans[sl.start], sigma_r, LABEL_MARGIN, max_offset)

        def fit_block(state: np.ndarray, sl: slice) -> tuple:
            return fitter.block(state, sl)

        with workers(label_block, fit_block) as pool:
            while done < rounds:
                done += 1
                sigma = float(np.nanmedian(jets.sigma)) if np.isfinite(jets.sigma).any() \
                    else 0.0
                max_offset = 0.5 * wall + 4.0 * sigma
                new = labels[sub]
                if inside.any():
                    jets._prepared  # built once here, not by every worker  # noqa: B018
                    new[inside] = np.concatenate(pool.map(
                        0, len(plans), 1, state=(jets, sheet_noise(jets), max_offset)))
                last = (jets, max_offset)
                if np.array_equal(new, labels[sub]):
                    return labels, jets, last
                labels[sub] = new
                jets = fitter.jets(pool.map(1, m, JET_BLOCK, state=labels.astype(small)))
                if not np.array_equal(jets._tree()[1], ok):
                    break
    return labels, jets, last


def sheet_surfaces(
    points: np.ndarray,
    labels: np.ndarray,
    references: np.ndarray,
    normals: np.ndarray,
    targets: np.ndarray,
    index: np.ndarray,
    weights: np.ndarray,
    slab: np.ndarray,
    radius: np.ndarray,
    *,
    kind: str,
    degree: int,
    spacing: float | None,
    center: np.ndarray,
    scale: float,
    tree: cKDTree | None = None,
    mesh: bool = True,
    relabel: int = 10,
) -> SurfaceStage:
    """Run the surface stage.

    Parameters
    ----------
    points : (n, d) float
        Normalised input points.
    labels : (n,) int
    references : (m, d) float
    normals : (m, d) float
        Oriented unit normals.
    targets : (m, s, d) float
        Ordered targets (normalised).
    index, weights : (m, kmax)
        Neighbourhoods and the weights of the sides' fits (those of the refit: of the distance
        in each tangent plane, for Gauss weights).
    slab : (m,) float
        Width of the noisy slab at each reference point (for the default spacing without a wall).
    radius : (m,) float
        Radius of every neighbourhood.
    kind : {"surface", "curve"}
    degree : int
        The model families' degree (:func:`family_degree`).
    spacing : float, optional
        Vertex spacing (normalised); default :func:`default_spacing`.
    center, scale :
        World = normalised · scale + center.
    tree : cKDTree, optional
        Tree of ``points``.
    mesh : bool
        Build the meshes (else the sheets carry empty meshes).
    relabel : int
        Most rounds of "label every point by the nearest blended jet, refit the jets"
        (:func:`jet_labels`); the rounds stop as soon as no label changes.

    Returns
    -------
    SurfaceStage
    """
    s, d = targets.shape[1:]
    # Space curves are solved in a local plane each; surface jets do not describe them, so they
    # keep their labels, get B-spline meshes (estimator) and no standard errors.
    space_curve = kind == "curve" and d == 3
    relabel = 0 if space_curve else relabel
    ok_t = np.isfinite(targets).all(axis=2)
    jets = fit_jets(points, labels, references, normals, index, weights, s, radius, present=ok_t)
    level = np.einsum("isd,id->is", targets, np.nan_to_num(normals))
    level[~ok_t] = np.nan
    thickness = np.diff(level, axis=1)
    wall = float(np.nanmedian(thickness)) if np.isfinite(thickness).any() else 0.0
    # The jets follow each sheet's curvature between the reference points, which the targets
    # alone do not: labels from them, then jets from those labels. Farther than half a wall
    # plus 4 σ from every sheet is an outlier. The alternation is run to its fixed point: on a
    # sparse wall (1.2 point spacings thick, tests/test_thin_walls.py) a fixed number of two
    # rounds stopped short of it, with points still changing sides. The jets read the labels
    # of the balls' points only, so the rounds relabel those, and the points outside every
    # ball take their labels once, from the jets of the last round: the same labels as
    # relabelling every point in every round, at a fraction of the cost on a large cloud.
    in_balls = np.zeros(len(points), dtype=bool)
    in_balls[index[index >= 0]] = True
    sub = np.flatnonzero(in_balls)
    fitter = JetFitter(points, references, normals, index, weights, s, radius, present=ok_t)
    labels, jets, last = _relabel(fitter, jets, labels, sub, radius, wall, relabel)
    if last is not None and len(sub) < len(points):
        rest = np.flatnonzero(~in_balls)
        labels[rest] = jet_labels(last[0], points[rest], labels[rest], radius,
                                  max_offset=last[1])  # fmt: skip
    tjets = jets if degree == 2 else fit_jets(points, labels, references, normals, index,
                                             weights, s, radius, degree=degree, present=ok_t)
    target_std = np.where(ok_t & (not space_curve), tjets.height_std, np.nan)
    if not space_curve:
        joint, joint_std = fit_wall_thickness(points, labels, references, normals, index,
                                              weights, s)
        # The joint fit is the estimate; where it cannot be made, the targets' difference.
        use = np.isfinite(joint) & np.isfinite(thickness)
        thickness = np.where(use, joint, thickness)
        thickness_std = np.where(use, joint_std, np.hypot(target_std[:, 1:], target_std[:, :-1]))
    else:
        thickness_std = np.full_like(thickness, np.nan)
    # Sheets that cross on the normal line (a thickness below zero by more than twice its
    # standard error, or below zero without one) are a failed local model, not a wall: no
    # value. A thickness just below zero, within its error, is an honest estimate of a wall
    # thinner than the noise and is kept, since truncating it would bias thin walls upwards.
    with np.errstate(invalid="ignore"):
        crossed = (thickness < -2.0 * np.where(np.isfinite(thickness_std), thickness_std, 0.0))
    thickness = np.where(crossed, np.nan, thickness)
    thickness_std = np.where(crossed, np.nan, thickness_std)
    h = default_spacing(thickness, slab, references) if spacing is None else float(spacing)
    h = grid_spacing(points, h)
    sheets: list[Sheet]
    if mesh and not space_curve:
        tree = cKDTree(points) if tree is None else tree
        sample = points[:: max(1, len(points) // 20000)]
        gap = float(np.median(tree.query(sample, k=2)[0][:, 1])) if len(points) > 1 else 0.0
        wall = np.nanmedian(thickness) if np.isfinite(thickness).any() else 0.0
        # A grid cube is kept when an input point is this near: from the middle surface the
        # nearest point is about half a wall away, plus a cube diagonal and the point gaps.
        tau = 0.5 * wall + 2.0 * h + 2.0 * gap
        middle = mesh_middle(jets, points, h, tau=tau, tree=tree)
    else:
        from mmcsa_sym.meshing import MiddleMesh

        width = 2 if (kind == "curve") else 3
        middle = MiddleMesh(np.zeros((0, d)), np.zeros((0, width), dtype=np.int64))
    sheets = build_sheets(jets, middle, kind, targets * scale + center, center=center,
                          scale=scale, points=points, labels=labels, spacing=h,
                          thickness=(thickness, thickness_std))
    if space_curve:
        for sh in sheets:
            sh._jets = None
    return SurfaceStage(jets=jets, labels=labels, target_std=target_std, thickness=thickness,
                        thickness_std=thickness_std, spacing=h, sheets=sheets, crossed=crossed)
