"""Automatic model selection (``MMCSA("auto")``, :mod:`mmcsa_sym.selection`) on known truth.

The end-to-end cases are the ones of issue 7 on small seeded clouds with explicit reference
points; each must be chosen correctly at >= 95 % of its reference points. Their accuracy on
larger clouds and several seeds is in ``reports/selection/README.md``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SEED
from scipy.optimize import brentq

from mmcsa_sym import MMCSA
from mmcsa_sym.bench import datasets
from mmcsa_sym.bench.metrics import sheet_distances
from mmcsa_sym.errors import InputError
from mmcsa_sym.selection import (
    auto_candidates,
    candidate_models,
    check_selection,
    choose,
    level_scores,
    mixture_bic,
    n_free_parameters,
    plausible_candidates,
    pool_scores,
    screening_subset,
)

REQUIRED = 0.95  # issue 7: each case right at >= 95 % of its reference points


# ----------------------------------------------------------------------------- candidates
def test_default_surface_candidates():
    names = [c.name for c in candidate_models("surface")]
    assert names == [
        "1-plane",
        "1-paraboloid",
        "2-planes",
        "1-paraboloid+1-plane",
        "2-paraboloids",
        "3-planes",
        "1-paraboloid+2-planes",
        "3-paraboloids",
        "4-planes",
        "1-paraboloid+3-planes",
        "4-paraboloids",
    ]
    mixed = candidate_models("surface")[3]
    assert [c.family for c in mixed.components] == ["paraboloid", "plane"]
    assert mixed.components[0].anchored and not mixed.components[1].anchored


def test_curve_candidates_options():
    specs = candidate_models("curve", s_max=3, mixed=False)
    assert [c.name for c in specs] == [
        "1-line", "1-parabola", "2-lines", "2-parabolas", "3-lines", "3-parabolas",
    ]
    assert all(c.kind == "curve" for c in specs)
    only = candidate_models("curve", s_max=2, families=["parabola"])
    assert [c.name for c in only] == ["1-parabola", "2-parabolas"]  # mixed needs both families


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"kind": "volume"}, "kind"),
        ({"kind": "surface", "s_max": 0}, "s_max"),
        ({"kind": "surface", "families": ["line"]}, "'line' is not a surface family"),
        ({"kind": "curve", "families": []}, "at least one family"),
    ],
)
def test_candidate_models_bad_input(kwargs, words):
    with pytest.raises(InputError, match=words):
        candidate_models(**kwargs)


def test_free_parameters():
    # (decision variables - 1 for n.n = 1) + s free mixing weights (s sheets and the
    # background sum to 1) + sigma
    by_name = {c.name: n_free_parameters(c) for c in candidate_models("surface")}
    assert by_name["1-plane"] == 3 + 1 - 1 + 1 + 1  # n, xi
    assert by_name["1-paraboloid"] == 3 + 1 + 3 - 1 + 1 + 1  # anchored: curvatures only
    assert by_name["2-planes"] == 3 + 1 + 3 - 1 + 2 + 1
    assert by_name["2-paraboloids"] == 3 + 1 + 3 + 6 - 1 + 2 + 1
    curves = {c.name: n_free_parameters(c) for c in candidate_models("curve")}
    assert curves["1-line"] == 2 + 1 - 1 + 1 + 1
    assert curves["4-parabolas"] == 2 + 1 + 1 + 3 * 3 - 1 + 4 + 1


def test_auto_candidates_follow_the_dimension():
    assert {c.kind for c in auto_candidates(2)} == {"curve"}
    assert {c.kind for c in auto_candidates(3)} == {"surface"}
    assert {c.kind for c in auto_candidates(3, {"kind": "curve"})} == {"curve"}  # space curves
    with pytest.raises(InputError, match="3-D points"):
        auto_candidates(2, {"kind": "surface"})


@pytest.mark.parametrize(
    ("options", "key"),
    [
        ({"smax": 3}, "unknown key 'smax'"),
        ({"s_max": 1.5}, "s_max"),
        ({"families": "plane"}, "families"),
        ({"mixed": 1}, "mixed"),
        ({"score_weights": "gauss"}, "score_weights"),
        ({"n_pool": 0}, "n_pool"),
        ({"bandwidth": -1.0}, "bandwidth"),
        ({"screen": -1.0}, "screen"),
        ({"screen": True}, "screen"),
    ],
)
def test_check_selection_names_the_key(options, key):
    with pytest.raises(InputError, match=key):
        check_selection(options)


def test_estimator_validates_selection(rng):
    pts = rng.normal(size=(50, 3))
    with pytest.raises(InputError, match="selection"):
        MMCSA("two-planes", selection={"s_max": 2}).fit(pts)
    with pytest.raises(InputError, match="unknown key"):
        MMCSA("auto", selection={"sheets": 2}).fit(pts)
    with pytest.raises(InputError, match="surface family"):
        MMCSA("auto", selection={"families": ["line"]}).fit(pts)


# ----------------------------------------------------------------------------- criterion
# Residuals are in units of the neighbourhood radius: noise of a few per cent of it.
NOISE = 0.02


def test_mixture_rejects_a_split_noise_band_that_nearest_sheet_residuals_accept(rng):
    # One Gaussian band, and the two "sheets" a hard-assignment fit puts at its half means.
    x = NOISE * rng.normal(size=2000)
    half_mean = NOISE * np.sqrt(2 / np.pi)
    one = mixture_bic(x[:, None], np.ones_like(x), n_params=5)
    two_r = np.column_stack([x - half_mean, x + half_mean])
    two = mixture_bic(two_r, np.ones_like(x), n_params=9)
    # Distance to the nearest sheet: the split looks much better (variance 1 - 2/pi) ...
    assert np.mean(np.min(two_r**2, axis=1)) < 0.45 * np.mean(x**2)
    # ... the mixture likelihood does not, and the penalty settles it.
    assert one.bic < two.bic
    assert one.sigma == pytest.approx(NOISE, rel=0.05)
    assert one.background < 0.01


def test_mixture_accepts_two_separated_sheets(rng):
    # Two sheets 4.4 sigma apart (the paper's offset at 22.5 % noise), equal shares.
    side = rng.integers(0, 2, size=600)
    x = NOISE * (rng.normal(size=600) + np.where(side == 1, 2.2, -2.2))
    one = mixture_bic((x - x.mean())[:, None], np.ones_like(x), n_params=5)
    two = mixture_bic(
        np.column_stack([x + 2.2 * NOISE, x - 2.2 * NOISE]), np.ones_like(x), n_params=9
    )
    assert two.bic < one.bic - 100
    assert two.pi == pytest.approx([0.5, 0.5], abs=0.05)
    assert two.sigma == pytest.approx(NOISE, rel=0.1)
    assert not two.degenerate


def _plain_em(r2, w, s, n_iter=20000, tol=1e-14):
    """EM of one row without acceleration, to near machine precision (the reference)."""
    from mmcsa_sym.selection import BACKGROUND

    nearest = np.sqrt(r2.min(axis=1))
    var = max((1.4826 * np.median(nearest)) ** 2, 1e-10)
    pi = np.r_[np.full(s, 0.99 / s), 0.01]
    old = -np.inf
    for _ in range(n_iter):
        logp = np.c_[-0.5 * r2 / var - 0.5 * np.log(2 * np.pi * var),
                     np.full(len(r2), np.log(BACKGROUND))] + np.log(pi)
        top = logp.max(axis=1, keepdims=True)
        dens = np.exp(logp - top)
        loglik = w @ (top[:, 0] + np.log(dens.sum(axis=1)))
        resp = dens / dens.sum(axis=1, keepdims=True)
        pi = w @ resp
        var = (w @ np.sum(resp[:, :s] * r2, axis=1)) / pi[:s].sum()
        if abs(loglik - old) <= tol:
            break
        old = loglik
    return pi, var


@pytest.mark.parametrize("gap", [1.0, 2.0, 4.4])
def test_accelerated_em_reaches_the_fixed_point_of_plain_em(gap):
    # Sheets 1-4.4 sigma apart: at 1 sigma they overlap and plain EM crawls (a linear rate near
    # 1), which is what the acceleration is for. Every row must end where plain EM does.
    from mmcsa_sym.selection import _em

    rng = np.random.default_rng(SEED)
    m, k, s = 6, 400, 2
    R2 = np.empty((m, k, s))
    for i in range(m):
        side = rng.integers(0, 2, size=k)
        x = NOISE * (rng.normal(size=k) + np.where(side == 1, gap / 2, -gap / 2))
        x[: 10 * i] = rng.uniform(-0.5, 0.5, size=10 * i)  # some rows with strays
        R2[i] = np.column_stack([x + gap / 2 * NOISE, x - gap / 2 * NOISE]) ** 2
    W = np.full((m, k), 1.0 / k)
    pi, var = _em(R2, W, n_iter=3000, tol=1e-13, sigma_floor=1e-5)
    for i in range(m):
        want_pi, want_var = _plain_em(R2[i], W[i], s)
        np.testing.assert_allclose(pi[i], want_pi, atol=1e-6)
        assert var[i] == pytest.approx(want_var, rel=1e-6)


def test_mixture_background_takes_stray_points(rng):
    # 5 % of the points far from the sheet (the cut ends of other sheets, strays): they go to
    # the background instead of inflating sigma past the sheet spacing.
    x = NOISE * rng.normal(size=1000)
    x[:50] = rng.uniform(-0.8, 0.8, size=50)
    fit = mixture_bic(x[:, None], np.ones_like(x), n_params=5)
    assert fit.sigma == pytest.approx(NOISE, rel=0.1)
    assert fit.background == pytest.approx(0.05, abs=0.02)


def test_mixture_effective_sample_size(rng):
    r = NOISE * rng.normal(size=(400, 1))
    assert mixture_bic(r, np.ones(400), 5).n_eff == pytest.approx(400)
    w = np.r_[np.ones(200), np.zeros(200)]
    assert mixture_bic(r, w, 5).n_eff == pytest.approx(200)
    w = rng.uniform(0.1, 1.0, 400)
    assert mixture_bic(r, w, 5).n_eff == pytest.approx(w.sum() ** 2 / np.sum(w**2))


def test_mixture_flags_degenerate_fits(rng):
    x = NOISE * rng.normal(size=500)
    coincide = mixture_bic(np.column_stack([x, x - 0.3 * NOISE]), np.ones(500), 9)
    assert "coincide" in coincide.degenerate
    far = mixture_bic(np.column_stack([x, x - 40 * NOISE]), np.ones(500), 9)  # holds no point
    assert "holds" in far.degenerate
    assert not mixture_bic(x[:, None], np.ones(500), 5).degenerate


def test_batched_mode_counts_are_those_of_n_modes(rng):
    from mmcsa_sym.selection import _n_modes_batch, n_modes

    h = rng.normal(size=(600, 3))
    h[:100, 1] = h[:100, 0]  # coinciding sheets: repeated grid values
    h[100:200] = np.round(h[100:200], 1)
    pi = rng.uniform(0.05, 1.0, (600, 3))
    sigma = rng.uniform(0.05, 2.0, 600)
    want = [n_modes(a, b, c) for a, b, c in zip(h, pi, sigma, strict=True)]
    np.testing.assert_array_equal(_n_modes_batch(h, pi, sigma), want)
    assert len(set(want)) >= 3


def test_mixture_clean_data_compare_by_parameter_count():
    # Exact fits (residual 0): sigma is floored, so the smaller model wins on its penalty.
    r = np.zeros((300, 1))
    a = mixture_bic(r, np.ones(300), 5)
    b = mixture_bic(r, np.ones(300), 8)
    assert np.isfinite(a.bic) and a.bic < b.bic
    assert b.bic - a.bic == pytest.approx(3 * np.log(300))


# ----------------------------------------------------------------------------- pooling
def test_pooling_removes_an_isolated_flip_but_keeps_a_region():
    refs = np.column_stack([np.arange(30.0), np.zeros(30)])
    scores = np.zeros((30, 2))
    scores[:, 1] = 5.0  # candidate 0 is better by 5 everywhere ...
    scores[7, 1] = -2.0  # ... except a weak flip at one point
    scores[20:, 1] = -30.0  # and a region where candidate 1 is clearly better
    everywhere = np.ones((30, 2), dtype=bool)
    raw = choose(pool_scores(refs, scores, n_pool=1), everywhere)
    assert raw[7] == 1
    chosen = choose(pool_scores(refs, scores), everywhere)
    assert chosen[7] == 0
    assert np.all(chosen[:19] == 0) and np.all(chosen[21:] == 1)


def test_pooling_ignores_unsolved_candidates():
    refs = np.column_stack([np.arange(5.0), np.zeros(5)])
    scores = np.array([[0.0, 1.0], [0.0, np.inf], [0.0, 1.0], [np.inf, np.inf], [0.0, 1.0]])
    pooled = pool_scores(refs, scores, n_pool=3)
    assert np.all(np.isfinite(pooled))  # every candidate solved at some pooled neighbour
    assert np.all(pooled[:, 1] > pooled[:, 0])
    alone = pool_scores(refs, scores, n_pool=1)
    assert np.isinf(alone[1, 1]) and np.isinf(alone[3]).all()


def test_choose_skips_ineligible_candidates():
    pooled = np.array([[3.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    eligible = np.array([[True, False, True], [True, True, True]])
    assert choose(pooled, eligible).tolist() == [2, 0]  # tie -> the simpler candidate


def test_choose_decides_the_number_of_sheets_first():
    # Candidates: s = 1, then three with s = 2. The pooled family scores are split, and the
    # best family (2) is not eligible here; the level decides s = 2, then the best eligible.
    levels = np.array([1, 2, 2, 2])
    bic = np.array([[10.0, 12.0, 0.0, 11.0]])
    pooled_levels = pool_scores(np.zeros((1, 3)), level_scores(bic, levels), n_pool=1)
    assert pooled_levels.tolist() == [[10.0, 0.0]]
    pooled = np.array([[10.0, 12.0, 0.0, 11.0]])
    eligible = np.array([[True, True, False, True]])
    assert choose(pooled, eligible, levels, pooled_levels).tolist() == [3]
    nothing = np.zeros((1, 4), dtype=bool)  # a failure: the best pooled candidate anyway
    assert choose(pooled, nothing, levels, pooled_levels).tolist() == [2]


def test_sheet_identities_sort_each_row_and_keep_the_base_indices():
    # Base: two sheets (the most frequent s). A row with three keeps the base sheets' indices
    # by position (z = 0 and 1 -> 0 and 1) and its extra sheet (z = 0.5) becomes sheet 2; a row
    # with one sheet near z = 1 continues sheet 1.
    from mmcsa_sym.sheets import sheet_identities

    refs = np.array([[0, 0, 0.5], [1, 0, 0.5], [0, 1, 0.5], [1, 1, 0.5], [0.5, 0.5, 0.5]])
    normals = np.tile([0.0, 0.0, 1.0], (5, 1))
    targets = np.full((5, 3, 3), np.nan)
    for i in range(3):
        targets[i, :2] = [refs[i] + [0, 0, 0.5], refs[i] - [0, 0, 0.5]]
    targets[3] = [refs[3] + [0, 0, 0.5], refs[3], refs[3] - [0, 0, 0.5]]
    targets[4, 0] = refs[4] + [0, 0, 0.45]
    out = sheet_identities(refs, normals, targets, np.array([2, 2, 2, 3, 1]))
    assert out.shape == (5, 3, 3)
    assert out[0, :2, 2].tolist() == [0.0, 1.0] and np.isnan(out[0, 2]).all()
    assert out[3, :, 2].tolist() == [0.0, 1.0, 0.5]
    assert np.isnan(out[4, [0, 2]]).all() and out[4, 1, 2] == pytest.approx(0.95)
    # Every s_i equal: order_sheets, bit for bit.
    from mmcsa_sym.sheets import order_sheets

    same = targets[:3, :2]
    np.testing.assert_array_equal(
        sheet_identities(refs[:3], normals[:3], same, np.array([2, 2, 2])),
        order_sheets(same, normals[:3])[0],
    )


# ----------------------------------------------------------------------------- screening
def _spacing(refs) -> float:
    from scipy.spatial import cKDTree

    return float(np.median(cKDTree(refs).query(refs, k=2)[0][:, 1]))


def test_screening_subset_is_a_poisson_disk_cover(rng):
    from scipy.spatial import cKDTree

    refs = np.column_stack([rng.uniform(0, 10, (400, 2)), 0.05 * rng.normal(size=400)])
    keep = screening_subset(refs, 2.5)
    h = 2.5 * _spacing(refs)
    sub = refs[keep]
    assert 0.05 < keep.mean() < 0.5
    # No two kept points closer than the spacing, every point within it of a kept one.
    assert cKDTree(sub).query(sub, k=2)[0][:, 1].min() >= h * (1 - 1e-9)
    assert cKDTree(sub).query(refs)[0].max() < h
    # The same subset for any order of the points and after a rigid motion.
    perm = rng.permutation(len(refs))
    assert np.array_equal(screening_subset(refs[perm], 2.5), keep[perm])
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    assert np.array_equal(screening_subset(refs @ q.T + [3.0, -1.0, 2.0], 2.5), keep)
    # Spacing <= 1 keeps everything; so does a single point.
    assert screening_subset(refs, 1.0).all() and screening_subset(refs[:1], 2.5).all()


def _solutions(bic, degenerate=None):
    from mmcsa_sym.selection import CandidateSolutions

    bic = np.asarray(bic, dtype=float)
    sol = CandidateSolutions.empty(len(bic), bic.shape[1], 1, 3)
    sol.bic[:] = bic
    sol.success[:] = np.isfinite(bic)
    if degenerate is not None:
        sol.degenerate[:] = degenerate
    return sol


def test_plausible_candidates_are_those_within_the_evidence_margin():
    coarse = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0]])
    levels = np.array([1, 1, 2, 2])
    bic = [
        [0.0, 9.0, 11.0, np.inf],  # 1 is within 10 of the best, 2 is not, 3 failed
        [5.0, 0.0, 40.0, 30.0],
        [np.inf] * 4,  # nothing eligible: a fine neighbour tries everything
        [0.0, -20.0, 50.0, 60.0],  # 1 is best but degenerate: 0 is the best eligible
    ]
    degenerate = np.zeros((4, 4), dtype=bool)
    degenerate[3, 1] = True
    sol = _solutions(bic, degenerate)
    fine = np.array([[1.0, 0, 0], [9.0, 0, 0], [21.0, 0, 0], [31.0, 0, 0]])
    one = plausible_candidates(coarse, sol, fine, levels, n_nearest=1)
    assert one.tolist() == [
        [True, True, False, False],
        [True, True, False, False],
        [True, True, True, True],
        [True, False, False, False],
    ]
    # With the two nearest coarse points: the union of theirs; they agree on s = 1.
    two = plausible_candidates(coarse, sol, fine[:1], levels, n_nearest=2)
    assert two.tolist() == [[True, True, False, False]]
    assert plausible_candidates(coarse[:0], _solutions(np.zeros((0, 4))), fine, levels).all()


def test_screened_points_that_disagree_on_s_give_every_level_between():
    coarse = np.array([[0.0, 0, 0], [10, 0, 0]])
    levels = np.array([1, 2, 2, 3, 3])
    bic = [
        [0.0, 50.0, 50.0, 50.0, 50.0],  # best: s = 1
        [50.0, 50.0, 50.0, 0.0, 50.0],  # best: s = 3
    ]
    fine = np.array([[5.0, 0, 0], [-5.0, 0, 0]])
    out = plausible_candidates(coarse, _solutions(bic), fine, levels, n_nearest=2)
    # Levels 1..3 between them: everything here (no candidate outside that range).
    assert out.all()
    levels = np.array([1, 2, 2, 3, 4])
    bic = [[0.0, 50.0, 50.0, 50.0, 50.0], [50.0, 50.0, 0.0, 50.0, 50.0]]  # s = 1 and s = 2
    out = plausible_candidates(coarse, _solutions(bic), fine, levels, n_nearest=2)
    assert out.tolist() == [[True, True, True, False, False]] * 2
    # Families that disagree within one level do not widen the set.
    bic = [[50.0, 0.0, 50.0, 50.0, 50.0], [50.0, 50.0, 0.0, 50.0, 50.0]]
    out = plausible_candidates(coarse, _solutions(bic), fine, levels, n_nearest=2)
    assert out.tolist() == [[False, True, True, False, False]] * 2


def test_screening_solves_fewer_candidates_and_chooses_as_solving_all():
    # A noisy plane pair: every candidate solved at every point, and screened. The screened
    # points (the Poisson-disk subset) solve all 11; the others only what their nearest
    # screened points found plausible.
    ds = datasets.plane_pair(n=3000, noise_fraction=0.225, grid=8, seed=SEED + 9)
    full = _fit(ds, ds.references, selection={"screen": 0}, fit_sheets=False)
    screened = _fit(ds, ds.references, fit_sheets=False)
    sol = screened.selection_.solutions
    out = np.array([[m == "screened out" for m in row] for row in sol.messages])
    coarse = screening_subset(ds.references, 2.5)
    assert not out[coarse].any()
    assert out[~coarse].mean() > 0.5
    assert np.all(np.isinf(sol.bic[out]))
    assert screened.models_ == full.models_
    np.testing.assert_array_equal(screened.targets_, full.targets_)
    np.testing.assert_array_equal(screened.labels_, full.labels_)
    # Where a candidate was solved, it is the solve of the exhaustive run (the mixture EM runs
    # over a different batch of balls: equal to rounding).
    np.testing.assert_allclose(sol.bic[~out], full.selection_.solutions.bic[~out], rtol=1e-12)
    assert screened.selection_.options["screen"] == 2.5


# ----------------------------------------------------------------------------- end to end
def _fit(ds, refs, **kwargs) -> MMCSA:
    return MMCSA("auto", **kwargs).fit(ds.points, refs)


def _share(mask) -> float:
    return float(np.mean(mask))


def test_single_noisy_sheet_is_one_sheet():
    ds = datasets.single_sheet(n=2000, grid=5, seed=SEED)  # noise 0.0045, curved sheet
    est = _fit(ds, ds.references)
    assert _share(est.n_sheets_ == 1) >= REQUIRED
    one = est.success_ & (est.n_sheets_ == 1)
    assert np.max(ds.distance(est.targets_[one, 0], 0)) < 2 * ds.noise


def test_noisy_plane_pair_is_two_planes():
    ds = datasets.plane_pair(n=2000, noise_fraction=0.225, grid=5, seed=SEED + 1)
    est = _fit(ds, ds.references)
    assert _share(np.array(est.models_) == "2-planes") >= REQUIRED
    assert est.spec_.name == "2-planes"
    summary = est.summary()
    assert summary["selection"]["global"] == "2-planes"
    assert summary["model"]["auto"] is True
    names = {c.name for c in est.selection_.candidates}
    assert {r["model"] for r in summary["references"]} <= names


def test_sphere_pair_is_two_paraboloids():
    # Concentric spheres of radius 0.3 and 0.32, 22.5 % noise: over a neighbourhood of radius
    # ~0.085 a plane leaves a bias of ~0.8 noise std, which 150+ points resolve. (The paper's
    # cap of radius 0.9 bends 9 times less: a plane model is right there, see the report.)
    ds = datasets.sphere_shell(
        n=4000, radius=0.3, noise_fraction=0.225, n_references=25, seed=SEED + 2
    )
    est = _fit(ds, ds.references)
    assert _share(np.array(est.models_) == "2-paraboloids") >= REQUIRED


def test_three_stacked_layers_are_three_sheets():
    ds = datasets.three_layers(n=2000, grid=5, seed=SEED + 3)
    est = _fit(ds, ds.references)
    assert _share(est.n_sheets_ == 3) >= REQUIRED
    ok = est.success_ & (est.n_sheets_ == 3)
    # Each sheet on one true layer (sheets are matched to layers as sets: the orientation of a
    # bowl's normals is the estimator's choice).
    dist = sheet_distances(est.targets_[ok][:, :3], ds)
    assert np.all(np.median(dist, axis=0) < ds.noise)


def test_four_parabolas_are_four_curves():
    ds = datasets.four_curves(n=400, n_references=24, seed=SEED + 4)
    est = _fit(ds, ds.references)
    assert est.spec_.kind == "curve"
    assert est.spec_.s == 4
    # The balls (radius 2.5 x the slab of all four curves, ~0.46) of the last two references
    # at each end reach past the curves' staggered ends by more than half their radius. There
    # every candidate fits badly (mixture sigma ~2x the noise) and the choice is not reliable:
    # over 8 seeds 7 % of all references, all of them end references, get 2 or 3 sheets, with
    # the 3-D or the tangential weights of the refit alike. The interior ones are held to the
    # rule of every case.
    ends = []
    for x in (-1.0, 1.0):
        n = np.array([x, 1.0]) / np.hypot(x, 1.0)  # left unit normal of y = -x^2/2
        ends.append(np.array([x, -0.5 * x * x]) + ds.geometry.center * n)
    reach = np.min([np.linalg.norm(ds.references - e, axis=1) for e in ends], axis=0)
    interior = reach > 0.5 * est.radius_
    assert interior.sum() >= 18
    assert _share(est.n_sheets_[interior] == 4) >= REQUIRED


def _first_crossing(f, level: float, lo: float, hi: float) -> float:
    return brentq(lambda x: f(x) - level, lo, hi)


def test_merging_wall_switches_from_two_sheets_to_one():
    # Low noise (10 % of the gap at the open end) so that the wall is resolved over a long
    # stretch; the gap closes tangentially (quintic smoothstep) and is zero from x = 0.2 on.
    ds = datasets.merging_wall(n=2000, noise_fraction=0.1, seed=SEED + 5)
    xs = np.linspace(-0.45, 0.45, 19)
    rows = (-0.2, 0.2)
    xy = np.array([(x, y) for y in rows for x in xs])
    refs = np.column_stack([xy, ds.geometry.middle.f(xy[:, 0], xy[:, 1])])
    est = _fit(ds, refs)

    sigma = ds.noise
    gap = lambda x: 2.0 * float(ds.geometry.middle.f(np.array([x]), np.array([0.0]))[0])  # noqa: E731
    # Two sheets are visible where the gap clearly exceeds 2 sigma (below it a two-Gaussian
    # mixture is unimodal); between 2 and 3 sigma either answer is right.
    x3 = _first_crossing(gap, 3 * sigma, -0.5, 0.2)
    x2 = _first_crossing(gap, 2 * sigma, -0.5, 0.2)
    gaps = np.array([gap(x) for x in xy[:, 0]])
    decided = (gaps > 3 * sigma) | (gaps < 2 * sigma)
    expected = np.where(gaps > 3 * sigma, 2, 1)
    assert _share(est.n_sheets_[decided] == expected[decided]) >= REQUIRED

    # A local model at x sees the wall over [x - R, x + R] (R the neighbourhood radius): that
    # is the resolution in x of the switch.
    tolerance = float(np.median(est.radius_))
    for r in range(len(rows)):
        s = est.n_sheets_[r * len(xs):(r + 1) * len(xs)]
        # s = 2, then s = 1: one switch, no flicker.
        assert s[0] == 2 and s[-1] == 1 and np.all(np.diff(s) <= 0)
        last_two = np.flatnonzero(s == 2).max()
        switch = 0.5 * (xs[last_two] + xs[last_two + 1])
        assert x3 - tolerance <= switch <= x2 + tolerance
        assert switch < ds.params["x_merge"]

    # Where s = 1 the merged sheet is sheet 0 and sheet 1 is absent.
    one = (est.n_sheets_ == 1) & est.success_
    assert np.isnan(est.targets_[one, 1]).all()
    assert np.max(ds.distance(est.targets_[one, 0], 0)) < 3 * sigma
    two = (est.n_sheets_ == 2) & est.success_
    assert np.isfinite(est.targets_[two]).all()


def test_auto_gives_the_fixed_models_targets():
    # With the same neighbourhoods (the largest candidate is two planes, as for the fixed
    # model), the chosen candidate's solution is the fixed-model solution, bit for bit.
    ds = datasets.plane_pair(n=1500, noise_fraction=0.225, grid=4, seed=SEED + 6)
    auto = _fit(ds, ds.references, selection={"s_max": 2, "families": ["plane"]})
    # Candidates are solved by the fixed model's path and backend (the default, Newton).
    fixed = MMCSA("two-planes").fit(ds.points, ds.references)
    assert auto.models_ == ["2-planes"] * len(ds.references)
    np.testing.assert_array_equal(auto.targets_, fixed.targets_)
    np.testing.assert_array_equal(auto.labels_, fixed.labels_)
    # With IPOPT for both, too.
    auto = _fit(ds, ds.references, selection={"s_max": 2, "families": ["plane"]},
                solver="ipopt")  # fmt: skip
    fixed = MMCSA("two-planes", solver="ipopt").fit(ds.points, ds.references)
    np.testing.assert_array_equal(auto.targets_, fixed.targets_)


def test_cli_auto_writes_model_column_and_choices(tmp_path):
    from mmcsa_sym.cli import main

    # 6 x 6 references: a two-sheet region of at least n_pool = 9 of them (the support rule)
    # fits in the open half of the wall; with 4 x 4 it holds at most 8.
    ds = datasets.merging_wall(n=1200, noise_fraction=0.1, grid=6, seed=SEED + 7)
    inp, refs = tmp_path / "wall.xyz", tmp_path / "refs.xyz"
    np.savetxt(inp, ds.points)
    np.savetxt(refs, ds.references)
    out = tmp_path / "out"
    argv = ["fit", str(inp), "--model", "auto", "--s-max", "2", "--families", "plane",
            "--references", str(refs), "--out", str(out), "--quiet", "--no-preview"]
    assert main(argv) == 0
    lines = (out / "targets.csv").read_text().splitlines()
    assert lines[0] == "reference,sheet,x,y,z,success,thickness,std,model"
    models = [line.rsplit(",", 1)[1] for line in lines[1:]]
    assert set(models) <= {"1-plane", "2-planes"} and len(models) == 2 * len(ds.references)
    summary = json.loads((out / "summary.json").read_text())
    per_ref = [r["model"] for r in summary["references"]]
    assert models[::2] == per_ref
    counts = summary["selection"]["counts"]
    assert summary["selection"]["global"] == max(counts, key=counts.get)
    assert main(["fit", str(inp), "--model", "two-planes", "--s-max", "2",
                 "--out", str(tmp_path / "x")]) == 2


def test_auto_does_not_depend_on_the_number_of_workers():
    ds = datasets.merging_wall(n=1200, noise_fraction=0.1, grid=4, seed=SEED + 8)
    opts = {"s_max": 2, "families": ["plane"]}
    one = _fit(ds, ds.references, selection=opts)
    two = _fit(ds, ds.references, selection=opts, n_jobs=2)
    assert one.models_ == two.models_
    np.testing.assert_array_equal(one.targets_, two.targets_)
    np.testing.assert_array_equal(one.selection_.pooled, two.selection_.pooled)
