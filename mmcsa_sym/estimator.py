"""The MMCSA estimator: chains the stages of the paper's pipeline (Fig. 4).

points -> reference points -> neighbourhoods -> local solves -> oriented
normals and ordered target points -> labels -> B-spline sheets.

Each stage is a function of its own module; this class only validates the
parameters, normalises the coordinates and records what each stage returned.
"""

from __future__ import annotations

import inspect
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.errors import InputError, NotFittedError
from mmcsa_sym.parallel import map_each
from mmcsa_sym.params import PARAMETERS, PARAMS, validate_params
from mmcsa_sym.spec import ModelSpec, load_model

__all__ = ["FAR_OUTLIER", "MMCSA", "SOLVERS", "ThicknessWarning", "check_extent"]

#: Built-in names accepted by ``solver=`` (the registry of :mod:`mmcsa_sym.local.registry`
#: adds registered names; a backend callable is accepted too).
SOLVERS = ("batch", "newton", "ipopt", "ipopt-block")
EXECUTORS = PARAMS["executor"].constraints[0].options

# Set by fit; reading one before raises NotFittedError (see __getattr__).
_FITTED = (
    "spec_",
    "selection_",
    "models_",
    "n_sheets_",
    "references_",
    "targets_",
    "normals_",
    "success_",
    "status_",
    "nit_",
    "messages_",
    "fallback_steps_",
    "step_",
    "labels_",
    "thickness_",
    "thickness_std_",
    "crossed_",
    "target_std_",
    "slab_width_",
    "mesh_spacing_",
    "radius_",
    "radius_choice_",
    "n_neighbours_",
    "sheets_",
    "timings_",
    "n_failed_",
)


#: A point farther from the cloud's median than this many times the median distance to
#: it is a far outlier, and the cloud is refused (see :func:`check_extent`).
FAR_OUTLIER = 1e6


def canonical_order(points: np.ndarray) -> np.ndarray:
    """Order of the points by distance from the origin, then by their coordinates.

    Parameters
    ----------
    points : (n, d) float

    Returns
    -------
    (n,) int
        ``np.lexsort((*points.T[::-1], norm))``, computed as a sort by the distance alone
        and a sort by all keys of the points whose distance is tied: a sort by four keys of
        every point costs several sorts by one.
    """
    r = np.linalg.norm(points, axis=1)
    order = np.argsort(r, kind="stable")
    sr = r[order]
    tied = np.zeros(len(r), dtype=bool)
    same = sr[1:] == sr[:-1]
    tied[1:] |= same
    tied[:-1] |= same
    if tied.any():
        # The tied positions are runs of equal distance in increasing order of it: sorting
        # their points by (distance, coordinates) puts every run in order and in place.
        sub = order[tied]
        order[tied] = sub[np.lexsort((*points[sub].T[::-1], r[sub]))]
    return order


def check_extent(points: np.ndarray, name: str = "points") -> None:
    """Refuse clouds that cannot be normalised: far outliers, or coordinates too large.

    The stages work in coordinates centred and scaled to unit RMS radius. One point at
    1e20 in a cloud of size 1 makes that radius 1e20 / sqrt(n): the cloud itself shrinks to
    below the resolution of every tolerance, and squares of 1e300 overflow. Such points
    are refused (not dropped): nothing in the cloud says whether they are noise or a
    unit error, and dropping them silently would change the input.

    Parameters
    ----------
    points : (n, d) float
        Finite coordinates.
    name : str
        Named in the message (a file or a parameter).

    Raises
    ------
    InputError
        Points farther than :data:`FAR_OUTLIER` times the median distance from the
        coordinate-wise median, or coordinates whose squares overflow.
    """
    center = np.median(points, axis=0)
    diff = points - center
    spread = float(np.abs(diff).max(initial=0.0))
    if points.shape[1] == 1:
        dist = np.abs(diff[:, 0])
    elif spread < 1e150:
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    else:
        # hypot: no overflow for coordinates up to the largest float (and 5x the cost).
        dist = np.hypot.reduce(diff, axis=1)
    if not np.isfinite(dist).all():
        raise InputError(f"{name}: coordinates too large to difference (|x| up to "
                         f"{np.abs(points).max():.3g}); rescale the points")  # fmt: skip
    typical = float(np.median(dist))
    if typical > 0:
        far = np.flatnonzero(dist > FAR_OUTLIER * typical)
        if far.size:
            i = int(far[np.argmax(dist[far])])
            raise InputError(
                f"{name}: {far.size} far outlier(s), e.g. point {i} (0-based) at "
                f"{dist[i]:.3g} from the median of the cloud, more than {FAR_OUTLIER:g} times "
                f"its typical distance {typical:.3g}; remove them"
            )
    # Every coordinate is within 2 spread of the mean, so the sum of squares about the mean
    # is at most 4 n d spread²: summed only where that bound does not show it finite.
    # (The bound needs the mean itself finite: n equal coordinates of 1e305 sum to inf.)
    with np.errstate(over="ignore"):  # the overflow is what is looked for
        mean = points.mean(axis=0)
        if not np.isfinite(mean).all():
            squares = np.inf
        elif spread > 0 and np.log10(4.0 * points.size) + 2.0 * np.log10(spread) > 307.0:
            squares = np.sum((points - mean) ** 2)
        else:
            squares = 0.0
    if not np.isfinite(squares):
        raise InputError(f"{name}: coordinates too large (|x| up to "
                         f"{np.abs(points).max():.3g}); rescale the points")  # fmt: skip


def _check_kernel_cache() -> None:
    # An unsafe kernel cache is refused before the work, as the command line does;
    # otherwise every local solve would fail with the same error.
    import contextlib

    from mmcsa_sym.local.kernels import check_cache, compile_enabled

    if compile_enabled():
        with contextlib.suppress(OSError):  # cannot be created: interpreted, warned later
            check_cache()


def _bad(name: str, value: Any, expected: str) -> InputError:
    # One wording for every parameter error, as scikit-learn does.
    return InputError(f"The '{name}' parameter of MMCSA must be {expected}. Got {value!r} instead.")


def _same(a: Any, b: Any) -> bool:
    # For the repr: is a parameter at its default? Arrays or odd objects are "changed".
    if a is b:
        return True
    try:
        return type(a) is type(b) and bool(a == b)
    except (TypeError, ValueError):
        return False


def _drop_collapsed(sol, references: np.ndarray, slab: np.ndarray) -> None:
    """Turn the local models whose sheets collapsed (see
    :func:`mmcsa_sym.sheets.collapsed_sheets`) into failures, in place: their targets would
    put one side's points on the other sheet, and its mesh across the wall."""
    from mmcsa_sym.local.problem import STATUS_MESSAGES, Status
    from mmcsa_sym.sheets import collapsed_sheets

    bad = collapsed_sheets(references, sol.normals, sol.targets, slab) & sol.success
    for i in np.flatnonzero(bad):
        sol.success[i] = False
        sol.status[i] = Status.COLLAPSED
        sol.targets[i] = np.nan
        sol.step[i] = -1
        sol.messages[i] = STATUS_MESSAGES[Status.COLLAPSED]


class ThicknessWarning(UserWarning):
    """The thickness scan measured no wall at most of its centres: the sheets may coincide.

    On a single sheet, or on a scan whose faces the scan cannot tell apart (the whole CT blade,
    whose root block holds most of the scan's centres), the automatic thickness is a floor, and
    a model of two or more sheets puts them all on one face.
    """


#: A thickness scan that measured no wall warns where its floor is below this share of the
#: median point spacing: its smallest balls saw one face (see :class:`ThicknessWarning`).
ONE_FACE_FRACTION = 0.25


def _warn_if_one_face(points: np.ndarray, tree: cKDTree, thickness: float, measured: float,
                      unit: float, sample: int = 2000) -> None:  # fmt: skip
    """Warn where the scan measured no wall and its floor is a fraction of the spacing.

    Unmeasured, the thickness is the width of the smallest balls (k0 = 32 points): on a
    sparse clean wall those already span both sheets, and their width is the wall; on one
    face (a single clean sheet, the CT blade's root block) it is far below the point spacing.
    """
    pick = np.random.default_rng(0).choice(len(points), min(sample, len(points)), replace=False)
    gap = float(np.median(tree.query(points[np.sort(pick)], k=2)[0][:, 1]))
    if thickness < ONE_FACE_FRACTION * gap:
        warnings.warn(
            f"mmcsa_sym: the thickness scan measured no wall at {1 - measured:.0%} of its "
            f"centres, and its estimate {thickness * unit:.4g} is below a quarter of the point "
            f"spacing {gap * unit:.4g}: the sheets may coincide; if the cloud has a wall, pass "
            "its thickness (thickness=T, --thickness T)",
            ThicknessWarning,
            stacklevel=4,
        )


def _weigh_the_wall(points: np.ndarray, jets: Any, references: np.ndarray,
                    normals: np.ndarray, index: np.ndarray, success: np.ndarray,
                    spec: ModelSpec) -> Any:
    """The wall's evidence at a sample of the reference points, and a warning for one face.

    :func:`mmcsa_sym.evidence.wall_evidence` where both sides have a jet; warns where the
    cloud looks like one face split into two sheets.
    """
    from mmcsa_sym.evidence import sample_rows, wall_evidence
    from mmcsa_sym.local.stage import sheet_parameters
    from mmcsa_sym.selection import n_free_parameters
    from mmcsa_sym.symbolic import build_model

    valid = success & np.isfinite(jets.coef[:, :, 0]).all(axis=1)
    two = n_free_parameters(spec)
    # One sheet: the first, without the second's parameters and mixing weight.
    one = two - int(sheet_parameters(build_model(spec))[1]) - 1
    ev = wall_evidence(points, jets, references, normals, index, sample_rows(valid),
                       n_params_two=two, n_params_one=one)
    if ev.unresolved:
        warnings.warn(
            f"mmcsa_sym: one sheet explains the points as well as two (BIC) at "
            f"{ev.one_sheet_share:.0%} of the {len(ev.rows)} reference points weighed, and the "
            f"two sheets are not distinct modes of the heights at {ev.not_distinct_share:.0%}: "
            "the cloud looks like one face, and the thickness measures its noise, not a wall; "
            "model='auto' (--model auto) chooses the number of sheets at every reference point",
            ThicknessWarning,
            stacklevel=4,
        )
    return ev


class MMCSA:
    """Moving Multiple Curves/Surfaces Approximation of a mixed point cloud.

    A scikit-learn estimator without depending on scikit-learn: ``__init__``
    stores the parameters, ``fit`` validates them against
    :data:`mmcsa_sym.params.PARAMETERS` (the same table generates the options of
    ``mmcsa-sym fit``), and ``get_params``/``set_params``, ``clone``, grid
    search and pipelines work as for any scikit-learn clusterer.

    Parameters
    ----------
    model : str, path or ModelSpec, default "two-planes"
        The local model: a built-in name (see ``mmcsa-sym models``), the path
        of a TOML spec, or a loaded spec. ``"auto"`` chooses the model (number
        of sheets and families) per reference point, see :mod:`mmcsa_sym.selection`.
    radius_factor : float, default 2.5
        Radius of each neighbourhood over the local thickness of the cloud (Sect. 4). With
        the estimated (global) thickness, where most of the wall folds within balls of a few
        thicknesses (a narrow tube), no radius exceeds the scale before the fold
        (:func:`mmcsa_sym.neighbourhoods.global_thickness`).
    radius : float, "adaptive" or None, default None
        The neighbourhood radius in world units, the same for every reference point; or
        ``"adaptive"``: after a first pass at ``radius_factor`` × thickness, the local models
        are solved again in balls of 0.25–4 times that radius, and each reference point keeps
        the ball of least estimated mean squared error of its sheets' heights (the bias read
        off the drift from one ball to the next, the noise from a jet one degree higher;
        :mod:`mmcsa_sym.radius`). The targets and ``radius_`` are those of the chosen balls;
        the labels, meshes and thickness keep the first pass's balls. Fixed models only.
    weight : {"gauss", "inverse-square"}, default "gauss"
        Weights of the objective: eq. (4), or the paper's 1/|P - X|^2 fallback.
    solver : {"batch", "newton", "ipopt", "ipopt-block"}, a registered name or a callable, \
default "batch"
        Local solver backend. "ipopt" runs one reused IPOPT solve per reference
        point; "batch" solves the same NLPs (same KKT conditions, same tolerance)
        by a vectorised Newton method over all reference points of a chunk and
        hands every model it cannot vouch for to IPOPT (:mod:`mmcsa_sym.local.newton`;
        "newton" is the same backend, see :mod:`mmcsa_sym.local.registry`).
    init : {"cluster", "paper"}, default "cluster"
        Initial guess scheme (see :mod:`mmcsa_sym.initial`).
    refine : int, default 3
        Rounds of assignment refit after each product solve, which remove the
        product objective's bias under noise (see
        :mod:`mmcsa_sym.local.stage`). 0 runs the paper's method as is.
    max_neighbours : int >= 16 or None, default 1024
        Largest neighbourhood of a local model; a larger one is subsampled.
    spacing : float, optional
        Spacing of automatic reference points (world units). Default: from
        the estimated thickness (see :func:`mmcsa_sym.references.auto_references`).
    thickness : float or "global" or "local", optional
        Wall thickness: a number (world units), or estimated from the data,
        once for the cloud ("global", the default) or per reference point ("local").
    fallback : bool, default True
        Retry a failed local model with inverse-square weights, then from the
        other side (see :mod:`mmcsa_sym.local`).
    n_jobs : int, default 1
        Workers: processes for the local solves, and for every other stage
        forked copies of this process on Linux, threads elsewhere (see
        :mod:`mmcsa_sym.parallel`). Results do not depend on it.
        ``--workers`` (or ``--jobs``) on the command line.
    executor : {"processes", "dask"} or callable, optional
        Where the local solves run. "dask": a dask ``LocalCluster`` of
        ``n_jobs`` workers, or the scheduler at dask's configured
        ``scheduler-address``; :func:`mmcsa_sym.distributed.dask_map` gives
        other clusters. A callable ``map(fn, args)`` is used as is.
    nlpsol_opts : dict, optional
        Passed through to ``casadi.nlpsol`` (e.g. ``{"ipopt.max_iter": 500}``).
    fit_sheets : bool, default True
        Fit a B-spline to every sheet, and build its mesh (see ``mesh``).
    progress : bool, default False
        Show a progress bar over the local solves.
    mesh_spacing : float, optional
        Vertex spacing of the sheet meshes (world units). Default: half the median wall
        thickness, and at least a tenth of the median reference spacing
        (:func:`mmcsa_sym.surfaces.default_spacing`).
    min_thickness : float, optional
        Reference points whose wall is thinner than this (world units) are flagged in
        :meth:`summary` and the thickness figure. Default: none flagged.
    selection : dict, optional
        Options of ``model="auto"`` (s_max, families, mixed, kind, score_weights,
        n_pool, bandwidth, screen), see :func:`mmcsa_sym.selection.check_selection`.
        The candidates are solved by the same backend as a fixed model (``solver``).
    mesh : bool, default True
        Build the triangle mesh (a polyline in 2-D) of every sheet. Without it (or without
        ``fit_sheets``) the sheets keep empty meshes: the B-splines of height-field sheets
        are still fitted, a sheet that folds over gets no atlas.

    Attributes
    ----------
    spec_ : ModelSpec
        The model; with ``model="auto"`` the most frequent choice.
    models_ : list of str or None
        ``model="auto"``: the model chosen at every reference point (else None).
    n_sheets_ : (m,) int
        Number of sheets of the local model at every reference point.
    selection_ : mmcsa_sym.selection.Selection or None
        ``model="auto"``: scores and choices of every candidate (else None).
    references_ : (m, d) float
        The reference points used (given, or spread over the cloud).
    targets_ : (m, s, d) float
        Target point of sheet j at reference i; NaN where that local model failed.
        With ``model="auto"``, s is the largest number of sheets chosen and a
        reference point with fewer sheets fills sheets 0 .. s_i - 1 (lowest first).
    normals_ : (m, d) float
        Unit normals, oriented consistently over the cloud.
    success_ : (m,) bool
        Whether the local model at each reference point converged and passed
        the checks (its status is 0 or 1).
    status_ : (m,) int
        See :data:`mmcsa_sym.local.problem.STATUS_MESSAGES`.
    nit_ : (m,) int
        Solver iterations of the step that decided each local model.
    messages_ : list of str
        Per reference point: the fallback step that succeeded, or why all failed.
    fallback_steps_ : list of str
        Names of the steps of the fallback chain, in the order they are tried
        (the first uses ``weight``; with ``fallback=False`` it is the only one).
    step_ : (m,) int
        Index into ``fallback_steps_`` of the step that succeeded at each
        reference point, -1 where every step failed.
    labels_ : (n,) int
        Sheet index of every input point, -1 where undecided.
    sheets_ : list of :class:`~mmcsa_sym.sheet.Sheet`
        One per sheet, always (never an exception): its mesh (triangles in 3-D, ordered
        polylines in 2-D) with oriented normals, thickness and standard errors per vertex,
        ``project``/``distance``/``sample``, and its B-spline ``patches`` where they could be
        fitted (``fit_error`` says why not otherwise, or which share of the mesh no patch
        covers where only part of it could be).
    target_std_ : (m, s) float
        Standard error of every target point along its normal (:mod:`mmcsa_sym.surfaces`).
    thickness_ : (m, s - 1) float
        Wall thickness at every reference point: the distance from sheet j to sheet j + 1
        along the normal line, |T_{j+1} − T_j|.
    thickness_std_ : (m, s - 1) float
        Standard error of ``thickness_``.
    crossed_ : (m, s - 1) bool
        Where adjacent sheets cross on the normal line of a reference point: a thickness below
        zero by more than twice its standard error is a failed local model, and ``thickness_``
        is NaN there (counted as ``thickness.crossed`` in the summary).
    wall_evidence_ : WallEvidence or None
        For a fixed model of two sheets (not of space curves): at up to 256 reference points,
        the BIC of one sheet against two and whether the two are distinct modes of the heights
        (:mod:`mmcsa_sym.evidence`); a :class:`ThicknessWarning` where the cloud looks like one
        face split in two, whose thickness is noise. None for auto and other sheet counts.
    slab_width_ : (m,) float
        Width of the noisy slab of points (wall + about 3.3 noise σ) that set the radius.
    mesh_spacing_ : float
        Vertex spacing of the sheet meshes (``mesh_spacing``, or half the median thickness).
    radius_ : (m,) float
        Neighbourhood radius at each reference point (``radius_factor`` × the slab width, the
        given ``radius``, or the adaptive choice).
    radius_choice_ : AdaptiveRadius or None
        With ``radius="adaptive"``: the candidate radii, the target heights and standard errors
        compared at each, and the choice (:class:`mmcsa_sym.radius.AdaptiveRadius`, normalised
        units); else None.
    n_neighbours_ : (m,) int
        Points in each neighbourhood.
    n_failed_ : int
        Number of reference points whose local model failed.
    timings_ : dict
        Seconds per stage: "references", "neighbourhoods", "local_solve", "sheets" (orient,
        order, label), "meshes" (jets, thickness, meshes), "fitting" (B-splines).

    Reading a fitted attribute, or calling :meth:`summary`, before :meth:`fit`
    raises :class:`~mmcsa_sym.errors.NotFittedError`.
    """

    #: The table of constraints, by name, as scikit-learn's estimators declare it.
    _parameter_constraints: ClassVar[dict[str, list]] = {
        p.name: list(p.constraints) for p in PARAMETERS
    }

    # The signature is the table's (tests/test_params.py checks name, order and default).
    def __init__(
        self,
        model: str | ModelSpec = "two-planes",
        *,
        radius_factor: float = 2.5,
        radius: float | str | None = None,
        weight: str = "gauss",
        solver: str = "batch",
        init: str = "cluster",
        refine: int = 3,
        max_neighbours: int | None = 1024,
        spacing: float | None = None,
        thickness: float | str | None = None,
        fallback: bool = True,
        n_jobs: int = 1,
        executor: str | Callable | None = None,
        nlpsol_opts: dict | None = None,
        fit_sheets: bool = True,
        progress: bool = False,
        selection: dict | None = None,
        mesh_spacing: float | None = None,
        min_thickness: float | None = None,
        mesh: bool = True,
    ) -> None:
        self.model = model
        self.radius_factor = radius_factor
        self.radius = radius
        self.weight = weight
        self.solver = solver
        self.init = init
        self.refine = refine
        self.max_neighbours = max_neighbours
        self.spacing = spacing
        self.thickness = thickness
        self.fallback = fallback
        self.n_jobs = n_jobs
        self.executor = executor
        self.nlpsol_opts = nlpsol_opts
        self.fit_sheets = fit_sheets
        self.progress = progress
        self.selection = selection
        self.mesh_spacing = mesh_spacing
        self.min_thickness = min_thickness
        self.mesh = mesh

    # -- parameters ------------------------------------------------------------

    @classmethod
    def _get_param_names(cls) -> list[str]:
        # By introspection of __init__, as scikit-learn does.
        sig = inspect.signature(cls.__init__)
        return [
            p.name
            for p in sig.parameters.values()
            if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
        ]

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Parameters of the estimator, by name.

        Parameters
        ----------
        deep : bool, default True
            Also the parameters of parameters that are estimators themselves
            (as ``name__key``), as scikit-learn does; none of MMCSA's is one today.
        """
        out: dict[str, Any] = {}
        for name in self._get_param_names():
            value = getattr(self, name)
            if deep and hasattr(value, "get_params") and not isinstance(value, type):
                out.update((f"{name}__{k}", v) for k, v in value.get_params().items())
            out[name] = value
        return out

    def set_params(self, **params: Any) -> MMCSA:
        """Set parameters by name; values are checked by the next :meth:`fit`.

        Returns
        -------
        self

        Raises
        ------
        InputError
            For a name that is not a parameter.
        """
        valid = self._get_param_names()
        for key, value in params.items():
            name, _, sub = key.partition("__")
            if name not in valid:
                raise InputError(
                    f"Invalid parameter {name!r} for estimator MMCSA. "
                    f"Valid parameters are: {sorted(valid)!r}."
                )
            if sub:
                getattr(self, name).set_params(**{sub: value})
            else:
                setattr(self, name, value)
        return self

    def __repr__(self) -> str:
        # Only the parameters that differ from their default, as scikit-learn prints.
        changed = [
            f"{name}={value!r}"
            for name, value in self.get_params(deep=False).items()
            if not _same(value, PARAMS[name].default if name in PARAMS else None)
        ]
        return f"{type(self).__name__}({', '.join(changed)})"

    def __getattr__(self, name: str) -> Any:
        # Only called for a missing attribute: a fitted one before fit gets a clear error.
        if name in _FITTED:
            raise NotFittedError(
                f"This {type(self).__name__} instance is not fitted yet: "
                f"call fit first (no attribute {name!r})."
            )
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # -- scikit-learn's protocol: called by scikit-learn only, so importing it adds no dependency.

    def __sklearn_tags__(self):
        from sklearn.utils import Tags, TargetTags

        return Tags(estimator_type="clusterer", target_tags=TargetTags(required=False))

    def __sklearn_is_fitted__(self) -> bool:
        return "labels_" in vars(self)

    def _check_fitted(self) -> None:
        if "labels_" not in vars(self):
            raise NotFittedError(
                f"This {type(self).__name__} instance is not fitted yet: call fit first."
            )

    def _validate_params(self) -> ModelSpec | None:
        """The loaded spec, or None for ``model="auto"``."""
        from mmcsa_sym.selection import AUTO, check_selection

        validate_params(self.get_params(deep=False))
        auto = isinstance(self.model, str) and self.model == AUTO
        if self.selection is not None and not auto:
            raise _bad("selection", self.selection, "None unless model='auto'")
        if auto and isinstance(self.radius, str):
            raise _bad("radius", self.radius, "a number or None with model='auto' (an "
                       "adaptive radius needs the sheets of one model)")
        check_selection(self.selection)
        # The spec last: the parameters are checked before any file is read.
        return None if auto else load_model(self.model)

    # -- fitting ---------------------------------------------------------------

    def fit(self, points: np.ndarray, references: np.ndarray | None = None) -> MMCSA:
        """Separate the sheets of a mixed point cloud.

        Parameters
        ----------
        points : (n, d) float
            The cloud: d = 2 for plane curves, 3 for surfaces or space curves.
        references : (m, d) float, optional
            Reference points. Default: spread evenly over the cloud and pulled
            onto its middle surface or curve. scikit-learn's pipelines pass
            ``y=None`` in this place, which is the default.

        Returns
        -------
        self
        """
        from mmcsa_sym.parallel import threads

        with threads(self.n_jobs):
            return self._fit(points, references)

    def _fit(self, points: np.ndarray, references: np.ndarray | None) -> MMCSA:
        from mmcsa_sym.io import validate_points
        from mmcsa_sym.local import solve_local_models
        from mmcsa_sym.neighbourhoods import (
            MIN_MEASURED,
            cloud_tree,
            find_neighbourhoods,
            global_thickness,
            local_frames,
        )
        from mmcsa_sym.references import auto_references
        from mmcsa_sym.sheets import label_sheets, orient_normals, sheet_identities
        from mmcsa_sym.symbolic import build_model

        spec = self._validate_params()
        _check_kernel_cache()
        pts = validate_points(points, name="points")
        dim = pts.shape[1]
        candidates = None
        if spec is None:
            from mmcsa_sym.selection import auto_candidates

            candidates = auto_candidates(dim, self.selection)
        # The largest candidate sets the kind, the dimensions and the neighbours needed.
        lead = spec or max(candidates, key=lambda c: build_model(c).n_variables)
        if dim not in lead.point_dims:
            want = " or ".join(f"{d}-D" for d in lead.point_dims)
            raise InputError(f"points: model '{lead.name}' expects {want} points, got {dim}-D")
        timings: dict[str, float] = {}
        check_extent(pts)
        # Work in coordinates centred and scaled to unit RMS radius, so that
        # tolerances inside the stages are relative and the result is
        # equivariant under translation and uniform scaling.
        center = pts.mean(axis=0)
        rms_radius = float(np.sqrt(np.mean(np.sum((pts - center) ** 2, axis=1))))
        if not rms_radius > 0:
            raise InputError("points: all points coincide")
        # Canonical point order: every stage then sees the same array whatever
        # order the points came in, so sampling inside the stages (thickness
        # probes, ball subsamples) cannot depend on it. By distance from the
        # centre (coordinates only for exact ties): a rotation, translation or
        # scaling keeps that order, so the samples, and the result, follow it.
        rel = (pts - center) / rms_radius
        order = canonical_order(rel)
        pn = rel[order]
        dim_manifold = lead.local_dim - 1
        # The tree of the cloud also keeps the ball samplers' coarser levels, built once for
        # all stages (beside the tree itself on more than one worker).
        tree = cloud_tree(pn)

        t0 = time.perf_counter()
        thickness = self.thickness  # validated: a number > 0, "global", "local" or None
        fold = None
        if thickness is None or thickness == "global":
            # Once, for both the reference points and the neighbourhoods. Where most of the
            # wall folds within balls of a few thicknesses (a tube of 3-4 wall thicknesses),
            # no ball is wider than the scale before the fold: the balls of 2.5 thicknesses
            # span 1.4 radians of a tube of 3 d, which the local models follow poorly.
            thickness, fold, measured = global_thickness(
                pn, tree=tree, dim_manifold=dim_manifold, return_fold=True, return_measured=True
            )
            fold = fold if np.isfinite(fold) else None
            if candidates is None and lead.s > 1 and measured < MIN_MEASURED:
                # auto is not warned: one sheet may well be its answer there.
                _warn_if_one_face(pn, tree, thickness, measured, rms_radius)
        elif thickness != "local":
            thickness = float(thickness) / rms_radius
        if references is None:
            spacing = None if self.spacing is None else self.spacing / rms_radius
            refs = auto_references(
                pn,
                spacing=spacing,
                dim_manifold=dim_manifold,
                tree=tree,
                thickness=thickness if not isinstance(thickness, str) else None,
            )
        else:
            refs = validate_points(references, name="references")
            if refs.shape[1] != dim:
                raise InputError(
                    f"references: expected {dim}-D points like the cloud, got {refs.shape[1]}-D"
                )
            refs = (refs - center) / rms_radius
        timings["references"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        model_vars = build_model(lead).n_variables
        nb = find_neighbourhoods(
            pn,
            refs,
            radius_factor=float(self.radius_factor),
            thickness=thickness,
            tree=tree,
            dim_manifold=dim_manifold,
            min_k=max(3 * model_vars, 16),
            max_k=self.max_neighbours,
            max_radius=fold,
        )
        if self.radius is not None and not isinstance(self.radius, str):
            from mmcsa_sym.radius import adapted_neighbourhoods

            nb = adapted_neighbourhoods(
                pn, refs, np.full(len(refs), float(self.radius) / rms_radius), nb, tree=tree,
                max_k=self.max_neighbours, min_k=max(3 * model_vars, 16))
        hints = None
        if lead.local_dim == dim:
            # Normals seen at twice the radius: at the border of the cloud, B_x is
            # a half ball whose own plane fit can follow the border (local/problem.py).
            hints, _ = local_frames(pn, refs, 2.0 * nb.radius, tree=tree, dim_manifold=dim_manifold)
        timings["neighbourhoods"] = time.perf_counter() - t0

        # Curves: the two references that bracket a point decide; the quadratic
        # correction of the tangent-line heights needs references on both sides
        # in every tangent direction, which a curve (one direction) lacks.
        label_opts = {"k": 2, "curvature": False} if lead.kind == "curve" else {}

        def solve_fixed(nb):
            index = [nb.neighbours(i) for i in range(len(nb))]
            sol = solve_local_models(
                spec,
                pn,
                refs,
                index,
                nb.radius,
                weight=self.weight,
                init=self.init,
                refine=self.refine,
                fallback=self.fallback,
                nlpsol_opts=self.nlpsol_opts,
                solver=self.solver,
                n_jobs=self.n_jobs,
                progress=self.progress,
                map_chunks=self._map_chunks(),
                normals=hints,
            )
            _drop_collapsed(sol, refs, nb.thickness)
            return sol

        def sheets_of(sol, n_sheets):
            # One path for fixed models and auto: sheet indices kept where s changes.
            normals = orient_normals(refs, sol.normals, valid=sol.success, points=pn,
                                     wall=float(np.median(nb.thickness)))
            targets = sheet_identities(refs, normals, sol.targets, n_sheets)
            return normals, targets, label_sheets(pn, refs, normals, targets, **label_opts)

        t0 = time.perf_counter()
        selection = None
        if candidates is None:
            sol = solve_fixed(nb)
            n_sheets = np.full(len(refs), spec.s, dtype=np.int64)
        else:
            from mmcsa_sym.selection import check_selection, select_models

            opts = check_selection(self.selection)
            selection = select_models(
                candidates,
                pn,
                refs,
                [nb.neighbours(i) for i in range(len(nb))],
                nb.radius,
                weight=self.weight,
                init=self.init,
                refine=self.refine,
                fallback=self.fallback,
                nlpsol_opts=self.nlpsol_opts,
                solver=self.solver,
                normals=hints,
                score_weights=opts["score_weights"],
                n_pool=opts["n_pool"],
                bandwidth=opts["bandwidth"],
                screen=opts["screen"],
                n_jobs=self.n_jobs,
                map_chunks=self._map_chunks(),
                progress=self.progress,
            )
            sol = selection.chosen()
            n_sheets = selection.n_sheets
            spec = candidates[selection.global_choice()]
        timings["local_solve"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        normals, targets, labels = sheets_of(sol, n_sheets)
        timings["sheets"] = time.perf_counter() - t0

        from mmcsa_sym.local.stage import padded_weights_of

        def ball_weights(balls, normals):
            # Of the distance in each tangent plane: the sides' fits are then unbiased (see
            # padded_weights). Through the model's C loops, as the local stage weighs: ρ of
            # (4) is O(k²) per ball, cheaper there than by pdist (see padded_rho_of).
            return padded_weights_of(spec, self.weight, pn[np.where(balls.mask, balls.index, 0)],
                                     refs, balls.count, None, normals=normals)

        self.radius_choice_ = None
        # The balls of the surface stage: the sides' jets label the points between the reference
        # points, away from the centres whose target heights the adaptive radius is chosen for.
        surface_nb = nb
        if self.radius == "adaptive":
            from mmcsa_sym.radius import adaptive_radius
            from mmcsa_sym.surfaces import family_degree

            # More passes: the first one's normals and labels tell the sheets apart in every
            # candidate ball, and each reference point keeps the solve of its chosen ball.
            t0 = time.perf_counter()
            first = normals
            choice, sol, nb = adaptive_radius(
                pn, labels, refs, normals, nb, spec.s, solve_fixed, degree=family_degree(spec),
                tree=tree, pilot=sol, weight=self.weight,
                weigh=lambda balls: ball_weights(balls, first),
                max_k=self.max_neighbours, min_k=max(3 * model_vars, 16))
            timings["adaptive_radius"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            normals, targets, labels = sheets_of(sol, n_sheets)
            timings["sheets"] += time.perf_counter() - t0
            self.radius_choice_ = choice

        self.spec_ = spec
        self.selection_ = selection
        self.models_ = None if selection is None else selection.names
        self.n_sheets_ = n_sheets
        self.references_ = refs * rms_radius + center
        self.targets_ = targets * rms_radius + center
        self.normals_ = normals
        self.success_ = sol.success
        self.status_ = sol.status
        self.nit_ = sol.nit
        self.messages_ = sol.messages
        self.fallback_steps_ = sol.steps
        self.step_ = sol.step
        self.labels_ = np.empty_like(labels)
        self.labels_[order] = labels
        self.slab_width_ = nb.thickness * rms_radius
        self.radius_ = nb.radius * rms_radius
        self.n_neighbours_ = nb.count

        t0 = time.perf_counter()
        from mmcsa_sym.surfaces import family_degree, sheet_surfaces

        # The meshes, thickness and errors are built in the normalised frame; a stage that
        # fails here must not lose the local results, so it reports and leaves empty meshes.
        stage = sheet_surfaces(
            pn,
            labels,
            refs,
            normals,
            targets,
            surface_nb.index,
            ball_weights(surface_nb, normals),
            surface_nb.thickness,
            surface_nb.radius,
            kind=spec.kind,
            degree=family_degree(None if selection is not None else spec),
            spacing=None if self.mesh_spacing is None else self.mesh_spacing / rms_radius,
            center=center,
            scale=rms_radius,
            tree=tree,
            mesh=bool(self.fit_sheets and self.mesh),
        )
        self.labels_[order] = stage.labels
        self.target_std_ = stage.target_std * rms_radius
        self.thickness_ = stage.thickness * rms_radius
        self.thickness_std_ = stage.thickness_std * rms_radius
        self.crossed_ = stage.crossed
        self.mesh_spacing_ = stage.spacing * rms_radius
        self.sheets_ = stage.sheets
        self.wall_evidence_ = None
        # Space curves have no jets of their own (surfaces.py) to weigh.
        if selection is None and spec.s == 2 and not (spec.kind == "curve" and dim == 3):
            self.wall_evidence_ = _weigh_the_wall(pn, stage.jets, refs, normals,
                                                  surface_nb.index, sol.success, spec)
        timings["meshes"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        self._fit_bsplines(spec)
        timings["fitting"] = time.perf_counter() - t0
        self.timings_ = timings
        return self

    def fit_predict(self, points: np.ndarray, references: np.ndarray | None = None) -> np.ndarray:
        """Fit, and return the sheet of every point.

        Parameters
        ----------
        points, references
            As for :meth:`fit`.

        Returns
        -------
        labels : (n,) int
            ``labels_``: sheet index of every point, -1 where undecided.
        """
        return self.fit(points, references).labels_

    def _fit_bsplines(self, spec: ModelSpec) -> None:
        """One B-spline patch per sheet where the sheet is a height field (or a curve); an atlas
        of overlapping patches (:mod:`mmcsa_sym.atlas`) where a surface sheet folds over."""
        if not self.fit_sheets:
            return
        from mmcsa_sym.fitting import fit_sheets

        space_curve = spec.kind == "curve" and self.targets_.shape[2] == 3
        for sheet, fitted in zip(self.sheets_, fit_sheets(self.targets_, kind=spec.kind),
                                 strict=True):
            if isinstance(fitted, Exception):
                sheet.fit_error = str(fitted)
                if spec.kind == "surface" and len(sheet.mesh.faces):
                    from mmcsa_sym.atlas import fit_sheet_atlas

                    # Not one height field (it folds over, or its targets overlap in the best
                    # plane, as a tube's front and back do): an atlas of overlapping
                    # height-field patches of the mesh, where they can be made (the share on
                    # no patch is the sheet's fit_error); if none can, the first reason.
                    patches, why = fit_sheet_atlas(sheet)
                    sheet.patches = patches
                    if patches:
                        sheet.fit_error = why  # None, or the share of the mesh on no patch
            else:
                sheet.patches = [fitted]
                if space_curve:
                    from mmcsa_sym.sheet import curve_mesh

                    # A space curve has no surface jets: its mesh is its B-spline, sampled.
                    sheet.mesh = curve_mesh(fitted, self.mesh_spacing_, self.references_,
                                            self.thickness_, self.target_std_, sheet.index)

    def _map_chunks(self) -> Callable | None:
        if self.executor is None or self.executor == "processes":
            return None
        if callable(self.executor):
            return self.executor
        from mmcsa_sym.distributed import dask_map

        # As --executor dask --workers N: n_jobs workers in the LocalCluster
        # (or dask's configured scheduler-address, where n_jobs does not apply).
        return dask_map(n_workers=self.n_jobs)

    # -- results ---------------------------------------------------------------

    @property
    def n_failed_(self) -> int:
        """Number of reference points whose local model failed."""
        return int(np.count_nonzero(~self.success_))

    def thin_references(self) -> np.ndarray:
        """(k,) int: reference points where some wall is thinner than ``min_thickness``."""
        if self.min_thickness is None or self.thickness_.size == 0:
            return np.zeros(0, dtype=np.int64)
        with np.errstate(invalid="ignore"):
            thin = (self.thickness_ < self.min_thickness).any(axis=1)
        return np.flatnonzero(thin)

    def _thickness_summary(self) -> dict[str, Any]:
        t = self.thickness_[np.isfinite(self.thickness_)]
        out: dict[str, Any] = {"count": int(t.size),
                               "crossed": int(np.count_nonzero(self.crossed_))}
        if t.size:
            out.update(_stats(t))
            std = self.thickness_std_[np.isfinite(self.thickness_std_)]
            # None, not NaN, where no thickness has a standard error (too few points per side).
            out["std_median"] = float(np.median(std)) if std.size else None
        if self.min_thickness is not None:
            thin = self.thin_references()
            out["min_thickness"] = float(self.min_thickness)
            out["thin_references"] = [int(i) for i in thin]
            out["thin_count"] = int(thin.size)
        return out

    def write_step(self, path: str | os.PathLike, *, unit: str = "MM",
                   overwrite: bool = False) -> list[Path]:
        """Write ``sheet-<j>.step`` for every sheet into the folder ``path``, atomically.

        One B-spline face per patch of the sheet (curves: one B-spline edge), coordinates as
        fitted, labelled with ``unit``; see :mod:`mmcsa_sym.io.step`. Needs the ``cad`` extra
        (``pip install "mmcsa_sym[cad]"``). A sheet with no patches gets no file.

        Returns
        -------
        list of Path
            The files written.
        """
        from mmcsa_sym.atlas import sheet_patches
        from mmcsa_sym.io import staged_output
        from mmcsa_sym.io.step import require_cad, write_step

        self._check_fitted()
        require_cad()  # before anything is staged
        names = []
        with staged_output(path, overwrite=overwrite) as stage:
            for j, sheet in enumerate(self.sheets_):
                patches = sheet_patches(sheet)
                if patches:
                    write_step(stage / f"sheet-{j}.step", patches, unit=unit)
                    names.append(f"sheet-{j}.step")
        return [Path(path) / n for n in names]

    def summary(self) -> dict[str, Any]:
        """A JSON-able account of the fit: model, counts, failures, timings, options."""
        from mmcsa_sym.local.problem import STATUS_MESSAGES

        self._check_fitted()
        params = self.get_params(deep=False)
        params["model"] = self.spec_.name
        # How the work ran, not what it computed: kept apart so that the rest
        # of the summary is identical for any number of workers.
        run = {
            "timings": dict(self.timings_),
            "n_jobs": params.pop("n_jobs"),
            "progress": params.pop("progress"),
            "executor": params.pop("executor"),
        }
        if callable(run["executor"]):
            run["executor"] = getattr(run["executor"], "__name__", "callable")
        statuses = {
            STATUS_MESSAGES.get(int(k), str(k)): int(v)
            for k, v in zip(*np.unique(self.status_, return_counts=True), strict=True)
        }
        steps = {
            name: int(np.count_nonzero(self.step_ == i))
            for i, name in enumerate(self.fallback_steps_)
        }
        auto = getattr(self, "selection_", None) is not None
        out = {
            "model": {
                "name": self.spec_.name,
                "kind": self.spec_.kind,
                "s": self.spec_.s,
                "families": [c.family for c in self.spec_.components],
                "source": self.spec_.source,
                "auto": auto,
            },
            "counts": {
                "points": len(self.labels_),
                "references": len(self.references_),
                "succeeded": int(np.count_nonzero(self.success_)),
                "failed": self.n_failed_,
                "labelled": {
                    str(j): int(np.count_nonzero(self.labels_ == j))
                    for j in range(-1, self.targets_.shape[1])
                },
            },
            "statuses": statuses,
            "fallback_steps": steps,
            "failures": [
                {"reference": int(i), "status": int(self.status_[i]), "message": self.messages_[i]}
                for i in np.flatnonzero(~self.success_)
            ],
            "references": [
                {
                    "reference": int(i),
                    "step": self.messages_[i] if self.success_[i] else None,
                    "nit": int(self.nit_[i]),
                }
                for i in range(len(self.success_))
            ],
            "neighbours": {
                "median": float(np.median(self.n_neighbours_)),
                "min": int(np.min(self.n_neighbours_)),
                "max": int(np.max(self.n_neighbours_)),
            },
            "slab_width": _stats(self.slab_width_),
            "thickness": self._thickness_summary(),
            "wall_evidence": None if self.wall_evidence_ is None
            else self.wall_evidence_.summary(),
            "mesh": {
                "spacing": float(self.mesh_spacing_),
                # One sheet per worker: the topology of a large mesh takes a while.
                "sheets": map_each(_mesh_summary, self.sheets_),
            },
            "sheets": [
                {
                    "index": sh.index,
                    "targets": len(sh.targets),
                    "patches": len(sh.patches),
                    "fit_error": sh.fit_error,
                }
                for sh in self.sheets_
            ],
            "options": params,
            "run": run,
        }
        if auto:
            # The global choice is the most frequent model; every reference point records its own.
            out["selection"] = self.selection_.summary()
            for row, name, s in zip(out["references"], self.models_, self.n_sheets_, strict=True):
                row["model"] = name
                row["s"] = int(s)
        return out


def _stats(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"median": None, "min": None, "max": None}
    return {"median": float(np.median(v)), "min": float(np.min(v)), "max": float(np.max(v))}


def _mesh_summary(sheet: Any) -> dict[str, Any]:
    from mmcsa_sym.meshing import boundary_loops, euler_characteristic

    m = sheet.mesh
    out: dict[str, Any] = {"vertices": m.n_vertices, "elements": len(m.faces)}
    if m.faces.shape[1] == 3 and len(m.faces):
        out["euler_characteristic"] = euler_characteristic(m.vertices, m.faces)
        out["boundary_loops"] = boundary_loops(m.faces)
    elif m.pieces:
        out["pieces"] = len(m.pieces)
        out["closed"] = [bool(c) for c in m.closed]
    return out
