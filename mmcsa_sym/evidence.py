"""Does the cloud support the two sheets a fixed model fitted? The evidence for a wall.

A fixed two-sheet model always returns two sheets. Where the cloud is one noisy face (one side
of a part scanned, a sheet whose other side is out of view) it splits that face's noise into
two sheets and reports their distance as a wall thickness, with a small standard error, since
the split is stable. This module weighs, at a sample of the reference points, the sides' jets
of the surface stage against the one sheet between them, on the points of each ball:

- the BIC of a Gaussian mixture across the two jets against that of one Gaussian about their
  mean jet (the mid surface), the geometry held fixed, as ``model="auto"`` scores its
  candidates (:func:`mmcsa_sym.selection.mixture_bics`);
- whether the two jets are distinct modes of the mixture of heights
  (:func:`mmcsa_sym.selection.n_modes`): a split of one Gaussian face is not.

A side with too few points for the model's degree has a jet of lower degree
(:func:`mmcsa_sym.jets.fit_jets`), whose misfit of the curvature reads as noise: on a clean
paraboloid pair a fifth of the balls, those with a thin side, read not distinct. They are kept:
on a face split in two, thin sides are most of the evidence (a noisy single sheet fitted with
two planes has a thin side in nearly every ball), and the BIC, clear for two sheets on a clean
wall, outweighs them there.

Either test alone is a poor one. The BIC prefers one sheet wherever the ball holds too few
points to pay for the second sheet's parameters: on the paper's plane pair with noise 0.35 of
the wall (two modes, the thickness right) it does so at most balls of a few hundred points. The
modes alone call a third of the balls of a CT blade's airfoil (a real wall, ``tests/data``) not
distinct. The estimator warns where both shares are large (:data:`ONE_SHEET_SHARE`,
:data:`NOT_DISTINCT_SHARE`); ``tests/test_evidence.py`` holds the walls and faces it tells
apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmcsa_sym.jets import SheetJets, _ball_coordinates, _monomial_degrees, jet_features

__all__ = [
    "EVIDENCE_POINTS",
    "EVIDENCE_SAMPLE",
    "NOT_DISTINCT_SHARE",
    "ONE_SHEET_SHARE",
    "WallEvidence",
    "sample_rows",
    "wall_evidence",
]

#: Reference points weighed at most (the verdict is one for the cloud; the EM of every ball
#: would cost more than the local solves on large clouds).
EVIDENCE_SAMPLE = 256
#: Points of a ball weighed at most, evenly spread over its list (the EM's cost; a ball's
#: verdict on a wall or a face is clear well before).
EVIDENCE_POINTS = 256
#: Warn where more than this share of the sampled balls prefer one sheet (BIC) ...
ONE_SHEET_SHARE = 0.5
#: ... and more than this share have sheets that are not distinct modes of the heights.
NOT_DISTINCT_SHARE = 0.25


@dataclass(frozen=True)
class WallEvidence:
    """The evidence at the sampled reference points.

    Attributes
    ----------
    rows : (r,) int
        The reference points weighed.
    delta_bic : (r,) float
        BIC of one sheet minus BIC of two: positive where the ball's points support two.
    not_distinct : (r,) bool
        Where the two sheets are not distinct modes of the heights (or a sheet has too few
        effective points), as :class:`mmcsa_sym.selection.MixtureFit`'s ``degenerate``.
    """

    rows: np.ndarray
    delta_bic: np.ndarray
    not_distinct: np.ndarray

    @property
    def one_sheet_share(self) -> float:
        """Share of the sampled balls whose points one sheet explains as well (NaN if none)."""
        return float(np.mean(self.delta_bic <= 0)) if len(self.rows) else float("nan")

    @property
    def not_distinct_share(self) -> float:
        """Share of the sampled balls whose sheets are not distinct modes (NaN if none)."""
        return float(np.mean(self.not_distinct)) if len(self.rows) else float("nan")

    @property
    def unresolved(self) -> bool:
        """Whether the cloud looks like one face rather than a wall (both shares large)."""
        return bool(len(self.rows)) and self.one_sheet_share > ONE_SHEET_SHARE and \
            self.not_distinct_share > NOT_DISTINCT_SHARE

    def summary(self) -> dict:
        """The shares and the verdict, JSON-able (``summary.json``'s ``wall_evidence``)."""
        return {"sampled": len(self.rows), "one_sheet_share": self.one_sheet_share,
                "not_distinct_share": self.not_distinct_share, "unresolved": self.unresolved}


def sample_rows(valid: np.ndarray, size: int = EVIDENCE_SAMPLE) -> np.ndarray:
    """At most ``size`` of the rows where ``valid``, evenly spaced in their order.

    Parameters
    ----------
    valid : (m,) bool
    size : int
        Rows kept at most, the first and the last valid ones among them.

    Returns
    -------
    (r,) int
    """
    return _spread(np.flatnonzero(valid), size)


def _spread(items: np.ndarray, size: int) -> np.ndarray:
    """At most ``size`` of ``items``, evenly spaced, the first and last among them."""
    if len(items) <= size:
        return items
    return items[np.unique(np.linspace(0, len(items) - 1, size).round().astype(np.int64))]


def wall_evidence(points: np.ndarray, jets: SheetJets, references: np.ndarray,
                  normals: np.ndarray, index: np.ndarray, rows: np.ndarray, *,
                  n_params_two: int, n_params_one: int) -> WallEvidence:
    """Weigh two sheets against one at the reference points ``rows``.

    Parameters
    ----------
    points : (n, d) float
    jets : SheetJets
        The two sides' jets of the surface stage (``coef`` (m, 2, p)).
    references, normals : (m, d) float
    index : (m, kmax) int
        The balls, −1 padded.
    rows : (r,) int
        Reference points whose two jets are both finite.
    n_params_two, n_params_one : int
        Free parameters of the two-sheet model and of its one-sheet counterpart in the BIC
        (:func:`mmcsa_sym.selection.n_free_parameters`).

    Returns
    -------
    WallEvidence
    """
    from mmcsa_sym.selection import mixture_bics

    rows = np.asarray(rows, dtype=np.int64)
    coef = np.asarray(jets.coef, dtype=float)
    if coef.ndim != 3 or coef.shape[1] != 2:
        raise ValueError(f"wall_evidence: the jets of two sheets are needed, got {coef.shape}")
    if len(rows) == 0:
        return WallEvidence(rows=rows, delta_bic=np.zeros(0), not_distinct=np.zeros(0, bool))
    q = references.shape[1] - 1
    p = coef.shape[2]
    degree = next(g for g in range(4) if len(_monomial_degrees(q, g)) == p)
    power = np.array(_monomial_degrees(q, degree), dtype=float)
    # The picked points of every ball, −1 padded, in the coordinates of its reference point.
    picks = [_spread(np.flatnonzero(index[r] >= 0), EVIDENCE_POINTS) for r in rows]
    sub = np.full((len(rows), max(len(k) for k in picks)), -1, dtype=np.int64)
    for i, (r, k) in enumerate(zip(rows, picks, strict=True)):
        sub[i, : len(k)] = index[r, k]
    _, h, t, L = _ball_coordinates(points, np.broadcast_to(np.int64(0), len(points)),
                                   references[rows], normals[rows], sub, np.arange(len(rows)))
    # The jets' coefficients are in world tangent units; t is in units of the ball.
    c = coef[rows] * L[:, None, None] ** power[None, None, :]
    A = jet_features(t, degree)
    two = h[:, :, None] - np.einsum("rkp,rsp->rks", A, c)
    one = h - np.einsum("rkp,rp->rk", A, c.mean(axis=1))
    n = [len(k) for k in picks]
    w = [np.ones(k) for k in n]
    f2 = mixture_bics([two[i, :k] for i, k in enumerate(n)], w, n_params_two)
    f1 = mixture_bics([one[i, :k, None] for i, k in enumerate(n)], w, n_params_one)
    return WallEvidence(rows=rows,
                        delta_bic=np.array([a.bic - b.bic for a, b in zip(f1, f2, strict=True)]),
                        not_distinct=np.array([bool(b.degenerate) for b in f2]))
