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

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from mmcsa_sym.parallel import block_slices, map_blocks
from mmcsa_sym.sheets import tangent_basis

__all__ = [
    "BlendPlan",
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

    q = 1 (curves): 1, t, t²/2, t³/6. q = 2 (surfaces): 1, u, v, u²/2, uv, v²/2, u³/6, u²v/2,
    uv²/2, v³/6. ``degree`` 0 to 3 keeps the monomials up to that degree.
    """
    if not 0 <= degree <= 3:
        raise ValueError(f"jet_features: degree must be 0 to 3, got {degree}")
    one = np.ones(t.shape[:-1])
    cols = [one]
    if degree >= 1:
        cols += [t[..., i] for i in range(t.shape[-1])]
    if t.shape[-1] == 1:
        u = t[..., 0]
        cols += [u**2 / 2, u**3 / 6][: max(degree - 1, 0)]
    else:
        u, v = t[..., 0], t[..., 1]
        if degree >= 2:
            cols += [u * u / 2, u * v, v * v / 2]
        if degree >= 3:
            cols += [u**3 / 6, u * u * v / 2, u * v * v / 2, v**3 / 6]
    return np.stack(cols, axis=-1)


def _n_features(q: int, degree: int) -> int:
    return len(_monomial_degrees(q, degree))


def _monomial_degrees(q: int, degree: int) -> list[int]:
    """The degree of every column of :func:`jet_features` (q tangent coordinates)."""
    return [e for e in range(degree + 1) for _ in range(1 if q == 1 or e == 0 else e + 1)]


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
    # Matrix products, not einsum: its generic loops cost several times more here.
    Awt = Aw.transpose(0, 2, 1)
    M = Awt @ A
    rhs = (Awt @ h[..., None])[..., 0]
    # Relative ridge: keeps singular rows finite; they are flagged NaN below.
    scale = np.maximum(np.trace(M, axis1=1, axis2=2) / p, np.finfo(float).tiny)
    Minv = np.linalg.inv(M + 1e-12 * scale[:, None, None] * np.eye(p))
    beta = (Minv @ rhs[..., None])[..., 0]
    r = h - (A @ beta[..., None])[..., 0]
    lev = np.sum((A @ Minv) * A, axis=2) * w  # H_ii
    dof = w.sum(axis=1) - (w * lev).sum(axis=1)  # tr W(I − H)
    n_eff = np.count_nonzero(w > 0, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        var = np.where((n_eff > p) & (dof > 0), (w * r * r).sum(axis=1) / dof, np.nan)
    meat = (Aw * w[..., None]).transpose(0, 2, 1) @ A
    cov = var[:, None, None] * (Minv @ meat @ Minv)
    return beta, cov, np.sqrt(var)


@dataclass(frozen=True)
class BlendPlan:
    """The reference-only part of a blend at q points (:meth:`SheetJets.plan`).

    Attributes
    ----------
    nb : (q, k) int32      the blended references (indices among those with a jet)
    w : (q, k) float       their Wendland weights
    cosine : (q, k) float  cosine between each n_i and the blended normal (at least 0.5)
    psi : (q, F) float     monomials of the query point
    """

    nb: np.ndarray
    w: np.ndarray
    cosine: np.ndarray
    psi: np.ndarray

    def __getitem__(self, rows: slice) -> BlendPlan:
        """The plan of the query points ``rows``."""
        return BlendPlan(self.nb[rows], self.w[rows], self.cosine[rows], self.psi[rows])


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
        coef = np.nan_to_num(self.coef[ok])
        return (cKDTree(self.references[ok]), ok, coef, np.nan_to_num(self.cov[ok]),
                self.valid[ok], _global_quadratics(coef, self.references[ok],
                                                   self.normals[ok], self.basis[ok]))

    @staticmethod
    def _offset_features(query: np.ndarray) -> np.ndarray:
        """(q, F) monomials of the query coordinates that :func:`_global_quadratics` weighs."""
        d = query.shape[1]
        cols = [np.ones(len(query))] + [query[:, a] for a in range(d)]
        cols += [query[:, a] * query[:, b] for a in range(d) for b in range(a, d)]
        return np.stack(cols, axis=1)

    @staticmethod
    def _offset_gradients(query: np.ndarray) -> np.ndarray:
        """(q, F, d) derivatives of :meth:`_offset_features` in the query coordinates."""
        q, d = query.shape
        out = np.zeros((q, 1 + d + d * (d + 1) // 2, d))
        out[:, 1:1 + d, :] = np.eye(d)
        f = 1 + d
        for a in range(d):
            for b in range(a, d):
                out[:, f, a] += query[:, b]
                out[:, f, b] += query[:, a]
                f += 1
        return out

    def _query(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tree, ok = self._tree()
        k = min(self.k, len(ok))
        dist, nb = tree.query(Q, k=k)
        if k == 1:
            dist, nb = dist[:, None], nb[:, None]
        return dist, nb

    def _plan_block(self, Q: np.ndarray, dist: np.ndarray, nb: np.ndarray) -> tuple:
        """What a blend at Q takes from the references alone: weights (c, k), the blended
        normal (c, d), the cosines (c, k) and the monomials (c, F)."""
        _, ok = self._tree()
        # Wendland C2 weights on each reference's own ball: continuous in Q, and 0 where the
        # jet was not fitted.
        r = np.clip(dist / self.radius[ok][nb], 0.0, 1.0)
        w = (1 - r) ** 4 * (4 * r + 1)
        Nn = self.normals[ok][nb]
        with np.errstate(invalid="ignore", divide="ignore"):
            # The offsets are along each n_i; their direction is blended the same way.
            normal = np.sum(w[:, :, None] * Nn, axis=1)
            normal /= np.linalg.norm(normal, axis=1, keepdims=True)
            # A step δ along the blended normal rises δ·cos along n_i.
            cosine = np.maximum(_dot_last(Nn, normal[:, None, :]), 0.5)
        return w, normal, cosine, self._offset_features(Q)

    def _offset_block(self, nb, w, cosine, psi, cols=None) -> tuple[np.ndarray, ...]:
        """Blended offsets (c, s), NaN without a jet, with the weights ws (c, k, s), wsum and
        the blended jets' quadratics (c, k, s, F); only the sheets ``cols`` if given."""
        _, _, _, _, valid, quad = self._prepared
        if cols is not None:
            valid, quad = valid[:, cols], quad[:, cols]
        # a − h of every jet at Q, from its quadratic in the global coordinates.
        qn = quad[nb]
        a_h = np.einsum("cksf,cf->cks", qn, psi)
        ws = w[:, :, None] * valid[nb]
        wsum = ws.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            off = np.sum(ws * (a_h / cosine[:, :, None]), axis=1) / wsum
        return np.where(wsum > 0, off, np.nan), ws, wsum, qn

    def plan(self, query: np.ndarray, chunk: int = 1 << 14) -> BlendPlan:
        """The part of a blend at ``query`` that depends on the references only.

        Reused by :meth:`offsets` for other jets of the same references, normals, radii
        and valid set (the rounds of a relabelling), it saves the tree queries and the
        weights.
        """
        parts = self.plan_blocks(query, chunk)
        if len(parts) == 1:
            return parts[0]
        return BlendPlan(*(np.concatenate(a) for a in zip(*(
            (p.nb, p.w, p.cosine, p.psi) for p in parts), strict=True)))

    def plan_blocks(self, query: np.ndarray, chunk: int = 1 << 14) -> list[BlendPlan]:
        """:meth:`plan` as the plans of the consecutive blocks of ``chunk`` query points.

        Work shared out in the same blocks reads each one as it is, without the copy that
        joins them.
        """
        query = np.asarray(query, dtype=float)
        _, ok = self._tree()
        if len(ok) == 0 or len(query) == 0:
            return [BlendPlan(np.zeros((len(query), 0), np.int32), np.zeros((len(query), 0)),
                              np.zeros((len(query), 0)), np.zeros((len(query), 0)))]

        def block(sl: slice) -> BlendPlan:
            Q = query[sl]
            dist, nb = self._query(Q)
            w, _, cosine, psi = self._plan_block(Q, dist, nb)
            return BlendPlan(nb.astype(np.int32), w, cosine, psi)

        return map_blocks(block, len(query), chunk)

    def offsets(self, plan: BlendPlan, chunk: int = 1 << 14) -> np.ndarray:
        """``blend(query)["offset"]`` from a :meth:`plan` of the query points: (q, s)."""
        q = len(plan.nb)
        out = np.full((q, self.s), np.nan)
        if plan.nb.shape[1] == 0:
            return out
        self._prepared  # built once here, not by every worker  # noqa: B018

        def block(sl: slice) -> np.ndarray:
            return self._offset_block(plan.nb[sl], plan.w[sl], plan.cosine[sl],
                                      plan.psi[sl])[0]  # fmt: skip

        for sl, part in zip(block_slices(q, chunk), map_blocks(block, q, chunk), strict=True):
            out[sl] = part
        return out

    def blend(self, query: np.ndarray, *, full: bool = True, std: bool = True,
              sheets: Sequence[int] | None = None,
              chunk: int = 1 << 14) -> dict[str, np.ndarray]:
        """Evaluate every sheet at the points ``query`` by blending the nearby jets.

        Parameters
        ----------
        query : (q, d) float
        full : bool
            Also compute ``sheet_normal`` and ``std`` (else they stay NaN).
        std : bool
            With ``full``, also ``std`` (it reads every jet's covariance: the costliest part).
        sheets : sequence of int, optional
            Evaluate only these sheets; the columns of the others stay NaN (``weight`` 0).
            The values of those evaluated are those without it, to rounding.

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
        _, ok, coef, cov, _, _ = self._prepared
        if len(ok) == 0 or q == 0:
            return out
        X, B = self.references[ok], self.basis[ok]
        p = coef.shape[2]
        qdim = d - 1
        degree = {1: 0, 1 + qdim: 1}.get(p, 2)
        cols = None if sheets is None else np.asarray(sheets, dtype=np.intp).reshape(-1)
        at = slice(None) if cols is None else cols
        if cols is not None:
            if cols.size == 0:
                return out
            s = len(cols)
            cov = cov[:, cols]

        def block(sl: slice) -> dict[str, np.ndarray]:
            Q = query[sl]
            dist, nb = self._query(Q)
            w, normal, cosine, psi = self._plan_block(Q, dist, nb)
            off, ws, wsum, qn = self._offset_block(nb, w, cosine, psi, cols)
            have = wsum > 0
            got = {"offset": off, "normal": normal}
            with np.errstate(invalid="ignore", divide="ignore"):
                got["weight"] = np.nan_to_num(wsum / w.sum(axis=1, keepdims=True))
            if not full:
                return got
            with np.errstate(invalid="ignore", divide="ignore"):
                if std:
                    t = _dot_last(B[nb], (Q[:, None, :] - X[nb])[:, :, None, :])  # (c, k, q)
                    phi = jet_features(t, degree)  # (c, k, p)
                    # φᵀ Cov φ as (Cov φ)·φ: two products instead of einsum's triple loop.
                    cphi = np.einsum("ckspq,ckq->cksp", cov[nb], phi)
                    var = np.einsum("cksp,ckp->cks", cphi, phi)
                    sd = np.sum(ws * np.sqrt(np.maximum(var, 0)), axis=1) / wsum
                    got["std"] = np.where(have, sd, np.nan)
                # The normal of jet i's sheet, n_i − B_iᵀ ∂a/∂t, is −∇_Q (a − h): the gradient
                # of its quadratic in Q.
                c, k = nb.shape
                qn = qn.reshape(c, k * s, -1)
                sn = -np.matmul(qn, self._offset_gradients(Q)).reshape(c, k, s, d)
                sn /= np.sqrt(np.einsum("ckse,ckse->cks", sn, sn))[..., None]
                sn = np.einsum("cks,ckse->cse", ws, sn)
                sn /= np.sqrt(np.einsum("cse,cse->cs", sn, sn))[..., None]
            got["sheet_normal"] = np.where(have[:, :, None], sn, np.nan)
            return got

        for sl, got in zip(block_slices(q, chunk), map_blocks(block, q, chunk), strict=True):
            for key, value in got.items():
                if key == "normal":
                    out[key][sl] = value
                else:
                    out[key][sl, at] = value
        return out


#: Reference points per block of the jets' fits (the workers' unit).
JET_BLOCK = 32


def _global_quadratics(coef: np.ndarray, references: np.ndarray, normals: np.ndarray,
                       basis: np.ndarray) -> np.ndarray:
    """Every jet's a(t) − h as a quadratic in the global coordinates Q.

    With y = Q − X_i, t = B_i y and h = n_i·y, the jet c0 + l·t + ½ tᵀHt gives
    a − h = c0 + (B_iᵀl − n_i)·y + yᵀAy, A = ½ B_iᵀHB_i: one set of coefficients per jet, so
    a blend weighs the same monomials of Q for every reference instead of computing each
    reference's coordinates.

    Parameters
    ----------
    coef : (m, s, p) float       jets (:func:`jet_features` order), no NaN
    references, normals : (m, d) float
    basis : (m, d − 1, d) float

    Returns
    -------
    (m, s, F) float
        Coefficients of 1, Q_a, Q_a Q_b (a <= b), the order of ``SheetJets._offset_features``.
    """
    m, s, p = coef.shape
    d = references.shape[1]
    q = d - 1
    lin = np.zeros((m, s, q))
    hess = np.zeros((m, s, q, q))
    if p > 1:
        lin = coef[..., 1:1 + q]
    if p > 1 + q:
        if q == 1:
            hess[..., 0, 0] = coef[..., 2]
        else:
            hess[..., 0, 0], hess[..., 1, 1] = coef[..., 3], coef[..., 5]
            hess[..., 0, 1] = hess[..., 1, 0] = coef[..., 4]
    g_y = np.einsum("mqd,msq->msd", basis, lin) - normals[:, None, :]  # (m, s, d)
    a = 0.5 * np.einsum("mqd,msqr,mre->msde", basis, hess, basis)  # (m, s, d, d)
    x = references[:, None, :]
    ax = np.einsum("msde,mse->msd", a, np.broadcast_to(x, (m, s, d)))
    const = coef[..., 0] - np.sum(g_y * x, axis=2) + np.sum(ax * x, axis=2)
    grad = g_y - 2.0 * ax
    quad = [a[..., i, j] * (1.0 if i == j else 2.0) for i in range(d) for j in range(i, d)]
    return np.concatenate([const[..., None], grad, np.stack(quad, axis=-1)], axis=2)


def _dot_last(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Σ_i a[..., i] b[..., i] with broadcasting, term by term."""
    out = a[..., 0] * b[..., 0]
    for i in range(1, a.shape[-1]):
        out = out + a[..., i] * b[..., i]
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


def _ball_coordinates(points: np.ndarray, labels: np.ndarray, references: np.ndarray,
                      normals: np.ndarray, index: np.ndarray, rows: np.ndarray):
    """Labels, heights along n_i, tangent coordinates in units of the ball and that unit, for the
    balls of ``rows``: (r, k), (r, k), (r, k, q), (r,)."""
    idx = index[rows]
    lab = np.where(idx >= 0, np.asarray(labels)[np.maximum(idx, 0)], -1)  # padding: −1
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
    chunk: int = JET_BLOCK,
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
    degree : {0, 1, 2, 3}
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
    fitter = JetFitter(points, references, normals, index, weights, s, radius, degree=degree,
                       k=k, present=present)
    return fitter.jets(map_blocks(lambda sl: fitter.block(labels, sl), len(fitter.references),
                                  chunk))


class JetFitter:
    """:func:`fit_jets` of one cloud, references and balls, for any labels.

    A relabelling fits the jets of the same balls again and again with new labels; its
    workers keep one of these (:func:`~mmcsa_sym.parallel.workers`) and are sent the labels.
    The parameters are those of :func:`fit_jets`.
    """

    def __init__(self, points: np.ndarray, references: np.ndarray, normals: np.ndarray,
                 index: np.ndarray, weights: np.ndarray, s: int, radius: np.ndarray, *,
                 degree: int = 2, k: int = 10, present: np.ndarray | None = None) -> None:
        self.points = np.asarray(points, dtype=float)
        self.references = np.asarray(references, dtype=float)
        self.normals = np.asarray(normals, dtype=float)
        self.index, self.weights, self.s = index, weights, s
        self.radius = np.asarray(radius, dtype=float)
        self.degree, self.k, self.present = degree, k, present
        m, d = self.references.shape
        self.ok = np.isfinite(self.normals).all(axis=1)
        self.basis = np.full((m, d - 1, d), np.nan)
        if self.ok.any():
            self.basis[self.ok] = tangent_basis(self.normals[self.ok])

    def block(self, labels: np.ndarray, sl: slice) -> tuple[np.ndarray, ...]:
        """The jets of the references ``sl``: coef, cov, sigma and count, row i for sl.start + i.

        labels : (n,) int, the sheet of every point (−1 undecided)
        """
        points, references, normals = self.points, self.references, self.normals
        index, weights, s, degree, present = (self.index, self.weights, self.s, self.degree,
                                              self.present)
        ok = self.ok
        q = references.shape[1] - 1
        p = _n_features(q, degree)
        # A block's own arrays; every sum runs over the whole padded width of ``index``, so a
        # row's jet does not depend on the blocks.
        b = sl.stop - sl.start
        coef = np.full((b, s, p), np.nan)
        cov = np.full((b, s, p, p), np.nan)
        sigma = np.full((b, s), np.nan)
        count = np.zeros((b, s), dtype=np.int64)
        loc = np.flatnonzero(ok[sl])
        rows = loc + sl.start
        if rows.size == 0:
            return coef, cov, sigma, count
        lab, h, t, L = _ball_coordinates(points, labels, references, normals, index, rows)
        for j in range(s):
            mine = lab == j
            if present is not None:
                mine &= present[rows, j][:, None]
            wj = np.where(mine, weights[rows], 0.0)
            nj = np.count_nonzero(wj > 0, axis=1)
            count[loc, j] = nj
            for deg in range(degree, -1, -1):
                pd = _n_features(q, deg)
                pick = nj >= _POINTS_PER_COEFFICIENT * pd
                if deg < degree:
                    pick &= ~np.isfinite(coef[loc, j, 0])
                if not pick.any():
                    continue
                r_ = loc[pick]
                A = jet_features(t[pick], deg)
                beta, cv, sg = wls_intercepts(A, h[pick], wj[pick])
                # Back to world tangent units: column c of degree e scales by L^-e.
                e = np.array(_monomial_degrees(q, deg))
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
        return coef, cov, sigma, count

    def jets(self, parts: list[tuple[np.ndarray, ...]]) -> SheetJets:
        """The :class:`SheetJets` of the blocks' results, in order."""
        coef, cov, sigma, count = (np.concatenate(a) for a in zip(
            self.block(np.zeros(0, dtype=np.int64), slice(0, 0)), *parts, strict=True))
        return SheetJets(references=self.references, normals=self.normals, basis=self.basis,
                         coef=coef, cov=cov, sigma=sigma, count=count, radius=self.radius,
                         k=self.k)


def fit_wall_thickness(
    points: np.ndarray,
    labels: np.ndarray,
    references: np.ndarray,
    normals: np.ndarray,
    index: np.ndarray,
    weights: np.ndarray,
    s: int,
    *,
    chunk: int = JET_BLOCK,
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

    def block(sl: slice) -> tuple[np.ndarray, np.ndarray]:
        # As fit_jets: a block's own rows, sums over the whole padded width of ``index``.
        thick = np.full((sl.stop - sl.start, s - 1), np.nan)
        std = np.full_like(thick, np.nan)
        loc = np.flatnonzero(ok[sl])
        rows = loc + sl.start
        if rows.size == 0:
            return thick, std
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
            thick[loc[good], j] = beta[good, b] - beta[good, a]
            std[loc[good], j] = np.sqrt(np.maximum(var[good], 0.0))
        return thick, std

    thick, std = (np.concatenate(a) for a in zip(
        block(slice(0, 0)), *map_blocks(block, m, chunk), strict=True))
    return thick, std
