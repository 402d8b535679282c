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
A candidate is solved exactly as a fixed model would be
(:func:`mmcsa_sym.local.stage.solve_chunk` with the same backend, weights, refinement, normal
hint and fallback chain), so where it is chosen its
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

Degenerate fits (:func:`mixture_bic`, ``degenerate``): a candidate whose sheets are not
distinct modes of the fitted density of heights (:func:`n_modes`: fewer modes than sheets, the
sheet heights taken where the targets are reported, on the reference point's normal line) or
whose component holds fewer than ``MIN_POINTS`` effective points is a smaller model in
disguise, or a failed fit. It keeps its score (an honest likelihood, penalised for its extra
parameters) but is not eligible at that reference point. The mode rule is the definition of a
sheet as a layer of points: a band of heights with one maximum is one sheet however EM slices
it. It is what catches a "third sheet" that is a density split of one side (of the denser side
of an uneven wall: two components 2-2.5 sigma apart, which a rule of a fixed number of sigma
would have to be tuned to). It needs no constant of its own: two Gaussians of a common sigma
make two modes only beyond 2 sigma, and how far beyond depends on their weights, which the
count takes as they are. Last, every sheet must pay for its parameters where its target is
reported: over the points within half the radius of the reference's normal line (where the
Gauss weights (4) of the fit put most of their weight), twice the log-likelihood the sheet
adds to the mixture (against the mixture without it) must exceed its BIC penalty there,
(free parameters of the sheet + 1) log n_inner. A sheet seen only at the edge of a ball (a
local layer a ball grazes) is an extrapolation at the target and is rejected.

Smoothing and choice (:func:`potts_levels`, :func:`pool_scores`, :func:`choose`)
-------------------------------------------------------------------------------
The choice has two steps. First the number of sheets s_i, by a Potts smoothing of every
point's own evidence on the reference graph (:func:`potts_levels`): the level score of s at a
point is the best BIC among its eligible (solved, not degenerate) candidates with s sheets
(:func:`level_scores`), half its difference to the point's best is the point's evidence
against s (about a log Bayes factor), and a change of s between two neighbours on the graph
costs ``POTTS_EVIDENCE / (2 (n_pool - 1))``: a point alone against all its neighbours keeps its
own s only with a BIC margin over 10, "very strong" evidence on the scale of Kass and Raftery
(1995). This removes the flicker of a noisy score but, unlike the average of the neighbours'
scores used before, never imposes a level on a point whose own data reject it by more than
that: on a two-sided wall with a local foot ring the balls that see the ring carried hundreds
of BIC units for three sheets, their average outvoted the balls that do not see it, and those
took three-sheet fits that split one side in two (the wall of ``tests/test_auto_sheets.py``:
40 % of the references had 3 sheets, 89 % of the points on the right side; now 19 %, all of
them within reach of the ring, and 99 %).

Then the family: the eligible candidate with s_i sheets of least pooled score. Scores are
made relative to the best candidate at each reference point (Delta_ic = BIC_ic - min_c BIC_ic,
which removes the per-point constants such as the number of points) and averaged over the
``n_pool`` nearest reference points (itself included) with Gaussian distance weights of
bandwidth ``bandwidth`` x the median spacing of the reference points (:func:`pool_scores`).
Averaging, not summing: neighbouring neighbourhoods overlap and are not independent evidence.
This keeps the family stable where the best one flips from point to point (where a curved fit
fails at the end of a curve, the flat one of the same s is next best). Ties go to the simpler
candidate (the order of :func:`candidate_models`). A point with no eligible candidate takes the
best pooled one anyway and is a failure (``success=False``), as for a fixed model.

Support (:func:`enforce_support`): a sheet must be carried by a connected region of at least
``n_pool`` reference points (connected on the graph of each point's ``n_pool`` nearest). Smaller
regions cannot hold a single point whose pooling neighbourhood agrees with its choice; they take
their best eligible choice with fewer sheets, from the top level down. With the smoothing this
removes the sheets once invented at single reference points and at corners of a cloud.

Screening (:func:`screening_subset`, :func:`plausible_candidates`)
------------------------------------------------------------------
Solving all 11 candidates at every reference point costs about 11 fixed-model fits. Neighbouring
balls overlap and their scores change slowly, so every candidate is solved only at a
Poisson-disk subset of the reference points, ``screen`` (2.5) median spacings apart: about 1 in
6 of them on a surface, 1 in 3 on a curve. Every other point solves:

1. the candidates that are plausible at one of its ``SCREEN_NEAREST`` (3) nearest screened
   points: eligible there and within the point's margin of that point's best BIC. The margin
   is the one the smoothing can overrule at the point, ``POTTS_EVIDENCE`` deg / (n_pool - 1)
   for a point of deg neighbours on the reference graph (deg is often above n_pool - 1: the
   graph is symmetric). A level worse than that by more than the margin costs the point more
   than all its neighbours' agreement can repay (:func:`potts_levels`);
2. where those screened points disagree on the number of sheets of their best candidate, every
   candidate with a number of sheets between theirs (the scores change within one screening
   spacing there: a border, a local layer); where one of them has no eligible candidate,
   every candidate;
3. then, until nothing new is chosen, every candidate that the point or one of its neighbours
   on the reference graph chose and the point did not solve; the choice is made again after
   each round. Each round solves at least one more entry, so this ends; the chosen candidate
   of every point, and of its neighbours, is always solved there.

The rest (mixture scores, smoothing, support) is unchanged; a candidate not solved at a point
has BIC inf there, as a failed one, and the message ``SCREENED_OUT``.

This is a screen, not a bound. A candidate can win at a point where none of its nearest
screened points found it plausible and no neighbour chose it: a local structure smaller than
the screening spacing that the screened points do not see. ``selection={"screen": 0}`` solves
every candidate everywhere. On the clouds of ``benchmarks/bench_auto.py`` and the wall with a
foot ring of ``tests/test_auto_sheets.py`` the choices are those of the exhaustive search or
differ at a few border points, with the same share of points on the right side; the
measurements are in ``benchmarks/README.md``. Where the data change faster than the screening
spacing the rules 2 and 3 solve more, and the screen saves less. Skipping the levels above
the first one that does not improve on the one below (forward selection) was tried earlier
and dropped: the BIC is not unimodal in s at the border of a cloud (three layers: at a border
reference two sheets score worse than one and three better than both), and it chose 1 sheet
at 28 % of them. The screen keeps every level at the screened points, borders included.

Sheet indices where s changes (:func:`mmcsa_sym.sheets.sheet_identities`)
--------------------------------------------------------------------------
Fixed models and auto share one ordering and labelling path. The base number of sheets is the
most frequent s_i; a reference point with another s_i keeps the indices of the base sheets it
has by their position along its normal, and a local extra sheet (a foot ring over a two-sided
wall) gets the next index, b, wherever it appears. Sheets a point lacks are NaN in its row
(so where a two-sheet wall merges into one, the merged sheet continues the nearer side, and
the other ends). Points are labelled by :func:`mmcsa_sym.sheets.label_sheets`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import logsumexp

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
    "level_scores",
    "mixture_bic",
    "mixture_bics",
    "n_free_parameters",
    "n_modes",
    "plausible_candidates",
    "pool_scores",
    "potts_levels",
    "screening_subset",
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
#: Grid of the mode count (:func:`n_modes`): half-width of the window around every component,
#: in sigma, and the samples per sigma.
MODE_WINDOW = 4.0
MODE_SAMPLES = 10
#: A component holding fewer effective points (pi_l n_eff) is empty.
MIN_POINTS = 2.0
#: EM stops when an iteration changes the mean log-likelihood (weights summing to 1) by less:
#: the BIC, 2 n_eff times it, then moves by about 1e-5 per iteration for a ball of a few hundred
#: points. On the clouds of ``benchmarks/bench_auto.py`` the scores stay within 1.5e-4 of those
#: at 1e-10 (every choice the same) in two thirds of the EM time; evidence counts from 10 up.
EM_TOL = 1e-8
#: Reference points pooled per decision, and the bandwidth in units of their median spacing.
DEFAULT_POOL = 9
DEFAULT_BANDWIDTH = 1.0
#: BIC difference a point alone against all its neighbours needs to keep its number of sheets
#: ("very strong" evidence, Kass and Raftery 1995; :func:`potts_levels`).
POTTS_EVIDENCE = 10.0
#: Point weights of the likelihood: every point of B_x alike, or the solver's weights.
SCORE_WEIGHTS = ("ball", "fit")
#: Screening (:func:`screening_subset`): the least distance between the reference points that
#: solve every candidate, in units of the median spacing of all reference points; 0 solves
#: every candidate everywhere.
SCREEN_SPACING = 2.5
#: Coarse reference points whose plausible candidates a fine one solves: its nearest ones.
SCREEN_NEAREST = 3
#: The message of a candidate the screen did not solve at a point.
SCREENED_OUT = "screened out"


# ----------------------------------------------------------------------------- candidates
def _plural(family: str, count: int) -> str:
    return f"{count}-{family}" + ("s" if count > 1 else "")


@functools.lru_cache(maxsize=256)
def _spec(kind: str, families: tuple[str, ...]) -> ModelSpec:
    # Cached: parsing checks each family symbolically at its anchor (SymPy, ~0.05 s per
    # candidate), and a ModelSpec is immutable.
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
            out.append(_spec(kind, (FLAT[kind],) * s))
        if mixed and flat and curved and s >= 2:
            out.append(_spec(kind, (CURVED[kind],) + (FLAT[kind],) * (s - 1)))
        if curved:
            out.append(_spec(kind, (CURVED[kind],) * s))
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


def n_modes(heights: np.ndarray, pi: np.ndarray, sigma: float) -> int:
    """Number of modes of the density sum_l pi_l N(h; heights_l, sigma^2) of the heights.

    A sheet is a mode of the density of heights along the normal: two Gaussians of a common
    sigma closer than 2 sigma never make two modes, whatever their weights, and farther apart
    they make two only if the lighter one is not a shoulder of the heavier (Robertson and
    Fryer, 1969). A candidate with fewer modes than sheets has split one sheet's band of
    heights into slices (a "density split", e.g. of the denser side of an uneven wall).

    The density is sampled every ``1 / MODE_SAMPLES`` sigma within ``MODE_WINDOW`` sigma of
    every component (beyond that it only falls towards the next window).

    Parameters
    ----------
    heights : (s,) float
    pi : (s,) float
        Non-negative weights.
    sigma : float
        > 0.

    Returns
    -------
    int
    """
    h = np.asarray(heights, dtype=float)
    pi = np.asarray(pi, dtype=float)
    step = np.linspace(-MODE_WINDOW, MODE_WINDOW, int(2 * MODE_WINDOW * MODE_SAMPLES) + 1)
    grid = np.unique((h[:, None] + sigma * step[None, :]).ravel())
    f = np.exp(-0.5 * ((grid[:, None] - h[None, :]) / sigma) ** 2) @ pi
    inner = (f[1:-1] > f[:-2]) & (f[1:-1] >= f[2:])
    return int(np.count_nonzero(inner))


def mixture_bic(
    residuals: np.ndarray,
    weights: np.ndarray,
    n_params: int,
    *,
    n_iter: int = 200,
    tol: float = EM_TOL,
    sigma_floor: float = SIGMA_FLOOR,
    min_points: float = MIN_POINTS,
    heights: np.ndarray | None = None,
    inner: np.ndarray | None = None,
    sheet_parameters: np.ndarray | None = None,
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
    min_points : float
        Fewest effective points on a sheet (module docstring); a candidate whose sheets are
        not distinct modes of the heights (:func:`n_modes`) is degenerate too.
    heights : (s,) float, optional
        Heights of the sheets on the reference point's normal line, where the targets are
        reported (normalised units, any origin). Default, and where any is NaN: the weighted
        mean height of every component over the ball (which only differs for sheets not
        parallel to each other).
    inner : (k,) bool, optional
        The points near the reference point's normal line (within half the radius, see the
        module docstring). With ``sheet_parameters``, a sheet that does not pay for its
        parameters there (twice the log-likelihood it adds over these points below its BIC
        penalty, (parameters + 1) log n_inner) is not seen at the reference point.
    sheet_parameters : (s,) int, optional
        Free parameters of every sheet (:func:`mmcsa_sym.local.stage.sheet_parameters`).

    Returns
    -------
    MixtureFit
    """
    return mixture_bics([residuals], [weights], n_params, n_iter=n_iter, tol=tol,
                        sigma_floor=sigma_floor, min_points=min_points,
                        heights=None if heights is None else [heights],
                        inner=None if inner is None else [inner],
                        sheet_parameters=sheet_parameters)[0]  # fmt: skip


def mixture_bics(
    residuals: Sequence[np.ndarray],
    weights: Sequence[np.ndarray],
    n_params: int,
    *,
    n_iter: int = 200,
    tol: float = EM_TOL,
    sigma_floor: float = SIGMA_FLOOR,
    min_points: float = MIN_POINTS,
    heights: Sequence[np.ndarray | None] | None = None,
    inner: Sequence[np.ndarray | None] | None = None,
    sheet_parameters: np.ndarray | None = None,
) -> list[MixtureFit]:
    """:func:`mixture_bic` of many neighbourhoods at once: EM on padded (m, K, s) arrays.

    Every row iterates until its own log-likelihood settles (the rows that have are frozen),
    so each result is that of :func:`mixture_bic` on the row alone, up to rounding.

    Parameters
    ----------
    residuals : sequence of m (k_i, s) float
    weights : sequence of m (k_i,) float
    n_params, n_iter, tol, sigma_floor, min_points, sheet_parameters
        As for :func:`mixture_bic`.
    heights, inner : sequence of m arrays (or None), optional
        Per row, as for :func:`mixture_bic`.

    Returns
    -------
    list of m MixtureFit
    """
    rows, ws = [], []
    for r, w in zip(residuals, weights, strict=True):
        r = np.asarray(r, dtype=float)
        w = np.asarray(w, dtype=float)
        if r.ndim != 2 or w.shape != (r.shape[0],):
            raise ValueError(f"mixture_bic: residuals {r.shape} must be (k, s), weights (k,)")
        rows.append(r)
        ws.append(w)
    m = len(rows)
    if m == 0:
        return []
    s = rows[0].shape[1]
    size = max(len(r) for r in rows)
    R = np.zeros((m, size, s))
    W = np.zeros((m, size))
    INNER = np.zeros((m, size), dtype=bool) if inner is not None else None
    H = np.full((m, s), np.nan)
    for i, (r, w) in enumerate(zip(rows, ws, strict=True)):
        R[i, : len(r)] = r
        W[i, : len(w)] = np.maximum(w, 0.0)
        if INNER is not None and inner[i] is not None:
            INNER[i, : len(r)] = np.asarray(inner[i], bool)
        if heights is not None and heights[i] is not None:
            H[i] = np.asarray(heights[i], dtype=float)
    W /= W.sum(axis=1, keepdims=True)
    R2 = R * R
    pi, var = _em(R2, W, n_iter=n_iter, tol=tol, sigma_floor=sigma_floor)
    return _finish(R, R2, W, pi, var, n_params, min_points=min_points, heights=H,
                   inner=INNER, sheet_parameters=sheet_parameters)


def _n_modes_batch(heights: np.ndarray, pi: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """:func:`n_modes` of m rows: heights, pi (m, s), sigma (m,) -> (m,) int."""
    if len(pi) == 0:
        return np.zeros(0, dtype=np.int64)
    step = np.linspace(-MODE_WINDOW, MODE_WINDOW, int(2 * MODE_WINDOW * MODE_SAMPLES) + 1)
    grid = np.sort((heights[:, :, None] + sigma[:, None, None] * step).reshape(len(pi), -1),
                   axis=1)  # fmt: skip
    z = (grid[:, :, None] - heights[:, None, :]) / sigma[:, None, None]
    f = np.einsum("mgs,ms->mg", np.exp(-0.5 * z * z), pi)
    inner = (f[:, 1:-1] > f[:, :-2]) & (f[:, 1:-1] >= f[:, 2:])
    out = np.count_nonzero(inner, axis=1)
    # A repeated grid value (coinciding sheets) would make a false mode on a slope: those rows
    # take the grid of distinct values, as n_modes does.
    for i in np.flatnonzero(np.any(grid[:, 1:] == grid[:, :-1], axis=1)):
        out[i] = n_modes(heights[i], pi[i], float(sigma[i]))
    return out


def _finish(r, r2, w, pi, var, n_params: int, *, min_points: float, heights, inner,
            sheet_parameters) -> list[MixtureFit]:
    """The scores and degeneracies of m rows from their EM estimates (see :func:`mixture_bic`).

    r, r2 (m, K, s) residuals and their squares, w (m, K) weights summing to 1 (0 on the
    padding), pi (m, s + 1), var (m,), heights (m, s) (NaN rows: the weighted mean heights),
    inner (m, K) bool or None.
    """
    m, _, s = r.shape
    n_eff = 1.0 / np.sum(w * w, axis=1)
    logp = _log_terms(r2, pi, var)  # (m, K, s + 1)
    full = logsumexp(logp, axis=-1)  # (m, K)
    loglik = n_eff * np.einsum("mk,mk->m", w, full)
    sigma = np.sqrt(var)
    sheets = pi[:, :s]
    degenerate = [""] * m
    low = np.min(sheets, axis=1) * n_eff
    for i in np.flatnonzero(~(low >= min_points)):  # NaN too (a row of zero weights)
        degenerate[i] = f"component {int(np.argmin(sheets[i]))} holds {low[i]:.2g} points"
    if s > 1:
        # r_il = height of point i above component l, so the height of l itself is -E_w[r_il].
        at = np.where(np.isfinite(heights).all(axis=1, keepdims=True), heights,
                      -np.einsum("mk,mks->ms", w, r))  # fmt: skip
        rows = np.flatnonzero(low >= min_points)
        modes = _n_modes_batch(at[rows], sheets[rows], sigma[rows])
        for i, n in zip(rows, modes, strict=True):
            if n < s:
                degenerate[i] = f"components coincide: {s} sheets but {n} modes of the heights"
    if inner is not None and sheet_parameters is not None:
        # Each sheet must pay for itself where its target is reported: over the points near
        # the normal line, the log-likelihood gained by having sheet l (against the mixture
        # without it, its weight spread over the rest) must exceed its BIC penalty there.
        todo = np.flatnonzero(np.array([not g for g in degenerate])
                              & (inner & (w > 0)).any(axis=1))
        if todo.size:
            wi = np.where(inner[todo], w[todo], 0.0)
            n_in = n_eff[todo] * wi.sum(axis=1)
            lp = logp[todo]
            gain = np.empty((len(todo), s))
            for j in range(s):
                rest = np.delete(lp, j, axis=2) - np.log(
                    np.maximum(1.0 - pi[todo, j], 1e-300))[:, None, None]
                gain[:, j] = 2.0 * n_eff[todo] * np.einsum("mk,mk->m", wi,
                                                           full[todo] - logsumexp(rest, axis=-1))
            cost = (np.asarray(sheet_parameters, dtype=float)[None, :] + 1.0) * np.log(
                np.maximum(n_in, 1.0 + 1e-12))[:, None]
            for a in np.flatnonzero(np.any(gain < cost, axis=1)):
                j = int(np.argmax(gain[a] < cost[a]))
                degenerate[todo[a]] = (
                    f"component {j} is not needed near the normal line (2 dlogL "
                    f"{gain[a, j]:.3g} < {cost[a, j]:.3g} over {n_in[a]:.3g} points)")
    bic = -2.0 * loglik + n_params * np.log(n_eff)
    return [MixtureFit(bic=float(bic[i]), loglik=float(loglik[i]), sigma=float(sigma[i]),
                       pi=sheets[i].copy(), background=float(pi[i, -1]), n_eff=float(n_eff[i]),
                       n_params=int(n_params), degenerate=degenerate[i]) for i in range(m)]


def _log_terms(r2: np.ndarray, pi: np.ndarray, var: np.ndarray) -> np.ndarray:
    """(..., k, s + 1) log of pi_l times the component densities; r2 (..., k, s), var (...)."""
    v = np.asarray(var)[..., None, None]
    gauss = -0.5 * r2 / v - 0.5 * np.log(2 * np.pi * v)
    back = np.broadcast_to(np.log(BACKGROUND), (*gauss.shape[:-1], 1))
    return np.log(np.maximum(pi, 1e-300))[..., None, :] + np.concatenate([gauss, back], axis=-1)


def _em(R2: np.ndarray, W: np.ndarray, *, n_iter: int, tol: float,
        sigma_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """EM of the mixture's pi (m, s + 1) and common variance (m,), the geometry fixed.

    R2 (m, K, s) squared residuals, W (m, K) weights summing to 1 per row (0 on padding).
    Accelerated by SQUAREM (Varadhan and Roland, 2008): two EM steps give the direction of an
    extrapolated point, which a third step stabilises; where that point is not a valid mixture
    or is less likely than the first step's, the two plain steps are kept. So the likelihood
    never falls, and each row stops where one step changes it by at most ``tol``, as plain EM
    does. On bench_auto's three layers plain EM took about 60 steps per batch of candidate
    fits, almost all for a few slow rows whose sheets overlap (a linear rate near 1); this
    takes about 28, with the same choices, labels and targets there.
    """
    m, _, s = R2.shape
    # Robust start (median absolute residual to the nearest sheet): a mean square would let
    # far points blow sigma up past the sheet spacing, and EM would merge the sheets.
    nearest = np.sqrt(R2.min(axis=2))
    nearest = np.where(W > 0, nearest, np.inf)
    order = np.argsort(nearest, axis=1, kind="stable")
    csum = np.cumsum(np.take_along_axis(W, order, axis=1), axis=1)
    at = np.argmax(csum >= 0.5, axis=1)
    mad = np.take_along_axis(nearest, order, axis=1)[np.arange(m), at]
    var = np.maximum((1.4826 * mad) ** 2, sigma_floor**2)
    pi = np.full((m, s + 1), 0.99 / s)
    pi[:, -1] = 0.01  # the background
    previous = np.full(m, -np.inf)
    live = np.arange(m)
    floor2 = sigma_floor**2
    for _ in range(-(-n_iter // 3)):  # cycles of 3 steps, at least n_iter steps in all
        if live.size == 0:
            break
        r2, w = R2[live], W[live]
        p1, v1, ll0 = _em_step(r2, w, pi[live], var[live], s, floor2)
        p2, v2, ll1 = _em_step(r2, w, p1, v1, s, floor2)
        # Extrapolate (pi, log var) along r = θ1 − θ0, v = θ2 − 2θ1 + θ0 with the SQUAREM
        # step length; halve it towards the plain step until the point is a valid mixture.
        t0 = np.column_stack([pi[live], np.log(var[live])])
        t1 = np.column_stack([p1, np.log(v1)])
        t2 = np.column_stack([p2, np.log(v2)])
        r, v = t1 - t0, t2 - 2 * t1 + t0
        nr, nv = np.linalg.norm(r, axis=1), np.linalg.norm(v, axis=1)
        alpha = np.where(nv > 0, -nr / np.where(nv > 0, nv, 1.0), -1.0)
        alpha = np.minimum(alpha, -1.0)
        for _ in range(9):
            t = t0 - 2 * alpha[:, None] * r + (alpha**2)[:, None] * v
            bad = np.any(t[:, : s + 1] <= 0, axis=1)
            if not bad.any():
                break
            alpha = np.where(bad, (alpha - 1.0) / 2, alpha)
        plain = bad | ~np.isfinite(t).all(axis=1)
        t[plain] = t2[plain]
        pe = t[:, : s + 1] / t[:, : s + 1].sum(axis=1, keepdims=True)
        ve = np.maximum(np.exp(t[:, -1]), floor2)
        p3, v3, ll_e = _em_step(r2, w, pe, ve, s, floor2)
        # The plain steps reach at least ll1 (EM does not lower the likelihood).
        worse = plain | ~(ll_e >= ll1)
        p3[worse], v3[worse] = p2[worse], v2[worse]
        ll = np.where(worse, ll1, ll_e)
        pi[live], var[live] = p3, v3
        settled = (np.abs(ll - previous[live]) <= tol) | (np.abs(ll1 - ll0) <= tol)
        previous[live] = ll
        live = live[~settled]
    return pi, var


def _em_step(r2: np.ndarray, w: np.ndarray, pi: np.ndarray, var: np.ndarray, s: int,
             floor2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One EM step: the new pi (m, s + 1) and var (m,), and the log-likelihood at the old."""
    logp = _log_terms(r2, pi, var)
    top = logp.max(axis=2, keepdims=True)
    dens = np.exp(logp - top)
    total = dens.sum(axis=2, keepdims=True)
    loglik = np.einsum("ik,ik->i", w, top[..., 0] + np.log(total[..., 0]))
    resp = dens / total
    new_pi = np.einsum("ik,ikc->ic", w, resp)
    share = new_pi[:, :s].sum(axis=1)
    spread = np.einsum("ik,ik->i", w, np.sum(resp[..., :s] * r2, axis=2))
    with np.errstate(invalid="ignore", divide="ignore"):
        new_var = np.where(share > 0, np.maximum(spread / np.where(share > 0, share, 1.0),
                                                 floor2), var)  # fmt: skip
    return new_pi, new_var, loglik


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

    def update(self, rows: np.ndarray, other: CandidateSolutions, mask: np.ndarray) -> None:
        """Copy the entries ``mask`` (r, C) of ``other`` (solutions at ``rows``) into self."""
        r, c = np.nonzero(mask)
        for name in self._ARRAYS:
            getattr(self, name)[rows[r], c] = getattr(other, name)[r, c]
        for a, b in zip(r, c, strict=True):
            self.messages[rows[a]][b] = other.messages[a][b]

    def take(self, rows: np.ndarray) -> CandidateSolutions:
        """The solutions of ``rows`` (an index array), in that order."""
        return CandidateSolutions(
            **{name: getattr(self, name)[rows] for name in self._ARRAYS},
            messages=[self.messages[i] for i in rows],
        )


def select_chunk(
    candidates: Sequence[ModelSpec],
    chunk,
    *,
    weight: str = "gauss",
    init: str = "cluster",
    refine: int = 0,
    fallback: bool = True,
    nlpsol_opts: dict | None = None,
    solver: str | Callable = "newton",
    score_weights: str = "ball",
    solve: np.ndarray | None = None,
    progress: Callable[[int], None] | None = None,
) -> CandidateSolutions:
    """Solve and score every candidate at the reference points of one chunk.

    Each candidate is solved by :func:`mmcsa_sym.local.stage.solve_chunk`, the
    path of a fixed model (a fixed model is a selection with one candidate):
    same backend, fallback chain and refit.

    Parameters
    ----------
    candidates : sequence of ModelSpec
    chunk : mmcsa_sym.local.Chunk
    weight, init, refine, fallback, nlpsol_opts, solver
        As for :func:`mmcsa_sym.local.stage.solve_chunk`.
    score_weights : {"ball", "fit"}
        Point weights of the likelihood (module docstring).
    solve : (M, C) bool, optional
        Which candidates to solve at each reference point of the whole run, of which the
        chunk holds rows ``chunk.start`` on (:func:`plausible_candidates`); default all. A
        candidate not solved at a point keeps the empty entries of
        :meth:`CandidateSolutions.empty` (``bic`` inf) and the message "screened out".
    progress : callable, optional
        Called with the number of reference points done.

    Returns
    -------
    CandidateSolutions
    """
    from mmcsa_sym.local.stage import padded_rho_of, solve_chunk
    from mmcsa_sym.neighbourhoods import WEIGHTS

    if score_weights not in SCORE_WEIGHTS:
        raise InputError(
            f"score_weights: expected one of {', '.join(SCORE_WEIGHTS)}, got {score_weights!r}"
        )
    m = len(chunk.references)
    dim = chunk.references.shape[1]
    s_max = max(c.s for c in candidates)
    out = CandidateSolutions.empty(m, len(candidates), s_max, dim)
    w_score = [
        WEIGHTS[weight](chunk.points[ix], x) if score_weights == "fit" else np.ones(len(ix))
        for ix, x in zip(chunk.index, chunk.references, strict=True)
    ]
    kwargs = {"weight": weight, "init": init, "refine": refine, "fallback": fallback,
              "nlpsol_opts": nlpsol_opts, "solver": solver}
    rows = np.arange(m)
    if chunk.rho is None:  # the same for every candidate
        rho = padded_rho_of(candidates[0], *chunk.padded(rows))
        chunk = dataclasses.replace(chunk, rho=rho)
    todo = (np.ones((m, len(candidates)), dtype=bool) if solve is None
            else np.asarray(solve, dtype=bool)[chunk.start:chunk.start + m])  # fmt: skip
    for c, cand in enumerate(candidates):
        sel = np.flatnonzero(todo[:, c])
        for i in np.flatnonzero(~todo[:, c]):
            out.messages[i][c] = SCREENED_OUT
        if sel.size == m:
            _score_candidate(out, c, cand, chunk, rows, w_score, solve_chunk, kwargs)
        elif sel.size:
            sub = dataclasses.replace(
                chunk, references=chunk.references[sel], index=[chunk.index[i] for i in sel],
                scale=chunk.scale[sel], rho=chunk.rho[sel],
                normals=None if chunk.normals is None else chunk.normals[sel],
            )  # fmt: skip
            _score_candidate(out, c, cand, sub, sel, w_score, solve_chunk, kwargs)
    if progress is not None:
        progress(m)
    return out


def _score_candidate(out, c, cand, sub, rows, w_score, solve_chunk, kwargs) -> None:
    """Solve candidate ``c`` at the ``rows`` of the chunk (``sub``) and score it into ``out``."""
    from mmcsa_sym.local.stage import sheet_parameters
    from mmcsa_sym.symbolic import build_model

    sol = solve_chunk(cand, sub, keep_residuals=True, **kwargs)
    n_params = n_free_parameters(cand)
    need = sheet_parameters(build_model(cand))
    heights = np.einsum("isd,id->is", sol.targets - sol.origins[:, None, :], sol.normals)
    heights = heights / np.asarray(sub.scale, dtype=float)[:, None]
    out.status[rows, c] = sol.status
    out.nit[rows, c] = sol.nit
    out.fun[rows, c] = sol.fun
    out.normals[rows, c] = sol.normals
    out.origins[rows, c] = sol.origins
    out.success[rows, c] = sol.success
    out.step[rows, c] = sol.step
    out.targets[rows, c, : cand.s] = sol.targets
    done = np.flatnonzero(sol.success)
    inner = []
    for a in done:
        rel = sub.points[sub.index[a]] - sub.references[a]
        along = rel @ sol.normals[a]
        inner.append(np.sum(rel * rel, axis=1) - along * along < (0.5 * sub.scale[a]) ** 2)
    fits = mixture_bics([sol.residuals[a] for a in done], [w_score[rows[a]] for a in done],
                        n_params, heights=[heights[a] for a in done], inner=inner,
                        sheet_parameters=need)  # fmt: skip
    for a, i in enumerate(rows):
        out.messages[i][c] = sol.messages[a]
    for a, fit in zip(done, fits, strict=True):
        i = rows[a]
        out.bic[i, c] = fit.bic
        out.sigma[i, c] = fit.sigma
        out.degenerate[i, c] = bool(fit.degenerate)
        if fit.degenerate:
            out.messages[i][c] += f"; {fit.degenerate}"


def _select_chunk_kw(chunk, *, candidates, progress=None, **kwargs) -> CandidateSolutions:
    return select_chunk(candidates, chunk, progress=progress, **kwargs)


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
    if m == 0 or k == 1:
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
    solver: str | Callable = "newton",
    normals: np.ndarray | None = None,
    score_weights: str = "ball",
    n_pool: int = DEFAULT_POOL,
    bandwidth: float = DEFAULT_BANDWIDTH,
    screen: float = SCREEN_SPACING,
    n_jobs: int = 1,
    map_chunks: Callable | None = None,
    progress: bool = False,
) -> Selection:
    """Solve the candidates at the reference points and choose one per point.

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
    weight, init, refine, fallback, nlpsol_opts, solver, normals
        As for :func:`mmcsa_sym.local.solve_local_models`.
    score_weights : {"ball", "fit"}
        Point weights of the likelihood (module docstring).
    n_pool, bandwidth
        Smoothing (:func:`pool_scores`).
    screen : float
        Spacing of the screening subset (:func:`screening_subset`), in units of the median
        spacing of the reference points; 0: every candidate is solved at every point.
    n_jobs, map_chunks, progress
        Parallelism, as for :func:`mmcsa_sym.local.solve_local_models`; the result does not
        depend on them (every reference point is solved from the same data, pooling comes after).

    Returns
    -------
    Selection
    """
    from mmcsa_sym.local.stage import fallback_steps, map_chunks_of

    candidates = list(candidates)
    if not candidates:
        raise InputError("candidates: expected at least one candidate model")
    kwargs = {
        "candidates": candidates,
        "weight": weight,
        "init": init,
        "refine": refine,
        "fallback": fallback,
        "nlpsol_opts": nlpsol_opts,
        "solver": solver,
        "score_weights": score_weights,
    }
    m = len(references)
    s_max = max(c.s for c in candidates)
    levels = np.array([c.s for c in candidates], dtype=np.int64)
    bar = None
    if progress and m:
        from tqdm.auto import tqdm

        bar = tqdm(total=m, unit="point", desc="model selection", leave=False)

    def solve_at(rows: np.ndarray, todo: np.ndarray | None) -> CandidateSolutions:
        if rows.size == 0:
            return CandidateSolutions.empty(0, len(candidates), s_max, points.shape[1])
        parts = map_chunks_of(
            _select_chunk_kw, points, references[rows], [index[i] for i in rows], scale[rows],
            {**kwargs, "solve": todo}, normals=None if normals is None else normals[rows],
            n_jobs=n_jobs, map_chunks=map_chunks, progress=bar.update if bar else None,
        )  # fmt: skip
        return parts[0] if len(parts) == 1 else CandidateSolutions.concatenate(parts)

    try:
        coarse = screening_subset(references, screen) if screen else np.ones(m, dtype=bool)
        first, rest = np.flatnonzero(coarse), np.flatnonzero(~coarse)
        sol = solve_at(first, None)
        # The reference graph, with each point its own neighbour, for the margins and the
        # closure (built once: the closure reads it every round).
        graph = support_graph(references, n_pool).tolil()
        degree = np.diff(graph.tocsr().indptr)
        graph.setdiag(1)
        graph = graph.tocsr()
        if rest.size:
            degree = degree[rest]
            margin = POTTS_EVIDENCE * degree / max(n_pool - 1, 1)
            todo = plausible_candidates(references[first], sol, references[rest], levels,
                                        margin=margin)  # fmt: skip
            sol = CandidateSolutions.concatenate([sol, solve_at(rest, todo)])
            sol = sol.take(np.argsort(np.concatenate([first, rest]), kind="stable"))
        pooled, pooled_levels, choice = _decide(references, sol, levels, n_pool, bandwidth)
        # Closure: a point solves what it or its neighbours chose, until nothing new is chosen.
        # Every round solves at least one more entry, so it ends (at worst in the exhaustive
        # search); one or two rounds are typical.
        while True:
            missing = _neighbours_choices(graph, choice, len(candidates)) & _screened_out(sol)
            rows = np.flatnonzero(missing.any(axis=1))
            if rows.size == 0:
                break
            if bar:
                bar.total += rows.size
            sol.update(rows, solve_at(rows, missing[rows]), missing[rows])
            pooled, pooled_levels, choice = _decide(references, sol, levels, n_pool, bandwidth)
    finally:
        if bar:
            bar.close()
    options = {
        "candidates": [c.name for c in candidates],
        "score_weights": score_weights,
        "n_pool": int(n_pool),
        "bandwidth": float(bandwidth),
        "screen": float(screen),
    }
    steps = [name for name, _, _ in fallback_steps(weight, fallback)]
    return Selection(candidates, sol, pooled, choice, steps, options, pooled_levels)


def _decide(references, sol: CandidateSolutions, levels, n_pool: int, bandwidth: float):
    """Pooled scores, pooled level scores and the choice (levels by Potts, then families,
    then the support rule) of every reference point."""
    m = len(references)
    pooled = pool_scores(references, sol.bic, n_pool=n_pool, bandwidth=bandwidth)
    pooled_levels = pool_scores(
        references, level_scores(sol.bic, levels), n_pool=n_pool, bandwidth=bandwidth
    )
    if m == 0:
        return pooled, pooled_levels, np.zeros(0, dtype=np.int64)
    eligible = sol.success & ~sol.degenerate
    own = level_scores(np.where(eligible, sol.bic, np.inf), levels)
    level = potts_levels(references, own, n_pool=n_pool)
    at = np.where(np.arange(own.shape[1])[None, :] == level[:, None], 0.0, 1.0)
    choice = choose(pooled, eligible, levels, at)
    choice = enforce_support(references, choice, levels, pooled, eligible, pooled_levels,
                             n_pool=n_pool)  # fmt: skip
    return pooled, pooled_levels, choice


def _screened_out(sol: CandidateSolutions) -> np.ndarray:
    """(m, C) bool: candidates not solved at a point because of the screen."""
    return np.array([[msg == SCREENED_OUT for msg in row] for row in sol.messages],
                    dtype=bool).reshape(sol.bic.shape)  # fmt: skip


def _neighbours_choices(graph, choice: np.ndarray, n_candidates: int) -> np.ndarray:
    """(m, C) bool: the candidates chosen by a point or its neighbours; ``graph`` (m, m) is
    the reference graph (:func:`support_graph`) with a unit diagonal."""
    m = len(choice)
    one_hot = np.zeros((m, n_candidates))
    one_hot[np.arange(m), choice] = 1.0
    return np.asarray(graph @ one_hot) > 0


def screening_subset(references: np.ndarray, spacing: float = SCREEN_SPACING) -> np.ndarray:
    """The reference points that solve every candidate: a subset at least ``spacing`` apart.

    A greedy Poisson-disk subset: the points are visited by increasing distance to their
    centroid, and a point joins unless one already in lies closer than ``spacing`` times the
    median distance of a reference point to its nearest other one. Every reference point then
    has one of the subset within that distance, and the subset is the same for any order of
    the points and after a rigid motion (ties aside). On a surface it holds about
    1 / (0.9 spacing^2) of the points (1 / 5.6 at the default), on a curve 1 / spacing.

    Parameters
    ----------
    references : (m, D) float
    spacing : float
        In units of the median nearest-neighbour spacing; <= 1 keeps every point.

    Returns
    -------
    (m,) bool
    """
    refs = np.asarray(references, dtype=float)
    m = len(refs)
    keep = np.zeros(m, dtype=bool)
    if m <= 1 or spacing <= 1:
        keep[:] = True
        return keep
    tree = cKDTree(refs)
    h = float(np.median(tree.query(refs, k=2)[0][:, 1]))
    if not h > 0:
        keep[:] = True
        return keep
    near = tree.query_ball_point(refs, r=spacing * h * (1 - 1e-9))
    blocked = np.zeros(m, dtype=bool)
    # Rounded so that the ties of a grid of references fall the same way after a rigid motion
    # or a scaling (the estimator's normalisation), broken by index.
    key = np.round(np.linalg.norm(refs - refs.mean(axis=0), axis=1) / h, 6)
    for i in np.argsort(key, kind="stable"):
        if not blocked[i]:
            keep[i] = True
            blocked[near[i]] = True
    return keep


def plausible_candidates(
    coarse: np.ndarray,
    solutions: CandidateSolutions,
    fine: np.ndarray,
    levels: np.ndarray,
    *,
    margin: float | np.ndarray = POTTS_EVIDENCE,
    n_nearest: int = SCREEN_NEAREST,
) -> np.ndarray:
    """The candidates worth solving at the fine reference points, from the screened ones.

    For a fine point, a candidate is plausible at a screened (coarse) reference point if it is
    eligible there (solved, not degenerate) and within the fine point's ``margin`` of that
    point's best eligible BIC. :func:`select_models` passes the margin :func:`potts_levels`
    can overrule at the fine point: a level more than POTTS_EVIDENCE deg / (n_pool - 1) worse
    than a point's best (deg its neighbours on the graph) costs it more than all its
    neighbours' agreement can repay. A fine point solves the union of the plausible
    candidates of its ``n_nearest`` nearest coarse points (all of them where one of these had
    no eligible candidate: the fine point may succeed where the coarse one failed).

    Parameters
    ----------
    coarse : (m_c, D) float
        The screened reference points.
    solutions : CandidateSolutions
        Every candidate solved at them.
    fine : (m_f, D) float
    levels : (C,) int
        s of every candidate.
    margin : float or (m_f,) float
        BIC margin of every fine point.
    n_nearest : int

    Returns
    -------
    (m_f, C) bool
    """
    bic = np.where(solutions.success & ~solutions.degenerate, solutions.bic, np.inf)
    m_c, n_cand = bic.shape
    if len(fine) == 0 or m_c == 0:
        return np.ones((len(fine), n_cand), dtype=bool)
    ok = np.isfinite(bic).any(axis=1)
    best = np.where(ok, np.min(bic, axis=1), 0.0)
    k = int(min(max(1, n_nearest), m_c))
    _, nb = cKDTree(coarse).query(fine, k=k)
    nb = np.asarray(nb).reshape(len(fine), k)
    margin = np.broadcast_to(np.asarray(margin, dtype=float), (len(fine),))
    plausible = np.isfinite(bic[nb]) & (bic[nb] <= best[nb][:, :, None]
                                        + margin[:, None, None])  # fmt: skip
    plausible[~ok[nb]] = True
    out = plausible.any(axis=1)
    # Screened points that disagree on the number of sheets: the scores change within a
    # screening spacing, and the fine point between them solves every candidate with a number
    # of sheets between theirs. (A disagreement on the family alone is common on a noisy
    # sheet and is covered by the union.)
    levels = np.asarray(levels)
    top = np.where(ok, levels[np.argmin(bic, axis=1)], -1)[nb]
    split = np.flatnonzero(np.any(top != top[:, :1], axis=1))
    lo = np.where(top[split] < 0, levels.min(), top[split]).min(axis=1)
    hi = np.where(top[split] < 0, levels.max(), top[split]).max(axis=1)
    out[split] |= (levels[None, :] >= lo[:, None]) & (levels[None, :] <= hi[:, None])
    return out


def potts_levels(
    references: np.ndarray,
    level_bic: np.ndarray,
    *,
    n_pool: int = DEFAULT_POOL,
    evidence: float = POTTS_EVIDENCE,
    n_sweeps: int = 100,
) -> np.ndarray:
    """The number of sheets at every reference point: a Potts smoothing of the own scores.

    Minimises, over the level l_i of every reference point (a column of ``level_bic``)::

        E = sum_i U_i(l_i) + beta sum_{(i, j) in G} [l_i != l_j],
        U_i(l) = (BIC_il - min_l' BIC_il') / 2,    beta = evidence / (2 (n_pool - 1))

    on the reference graph G (:func:`support_graph`). U is the point's own evidence against a
    level in log-likelihood units (half a BIC difference is about a log Bayes factor); beta
    is the prior cost of a change of level between neighbours. A point whose level differs
    from all its ``n_pool - 1`` neighbours pays ``evidence / 2``: it keeps its level only if
    its own scores favour it by more than ``evidence`` in BIC, by default 10, "very strong"
    evidence on the scale of Kass and Raftery (1995). Unlike an average of the neighbours'
    scores, the smoothing cannot impose a level on a point whose own data reject it strongly:
    where a local third layer (a foot ring) is seen in some balls, an average let their
    evidence for three sheets, hundreds of BIC units, outvote the neighbours that do not see
    it, which then took a three-sheet fit that split one side of the wall in two.

    Solved by iterated conditional modes from the own best levels, the points visited in
    index order, until no level changes (a local minimum of E; each sweep lowers E).

    Parameters
    ----------
    references : (m, D) float
    level_bic : (m, L) float
        Best eligible BIC of every level at every point; inf where the level has no eligible
        candidate (it is never chosen there). A row with no finite entry has no evidence
        (U = 0 for every level): its neighbours decide.
    n_pool : int
    evidence : float
    n_sweeps : int
        At most this many sweeps.

    Returns
    -------
    (m,) int
        Column index of the chosen level.
    """
    bic = np.asarray(level_bic, dtype=float)
    m, n_levels = bic.shape
    finite = np.isfinite(bic)
    best = np.where(finite.any(axis=1), np.min(np.where(finite, bic, np.inf), axis=1), 0.0)
    unary = np.where(finite, 0.5 * (bic - best[:, None]), np.inf)
    unary[~finite.any(axis=1)] = 0.0
    level = np.argmin(unary, axis=1)
    if m < 2 or n_levels < 2 or n_pool < 2:
        return level
    beta = evidence / (2.0 * (n_pool - 1))
    adj = support_graph(references, n_pool).tocsr()
    nbrs = [adj.indices[adj.indptr[i]:adj.indptr[i + 1]] for i in range(m)]
    for _ in range(n_sweeps):
        changed = False
        for i in range(m):
            if len(nbrs[i]) == 0:
                continue
            agree = np.bincount(level[nbrs[i]], minlength=n_levels)
            cost = unary[i] + beta * (len(nbrs[i]) - agree)
            new = int(np.argmin(cost))
            if cost[new] < cost[level[i]]:
                level[i] = new
                changed = True
        if not changed:
            break
    return level


def support_graph(references: np.ndarray, n_pool: int = DEFAULT_POOL):
    """The reference graph: each reference point joined to its ``n_pool - 1`` nearest others.

    Returns
    -------
    scipy.sparse matrix (m, m), symmetric
    """
    from scipy.sparse import coo_matrix

    refs = np.asarray(references, dtype=float)
    m = len(refs)
    k = int(min(max(2, n_pool), m))
    if m < 2:
        return coo_matrix((m, m)).tocsr()
    _, nb = cKDTree(refs).query(refs, k=k)
    rows = np.repeat(np.arange(m), k - 1)
    adj = coo_matrix((np.ones(len(rows)), (rows, nb[:, 1:].ravel())), shape=(m, m)).tocsr()
    return adj + adj.T


def enforce_support(
    references: np.ndarray,
    choice: np.ndarray,
    levels: np.ndarray,
    pooled: np.ndarray,
    eligible: np.ndarray,
    pooled_levels: np.ndarray,
    *,
    n_pool: int = DEFAULT_POOL,
) -> np.ndarray:
    """Remove sheets without support: a sheet needs a connected region of ``n_pool`` references.

    For every level s above the lowest, from the top down: the reference points that chose s
    or more sheets are split into connected regions of :func:`support_graph`; in a region of
    fewer than ``n_pool`` of them, every point takes its best eligible choice with fewer
    sheets (:func:`choose` restricted to the lower levels).

    Why ``n_pool``: a choice is smoothed over a point's ``n_pool`` nearest reference points
    (:func:`potts_levels`, :func:`pool_scores`). A region smaller than that cannot hold a
    single point whose neighbourhood agrees with it; its sheet is the flicker the smoothing
    is meant to remove, left over where a few strong but wrong scores outweigh the rest (e.g.
    at a corner of the cloud, where the neighbourhood is a half ball). The minimum in points
    is the mixture's (``MIN_POINTS`` effective points per component, and the sheet's free
    parameters near the normal line, :func:`mixture_bic`): a fit that has fewer on a sheet is
    degenerate and not eligible in the first place.

    Parameters
    ----------
    references : (m, D) float
    choice : (m,) int
        Chosen candidate of every point (:func:`choose`).
    levels : (C,) int
        s of every candidate.
    pooled, eligible : (m, C)
    pooled_levels : (m, L) float
        Pooled level scores, columns in increasing s.
    n_pool : int

    Returns
    -------
    (m,) int
        The choice, with unsupported sheets removed.
    """
    from scipy.sparse.csgraph import connected_components

    choice = np.asarray(choice).copy()
    levels = np.asarray(levels)
    values = np.unique(levels)
    minimum = int(min(max(1, n_pool), len(choice)))
    adj = support_graph(references, n_pool).tocsr()
    for top in values[::-1][:-1]:
        above = np.flatnonzero(levels[choice] >= top)
        if above.size == 0:
            continue
        _, lab = connected_components(adj[above][:, above], directed=False)
        weak = above[np.bincount(lab)[lab] < minimum]
        if weak.size == 0:
            continue
        lower = levels < top
        pool = np.where(lower[None, :], pooled[weak], np.inf)
        lv = np.where((values < top)[None, :], pooled_levels[weak], np.inf)
        choice[weak] = choose(pool, eligible[weak] & lower[None, :], levels, lv)
    return choice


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
    "screen": SCREEN_SPACING,
}


def check_selection(options: dict | None) -> dict:
    """Validate the options of automatic selection, filling in the defaults.

    Parameters
    ----------
    options : dict or None
        Any of the keys of :data:`SELECTION_DEFAULTS`: ``kind`` ("curve" or "surface"; default
        from the dimension of the points: curves in 2-D, surfaces in 3-D), ``s_max``,
        ``families``, ``mixed`` (see :func:`candidate_models`), ``score_weights`` (see
        :func:`select_chunk`), ``n_pool`` and ``bandwidth`` (see :func:`pool_scores`),
        ``screen`` (see :func:`screening_subset`; 0 solves every candidate everywhere).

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
    sc = out["screen"]
    if isinstance(sc, bool) or not isinstance(sc, int | float) or not sc >= 0:
        raise InputError(
            f"selection['screen']: expected a spacing >= 0 (0: no screening), got {sc!r}"
        )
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
