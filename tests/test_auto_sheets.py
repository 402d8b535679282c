"""model="auto" chooses the number of sheets and invents none (issue 11).

Every cloud is built here, with automatic reference points (the setting in which sheets used to
be invented at single references and corners). Every result must also respect the documented
minimum support: each level's reference points form connected regions of at least ``n_pool``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

from mmcsa_sym import MMCSA
from mmcsa_sym.bench import datasets
from mmcsa_sym.selection import DEFAULT_POOL, SCREENED_OUT, support_graph

SEED = 11


def _check_support(est) -> None:
    adj = support_graph(est.references_, DEFAULT_POOL).tocsr()
    for level in range(2, int(est.n_sheets_.max()) + 1):
        above = np.flatnonzero(est.n_sheets_ >= level)
        if above.size == 0:
            continue
        _, lab = connected_components(adj[above][:, above], directed=False)
        assert np.bincount(lab).min() >= DEFAULT_POOL, level


def _check_screen(est) -> None:
    # Every candidate chosen at a reference point or at one of its neighbours on the
    # reference graph was solved there: the screen never hides a neighbour's choice.
    sol = est.selection_.solutions
    solved = np.array([[msg != SCREENED_OUT for msg in row] for row in sol.messages])
    adj = support_graph(est.references_, DEFAULT_POOL).tocsr()
    choice = np.array([[c.name for c in est.selection_.candidates].index(n)
                       for n in est.models_])  # fmt: skip
    for i in range(len(choice)):
        near = np.append(adj.indices[adj.indptr[i]:adj.indptr[i + 1]], i)
        assert solved[i, choice[near]].all(), i


def _auto(points, **kwargs):
    est = MMCSA("auto", fit_sheets=False, **kwargs).fit(points)
    _check_support(est)
    _check_screen(est)
    return est


@pytest.mark.slow
def test_a_single_noisy_plane_is_one_sheet():
    rng = np.random.default_rng(SEED)
    xy = rng.uniform(-0.5, 0.5, (1500, 2))
    pts = np.column_stack([xy, rng.normal(0.0, 0.02, len(xy))])
    est = _auto(pts)
    assert est.success_.mean() > 0.95
    assert set(est.n_sheets_[est.success_].tolist()) == {1}


@pytest.mark.slow
def test_a_clean_plane_pair_is_two_sheets_everywhere():
    ds = datasets.plane_pair(n=3000, noise_fraction=0.0, seed=SEED)
    est = _auto(ds.points)
    assert est.success_.mean() > 0.95
    assert set(est.n_sheets_[est.success_].tolist()) == {2}
    # No one-point sheets in the outputs: every column of targets holds a whole sheet.
    assert est.targets_.shape[1] == 2


@pytest.mark.slow
def test_three_layers_are_three_sheets():
    ds = datasets.three_layers(n=3000, seed=SEED)
    est = _auto(ds.points)
    ok = est.success_
    assert ok.mean() > 0.9
    assert np.mean(est.n_sheets_[ok] == 3) > 0.9 and est.n_sheets_.max() == 3


@pytest.mark.slow
def test_four_parabolas_are_four_curves():
    ds = datasets.four_curves(n=400, seed=SEED)
    est = _auto(ds.points)
    ok = est.success_
    assert ok.mean() > 0.8
    assert np.mean(est.n_sheets_[ok] == 4) > 0.8 and est.n_sheets_.max() == 4


def _wall(rng, n_thin: int = 1500, t: float = 0.04):
    """A two-sided wall z = 0 (3x denser) and z = t over [0, 1]^2, folded over at x = 1.

    Plus a foot ring: a short third layer z = 2t over an annulus. Returns points and the true
    side of each point (0: z = 0 side, 1: z = t side, 2: the ring).
    """
    a = np.column_stack([rng.uniform(0, 1, (3 * n_thin, 2)), np.zeros(3 * n_thin)])
    b = np.column_stack([rng.uniform(0, 1, (n_thin, 2)), np.full(n_thin, t)])
    theta = rng.uniform(0, np.pi, n_thin // 4)
    rim = np.column_stack([1 + 0.5 * t * np.sin(theta), rng.uniform(0, 1, len(theta)),
                           0.5 * t - 0.5 * t * np.cos(theta)])  # fmt: skip
    rim_side = (theta > np.pi / 2).astype(int)
    r = np.sqrt(rng.uniform(0.08**2, 0.14**2, 300))
    phi = rng.uniform(0, 2 * np.pi, len(r))
    ring = np.column_stack([0.35 + r * np.cos(phi), 0.5 + r * np.sin(phi), np.full(len(r), 2 * t)])
    pts = np.vstack([a, b, rim, ring])
    side = np.concatenate([np.zeros(len(a)), np.ones(len(b)), rim_side, np.full(len(ring), 2)])
    pts = pts + rng.normal(0.0, 0.1 * t, pts.shape)
    return pts, side.astype(int)


@pytest.mark.slow
def test_a_two_sided_wall_with_uneven_sides_a_foot_ring_and_a_rim():
    rng = np.random.default_rng(SEED)
    pts, side = _wall(rng)
    est = _auto(pts)
    ok = est.success_
    assert ok.mean() > 0.9
    ns = est.n_sheets_[ok]
    assert np.mean(ns == 2) > 0.8 and ns.max() <= 3
    # A third sheet only at the foot ring.
    third = est.references_[ok][ns == 3]
    if len(third):
        assert np.max(np.linalg.norm(third[:, :2] - [0.35, 0.5], axis=1)) < 0.35
    # The wall's points on the right side (labels match the sides up to the order of sheets).
    wall = side < 2
    lab = est.labels_[wall]
    truth = side[wall]
    right = max(np.mean(lab == truth), np.mean(lab == 1 - truth))
    assert right >= 0.97, right


@pytest.mark.slow
def test_sheets_keep_their_index_and_position_across_a_local_third_layer():
    # A plane pair z = 0 and z = t with a local layer between them, z = t / 2 over a disc: the
    # references whose balls see the disc have 3 sheets. Sheets 0 and 1 are the two sides on
    # both sides of that region (matched by position along the normal), the layer is sheet 2;
    # sorting each reference's targets along its normal would make the layer sheet 1 there.
    rng = np.random.default_rng(SEED + 1)
    t, n = 0.04, 2000
    a = np.column_stack([rng.uniform(0, 1, (n, 2)), np.zeros(n)])
    b = np.column_stack([rng.uniform(0, 1, (n, 2)), np.full(n, t)])
    r = 0.2 * np.sqrt(rng.uniform(0, 1, 600))
    phi = rng.uniform(0, 2 * np.pi, len(r))
    mid = np.column_stack([0.5 + r * np.cos(phi), 0.5 + r * np.sin(phi), np.full(len(r), t / 2)])
    pts = np.vstack([a, b, mid]) + rng.normal(0.0, 0.05 * t, (2 * n + len(r), 3))
    side = np.repeat([0, 1, 2], [n, n, len(r)])
    est = _auto(pts)
    ok = est.success_
    ns = est.n_sheets_
    assert set(ns[ok].tolist()) == {2, 3}
    z = est.targets_[..., 2]
    # The normals' common sign is the estimator's choice: sheet 0 is one side everywhere.
    low, high = (0.0, t) if np.nanmedian(z[ok, 0]) < t / 2 else (t, 0.0)
    for s in (2, 3):
        rows = ok & (ns == s)
        assert np.all(np.abs(z[rows, 0] - low) < 0.25 * t), s
        assert np.all(np.abs(z[rows, 1] - high) < 0.25 * t), s
    three = ok & (ns == 3)
    assert np.all(np.abs(z[three, 2] - t / 2) < 0.25 * t)
    assert np.isnan(z[ok & (ns == 2), 2]).all()
    # Labels follow: the sides keep their sheet, the layer is sheet 2.
    want = np.where(side == 2, 2, np.where(side == 0, 0, 1) if low == 0.0 else 1 - side)
    assert np.mean(est.labels_ == want) > 0.97
