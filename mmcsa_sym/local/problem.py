"""The contract of the local stage: a batch of local problems and their results.

A :class:`LocalProblem` holds the prepared neighbourhoods of many reference
points, normalised (``(P_i - X) / L``), rotated into each guess's frame (the
initial normal is e_d) and zero-padded to one size K. Every backend
(:mod:`mmcsa_sym.local.registry`) maps a problem to a :class:`ProblemResult`:
one row per reference point, with x, success, a :class:`Status`, a message
and the iteration count. A backend may answer :attr:`Status.DEFERRED` for a
row it cannot vouch for; the reference backend (IPOPT) then solves that row.

The local problem of row j is

    min f(x) = sum_i phi(x; q_ji, w_ji, L_j)   s.t.  n.n = 1,  n = x[:d]

with ``phi = w prod_l r_l^2`` (objective (3), ``objective="product"``) or
``phi = sum_l w_l r_l^2`` (the assignment refit, ``objective="refit"``, whose
weights are (K, s) per row: w_i on the component point i is assigned to).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from mmcsa_sym.symbolic import SymbolicModel

__all__ = [
    "DEFAULT_IPOPT_OPTIONS",
    "MAX_NORMAL_TURN",
    "MAX_TARGET_DISTANCE",
    "MIN_SURFACE_SPREAD",
    "STATUS_MESSAGES",
    "SUCCESS_STATUSES",
    "LocalProblem",
    "ProblemResult",
    "Status",
    "one_line",
    "padded_size",
]


class Status(IntEnum):
    """Outcome of one local solve (the ``status`` column of ``targets.csv``)."""

    CONVERGED = 0
    ACCEPTABLE = 1
    MAX_ITER = 2
    SOLVER_FAILED = 3
    TARGET_OUTSIDE = 4
    TOO_FEW_NEIGHBOURS = 5
    NON_FINITE = 6
    DEGENERATE = 7
    NORMAL_TURNED = 8
    ERROR = 9
    #: Fewer points nearest to a sheet than the sheet has free parameters: the sheet fits
    #: them whatever they are, so it says nothing about a wall.
    THIN_SHEET = 10
    #: A backend's answer "not vouched for": the reference backend solves the row.
    #: Never appears in the results of the stage.
    DEFERRED = 11
    #: Two sheets that coincide here although the neighbouring reference points resolve the
    #: wall (:func:`mmcsa_sym.sheets.collapsed_sheets`): the model fitted one side twice.
    COLLAPSED = 12


STATUS_MESSAGES: dict[int, str] = {
    Status.CONVERGED: "converged",
    Status.ACCEPTABLE: "converged to an acceptable level",
    Status.MAX_ITER: "maximum number of iterations reached",
    Status.SOLVER_FAILED: "IPOPT failed",
    Status.TARGET_OUTSIDE: "a target point lies outside the neighbourhood",
    Status.TOO_FEW_NEIGHBOURS: "too few neighbours for the model's unknowns",
    Status.NON_FINITE: "non-finite result",
    Status.DEGENERATE: "degenerate neighbourhood",
    Status.NORMAL_TURNED: "the normal turned away from the surface normal",
    Status.ERROR: "the local solve raised an error",
    Status.THIN_SHEET: "too few points on a sheet for its free parameters",
    Status.DEFERRED: "left to the reference backend",
    Status.COLLAPSED: "two sheets coincide where the neighbouring reference points resolve "
    "the wall",
}
SUCCESS_STATUSES = frozenset({Status.CONVERGED, Status.ACCEPTABLE})

#: A solved normal more than this angle (degrees) away from a given normal
#: hint has fitted something other than the wall (e.g. the border of the cloud).
MAX_NORMAL_TURN = 60.0

#: A surface neighbourhood whose weighted spread across its main direction is below this
#: fraction of the spread along it lies on a line: every plane through the line fits it, so the
#: normal is undetermined (status 7). Rounding leaves about 1e-16; a patch of a wall is near 1.
MIN_SURFACE_SPREAD = 1e-6

#: Targets farther than this from X, in units of the neighbourhood radius, are
#: not supported by the data: the local model has wandered off.
MAX_TARGET_DISTANCE = 1.5

DEFAULT_IPOPT_OPTIONS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-12,
    "ipopt.acceptable_tol": 1e-8,
    "ipopt.max_iter": 200,
    "ipopt.hessian_approximation": "exact",
    # IPOPT cuts its step back where a trial point evaluates to NaN (a refit's tiny ball whose
    # normal passes through zero length), and the status says how the solve ended; CasADi's
    # warning at each such evaluation flooded stderr, 24 lines per candidate ball.
    "show_eval_warnings": False,
}

_BUCKETS = (16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024, 1536, 2048)


def padded_size(k: int) -> int:
    """Bucket size K >= k used to pad a neighbourhood of k points for IPOPT.

    Buckets grow geometrically (factor 1.5) so at most a third of a padded
    problem is zero-weight padding while few solvers need building.
    """
    for b in _BUCKETS:
        if k <= b:
            return b
    return int(2 ** np.ceil(np.log2(k)))


def one_line(exc: BaseException, limit: int = 300) -> str:
    """``Type: message`` on one line (CasADi's messages span several), shortened."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass
class LocalProblem:
    """m local problems of one model, padded to K points each.

    Attributes
    ----------
    model : SymbolicModel
    q : (m, K, d) float
        Normalised neighbours in each row's rotated frame; rows past ``count`` are 0.
    w : (m, K) float, or (m, K, s) for ``objective="refit"``
        Weights (sum 1 over a row for "product"); 0 on the padding.
    length : (m,) float
        L of each row (the normalising length).
    x0 : (m, n_var) float
        Starts, in the rotated frame.
    count : (m,) int
        Real points of each row.
    objective : {"product", "refit"}
    options : dict
        ``nlpsol_opts`` of IPOPT (on top of :data:`DEFAULT_IPOPT_OPTIONS`),
        and ``"compiled"`` (bool or None); backends ignore what they do not know.
    index : (m,) int
        Which reference points the rows are (for diagnostics and test backends).
    """

    model: SymbolicModel
    q: np.ndarray
    w: np.ndarray
    length: np.ndarray
    x0: np.ndarray
    count: np.ndarray
    objective: str = "product"
    options: dict = field(default_factory=dict)
    index: np.ndarray | None = None

    @property
    def m(self) -> int:
        """Number of rows."""
        return len(self.length)

    def rows(self, sel: np.ndarray) -> LocalProblem:
        """The sub-problem of rows ``sel`` (int indices or a boolean mask)."""
        sel = np.flatnonzero(sel) if np.asarray(sel).dtype == bool else np.asarray(sel, int)
        if len(sel) == self.m and np.array_equal(sel, np.arange(self.m)):
            # Every row in order (the refit's first round): the same arrays, no copy of the
            # chunk (no backend writes into a problem).
            return replace(self)
        return LocalProblem(
            model=self.model,
            q=self.q[sel],
            w=self.w[sel],
            length=self.length[sel],
            x0=self.x0[sel],
            count=self.count[sel],
            objective=self.objective,
            options=self.options,
            index=None if self.index is None else self.index[sel],
        )

    def flat(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(lo, hi, q, w)``: the rows laid end to end (row j owns points lo[j]:hi[j])."""
        m, size, d = self.q.shape
        lo = np.arange(m, dtype=np.int64) * size
        hi = lo + self.count
        w = self.w.reshape(m * size, *self.w.shape[2:])
        return lo, hi, self.q.reshape(m * size, d), w


@dataclass
class ProblemResult:
    """Results of the m rows of a :class:`LocalProblem`.

    Attributes
    ----------
    x : (m, n_var) float
        Solutions in the rotated frame (NaN where nothing was solved).
    fun : (m,) float
    success : (m,) bool
    status : (m,) int
        :class:`Status` values.
    message : list of str
    nit : (m,) int
    """

    x: np.ndarray
    fun: np.ndarray
    success: np.ndarray
    status: np.ndarray
    message: list[str]
    nit: np.ndarray

    @classmethod
    def empty(cls, m: int, n_variables: int, status: Status = Status.DEFERRED) -> ProblemResult:
        """m rows of nothing solved, all with ``status``."""
        return cls(
            x=np.full((m, n_variables), np.nan),
            fun=np.full(m, np.nan),
            success=np.zeros(m, dtype=bool),
            status=np.full(m, int(status), dtype=np.int64),
            message=[STATUS_MESSAGES[status]] * m,
            nit=np.zeros(m, dtype=np.int64),
        )

    def put(self, rows: np.ndarray, other: ProblemResult) -> None:
        """Overwrite ``rows`` (int indices) with the rows of ``other``."""
        self.x[rows] = other.x
        self.fun[rows] = other.fun
        self.success[rows] = other.success
        self.status[rows] = other.status
        self.nit[rows] = other.nit
        for r, msg in zip(rows, other.message, strict=True):
            self.message[r] = msg
