"""Automatic choice of the local model: how many sheets, and which family (``model="auto"``).

The paper leaves open "detecting the number of different surfaces automatically" and "adaptively
changing the type of surfaces". Here every reference point is fitted with every candidate model of
the existing symbolic framework and the candidates are compared by an information criterion.

Candidates (:func:`candidate_models`)
-------------------------------------
For s = 1 .. ``s_max`` (default 4) and the families of the kind of the data (``plane`` and
``paraboloid`` for surfaces, ``line`` and ``parabola`` for curves):

* every component of the same family: s planes, s paraboloids (s lines, s parabolas);
* mixed (``mixed=True``, s >= 2): one curved component and s - 1 flat ones. Which sheet of the
  stack is the curved one need not be enumerated: the cluster initial guess
  (:mod:`mmcsa_sym.initial`) tries every assignment of components to sheets and keeps the best.
  Other mixes (two curved and two flat, ...) are left out; they would add s - 2 candidates per s
  for a case (walls whose sides differ in curvature twice over) that the all-curved candidate
  covers at the price of a few parameters.

With the defaults that is 11 candidates (4 + 4 + 3). The anchored component is the first one.

Criterion (:func:`mixture_bic`)
-------------------------------
A candidate is solved exactly as a fixed model would be (:class:`~mmcsa_sym.solver.LocalSolver`
with the same weights, refinement, normal hint and fallback chain), so where it is chosen its
targets are those of the fixed-model fit. Its solved geometry gives the residual r_il of
neighbour i to component l along the normal (normalised by the neighbourhood radius L). The
heights of the points are modelled as a mixture of one Gaussian per sheet and a uniform
background::

    p(r_i) = pi_0 u + sum_l pi_l N(r_il; 0, sigma^2),    u = BACKGROUND = 1/2

with mixing weights pi, one common noise sigma, and u the density of heights spread evenly over
the ball (they span [-1, 1] in units of L). pi and sigma are estimated by EM with the geometry
held fixed and the points weighted by w_i (normalised, sum 1); sigma starts from the median
residual. With the effective sample size n_eff = (sum w)^2 / sum w^2::

    log L = n_eff sum_i w_i log p(r_i)
    BIC   = -2 log L + p log n_eff,   p = (decision variables - 1) + s + 1

(the unit-normal constraint removes one variable; s free mixing weights, as s + 1 sum to 1;
sigma). sigma is floored at ``SIGMA_FLOOR`` L, about the precision of a solve, so that on clean
data (sigma -> 0) candidates that fit exactly still compare by their parameter counts.

The background matters where a ball holds points that no sheet of the candidate explains: the
cut ends of staggered sheets at the end of a curve, a few strays. Without it they inflate the
common sigma beyond the sheet spacing and EM merges the sheets, so that a good four-sheet fit
scores like a bad two-sheet one (measured on the ends of the four parabolas).

The weights of the likelihood (``score_weights``) are by default those of the *ball*: every
point of B_x counts alike (n_eff = k), because B_x is the region the local model claims to
describe. The Gauss weights (4) are a fitting device: with rho half the mean distance they put
almost all the weight within half the radius, where a second sheet or a curvature is least
visible, and leave n_eff ~ 0.2-0.4 k. ``score_weights="fit"`` scores with the solver's
(requested) weights instead; ``reports/selection/README.md`` compares the two.

Why a mixture and not the distance to the nearest sheet: the nearest-sheet residual of a single
noisy sheet falls steadily with every extra sheet (s sheets at the noise quantiles cut the band
into s thin slices), so any penalty small enough to accept a real second sheet would accept the
spurious one too. Under the mixture a spurious split leaves the density of the band almost
unchanged, and the penalty decides.

Degenerate fits (:func:`mixture_bic`, ``degenerate``): a candidate whose components coincide
(weighted RMS gap between two components below ``MIN_SEPARATION`` sigma) or whose component
holds fewer than ``MIN_POINTS`` effective points is a smaller model in disguise, or a failed
fit. It keeps its score (an honest likelihood, penalised for its extra parameters) but is not
eligible at that reference point.

Smoothing and choice (:func:`pool_scores`, :func:`choose`)
----------------------------------------------------------
Scores are made relative to the best candidate at each reference point (Delta_ic = BIC_ic -
min_c BIC_ic, which removes the per-point constants such as the number of points) and averaged
over the ``n_pool`` nearest reference points (itself included) with Gaussian distance weights of
bandwidth ``bandwidth`` x the median spacing of the reference points. Averaging, not summing:
neighbouring neighbourhoods overlap and are not independent evidence; the average only removes
the flicker of a noisy score, it does not lower the bar a model has to clear.

The choice has two steps. First the number of sheets: the score of a level s at a point is the
best BIC among the candidates with s sheets (:func:`level_scores`); these are pooled the same way
and s_i is the level of least pooled score among those with an eligible (solved, not degenerate)
candidate at the point. Then the family: the eligible candidate with s_i sheets of least pooled
score. Pooling the levels separately keeps the number of sheets stable where the best family
flips from point to point (where a curved fit fails at the end of a curve, the flat one of the
same s is next best). Ties go to the simpler candidate (the order of :func:`candidate_models`).
A point with no eligible candidate takes the best pooled one anyway and is a failure
(``success=False``), as for a fixed model.

Cost: every candidate is solved at every reference point, so a fit with the 11 default
candidates costs about 11 fixed-model fits (less for the simpler ones).

Sheet indices where s changes (:func:`order_by_level`)
------------------------------------------------------
Reference point i of a model with s_i sheets gets its targets in sheets 0 .. s_i - 1, ordered
along the oriented normal (sheet 0 lowest); sheets s_i .. S - 1 (S = the largest s chosen
anywhere) are NaN. So where a two-sheet wall merges into one sheet
(:func:`~mmcsa_sym.bench.datasets.merging_wall`), the merged sheet continues sheet 0 and sheet 1
ends. Points are labelled by the references of the nearest level (see :func:`label_by_level`).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.errors import InputError
from mmcsa_sym.spec import ModelSpec, parse_model

__all__ = [
    "AUTO",
    "SELECTION_DEFAULTS",
    "CandidateSolutions",
    "MixtureFit",
    "Selection",
    "auto_candidates",
    "candidate_models",
    "check_selection",
    "choose",
    "label_by_level",
    "level_scores",
    "mixture_bic",
    "n_free_parameters",
    "order_by_level",
    "pool_scores",
    "select_chunk",
    "select_models",
]

#: The model name that asks for automatic selection.
AUTO = "auto"

FLAT = {"curve": "line", "surface": "plane"}
CURVED = {"curve": "parabola", "surface": "paraboloid"}

#: Density of the uniform background component: heights over the ball span [-1, 1] in units
#: of its radius.
BACKGROUND = 0.5
#: sigma floor, in units of the neighbourhood radius (about the precision of a solve).
SIGMA_FLOOR = 1e-5
#: Components closer than this many sigma (weighted RMS gap) coincide.
MIN_SEPARATION = 1.0
#: A component holding fewer effective points (pi_l n_eff) is empty.
MIN_POINTS = 2.0
#: Reference points pooled per decision, and the bandwidth in units of their median spacing.
DEFAULT_POOL = 9
DEFAULT_BANDWIDTH = 1.0
#: Point weights of the likelihood: every point of B_x alike, or the solver's weights.
SCORE_WEIGHTS = ("ball", "fit")


# ----------------------------------------------------------------------------- candidates
def _plural(family: str, count: int) -> str:
    return f"{count}-{family}" + ("s" if count > 1 else "")


def _spec(kind: str, families: Sequence[str]) -> ModelSpec:
    counts: dict[str, int] = {}
    for f in families:
        counts[f] = counts.get(f, 0) + 1
    name = "+".join(_plural(f, c) for f, c in counts.items())
    data = {
        "name": name,
        "kind": kind,
        "description": f"auto-selection candidate: {name}",
        "component": [{"family": f} for f in families],
    }
    return parse_model(data, source=f"<candidate {name}>")


def candidate_models(
    kind: str = "surface",
    *,
    s_max: int = 4,
    families: Sequence[str] | None = None,
    mixed: bool = True,
) -> list[ModelSpec]:
    """The candidate local models, simplest first.

    Parameters
    ----------
    kind : {"curve", "surface"}
    s_max : int
        Largest number of sheets.
    families : sequence of str, optional
        Built-in families to use; default both of the kind (flat and curved).
    mixed : bool
        Add "one curved + (s - 1) flat" for s >= 2 (needs both families).

    Returns
    -------
    list of ModelSpec
        For each s: all flat, mixed, all curved (those that apply); names such as
        ``"2-planes"``, ``"1-paraboloid+2-planes"``.
    """
    if kind not in FLAT:
        raise InputError(f"kind: expected 'curve' or 'surface', got {kind!r}")
    if isinstance(s_max, bool) or not isinstance(s_max, int | np.integer) or s_max < 1:
        raise InputError(f"s_max: expected a positive integer, got {s_max!r}")
    allowed = (FLAT[kind], CURVED[kind])
    fams = list(allowed) if families is None else list(families)
    if not fams:
        raise InputError("families: expected at least one family")
    for f in fams:
        if f not in allowed:
            raise InputError(
                f"families: '{f}' is not a {kind} family for selection (use: {', '.join(allowed)})"
            )
    flat, curved = FLAT[kind] in fams, CURVED[kind] in fams
    out = []
    for s in range(1, int(s_max) + 1):
        if flat:
            out.append(_spec(kind, [FLAT[kind]] * s))
        if mixed and flat and curved and s >= 2:
            out.append(_spec(kind, [CURVED[kind]] + [FLAT[kind]] * (s - 1)))
        if curved:
            out.append(_spec(kind, [CURVED[kind]] * s))
    return out


def n_free_parameters(spec: ModelSpec) -> int:
    """Free parameters p of a candidate in the BIC: (variables - 1) + s + 1.

    The unit normal removes one decision variable; s + 1 mixing weights (the sheets and the
    background) summing to 1 are s free ones; and sigma.
    """
    from mmcsa_sym.symbolic import build_model

    return build_model(spec).n_variables - 1 + spec.s + 1


# ----------------------------------------------------------------------------- criterion
@dataclass(frozen=True)
class MixtureFit:
    """The Gaussian-mixture score of one solved candidate at one reference point.

    Attributes
    ----------
    bic : float
    loglik : float
        n_eff-scaled weighted log-likelihood.
    sigma : float
        Common noise std (normalised units).
    pi : (s,) float
        Mixing weights of the sheets.
    background : float
        Mixing weight of the uniform background.
    n_eff : float
    n_params : int
    degenerate : str
        Why the candidate is a smaller model in disguise, or ``""``.
    """

    bic: float
    loglik: float
    sigma: float
    pi: np.ndarray
    background: float
    n_eff: float
    n_params: int
    degenerate: str = ""


def mixture_bic(
    residuals: np.ndarray,
    weights: np.ndarray,
    n_params: int,
    *,
    n_iter: int = 200,
    tol: float = 1e-10,
    sigma_floor: float = SIGMA_FLOOR,
    min_separation: float = MIN_SEPARATION,
    min_points: float = MIN_POINTS,
) -> MixtureFit:
    """BIC of a Gaussian mixture across the sheets, the geometry held fixed (module docstring).

    The mixture has one more component, a uniform background of density ``BACKGROUND`` over
    the heights of the ball, so that a few points that no sheet explains (the staggered ends
    of sheets, strays) do not inflate the common sigma of the sheets.

    Parameters
    ----------
    residuals : (k, s) float
        Residual of every point to every component along the normal (normalised units).
    weights : (k,) float
        Non-negative point weights (normalised here).
    n_params : int
        Free parameters (see :func:`n_free_parameters`).
    n_iter, tol : EM iterations and tolerance on the change of the mean log-likelihood.
    sigma_floor : float
        Smallest sigma.
    min_separation, min_points : float
        Degeneracy thresholds (module docstring).

    Returns
    -------
    MixtureFit
    """
    r = np.asarray(residuals, dtype=float)
    w = np.asarray(weights, dtype=float)
    if r.ndim != 2 or w.shape != (r.shape[0],):
        raise ValueError(f"mixture_bic: residuals {r.shape} must be (k, s), weights (k,)")
    keep = w > 0
    r, w = r[keep], w[keep] / w[keep].sum()
    s = r.shape[1]
    n_eff = 1.0 / float(np.sum(w * w))
    r2 = r * r
    log_u = np.log(BACKGROUND)
    # Robust start (median absolute residual to the nearest sheet): a mean square would let
    # far points blow sigma up past the sheet spacing, and EM would merge the sheets.
    nearest = np.sqrt(r2.min(axis=1))
    order = np.argsort(nearest)
    mad = nearest[order][np.searchsorted(np.cumsum(w[order]), 0.5)]
    var = max((1.4826 * mad) ** 2, sigma_floor**2)
    pi = np.full(s + 1, 0.99 / s)
    pi[-1] = 0.01  # the background
    previous = -np.inf

    def log_terms(pi: np.ndarray, var: float) -> np.ndarray:
        gauss = -0.5 * r2 / var - 0.5 * np.log(2 * np.pi * var)
        comps = np.column_stack([gauss, np.full(len(r), log_u)])
        return np.log(np.maximum(pi, 1e-300)) + comps

    for _ in range(n_iter):
        logp = log_terms(pi, var)
        top = logp.max(axis=1, keepdims=True)
        dens = np.exp(logp - top)
        total = dens.sum(axis=1, keepdims=True)
        loglik = float(w @ (top[:, 0] + np.log(total[:, 0])))
        resp = dens / total
        pi = w @ resp
        sheet_share = float(pi[:s].sum())
        if sheet_share > 0:
            var = max(float(w @ np.sum(resp[:, :s] * r2, axis=1)) / sheet_share, sigma_floor**2)
        if abs(loglik - previous) <= tol:
            break
        previous = loglik
    logp = log_terms(pi, var)
    top = logp.max(axis=1)
    loglik = n_eff * float(w @ (top + np.log(np.exp(logp - top[:, None]).sum(axis=1))))
    sigma = float(np.sqrt(var))
    sheets = pi[:s]
    degenerate = ""
    if np.min(sheets) * n_eff < min_points:
        degenerate = f"component {int(np.argmin(sheets))} holds {np.min(sheets) * n_eff:.2g} points"
    else:
        for a, b in itertools.combinations(range(s), 2):
            gap = float(np.sqrt(w @ (r[:, a] - r[:, b]) ** 2))
            if gap < min_separation * sigma:
                degenerate = f"components {a} and {b} coincide ({gap / sigma:.2g} sigma apart)"
                break
    bic = -2.0 * loglik + n_params * np.log(n_eff)
    return MixtureFit(
        bic=float(bic),
        loglik=loglik,
        sigma=sigma,
        pi=sheets,
        background=float(pi[-1]),
        n_eff=n_eff,
        n_params=int(n_params),
        degenerate=degenerate,
    )


# ----------------------------------------------------------------------------- solving
@dataclass
class CandidateSolutions:
    """Every candidate solved at m reference points (component order, not oriented).

    Attributes
    ----------
    bic : (m, C) float
        Inf where the solve failed.
    sigma : (m, C) float
    degenerate : (m, C) bool
    normals, origins : (m, C, D) float
    targets : (m, C, S, D) float
        S = the largest s of the candidates; NaN beyond a candidate's s and where it failed.
    success : (m, C) bool
    status, nit, step : (m, C) int
    fun : (m, C) float
    messages : list of m lists of C str
    """

    bic: np.ndarray
    sigma: np.ndarray
    degenerate: np.ndarray
    normals: np.ndarray
    origins: np.ndarray
    targets: np.ndarray
    success: np.ndarray
    status: np.ndarray
    nit: np.ndarray
    step: np.ndarray
    fun: np.ndarray
    messages: list[list[str]]

    _ARRAYS = ("bic", "sigma", "degenerate", "normals", "origins", "targets", "success",
               "status", "nit", "step", "fun")

    @classmethod
    def empty(cls, m: int, n_candidates: int, s_max: int, dim: int) -> CandidateSolutions:
        c = n_candidates
        return cls(
            bic=np.full((m, c), np.inf),
            sigma=np.full((m, c), np.nan),
            degenerate=np.zeros((m, c), dtype=bool),
            normals=np.full((m, c, dim), np.nan),
            origins=np.full((m, c, dim), np.nan),
            targets=np.full((m, c, s_max, dim), np.nan),
            success=np.zeros((m, c), dtype=bool),
            status=np.full((m, c), -1, dtype=np.int64),
            nit=np.zeros((m, c), dtype=np.int64),
            step=np.full((m, c), -1, dtype=np.int64),
            fun=np.full((m, c), np.nan),
            messages=[[""] * c for _ in range(m)],
        )

    @classmethod
    def concatenate(cls, parts: Sequence[CandidateSolutions]) -> CandidateSolutions:
        return cls(
            **{name: np.concatenate([getattr(p, name) for p in parts]) for name in cls._ARRAYS},
            messages=[row for p in parts for row in p.messages],
        )


def _residuals(local, q: np.ndarray, rotation: np.ndarray, x: np.ndarray, length: float):
    """(k, s) residuals of the neighbours to every solved component (normalised units)."""
    from mmcsa_sym.solver import padded_size

    k, d = q.shape
    size = padded_size(k)
    qr = np.zeros((size, d))
    qr[:k] = q @ rotation.T
    p = np.concatenate([qr.ravel(order="F"), np.zeros(size), [length]])
    return np.asarray(local.residual_function(size)(x, p))[:k]


def select_chunk(
    candidates: Sequence[ModelSpec],
    chunk,
    *,
    weight: str = "gauss",
    init: str = "cluster",
    refine: int = 0,
    fallback: bool = True,
    nlpsol_opts: dict | None = None,
    score_weights: str = "ball",
    progress: Callable[[int], None] | None = None,
) -> CandidateSolutions:
    """Solve and score every candidate at the reference points of one chunk.

    Parameters
    ----------
    candidates : sequence of ModelSpec
    chunk : mmcsa_sym.local.Chunk
    weight, init, refine, fallback, nlpsol_opts
        As for :func:`mmcsa_sym.local.solve_chunk`: each candidate is solved exactly as a fixed
        model would be.
    score_weights : {"ball", "fit"}
        Point weights of the likelihood (module docstring).
    progress : callable, optional
        Called with 1 after each reference point.

    Returns
    -------
    CandidateSolutions
    """
    from mmcsa_sym.initial import initial_guess
    from mmcsa_sym.local import fallback_steps
    from mmcsa_sym.neighbourhoods import WEIGHTS
    from mmcsa_sym.solver import LocalSolver

    if score_weights not in SCORE_WEIGHTS:
        raise InputError(
            f"score_weights: expected one of {', '.join(SCORE_WEIGHTS)}, got {score_weights!r}"
        )
    solvers = [
        LocalSolver(c, nlpsol_opts=nlpsol_opts, init=init, refine=refine) for c in candidates
    ]
    n_params = [n_free_parameters(c) for c in candidates]
    steps = fallback_steps(weight, fallback)
    m = len(chunk.references)
    dim = chunk.references.shape[1]
    s_max = max(c.s for c in candidates)
    out = CandidateSolutions.empty(m, len(candidates), s_max, dim)
    for i in range(m):
        x_ref = chunk.references[i]
        nb = chunk.points[chunk.index[i]]
        hint = None if chunk.normals is None else chunk.normals[i]
        scale = chunk.scale[i]
        weights = {wname: WEIGHTS[wname](nb, x_ref) for _, wname, _ in steps}
        w_score = weights[weight] if score_weights == "fit" else np.ones(len(nb))
        for c, local in enumerate(solvers):
            reasons = []
            for j, (name, wname, side) in enumerate(steps):
                w = weights[wname]
                # The guess is made here rather than inside solve() to keep its rotation:
                # the residuals are evaluated in the solver's rotated frame.
                q, wq, length, _, basis = local.prepare(x_ref, nb, w, scale)
                guess = None
                if np.count_nonzero(wq > 0) >= local.model.n_variables and length > 0:
                    guess = initial_guess(
                        local.model, q, wq, scheme=init, side=side, length=length,
                        normal=None if basis is not None else hint,
                    )
                res = local.solve(x_ref, nb, w, scale=scale, guess=guess, side=side,
                                  normal_hint=hint)
                if res.success or j == len(steps) - 1 or res.status == 5:
                    out.status[i, c] = res.status
                    out.nit[i, c] = res.nit
                    out.fun[i, c] = res.fun
                    out.normals[i, c] = res.normal
                    out.origins[i, c] = res.origin
                if res.success:
                    out.success[i, c] = True
                    out.step[i, c] = j
                    out.targets[i, c, : local.model.s] = res.targets
                    r = _residuals(local, q, guess.rotation, res.x, length)
                    fit = mixture_bic(r, w_score, n_params[c])
                    out.bic[i, c] = fit.bic
                    out.sigma[i, c] = fit.sigma
                    out.degenerate[i, c] = bool(fit.degenerate)
                    out.messages[i][c] = name + (f"; {fit.degenerate}" if fit.degenerate else "")
                    break
                reasons.append(f"{name}: {res.message}")
                if res.status == 5:
                    break  # no weighting can add the missing neighbours
            if not out.success[i, c]:
                out.messages[i][c] = "; ".join(reasons)
        if progress is not None:
            progress(1)
    return out


def _select_chunk_star(args: tuple) -> CandidateSolutions:
    candidates, chunk, kwargs = args
    return select_chunk(candidates, chunk, **kwargs)


# ----------------------------------------------------------------------------- pooling
def pool_scores(
    references: np.ndarray,
    scores: np.ndarray,
    *,
    n_pool: int = DEFAULT_POOL,
    bandwidth: float = DEFAULT_BANDWIDTH,
) -> np.ndarray:
    """Scores relative to each point's best, averaged over neighbouring reference points.

    Parameters
    ----------
    references : (m, d) float
    scores : (m, C) float
        BIC of every candidate; inf where it was not solved.
    n_pool : int
        Reference points averaged, itself included (1: no smoothing).
    bandwidth : float
        Std of the Gaussian distance weights, in units of the median distance of a reference
        point to its nearest other one.

    Returns
    -------
    pooled : (m, C) float
        Weighted mean of Delta_jc = BIC_jc - min_c BIC_jc over the pooled points j where
        candidate c was solved; inf where it was solved at none of them.
    """
    refs = np.asarray(references, dtype=float)
    scores = np.asarray(scores, dtype=float)
    m = len(refs)
    finite = np.isfinite(scores)
    best = np.where(finite.any(axis=1), np.min(np.where(finite, scores, np.inf), axis=1), 0.0)
    delta = np.where(finite, scores - best[:, None], 0.0)
    k = int(min(max(1, n_pool), m))
    if k == 1:
        return np.where(finite, delta, np.inf)
    tree = cKDTree(refs)
    dist, nb = tree.query(refs, k=k)
    spacing = float(np.median(dist[:, 1])) if m > 1 else 1.0
    h = bandwidth * spacing if spacing > 0 else 1.0
    a = np.exp(-0.5 * (dist / h) ** 2)  # (m, k)
    num = np.einsum("ik,ikc->ic", a, delta[nb] * finite[nb])
    den = np.einsum("ik,ikc->ic", a, finite[nb].astype(float))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.inf)


# ----------------------------------------------------------------------------- selection
@dataclass
class Selection:
    """The outcome of :func:`select_models`.

    Attributes
    ----------
    candidates : list of ModelSpec
    solutions : CandidateSolutions
    pooled : (m, C) float
        Pooled relative scores (:func:`pool_scores`).
    choice : (m,) int
        Index of the chosen candidate at each reference point.
    steps : list of str
        Names of the fallback steps.
    options : dict
        The selection options used (JSON-able).
    pooled_levels : (m, L) float or None
        Pooled best score of every number of sheets (columns in increasing s).
    """

    candidates: list[ModelSpec]
    solutions: CandidateSolutions
    pooled: np.ndarray
    choice: np.ndarray
    steps: list[str] = field(default_factory=list)
    options: dict = field(default_factory=dict)
    pooled_levels: np.ndarray | None = None

    @property
    def names(self) -> list[str]:
        """Chosen model name at every reference point."""
        return [self.candidates[c].name for c in self.choice]

    @property
    def n_sheets(self) -> np.ndarray:
        """(m,) int, s of the chosen model at every reference point."""
        return np.array([self.candidates[c].s for c in self.choice], dtype=np.int64)

    @property
    def success(self) -> np.ndarray:
        """(m,) bool, whether the chosen candidate was solved at each reference point."""
        return self.solutions.success[np.arange(len(self.choice)), self.choice]

    def global_choice(self) -> int:
        """Index of the most frequent choice over the solved points (the simpler on ties)."""
        ok = self.success
        picked = self.choice[ok] if ok.any() else self.choice
        return int(np.argmax(np.bincount(picked, minlength=len(self.candidates))))

    def chosen(self):
        """The chosen candidate's solution at every point, as ``LocalSolutions``.

        ``targets`` is (m, S, D) with S the largest s chosen at a solved point; a row of a
        smaller model is NaN beyond its s (component order, not yet ordered along the normal).
        ``nit`` counts the iterations of every candidate (the work done at the point).
        """
        from mmcsa_sym.local import LocalSolutions

        sol = self.solutions
        rows = np.arange(len(self.choice))
        c = self.choice
        ok = sol.success[rows, c]
        s_top = int(self.n_sheets[ok].max()) if ok.any() else int(self.n_sheets.max(initial=1))
        targets = sol.targets[rows, c, :s_top].copy()
        targets[~ok] = np.nan
        return LocalSolutions(
            normals=sol.normals[rows, c],
            origins=sol.origins[rows, c],
            targets=targets,
            success=ok,
            status=sol.status[rows, c],
            nit=sol.nit.sum(axis=1),
            fun=sol.fun[rows, c],
            step=sol.step[rows, c],
            messages=[sol.messages[i][ci] for i, ci in enumerate(c)],
            steps=list(self.steps),
        )

    def summary(self) -> dict:
        """JSON-able account: criterion, global choice, counts, candidates, options."""
        counts = np.bincount(self.choice, minlength=len(self.candidates))
        degenerate = self.solutions.degenerate.sum(axis=0)
        g = self.global_choice()
        return {
            "criterion": "BIC of a Gaussian mixture along the normal, pooled over neighbours",
            "global": self.candidates[g].name,
            "global_s": int(self.candidates[g].s),
            "counts": {
                c.name: int(n) for c, n in zip(self.candidates, counts, strict=True) if n
            },
            "degenerate": {
                c.name: int(n) for c, n in zip(self.candidates, degenerate, strict=True) if n
            },
            "candidates": [
                {
                    "name": c.name,
                    "s": c.s,
                    "families": [p.family for p in c.components],
                    "n_params": n_free_parameters(c),
                }
                for c in self.candidates
            ],
            "options": dict(self.options),
        }


def level_scores(scores: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """Best score of each number of sheets: (m, L) from (m, C), L = the distinct ``levels``.

    Parameters
    ----------
    scores : (m, C) float
        Inf where a candidate was not solved.
    levels : (C,) int
        s of every candidate.
    """
    values = np.unique(levels)
    return np.column_stack(
        [np.min(np.where(levels == v, scores, np.inf), axis=1) for v in values]
    )


def choose(
    pooled: np.ndarray,
    eligible: np.ndarray,
    levels: np.ndarray | None = None,
    pooled_levels: np.ndarray | None = None,
) -> np.ndarray:
    """The candidate of every point: first the number of sheets, then the family.

    1. s_i: the level (number of sheets) of least pooled level score among the levels with an
       eligible candidate at the point;
    2. among the candidates with s_i sheets that are eligible at the point, the one of least
       pooled score.

    Ties go to the first (the simpler, in the order of :func:`candidate_models`). A point with
    no eligible candidate at all, or none at its level, takes the least pooled score regardless
    (its solve failed there: a failure, as for a fixed model).

    Parameters
    ----------
    pooled : (m, C) float
        Pooled candidate scores.
    eligible : (m, C) bool
        Solved and not degenerate at the point.
    levels : (C,) int, optional
        s of every candidate; default one level (step 2 only).
    pooled_levels : (m, L) float, optional
        Pooled :func:`level_scores`, columns in increasing s.

    Returns
    -------
    (m,) int
    """
    m, n_cand = pooled.shape
    if levels is None:
        levels = np.zeros(n_cand, dtype=np.int64)
        pooled_levels = np.zeros((m, 1))
    levels = np.asarray(levels)
    values = np.unique(levels)
    level_ok = np.column_stack([(eligible & (levels == v)).any(axis=1) for v in values])
    score = np.where(level_ok, pooled_levels, np.inf)
    none = ~np.isfinite(score).any(axis=1)
    score[none] = pooled_levels[none]
    level = values[np.argmin(score, axis=1)]
    in_level = levels[None, :] == level[:, None]
    score = np.where(in_level & eligible, pooled, np.inf)
    none = ~np.isfinite(score).any(axis=1)
    score[none] = np.where(in_level[none], pooled[none], np.inf)
    # Nothing finite at all: the first candidate of the level.
    score[~np.isfinite(score).any(axis=1)] = np.where(in_level, 0.0, np.inf)[
        ~np.isfinite(score).any(axis=1)
    ]
    return np.argmin(score, axis=1)


def select_models(
    candidates: Sequence[ModelSpec],
    points: np.ndarray,
    references: np.ndarray,
    index: Sequence[np.ndarray],
    scale: np.ndarray,
    *,
    weight: str = "gauss",
    init: str = "cluster",
    refine: int = 0,
    fallback: bool = True,
    nlpsol_opts: dict | None = None,
    normals: np.ndarray | None = None,
    score_weights: str = "ball",
    n_pool: int = DEFAULT_POOL,
    bandwidth: float = DEFAULT_BANDWIDTH,
    n_jobs: int = 1,
    map_chunks: Callable | None = None,
    progress: bool = False,
) -> Selection:
    """Solve every candidate at every reference point and choose one per point.

    Parameters
    ----------
    candidates : sequence of ModelSpec
        See :func:`candidate_models`.
    points : (n, D) float
    references : (m, D) float
    index : sequence of m (k_i,) int arrays
        Neighbours of each reference point into ``points``.
    scale : (m,) float
        Neighbourhood radii.
    weight, init, refine, fallback, nlpsol_opts, normals
        As for :func:`mmcsa_sym.local.solve_local_models`.
    score_weights : {"ball", "fit"}
        Point weights of the likelihood (module docstring).
    n_pool, bandwidth
        Smoothing (:func:`pool_scores`).
    n_jobs, map_chunks, progress
        Parallelism, as for :func:`mmcsa_sym.local.solve_local_models`; the result does not
        depend on them (every reference point is solved from the same data, pooling comes after).

    Returns
    -------
    Selection
    """
    from mmcsa_sym.local import fallback_steps, make_chunks

    candidates = list(candidates)
    if not candidates:
        raise InputError("candidates: expected at least one candidate model")
    kwargs = {
        "weight": weight,
        "init": init,
        "refine": refine,
        "fallback": fallback,
        "nlpsol_opts": nlpsol_opts,
        "score_weights": score_weights,
    }
    m = len(references)
    s_max = max(c.s for c in candidates)
    if m == 0:
        sol = CandidateSolutions.empty(0, len(candidates), s_max, points.shape[1])
    else:
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=m, unit="point", desc="model selection", leave=False)
        try:
            if map_chunks is None and n_jobs == 1:
                chunk = make_chunks(points, references, index, scale, 1, normals)[0]
                sol = select_chunk(
                    candidates, chunk, progress=bar.update if bar else None, **kwargs
                )
            else:
                # Several chunks per worker keep the pool busy when chunks differ in cost.
                n_chunks = max(1, n_jobs) * 4 if map_chunks is None else max(1, min(m, 64))
                chunks = make_chunks(points, references, index, scale, n_chunks, normals)
                args = [(candidates, ch, kwargs) for ch in chunks]
                mapper = map_chunks if map_chunks is not None else _process_map(n_jobs)
                parts = []
                for part in mapper(_select_chunk_star, args):
                    parts.append(part)
                    if bar:
                        bar.update(len(part.bic))
                sol = CandidateSolutions.concatenate(parts)
        finally:
            if bar:
                bar.close()
    levels = np.array([c.s for c in candidates], dtype=np.int64)
    pooled = pool_scores(references, sol.bic, n_pool=n_pool, bandwidth=bandwidth)
    pooled_levels = pool_scores(
        references, level_scores(sol.bic, levels), n_pool=n_pool, bandwidth=bandwidth
    )
    eligible = sol.success & ~sol.degenerate
    choice = (
        choose(pooled, eligible, levels, pooled_levels) if m else np.zeros(0, dtype=np.int64)
    )
    options = {
        "candidates": [c.name for c in candidates],
        "score_weights": score_weights,
        "n_pool": int(n_pool),
        "bandwidth": float(bandwidth),
    }
    steps = [name for name, _, _ in fallback_steps(weight, fallback)]
    return Selection(candidates, sol, pooled, choice, steps, options, pooled_levels)


def _process_map(n_jobs: int) -> Callable[[Callable, Iterable], Iterable]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    def run(fn: Callable, args: Iterable) -> Iterable:
        # spawn: CasADi and IPOPT keep native state that is not fork-safe (as in local.py).
        with ProcessPoolExecutor(max_workers=n_jobs, mp_context=mp.get_context("spawn")) as pool:
            yield from pool.map(fn, args)

    return run


# ----------------------------------------------------------------------------- options
#: Keys of ``MMCSA(selection=...)`` and their defaults.
SELECTION_DEFAULTS: dict[str, object] = {
    "kind": None,
    "s_max": 4,
    "families": None,
    "mixed": True,
    "score_weights": "ball",
    "n_pool": DEFAULT_POOL,
    "bandwidth": DEFAULT_BANDWIDTH,
}


def check_selection(options: dict | None) -> dict:
    """Validate the options of automatic selection, filling in the defaults.

    Parameters
    ----------
    options : dict or None
        Any of the keys of :data:`SELECTION_DEFAULTS`: ``kind`` ("curve" or "surface"; default
        from the dimension of the points: curves in 2-D, surfaces in 3-D), ``s_max``,
        ``families``, ``mixed`` (see :func:`candidate_models`), ``score_weights`` (see
        :func:`select_chunk`), ``n_pool`` and ``bandwidth`` (see :func:`pool_scores`).

    Returns
    -------
    dict

    Raises
    ------
    InputError
        Naming the key at fault.
    """
    if options is None:
        options = {}
    if not isinstance(options, dict):
        raise InputError(f"selection: expected a dict or None, got {type(options).__name__}")
    unknown = sorted(set(options) - set(SELECTION_DEFAULTS))
    if unknown:
        raise InputError(
            f"selection: unknown key '{unknown[0]}' (allowed: {', '.join(SELECTION_DEFAULTS)})"
        )
    out = {**SELECTION_DEFAULTS, **options}
    if out["kind"] is not None and out["kind"] not in FLAT:
        raise InputError(f"selection['kind']: expected 'curve' or 'surface', got {out['kind']!r}")
    s_max = out["s_max"]
    if isinstance(s_max, bool) or not isinstance(s_max, int) or s_max < 1:
        raise InputError(f"selection['s_max']: expected a positive integer, got {s_max!r}")
    fams = out["families"]
    if fams is not None:
        if isinstance(fams, str) or not all(isinstance(f, str) for f in fams) or not fams:
            raise InputError(
                f"selection['families']: expected a non-empty list of names, got {fams!r}"
            )
        out["families"] = list(fams)
    if not isinstance(out["mixed"], bool):
        raise InputError(f"selection['mixed']: expected true or false, got {out['mixed']!r}")
    if out["score_weights"] not in SCORE_WEIGHTS:
        raise InputError(
            f"selection['score_weights']: expected one of {', '.join(SCORE_WEIGHTS)}, "
            f"got {out['score_weights']!r}"
        )
    n_pool = out["n_pool"]
    if isinstance(n_pool, bool) or not isinstance(n_pool, int) or n_pool < 1:
        raise InputError(f"selection['n_pool']: expected a positive integer, got {n_pool!r}")
    bw = out["bandwidth"]
    if isinstance(bw, bool) or not isinstance(bw, int | float) or not bw > 0:
        raise InputError(f"selection['bandwidth']: expected a positive number, got {bw!r}")
    return out


def auto_candidates(dim: int, options: dict | None = None) -> list[ModelSpec]:
    """The candidates for points of dimension ``dim`` (2: curves; 3: surfaces unless told).

    Parameters
    ----------
    dim : int
    options : dict, optional
        See :func:`check_selection`.
    """
    opts = check_selection(options)
    kind = opts["kind"] or ("curve" if dim == 2 else "surface")
    if kind == "surface" and dim != 3:
        raise InputError(f"points: automatic selection of surfaces needs 3-D points, got {dim}-D")
    if dim not in (2, 3):
        raise InputError(f"points: automatic selection needs 2-D or 3-D points, got {dim}-D")
    try:
        return candidate_models(
            kind, s_max=opts["s_max"], families=opts["families"], mixed=opts["mixed"]
        )
    except InputError as exc:
        raise InputError(f"selection: {exc}") from None


# ----------------------------------------------------------------------------- sheets
def order_by_level(
    targets: np.ndarray, normals: np.ndarray, n_sheets: np.ndarray
) -> np.ndarray:
    """Sort the first s_i targets of every reference along its normal (sheet 0 lowest).

    Parameters
    ----------
    targets : (m, S, d) float
        Row i holds its s_i targets first, NaN after.
    normals : (m, d) float
        Oriented normals.
    n_sheets : (m,) int

    Returns
    -------
    (m, S, d) float
        Rows with a NaN among their first s_i targets or a NaN normal are all NaN.
    """
    from mmcsa_sym.sheets import order_sheets

    targets = np.asarray(targets, dtype=float)
    out = np.full_like(targets, np.nan)
    for s in np.unique(n_sheets):
        rows = np.flatnonzero(n_sheets == s)
        s = min(int(s), targets.shape[1])
        ordered, _ = order_sheets(targets[rows, :s], normals[rows])
        out[rows, :s] = ordered
    return out


def label_by_level(
    points: np.ndarray,
    references: np.ndarray,
    normals: np.ndarray,
    targets: np.ndarray,
    n_sheets: np.ndarray,
    **label_opts,
) -> np.ndarray:
    """Labels when the number of sheets changes over the cloud.

    The reference points of each level (one value of s_i) label the points with
    :func:`~mmcsa_sym.sheets.label_points` on their own s_i sheets; every point takes the label
    of the level whose nearest valid reference point is nearest to it.

    Parameters
    ----------
    points : (n, d) float
    references : (m, d) float
    normals : (m, d) float
    targets : (m, S, d) float
        Ordered as by :func:`order_by_level`.
    n_sheets : (m,) int
    **label_opts
        Passed to :func:`~mmcsa_sym.sheets.label_points`.

    Returns
    -------
    labels : (n,) int
        Sheet index, -1 where undecided.
    """
    from mmcsa_sym.sheets import label_points, valid_references

    n = len(points)
    labels = np.full(n, -1, dtype=int)
    best = np.full(n, np.inf)
    for s in np.unique(n_sheets):
        rows = np.flatnonzero(n_sheets == s)
        s = min(int(s), targets.shape[1])
        t = targets[rows, :s]
        ok = valid_references(normals[rows], t)
        if not ok.any():
            continue
        lab = label_points(points, references[rows], normals[rows], t, **label_opts)
        dist, _ = cKDTree(references[rows][ok]).query(points)
        nearer = dist < best
        labels[nearer] = lab[nearer]
        best[nearer] = dist[nearer]
    return labels
