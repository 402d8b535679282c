"""A neighbourhood radius per reference point, chosen from the data (``radius="adaptive"``).

The paper's ball has one radius, 2.5 × the thickness, everywhere. That is a bias–variance
choice made once: on a flat wall a larger ball costs no model error and averages more noise
away, on a curved one it costs model error (a plane's offset grows as r²/R), and on a clean wall
the variance is nil and the smallest ball that determines the model is best. This module makes
the choice per reference point:

1. after a first pass at the base radius r₀ (its normals and point labels), the local model is
   solved again in balls of a geometric sequence of radii r_k = r₀ · RADIUS_STEPS[k]; the
   height a_kj of its target j on the normal line of X_i is the estimate, and its standard
   error s_kj is that of the weighted least-squares jet of the model's polynomial degree fitted
   to the points labelled j in the same ball with the same weights (the sandwich covariance of
   :func:`mmcsa_sym.jets.fit_jets`), at the noise level below;
2. the ball chosen minimises the estimated mean squared error of the heights, summed over the
   sheets (:func:`mse_choice`, an empirical-bias bandwidth selector in the manner of Ruppert
   1997): the bias of ball k is β rᵖ, with p the order of the family's model error
   (:func:`bias_order`) and β read off the drift of the estimates from one ball to the next
   larger one, up to ball k + 1; β² is averaged over the :data:`POOL_SIZE` nearest reference
   points, since a wall's curvature changes slowly and one ball's nine estimates measure it
   poorly under noise.

The noise level is the residual level of a jet one degree higher than the model's (a quadratic
for planes, a cubic for paraboloids), in the smallest ball from the base ball up where that jet
is determined: the model's own residuals would count its model error (a plane's sagitta on a
sphere) as noise, which makes a curved clean wall look noisy and its balls grow. The estimates
of a ball other than the base ball are trusted only where the model's solve agrees with the jet
of the same ball and labels within Γ standard errors: in a small noisy ball the product
objective can land on another split of the points. The base ball, the fixed radius's answer, is
always a candidate.

The rule is the same for every family, since each radius is judged by the model's own solve.
(A jet's intercept is not a substitute for it: on a clean paraboloid pair the jets of growing
balls keep agreeing, while the model, whose second sheet is a paraboloid and the true one its
offset surface, moves away from the truth as its ball grows.) The cost is one local stage per
candidate radius, K − 1 = 8 more than the fixed radius; the surface stage keeps the first
pass's balls, whose jets label the points between the reference points.

Lepski's method in its intersection-of-confidence-intervals form (ICI; Goldenshluger &
Nemirovski 1997, Katkovnik 1999) is kept as ``rule="ici"``: the largest radius whose interval
[a_kj − Γ s_kj, a_kj + Γ s_kj] still meets those of all the smaller ones. It judges a ball by
intervals alone and tolerates a bias of about Γ standard errors, so on curved noisy walls its
balls grow past the best (the noisy sphere of Table 1 at 5,000 points per sheet: 3.3e-3 against
1.6e-3 at the fixed radius). Γ is calibrated, not chosen (Spokoiny's "propagation condition"):
it is the smallest value for which pure noise stops the growth before the largest radius at no
more than :data:`ICI_ALPHA` = 5 % of the reference points, computed by :func:`ici_gamma` from a
seeded simulation of bias-free nested estimates (a ball holds all the points of the smaller
ones, so estimate k is estimate k + 1 plus independent noise of variance s_k² − s_{k+1}², with
s_k ∝ 1/r_k as for points spread over a surface). It grows with the number of radii and sheets
compared: Γ ≈ 2.45 for 9 radii and 2 sheets. Both rules use it for the agreement above. The
largest radius (4 × r₀) bounds the cost; the smallest candidate radius where a sheet has fewer
than 3 points per coefficient of its jet does not constrain the choice, and the chosen radius is
never below the smallest one at which every sheet is determined.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, fields, replace

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.jets import _POINTS_PER_COEFFICIENT, _n_features, fit_jets
from mmcsa_sym.local.stage import LocalSolutions
from mmcsa_sym.neighbourhoods import Neighbourhoods, find_neighbourhoods, neighbourhood_weights

__all__ = [
    "ICI_ALPHA",
    "POOL_SIZE",
    "RADIUS_STEPS",
    "AdaptiveRadius",
    "adapted_neighbourhoods",
    "adaptive_radius",
    "bias_order",
    "false_stop_rate",
    "ici_choice",
    "ici_gamma",
    "mse_choice",
    "take_rows",
]

#: Candidate radii relative to the base radius: 0.25 … 4, in steps of √2.
RADIUS_STEPS = 2.0 ** (np.arange(-4, 5) / 2)
#: Largest share of bias-free reference points whose radius noise may stop below the largest.
ICI_ALPHA = 0.05
_CALIBRATION_DRAWS = 4000
#: Reference points pooled into each one's estimate of the model error's growth (itself and its
#: nearest others).
POOL_SIZE = 8


@functools.lru_cache(maxsize=64)
def ici_gamma(steps: tuple[float, ...], s: int, alpha: float = ICI_ALPHA) -> float:
    """Half width Γ of the ICI intervals, in standard errors, calibrated by simulation.

    Parameters
    ----------
    steps : tuple of K float
        Candidate radii (relative), increasing.
    s : int
        Sheets compared at every radius.
    alpha : float
        Share of bias-free estimates allowed to stop before the largest radius.

    Returns
    -------
    float
        The smallest Γ on a grid of step 0.05 that meets ``alpha`` (seeded, so deterministic).
    """
    for gamma in np.arange(1.0, 6.0, 0.05):
        if false_stop_rate(steps, s, float(gamma)) <= alpha:
            return round(float(gamma), 2)
    return 6.0


def false_stop_rate(steps: tuple[float, ...], s: int, gamma: float) -> float:
    """Share of bias-free nested estimates that ICI with ``gamma`` stops before the largest
    radius (the seeded simulation :func:`ici_gamma` calibrates on).

    Parameters
    ----------
    steps : tuple of K float
    s : int
    gamma : float

    Returns
    -------
    float
    """
    r = np.asarray(steps, dtype=float)
    se = r[0] / r
    inc = np.sqrt(np.maximum(se**2 - np.r_[se[1:], 0.0] ** 2, 0.0))
    z = np.random.default_rng(0).normal(size=(_CALIBRATION_DRAWS, len(r), s))
    h = np.cumsum((inc[None, :, None] * z)[:, ::-1], axis=1)[:, ::-1]
    e = np.broadcast_to(se[None, :, None], h.shape)
    return float(np.mean(ici_choice(h, e, gamma) < len(r) - 1))


@dataclass(frozen=True)
class AdaptiveRadius:
    """The ICI choice at every reference point.

    Attributes
    ----------
    radius : (m,) float
        The chosen radius.
    candidates : (m, K) float
        The radii tried, smallest first.
    heights : (m, K, s) float
        Height of every sheet on the normal line of X_i in each candidate ball (NaN where the
        sheet is not determined there).
    std : (m, K, s) float
        Their standard errors, as the rule weighed them (``"mse"``: at the noise level of the
        higher jet; ``"ici"``: at the model's own residual level).
    choice : (m,) int
        Index of the chosen candidate.
    """

    radius: np.ndarray
    candidates: np.ndarray
    heights: np.ndarray
    std: np.ndarray
    choice: np.ndarray


def ici_choice(heights: np.ndarray, std: np.ndarray, gamma: float) -> np.ndarray:
    """Index of the largest radius whose intervals meet those of every smaller radius.

    Parameters
    ----------
    heights : (m, K, s) float
        Estimates at K radii, smallest first; NaN where undetermined (no constraint).
    std : (m, K, s) float
        Their standard errors.
    gamma : float
        Half width of the intervals in standard errors.

    Returns
    -------
    (m,) int
        At least the first index at which every sheet is determined (0 if there is none).
    """
    h = np.asarray(heights, dtype=float)
    e = np.asarray(std, dtype=float)
    known = np.isfinite(h) & np.isfinite(e)
    lo = np.where(known, h - gamma * e, -np.inf)
    hi = np.where(known, h + gamma * e, np.inf)
    low = np.maximum.accumulate(lo, axis=1)
    high = np.minimum.accumulate(hi, axis=1)
    meets = np.all(low <= high, axis=2)  # (m, K)
    K = h.shape[1]
    first_fail = np.where(meets.all(axis=1), K, np.argmin(meets, axis=1))
    determined = known.all(axis=2)
    first_known = np.where(determined.any(axis=1), np.argmax(determined, axis=1), 0)
    return np.maximum(first_fail - 1, first_known).clip(0, K - 1)


#: Share of a candidate's variance that its step to the next larger ball always adds (the
#: nested-ball model needs a positive step; thinning to ``max_neighbours`` can make it ≤ 0).
_STEP_FLOOR = 0.1


def bias_order(degree: int) -> int:
    """Order p of a local fit's model error, ∝ rᵖ in the ball's radius r.

    A polynomial of odd degree q fitted with symmetric weights about its centre errs by the
    next even term, r^(q+1); one of even degree by r^(q+2), since the odd term cancels (a plane
    on a sphere: the sagitta, ∝ r²; a paraboloid on an offset surface: ∝ r⁴). Half balls at
    the border of a cloud err one order lower for even q; the interior's order is taken.

    Parameters
    ----------
    degree : int
        Polynomial degree of the model's families.

    Returns
    -------
    int
    """
    return degree + 1 if degree % 2 else degree + 2


def mse_choice(heights: np.ndarray, std: np.ndarray, radii: np.ndarray, order: int,
               pool: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Index of the radius of least estimated mean squared error, the bias read off the drift.

    The estimates of one sheet in nested balls follow a_k = a₀ + β r_kᵖ + e_k, where the noise
    of a ball is that of the next larger one plus an independent part (a ball holds the points
    of the smaller ones): the steps a_k − a_(k+1) are independent, with mean β (r_kᵖ − r_(k+1)ᵖ)
    and variance s_k² − s_(k+1)². Their weighted least squares give β̂ and its variance v;
    β̂² − v estimates β² without bias, its mean over the pool is clipped at 0, and the squared
    bias of ball k is that times r_k²ᵖ. The chosen ball minimises it plus s_k², summed over
    the sheets. A flat noisy wall (β = 0) grows its ball until thinning stops its variance
    falling; a clean curved one keeps the smallest ball that determines the model.

    Parameters
    ----------
    heights : (m, K, s) float
        Estimates at K radii, smallest first; NaN where not trusted.
    std : (m, K, s) float
        Their standard errors.
    radii : (m, K) float
        The candidate radii.
    order : int
        p, the order of the model error (:func:`bias_order`).
    pool : (m, P) int, optional
        The reference points whose estimates of β² are averaged at each one (itself among them;
        −1 pads): a wall's curvature, and so β, changes slowly from one reference point to the
        next, and one ball's nine estimates measure it poorly under noise.

    Returns
    -------
    choice : (m,) int
        The chosen candidate; the first where none has every sheet (as :func:`ici_choice`).
    beta : (m, s) float
        β̂ of every sheet at the chosen ball (NaN where no step is known).
    """
    h = np.asarray(heights, dtype=float)
    e = np.asarray(std, dtype=float)
    x = np.asarray(radii, dtype=float) ** order
    m, K, s = h.shape
    known = np.isfinite(h) & np.isfinite(e)
    # Step k: from candidate k to the next larger known one, its terms of the normal equations.
    sxx = np.zeros((m, K, s))
    sxy = np.zeros((m, K, s))
    last_h = np.full((m, s), np.nan)
    last_e = np.full((m, s), np.nan)
    last_x = np.full((m, s), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        for k in range(K - 1, -1, -1):
            kn = known[:, k]
            var = np.maximum(e[:, k] ** 2 - last_e**2, _STEP_FLOOR * e[:, k] ** 2)
            dx = x[:, k, None] - last_x
            good = kn & np.isfinite(last_h) & (var > 0)
            sxx[:, k] = np.where(good, dx * dx / var, 0.0)
            sxy[:, k] = np.where(good, dx * (h[:, k] - last_h) / var, 0.0)
            last_h = np.where(kn, h[:, k], last_h)
            last_e = np.where(kn, e[:, k], last_e)
            last_x = np.where(kn, x[:, k, None], last_x)
        # The model error grows as rᵖ only at first (thinning to max_neighbours and the wall's
        # turning slow it down in large balls), so the bias of ball k is read off the steps
        # up to the next larger ball only, not extrapolated back from the largest.
        cxx = np.cumsum(sxx, axis=1)
        cxy = np.cumsum(sxy, axis=1)
        beta = np.where(cxx > 0, cxy / cxx, np.nan)
        # β̂² − v estimates β² without bias; it is averaged over the pool, not β̂, whose sign
        # changes across a saddle.
        b2 = np.where(cxx > 0, beta**2 - 1.0 / cxx, 0.0)
        if pool is not None:
            pool = np.asarray(pool)
            have = (pool >= 0)[:, :, None, None] & (cxx > 0)[np.maximum(pool, 0)]
            b2 = np.sum(np.where(have, b2[np.maximum(pool, 0)], 0.0), axis=1) / np.maximum(
                np.sum(have, axis=1), 1)
        b2 = np.maximum(b2, 0.0)
    mse = np.sum(b2 * x[:, :, None] ** 2 + e**2, axis=2)
    mse = np.where(known.all(axis=2), mse, np.inf)
    choice = np.argmin(mse, axis=1)
    beta = beta[np.arange(m), choice]
    return choice, beta


def adaptive_radius(
    points: np.ndarray,
    labels: np.ndarray,
    references: np.ndarray,
    normals: np.ndarray,
    base: Neighbourhoods,
    s: int,
    solve: Callable[[Neighbourhoods], LocalSolutions],
    *,
    degree: int,
    tree: cKDTree,
    pilot: LocalSolutions | None = None,
    weight: str = "gauss",
    weigh: Callable[[Neighbourhoods], np.ndarray] | None = None,
    max_k: int | None = None,
    min_k: int | None = None,
    steps: np.ndarray = RADIUS_STEPS,
    gamma: float | None = None,
    rule: str = "mse",
) -> tuple[AdaptiveRadius, LocalSolutions, Neighbourhoods]:
    """Choose the radius of every reference point's ball among ``base.radius × steps``.

    Each candidate ball is solved with the model itself (``solve``): its target heights on the
    normal line are the estimates compared. Their standard errors are those of the jet of the
    model's degree fitted to the same ball and weights (:func:`mmcsa_sym.jets.fit_jets`), which
    has the model's number of coefficients per sheet on the same points.

    Parameters
    ----------
    points : (n, d) float
    labels : (n,) int
        Sheet of every point from the first pass, −1 where undecided.
    references : (m, d) float
    normals : (m, d) float
        Oriented unit normals of the first pass (a NaN row keeps the first pass's result).
    base : Neighbourhoods
        The first pass's balls.
    s : int
        Number of sheets.
    solve : callable
        ``solve(neighbourhoods) -> LocalSolutions``, the local stage of the model.
    degree : {0, 1, 2}
        Polynomial degree of the model's families (:func:`mmcsa_sym.surfaces.family_degree`).
    tree : cKDTree
        Tree of ``points``.
    pilot : LocalSolutions, optional
        The first pass's solutions, reused for the candidate ``step == 1``.
    weight : str
        Weights of the balls, as in the local solves.
    weigh : callable, optional
        ``weigh(neighbourhoods) -> (m, kmax)`` weights of the sides' fits in those balls, of
        the distance in the tangent plane of ``normals``; default
        :func:`~mmcsa_sym.neighbourhoods.neighbourhood_weights` of ``weight``. The estimator
        passes the local stage's C loops (:func:`mmcsa_sym.local.stage.padded_weights_of`),
        which weigh as its surface stage does (the noisy plane pair of Table 1 at 5,000 points
        per sheet: ``timings_["adaptive_radius"]`` 2.3 s with ``pdist`` per ball, 1.5 s).
    max_k, min_k : int, optional
        As :func:`~mmcsa_sym.neighbourhoods.find_neighbourhoods`.
    steps : (K,) float
        Candidate radii relative to the base radius, increasing.
    gamma : float, optional
        Half width of the intervals in standard errors (the agreement of the solve with the
        jet, and ICI's intervals); default :func:`ici_gamma`.
    rule : {"mse", "ici"}
        The least estimated mean squared error (:func:`mse_choice`), or Lepski's ICI
        (:func:`ici_choice`).

    Returns
    -------
    choice : AdaptiveRadius
    solutions : LocalSolutions
        Row i from the candidate ball chosen at reference point i.
    neighbourhoods : Neighbourhoods
        The chosen balls (``thickness`` is the base pass's slab estimate).
    """
    if rule not in ("mse", "ici"):
        raise ValueError(f"adaptive_radius: rule must be 'mse' or 'ici', got {rule!r}")
    refs = np.asarray(references, dtype=float)
    nrm = np.asarray(normals, dtype=float)
    steps = np.asarray(steps, dtype=float)
    m, d = refs.shape
    K = len(steps)
    if gamma is None:
        gamma = ici_gamma(tuple(steps.tolist()), s)
    need = _POINTS_PER_COEFFICIENT * _n_features(d - 1, degree)
    high = min(degree + 1, 3)
    need_high = _POINTS_PER_COEFFICIENT * _n_features(d - 1, high)
    one = int(np.argmin(np.abs(np.log(steps))))
    noise = np.full((m, s), np.nan)
    cand = np.empty((m, K))
    estimate = np.full((m, K, s), np.nan)
    intercept = np.full((m, K, s), np.nan)
    design = np.full((m, K, s), np.nan)
    sols = []
    for k, f in enumerate(steps):
        nb = adapted_neighbourhoods(points, refs, f * base.radius, base, tree=tree, max_k=max_k,
                                    min_k=min_k)
        cand[:, k] = nb.radius
        sol = pilot if (pilot is not None and k == one and f == 1.0) else solve(nb)
        sols.append(sol)
        with np.errstate(invalid="ignore"):
            h = np.sort(np.einsum("msd,md->ms", sol.targets - refs[:, None, :], nrm), axis=1)
        estimate[:, k] = np.where(sol.success[:, None], h, np.nan)
        # The weights of the sides' fits, as in the refit and the surface stage.
        w = (neighbourhood_weights(points, refs, nb, weight, normals=nrm) if weigh is None
             else weigh(nb))
        jets = fit_jets(points, labels, refs, nrm, nb.index, w, s, nb.radius, degree=degree)
        full = jets.count >= need  # a jet of lower degree has another variance: no interval
        intercept[:, k] = np.where(full, jets.coef[:, :, 0], np.nan)
        if k == one:
            sigma = np.where(full, jets.sigma, np.nan)
        if k >= one and not np.isfinite(noise).all():
            # The noise alone: the residual level of a jet one degree higher, which the model
            # error of the model's own degree (a plane's sagitta on a sphere) does not inflate,
            # in the smallest ball from the first pass's up where that jet is determined.
            hi = fit_jets(points, labels, refs, nrm, nb.index, w, s, nb.radius, degree=high)
            fresh = ~np.isfinite(noise) & (hi.count >= need_high)
            noise[fresh] = hi.sigma[fresh]
        with np.errstate(invalid="ignore", divide="ignore"):
            design[:, k] = np.where(full, jets.cov[:, :, 0, 0] / jets.sigma**2, np.nan)
    # Both rules take the noise level as known, one per reference point and sheet (the median
    # over the references where a sheet has none): each ball's own residuals would count its
    # model error as noise just where the bias grows. ICI and the agreement below use the
    # residual level of the model's own degree in the base ball, the least-MSE rule the
    # higher jet's.
    std = _filled(sigma)[:, None, :] * np.sqrt(np.maximum(design, 0.0))
    # The model's solve must agree with the linear fit of the same ball and labels: in a small
    # noisy ball the product objective can land on another split of the points, an outlier that
    # would stop the intersection at once; with the model error of a large ball it leaves the
    # jet too. Either way the candidate neither constrains nor is chosen.
    with np.errstate(invalid="ignore"):
        agree = np.all(np.abs(estimate - intercept) <= gamma * std, axis=2)
    trusted = agree & np.isfinite(estimate).all(axis=2)
    # The first pass's ball is the fixed radius's answer: distrust of it must not send the
    # choice to a worse ball (a sparse clean sphere: 22 of 64 reference points to a ball of
    # twice the sagitta).
    trusted[:, one] = np.isfinite(estimate[:, one]).all(axis=1)
    heights = np.where(trusted[..., None], estimate, np.nan)
    if rule == "ici":
        choice = ici_choice(heights, std, gamma)
    else:
        # A sheet whose higher jet is determined nowhere (a very sparse cloud) falls back on
        # the model's own residual level, which overstates the noise where the model errs.
        nowhere = ~np.isfinite(noise).any(axis=0)
        noise[:, nowhere] = sigma[:, nowhere]
        noise_std = _filled(noise)[:, None, :] * np.sqrt(np.maximum(design, 0.0))
        # Where the first pass's ball has too few points of a sheet for its jet, its error is
        # that of the next larger ball with one, grown as r^(-(d - 1)/2): the points of a ball
        # grow as r^(d - 1) on a wall of d - 1 dimensions.
        nxt = noise_std[:, one + 1:]
        have = np.isfinite(nxt)
        if have.size:
            at = np.argmax(have, axis=1)  # (m, s): the nearest larger known candidate
            e_next = np.take_along_axis(nxt, at[:, None, :], axis=1)[:, 0]
            r_next = np.take_along_axis(cand[:, one + 1:], at, axis=1)
            grown = e_next * (r_next / cand[:, one, None]) ** (0.5 * (d - 1))
            fill = ~np.isfinite(noise_std[:, one]) & have.any(axis=1)
            noise_std[:, one] = np.where(fill, grown, noise_std[:, one])
        choice, _ = mse_choice(heights, noise_std, cand, bias_order(degree),
                               pool=_nearest_references(refs, POOL_SIZE))
    # An untrusted candidate is never the answer: the nearest smaller radius that is, else the
    # first pass.
    for i in np.flatnonzero(~trusted[np.arange(m), choice]):
        ok = np.flatnonzero(trusted[i, : choice[i] + 1])
        choice[i] = ok[-1] if len(ok) else one
    keep = ~np.isfinite(nrm).all(axis=1)
    choice[keep] = one
    nb = adapted_neighbourhoods(points, refs, cand[np.arange(m), choice], base, tree=tree,
                                max_k=max_k, min_k=min_k)
    result = AdaptiveRadius(radius=nb.radius, candidates=cand, heights=heights,
                            std=std if rule == "ici" else noise_std, choice=choice)
    return result, take_rows(sols, choice), nb


def _nearest_references(references: np.ndarray, k: int) -> np.ndarray:
    """(m, min(k, m)) the k nearest reference points of each, itself first."""
    k = min(k, len(references))
    _, idx = cKDTree(references).query(references, k=k)
    return np.asarray(idx).reshape(len(references), k)


def _filled(sigma: np.ndarray) -> np.ndarray:
    """(m, s) residual levels, NaN rows filled with each sheet's median (0 if it has none)."""
    with np.errstate(all="ignore"):
        fill = np.nan_to_num(np.nanmedian(sigma, axis=0)) if np.isfinite(sigma).any() \
            else np.zeros(sigma.shape[1])
    return np.where(np.isfinite(sigma), sigma, fill[None, :])


def take_rows(solutions: list[LocalSolutions], choice: np.ndarray) -> LocalSolutions:
    """Row i of ``solutions[choice[i]]`` for every reference point i.

    Parameters
    ----------
    solutions : list of K LocalSolutions of the same m reference points and model
    choice : (m,) int

    Returns
    -------
    LocalSolutions
    """
    rows = np.arange(len(choice))
    out = {}
    for f in fields(LocalSolutions):
        vals = [getattr(sol, f.name) for sol in solutions]
        if f.name == "steps":
            out[f.name] = vals[0]
        elif f.name == "timings":
            out[f.name] = {k: sum(v.get(k, 0.0) for v in vals) for k in vals[0]}
        elif any(v is None for v in vals):
            out[f.name] = None
        elif isinstance(vals[0], np.ndarray):
            out[f.name] = np.stack(vals, axis=0)[choice, rows]
        else:
            out[f.name] = [vals[c][i] for i, c in enumerate(choice)]
    return LocalSolutions(**out)


def adapted_neighbourhoods(
    points: np.ndarray,
    references: np.ndarray,
    radius: np.ndarray,
    base: Neighbourhoods,
    *,
    tree: cKDTree,
    max_k: int | None = None,
    min_k: int | None = None,
) -> Neighbourhoods:
    """The balls of the given radii (m,); ``thickness`` stays the base pass's slab estimate."""
    nb = find_neighbourhoods(points, references, radius_factor=1.0, thickness=radius, tree=tree,
                             max_k=max_k, min_k=min_k)
    return replace(nb, thickness=base.thickness)
