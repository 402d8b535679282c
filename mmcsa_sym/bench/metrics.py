"""Accuracy against known truth: the paper's err (14) and label rates."""

from __future__ import annotations

from itertools import permutations
from typing import Protocol

import numpy as np

__all__ = ["label_accuracy", "sheet_distances", "target_error"]


class _Truth(Protocol):
    n_sheets: int

    def distance(self, points: np.ndarray, sheet: int) -> np.ndarray: ...


def sheet_distances(
    targets: np.ndarray, truth: _Truth, *, success: np.ndarray | None = None
) -> np.ndarray:
    """Distance of every target point to its exact sheet.

    Sheets are matched to the true ones by the permutation with the least total
    squared distance (the estimator orders sheets along its own oriented normal,
    which need not point the way the generator's convention does).

    Parameters
    ----------
    targets : (m, s, d) float
    truth : object with ``n_sheets`` and ``distance(points, sheet) -> (p,)``
    success : (m,) bool, optional
        Rows to use (default: rows without NaN).

    Returns
    -------
    (m_ok, s) float
    """
    s = targets.shape[1]
    ok = np.all(np.isfinite(targets), axis=(1, 2))
    if success is not None:
        ok &= np.asarray(success, dtype=bool)
    t = targets[ok]
    if truth.n_sheets != s:
        raise ValueError(f"{s} sheets found but the truth has {truth.n_sheets}")
    dist = np.array([[truth.distance(t[:, j], k) for k in range(s)] for j in range(s)])
    # dist[j, k]: distances of found sheet j to true sheet k, shape (s, s, m_ok)
    best = min(
        permutations(range(s)),
        key=lambda p: sum(float(np.sum(dist[j, p[j]] ** 2)) for j in range(s)),
    )
    return np.column_stack([dist[j, best[j]] for j in range(s)]) if len(t) else np.zeros((0, s))


def target_error(targets: np.ndarray, truth: _Truth, *, success: np.ndarray | None = None) -> float:
    """The paper's err (14): sqrt(sum_i sum_j d_ij^2 / m) over the solved reference points.

    Parameters
    ----------
    targets : (m, s, d) float
    truth : dataset with exact sheets (see :mod:`mmcsa_sym.bench.datasets`)
    success : (m,) bool, optional
    """
    d = sheet_distances(targets, truth, success=success)
    if len(d) == 0:
        return float("nan")
    return float(np.sqrt(np.sum(d**2) / len(d)))


def label_accuracy(labels: np.ndarray, side: np.ndarray) -> float:
    """Fraction of points labelled with their true side, up to a relabelling of sheets.

    Undecided points (-1) count as wrong; points whose true side is -1 (outliers) are ignored.
    """
    labels = np.asarray(labels)
    side = np.asarray(side)
    keep = side >= 0
    labels, side = labels[keep], side[keep]
    s = int(side.max()) + 1 if len(side) else 0
    best = 0.0
    for p in permutations(range(s)):
        mapped = np.where(labels >= 0, np.asarray(p)[np.clip(labels, 0, s - 1)], -1)
        best = max(best, float(np.mean(mapped == side)))
    return best
