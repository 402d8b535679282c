"""Local height models of every sheet, with their covariance, blended between reference points.

After the local solves every reference point X_i has an oriented normal n_i and every input
point a sheet label. In the ball B_i of X_i, the points labelled j are heights over the
tangent plane of n_i, and a weighted least-squares *jet* (a polynomial in the tangent
coordinates t: constant, linear and, with enough points, quadratic terms) fitted to them is the
local model of sheet j at X_i:

    h = (P − X_i)·n_i ≈ a_ij(t) = φ(t)·β_ij,   t = B_i (P − X_i).

Its constant term is the height of sheet j on the normal line of X_i, and its covariance comes
from the fit itself (a sandwich estimator for weighted least squares under homoscedastic noise):

    Cov β = σ̂² (AᵀWA)⁻¹ (AᵀW²A) (AᵀWA)⁻¹,   σ̂² = Σ w r² / (Σ w − Σ w_i H_ii),

with H = A (AᵀWA)⁻¹ AᵀW the hat matrix, so that σ̂² is unbiased for any weights. The normal's
own uncertainty moves a height on the normal line only at second order (the sheets are nearly
perpendicular to n_i there), so it is left out.

Between the reference points the jets are blended as in moving least squares: a query point Q
takes the k nearest references, each with a Wendland weight ψ(|Q − X_i| / r_i) that falls to 0
at the edge of its ball (radius r_i), so the blend is continuous as Q moves and a jet is never
used outside the ball it was fitted in; each jet moves Q along its n_i onto its sheet. A point
in no ball gets NaN: there is no local model there. This
is what turns ~100 reference points into a dense mesh without one more NLP solve
(:mod:`mmcsa_sym.meshing`), gives every input point its signed distance to its sheet, and
gives the thickness between adjacent sheets anywhere on the wall.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.sheets import tangent_basis

__all__ = [
    "SheetJets",
    "blend_values",
    "fit_jets",
    "fit_wall_thickness",
    "jet_features",
    "wls_intercepts",
]

# Points per coefficient below which a jet drops its quadratic terms (then its linear ones).
_POINTS_PER_COEFFICIENT = 3


def jet_features(t: np.ndarray, degree: int = 2) -> np.ndarray:
    """Monomials of a jet: (..., q) tangent coordinates -> (..., p) features.

    q = 1 (curves): 1, t, t²/2. q = 2 (surfaces): 1, u, v, u²/2, uv, v²/2. ``degree`` 0, 1 or 2
    keeps the leading 1, 1 + q or all of them.
    """
    one = np.ones(t.shape[:-1])
    cols = [one]
    if degree >= 1:
        cols += [t[..., i] for i in range(t.shape[-1])]
    if degree >= 2:
        if t.shape[-1] == 1:
            cols.append(t[..., 0] ** 2 / 2)
        else:
            u, v = t[..., 0], t[..., 1]
            cols += [u * u / 2, u * v, v * v / 2]
    return np.stack(cols, axis=-1)


def _n_features(q: int, degree: int) -> int:
    return {0: 1, 1: 1 + q, 2: 1 + q + (1 if q == 1 else 3)}[degree]


def wls_intercepts(
    A: np.ndarray, h: np.ndarray, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched weighted least squares with the sandwich covariance of the coefficients.

    Parameters
    ----------
    A : (b, k, p) float
        Design matrices; padded rows have weight 0.
    h : (b, k) float
        Observations.
    w : (b, k) float
        Non-negative weights (0 on padding).

    Returns
    -------
    beta : (b, p) float
    cov : (b, p, p) float
        Covariance of beta; NaN where the fit is not determined (fewer effective points than p).
    sigma : (b,) float
        Estimated noise standard deviation of the observations.
    """
    p = A.shape[2]
    Aw = A * w[..., None]
    M = np.einsum("bkp,bkq->bpq", Aw, A)
    rhs = np.einsum("bkp,bk->bp", Aw, h)
    # Relative ridge: keeps singular rows finite; they are flagged NaN below.
    scale = np.maximum(np.einsum("bpp->b", M) / p, np.finfo(float).tiny)
    Minv = np.linalg.inv(M + 1e-12 * scale[:, None, None] * np.eye(p))
    beta = np.einsum("bpq,bq->bp", Minv, rhs)
    r = h - np.einsum("bkp,bp->bk", A, beta)
    lev = np.einsum("bkp,bpq,bkq->bk", A, Minv, A) * w  # H_ii
    dof = w.sum(axis=1) - (w * lev).sum(axis=1)  # tr W(I − H)
    n_eff = np.count_nonzero(w > 0, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        var = np.where((n_eff > p) & (dof > 0), (w * r * r).sum(axis=1) / dof, np.nan)
    meat = np.einsum("bkp,bkq->bpq", Aw * w[..., None], A)
    cov = var[:, None, None] * (Minv @ meat @ Minv)
    return beta, cov, np.sqrt(var)


@dataclass
class SheetJets:
    """The local model of every sheet at every reference point, and their blend.

    Attributes
    ----------
    references : (m, d) float
    normals : (m, d) float
        Oriented unit normals; NaN rows are invalid.
    basis : (m, d - 1, d) float
        Tangent bases of the normals.
    coef : (m, s, p) float
        Jet coefficients (see :func:`jet_features`) in the tangent coordinates of X_i; NaN where
        sheet j has too few points at X_i.
    cov : (m, s, p, p) float
        Covariance of ``coef``.
    sigma : (m, s) float
        Residual standard deviation of each fit.
    count : (m, s) int
        Points of sheet j in the ball of X_i.
    radius : (m,) float
        Ball radius of every reference point: the support of its jets in the blend.
    k : int
        Most references blended per query point.
    """

    references: np.ndarray
    normals: np.ndarray
    basis: np.ndarray
    coef: np.ndarray
    cov: np.ndarray
    sigma: np.ndarray
    count: np.ndarray
    radius: np.ndarray
    k: int = 10

    @property
    def s(self) -> int:
        return self.coef.shape[1]

    @property
    def valid(self) -> np.ndarray:
        """(m, s) bool: the jet of sheet j at X_i exists."""
        return np.isfinite(self.coef).all(axis=2) & np.isfinite(self.normals).all(axis=1)[:, None]

    @property
    def heights(self) -> np.ndarray:
        """(m, s) height of sheet j on the normal line of X_i, along n_i."""
        return self.coef[:, :, 0]

    @property
    def height_std(self) -> np.ndarray:
        """(m, s) standard error of :attr:`heights`."""
        # A variance a rounding below 0 is 0; NaN (no jet) stays NaN.
        return np.sqrt(np.clip(self.cov[:, :, 0, 0], 0.0, None))

    def _tree(self) -> tuple[cKDTree, np.ndarray]:
        return self._prepared[:2]

    @cached_property
    def _prepared(self) -> tuple:
        """The tree of the references with a jet, and their arrays with NaN made 0.

        Built once: the mesher blends block after block (hundreds of calls on a large sheet).
        The jets are not changed after they are fitted.
        """
        ok = np.flatnonzero(self.valid.any(axis=1))
        return (cKDTree(self.references[ok]), ok, np.nan_to_num(self.coef[ok]),
                np.nan_to_num(self.cov[ok]), self.valid[ok])

    def blend(self, query: np.ndarray, *, full: bool = True,
              chunk: int = 1 << 15) -> dict[str, np.ndarray]:
        """Evaluate every sheet at the points ``query`` by blending the nearby jets.

        Parameters
        ----------
        query : (q, d) float
        full : bool
            Also compute ``sheet_normal`` and ``std`` (else they stay NaN).

        Returns
        -------
        dict with
            ``offset`` (q, s): signed distance from Q to sheet j along ``normal``, so that
            Q + offset[:, j, None] * normal is on sheet j (NaN where no jet of sheet j is near);
            ``normal`` (q, d): blended unit normal of the references;
            ``sheet_normal`` (q, s, d): unit normal of sheet j at that point (from the jets'
            gradients);
            ``std`` (q, s): standard error of the offset (the weighted mean of the jets' errors,
            an upper bound for correlated jets);
            ``weight`` (q, s): share of the blend weight that came from jets of sheet j.
        """
        query = np.asarray(query, dtype=float)
        q, d = query.shape
        s = self.s
        out = {
            "offset": np.full((q, s), np.nan),
            "normal": np.full((q, d), np.nan),
            "sheet_normal": np.full((q, s, d), np.nan),
            "std": np.full((q, s), np.nan),
            "weight": np.zeros((q, s)),
        }
        tree, ok, coef, cov, valid = self._prepared
        if len(ok) == 0 or q == 0:
            return out
        X, N, B = self.references[ok], self.normals[ok], self.basis[ok]
        R = self.radius[ok]
        k = min(self.k, len(ok))
        p = coef.shape[2]
        qdim = d - 1
        degree = {1: 0, 1 + qdim: 1}.get(p, 2)
        for start in range(0, q, chunk):
            Q = query[start:start + chunk]
            dist, nb = tree.query(Q, k=k)
            if k == 1:
                dist, nb = dist[:, None], nb[:, None]
            # Wendland C2 weights on each reference's own ball: continuous in Q, and 0 where
            # the jet was not fitted.
            r = np.clip(dist / R[nb], 0.0, 1.0)
            w = (1 - r) ** 4 * (4 * r + 1)
            rel = Q[:, None, :] - X[nb]  # (c, k, d)
            t = np.einsum("ckqd,ckd->ckq", B[nb], rel)
            phi = jet_features(t, degree)  # (c, k, p)
            h = np.einsum("ckd,ckd->ck", rel, N[nb])
            a = np.einsum("ckp,cksp->cks", phi, coef[nb])
            ws = w[:, :, None] * valid[nb]  # (c, k, s)
            wsum = ws.sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                # Offsets along each n_i, blended; their direction is blended the same way.
                normal = np.einsum("ck,ckd->cd", w, N[nb])
                normal /= np.linalg.norm(normal, axis=1, keepdims=True)
                # A step δ along the blended normal rises δ·cos along n_i.
                cosine = np.maximum(np.einsum("ckd,cd->ck", N[nb], normal), 0.5)
                off = np.einsum("cks,cks->cs", ws, (a - h[:, :, None]) / cosine[:, :, None])
                off /= wsum
            have = wsum > 0
            sl = slice(start, start + len(Q))
            out["offset"][sl] = np.where(have, off, np.nan)
            out["normal"][sl] = normal
            with np.errstate(invalid="ignore", divide="ignore"):
                out["weight"][sl] = np.nan_to_num(wsum / w.sum(axis=1, keepdims=True))
            if not full:
                continue
            with np.errstate(invalid="ignore", divide="ignore"):
                var = np.einsum("ckp,ckspq,ckq->cks", phi, cov[nb], phi)
                std = np.einsum("cks,cks->cs", ws, np.sqrt(np.maximum(var, 0))) / wsum
                grad = _jet_gradient(t, coef[nb], degree)  # (c, k, s, q)
                sn = N[nb][:, :, None, :] - np.einsum("cksq,ckqd->cksd", grad, B[nb])
                sn /= np.linalg.norm(sn, axis=3, keepdims=True)
                sn = np.einsum("cks,cksd->csd", ws, sn)
                sn /= np.linalg.norm(sn, axis=2, keepdims=True)
            out["std"][sl] = np.where(have, std, np.nan)
            out["sheet_normal"][sl] = np.where(have[:, :, None], sn, np.nan)
        return out


def blend_values(jets: SheetJets, query: np.ndarray, values: np.ndarray,
                 chunk: int = 1 << 15) -> np.ndarray:
    """Per-reference values blended at the query points with the jets' weights.

    Parameters
    ----------
    jets : SheetJets
    query : (q, d) float
    values : (m, c) float
        NaN entries take no part.

    Returns
    -------
    (q, c) float
        NaN where no reference with a finite value covers the point.
    """
    query = np.asarray(query, dtype=float)
    values = np.asarray(values, dtype=float)
    out = np.full((len(query), values.shape[1]), np.nan)
    tree, ok = jets._tree()
    if len(ok) == 0 or len(query) == 0:
        return out
    R = jets.radius[ok]
    V = values[ok]
    k = min(jets.k, len(ok))
    for start in range(0, len(query), chunk):
        Q = query[start:start + chunk]
        dist, nb = tree.query(Q, k=k)
        if k == 1:
            dist, nb = dist[:, None], nb[:, None]
        r = np.clip(dist / R[nb], 0.0, 1.0)
        w = ((1 - r) ** 4 * (4 * r + 1))[:, :, None] * np.isfinite(V[nb])
        with np.errstate(invalid="ignore", divide="ignore"):
            out[start:start + len(Q)] = (w * np.nan_to_num(V[nb])).sum(axis=1) / w.sum(axis=1)
    return out


def _jet_gradient(t: np.ndarray, coef: np.ndarray, degree: int) -> np.ndarray:
    """∂a/∂t of every jet: t (c, k, q), coef (c, k, s, p) -> (c, k, s, q)."""
    c, k, q = t.shape
    s = coef.shape[2]
    if degree == 0:
        return np.zeros((c, k, s, q))
    lin = coef[..., 1:1 + q]
    if degree == 1:
        return lin
    if q == 1:
        return lin + coef[..., 2:3] * t[:, :, None, :]
    u, v = t[:, :, None, 0], t[:, :, None, 1]
    cuu, cuv, cvv = coef[..., 3], coef[..., 4], coef[..., 5]
    return lin + np.stack([cuu * u + cuv * v, cuv * u + cvv * v], axis=-1)


def _ball_coordinates(points: np.ndarray, labels: np.ndarray, references: np.ndarray,
                      normals: np.ndarray, index: np.ndarray, rows: np.ndarray):
    """Labels, heights along n_i, tangent coordinates in units of the ball and that unit, for the
    balls of ``rows``: (r, k), (r, k), (r, k, q), (r,)."""
    idx = index[rows]
    lab = np.append(np.asarray(labels), -1)[idx]  # index −1 (padding) reads the appended −1
    rel = points[np.maximum(idx, 0)] - references[rows, None, :]
    h = np.einsum("rkd,rd->rk", rel, normals[rows])
    t = np.einsum("rqd,rkd->rkq", tangent_basis(normals[rows]), rel)
    # Tangent coordinates in units of the ball, so the normal equations are well scaled.
    L = np.sqrt(np.max(np.einsum("rkq,rkq->rk", t, t) * (idx >= 0), axis=1))
    L = np.where(L > 0, L, 1.0)
    return lab, h, t / L[:, None, None], L


def fit_jets(
    points: np.ndarray,
    labels: np.ndarray,
    references: np.ndarray,
    normals: np.ndarray,
    index: np.ndarray,
    weights: np.ndarray,
    s: int,
    radius: np.ndarray,
    *,
    degree: int = 2,
    k: int = 10,
    chunk: int = 256,
    present: np.ndarray | None = None,
) -> SheetJets:
    """Fit the jet of every sheet at every reference point to the points labelled with it.

    Parameters
    ----------
    points : (n, d) float
    labels : (n,) int
        Sheet of every point, −1 where undecided (not used).
    references : (m, d) float
    normals : (m, d) float
        Oriented unit normals; NaN rows give NaN jets.
    index : (m, kmax) int
        Neighbours of every reference, −1 padded
        (:class:`~mmcsa_sym.neighbourhoods.Neighbourhoods`).
    weights : (m, kmax) float
        Weights of those neighbours (0 on padding), as in the local solves.
    s : int
        Number of sheets.
    radius : (m,) float
        Ball radius of every reference point.
    degree : {0, 1, 2}
        Highest degree of the jets; a sheet with fewer than 3 points per coefficient at a
        reference point falls back to a lower degree there, and to NaN below 3 points per
        coefficient of a constant.
    k : int
        References blended per query point (:meth:`SheetJets.blend`).
    present : (m, s) bool, optional
        The sheets of each reference point's local model (default all). A sheet the local model
        lacks gets no jet there: where the number of sheets changes (``model="auto"``), the
        points of a local sheet seen at the edge of a neighbouring ball must not make that ball
        a jet of a sheet it does not have, which would then claim the points of the other
        sheets (labels from the nearest jet, :func:`~mmcsa_sym.surfaces.jet_labels`).

    Returns
    -------
    SheetJets
    """
    points = np.asarray(points, dtype=float)
    references = np.asarray(references, dtype=float)
    normals = np.asarray(normals, dtype=float)
    m, d = references.shape
    q = d - 1
    p = _n_features(q, degree)
    coef = np.full((m, s, p), np.nan)
    cov = np.full((m, s, p, p), np.nan)
    sigma = np.full((m, s), np.nan)
    count = np.zeros((m, s), dtype=np.int64)
    ok = np.isfinite(normals).all(axis=1)
    basis = np.full((m, q, d), np.nan)
    if ok.any():
        basis[ok] = tangent_basis(normals[ok])
    for start in range(0, m, chunk):
        rows = np.arange(start, min(start + chunk, m))
        rows = rows[ok[rows]]
        if rows.size == 0:
            continue
        lab, h, t, L = _ball_coordinates(points, labels, references, normals, index, rows)
        for j in range(s):
            mine = lab == j
            if present is not None:
                mine &= present[rows, j][:, None]
            wj = np.where(mine, weights[rows], 0.0)
            nj = np.count_nonzero(wj > 0, axis=1)
            count[rows, j] = nj
            for deg in range(degree, -1, -1):
                pd = _n_features(q, deg)
                pick = nj >= _POINTS_PER_COEFFICIENT * pd
                if deg < degree:
                    pick &= ~np.isfinite(coef[rows, j, 0])
                if not pick.any():
                    continue
                r_ = rows[pick]
                A = jet_features(t[pick], deg)
                beta, cv, sg = wls_intercepts(A, h[pick], wj[pick])
                # Back to world tangent units: column c of degree e scales by L^-e.
                e = np.array([0] + [1] * q + [2] * (pd - 1 - q))[:pd]
                f = L[pick, None] ** (-e[None, :].astype(float))
                beta = beta * f
                cv = cv * f[:, :, None] * f[:, None, :]
                good = np.isfinite(cv).all(axis=(1, 2))
                full_b = np.zeros((len(r_), p))
                full_c = np.zeros((len(r_), p, p))
                full_b[:, :pd] = beta
                full_c[:, :pd, :pd] = cv
                coef[r_[good], j] = full_b[good]
                cov[r_[good], j] = full_c[good]
                sigma[r_[good], j] = sg[good]
    return SheetJets(references=references, normals=normals, basis=basis, coef=coef,
                     cov=cov, sigma=sigma, count=count,
                     radius=np.asarray(radius, dtype=float), k=k)


def fit_wall_thickness(
    points: np.ndarray,
    labels: np.ndarray,
    references: np.ndarray,
    normals: np.ndarray,
    index: np.ndarray,
    weights: np.ndarray,
    s: int,
    *,
    chunk: int = 256,
) -> tuple[np.ndarray, np.ndarray]:
    """Thickness between adjacent sheets on every normal line, from one joint fit of all sheets.

    In the ball of X_i the points of every sheet j are heights over the tangent plane,
    h = a_j + b_j·t + tᵀCt/2: an intercept and a slope per sheet, and one curvature C shared by
    all sheets (a thin wall's sides are parallel to second order: their curvatures differ by
    about d/R², far below what a ball resolves). The thickness is a_{j+1} − a_j. Sharing C
    removes its error from the difference (both intercepts see the same C), so the estimate has
    about the variance of a difference of two means, like M3C2's, without M3C2's curvature
    bias where the sides are not equally sampled.

    Parameters
    ----------
    points, labels, references, normals, index, weights, s :
        As :func:`fit_jets`.

    Returns
    -------
    thickness : (m, s - 1) float
        NaN where a sheet has fewer than 3 (1 + q) points in the ball.
    std : (m, s - 1) float
        Its standard error (the sandwich covariance of the joint fit).
    """
    points = np.asarray(points, dtype=float)
    references = np.asarray(references, dtype=float)
    normals = np.asarray(normals, dtype=float)
    m, d = references.shape
    q = d - 1
    per = 1 + q
    n_shared = 1 if q == 1 else 3
    p = s * per + n_shared
    thick = np.full((m, max(s - 1, 0)), np.nan)
    std = np.full((m, max(s - 1, 0)), np.nan)
    if s < 2:
        return thick, std
    ok = np.isfinite(normals).all(axis=1)
    for start in range(0, m, chunk):
        rows = np.arange(start, min(start + chunk, m))
        rows = rows[ok[rows]]
        if rows.size == 0:
            continue
        lab, h, t, _ = _ball_coordinates(points, labels, references, normals, index, rows)
        feats = jet_features(t, 2)  # 1, t..., quadratic...
        w = np.where(lab >= 0, weights[rows], 0.0)
        A = np.zeros((*lab.shape, p))
        for j in range(s):
            on = (lab == j)[..., None]
            A[..., j * per:(j + 1) * per] = np.where(on, feats[..., :per], 0.0)
        A[..., s * per:] = np.where((lab >= 0)[..., None], feats[..., per:], 0.0)
        counts = np.stack([np.count_nonzero((lab == j) & (w > 0), axis=1) for j in range(s)],
                          axis=1)
        beta, cov, _ = wls_intercepts(A, h, w)
        for j in range(s - 1):
            a, b = j * per, (j + 1) * per
            enough = (counts[:, j] >= _POINTS_PER_COEFFICIENT * per) & (
                counts[:, j + 1] >= _POINTS_PER_COEFFICIENT * per)
            var = cov[:, a, a] + cov[:, b, b] - 2 * cov[:, a, b]
            good = enough & np.isfinite(var)
            thick[rows[good], j] = beta[good, b] - beta[good, a]
            std[rows[good], j] = np.sqrt(np.maximum(var[good], 0.0))
    return thick, std
