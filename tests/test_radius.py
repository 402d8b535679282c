"""The adaptive neighbourhood radius (issue 14): the least-MSE rule, Lepski's ICI rule, and
radius= in the fit."""

from __future__ import annotations

import numpy as np
import pytest

from mmcsa_sym import MMCSA
from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.bench.reproduce.experiments import score
from mmcsa_sym.errors import InputError
from mmcsa_sym.jets import _monomial_degrees, _n_features, jet_features
from mmcsa_sym.radius import (
    ICI_ALPHA,
    RADIUS_STEPS,
    bias_order,
    false_stop_rate,
    ici_choice,
    ici_gamma,
    mse_choice,
)

GAMMA = ici_gamma(tuple(RADIUS_STEPS), 2)


def _estimates(bias_from: int | None, seed: int = 0, m: int = 400, K: int = 9):
    """Heights at K radii: noise σ_k halving every two steps, plus a bias that starts at
    ``bias_from`` and grows as r² (4 σ_k one step after it starts)."""
    rng = np.random.default_rng(seed)
    r = RADIUS_STEPS[:K]
    se = 0.01 / r  # se ∝ 1/r (points ∝ r²)
    bias = np.zeros(K)
    if bias_from is not None:
        grow = np.maximum(r**2 - r[bias_from] ** 2, 0.0)
        bias = 4 * se[bias_from + 1] * grow / grow[bias_from + 1]
    # Nested balls: the noise of a larger ball is mostly that of the smaller one's points.
    z = rng.normal(size=(m, 1, 2)) * se[None, -1:, None]
    h = bias[None, :, None] + z + rng.normal(size=(m, K, 2)) * np.sqrt(
        np.maximum(se**2 - se[-1] ** 2, 0.0))[None, :, None]
    return h, np.broadcast_to(se[None, :, None], h.shape).copy()


def test_ici_grows_to_the_largest_radius_without_bias():
    h, se = _estimates(None)
    choice = ici_choice(h, se, GAMMA)
    # Γ is calibrated so that noise alone stops at most ICI_ALPHA early (here on other draws).
    assert np.mean(choice < 8) < 2 * ICI_ALPHA
    assert 2.2 < GAMMA < 2.8


@pytest.mark.parametrize("start", [2, 4, 6])
def test_ici_stops_where_the_bias_exceeds_the_noise(start):
    h, se = _estimates(start)
    choice = ici_choice(h, se, GAMMA)
    # The bias is 4 σ one step after it starts: the choice is at most that step ...
    assert np.mean(choice <= start + 1) > 0.97
    # ... and noise alone stops few before the bias starts.
    assert np.mean(choice >= start - 1) > 0.9


def test_ici_ignores_undetermined_radii_and_never_chooses_below_the_first_determined():
    h, se = _estimates(None, m=50)
    h[:, :3, 0] = np.nan  # sheet 0 undetermined at the three smallest radii
    h[:, 0, 1] = np.nan  # and sheet 1 at the smallest
    choice = ici_choice(h, se, GAMMA)
    assert np.all(choice >= 3)
    none = ici_choice(np.full((3, 4, 2), np.nan), np.full((3, 4, 2), np.nan), GAMMA)
    assert np.all(none == 3)  # nothing constrains: the largest radius


def test_ici_is_invariant_to_the_units():
    h, se = _estimates(4, seed=3)
    np.testing.assert_array_equal(ici_choice(h, se, GAMMA),
                                  ici_choice(1e3 * h - 7, 1e3 * se, GAMMA))


def test_the_calibrated_gamma_grows_with_what_is_compared():
    g = [ici_gamma(tuple(RADIUS_STEPS[:k]), s) for k, s in ((5, 1), (9, 1), (9, 2), (9, 4))]
    assert g == sorted(g) and g[0] < g[-1]
    assert ici_gamma(tuple(RADIUS_STEPS), 2) == GAMMA  # deterministic
    # Γ is the smallest grid value meeting the 5 % share; a value 0.05 below does not.
    assert false_stop_rate(tuple(RADIUS_STEPS), 2, GAMMA) <= ICI_ALPHA
    assert false_stop_rate(tuple(RADIUS_STEPS), 2, GAMMA - 0.05) > ICI_ALPHA


def _nested(seed: int = 0, m: int = 400, K: int = 9):
    """Bias-free estimates of nested balls as the least-MSE rule models them: the largest ball's
    noise, and each smaller ball's the next larger one's plus an independent part of variance
    s_k² − s_(k+1)², s_k ∝ 1/r_k."""
    rng = np.random.default_rng(seed)
    se = 0.01 / RADIUS_STEPS[:K]
    step = np.sqrt(np.maximum(se**2 - np.r_[se[1:], 0.0] ** 2, 0.0))
    h = np.cumsum((step[None, :, None] * rng.normal(size=(m, K, 2)))[:, ::-1], axis=1)[:, ::-1]
    return h, np.broadcast_to(se[None, :, None], h.shape).copy()


def _sagitta(beta: float, seed: int = 0, m: int = 400, K: int = 9, p: int = 2):
    """Nested estimates whose model error is β rᵖ from the first radius on, the radii and the
    oracle's choice (the least bias² + σ_k²)."""
    h, se = _nested(seed=seed, m=m, K=K)
    r = np.broadcast_to(RADIUS_STEPS[:K], (m, K)).copy()
    bias = beta * RADIUS_STEPS[:K] ** p
    oracle = int(np.argmin(2 * bias**2 + 2 * se[0, :, 0] ** 2))
    return h + bias[None, :, None], se, r, oracle


def test_the_least_mse_rule_grows_to_the_largest_radius_without_bias():
    h, se, r, oracle = _sagitta(0.0)
    choice, beta = mse_choice(h, se, r, 2)
    assert oracle == 8
    assert np.mean(choice >= 7) > 0.9
    assert np.all(np.isfinite(beta))


@pytest.mark.parametrize("beta", [0.004, 0.02, 0.08])
def test_the_least_mse_rule_finds_the_balance_of_bias_and_noise(beta):
    h, se, r, oracle = _sagitta(beta)
    assert 1 <= oracle <= 7  # an interior optimum, so that the test can fail both ways
    choice, est = mse_choice(h, se, r, 2)
    assert np.mean(np.abs(choice - oracle) <= 1) > 0.8
    assert abs(np.median(est) - beta) < 0.5 * beta
    # Pooled over neighbours that share the bias, β² is measured better and the choice with it.
    pool = np.arange(len(h)).reshape(-1, 8).repeat(8, axis=0)
    pooled, _ = mse_choice(h, se, r, 2, pool=pool)
    assert np.mean(np.abs(pooled - oracle) <= 1) > 0.95
    assert np.mean(pooled == oracle) > np.mean(choice == oracle)
    # The sign of β does not cancel in the pool (a saddle's sheets curve both ways).
    flip = np.where((np.arange(len(h)) % 2 == 0)[:, None, None], h, -h)
    signed, _ = mse_choice(flip, se, r, 2, pool=pool)
    np.testing.assert_array_equal(signed, pooled)


def test_the_least_mse_rule_is_invariant_to_units_and_skips_undetermined_radii():
    h, se, r, _ = _sagitta(0.08, seed=5)
    a, _ = mse_choice(h, se, r, 2)
    b, _ = mse_choice(1e3 * h - 7, 1e3 * se, r, 2)
    c, _ = mse_choice(h * 4, se * 4, r * 2, 2)  # radii doubled, heights and errors × 4 = 2²
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    h[:, :3, 0] = np.nan
    d, _ = mse_choice(h, se, r, 2)
    assert np.all(d >= 3)


def test_bias_order_and_cubic_jets():
    assert [bias_order(q) for q in (0, 1, 2, 3)] == [2, 2, 4, 4]
    rng = np.random.default_rng(0)
    for q in (1, 2):
        t = rng.normal(size=(40, q))
        with pytest.raises(ValueError, match="degree must be 0 to 3"):
            jet_features(t, 4)
        for deg in range(4):
            A = jet_features(t, deg)
            assert A.shape[1] == _n_features(q, deg) == len(_monomial_degrees(q, deg))
            # Every monomial up to deg once, so that a polynomial of that degree is fitted exactly.
            assert A.shape[1] == {1: deg + 1, 2: (deg + 1) * (deg + 2) // 2}[q]
            assert np.linalg.matrix_rank(A) == A.shape[1]
        y = 0.3 + t.sum(axis=1) ** 3
        coef = np.linalg.lstsq(jet_features(t, 3), y, rcond=None)[0]
        np.testing.assert_allclose(jet_features(t, 3) @ coef, y, atol=1e-10)
        np.testing.assert_allclose(coef[0], 0.3, atol=1e-10)


def test_adaptive_radius_grows_on_a_noisy_plane_pair_and_recovers_a_clean_one():
    noisy = plane_pair(n=6000, noise_fraction=0.225, grid=4, seed=2)
    fixed = MMCSA("two-planes", mesh=False, fit_sheets=False).fit(noisy.points,
                                                                  noisy.references)
    est = MMCSA("two-planes", mesh=False, fit_sheets=False, radius="adaptive").fit(
        noisy.points, noisy.references)
    assert est.success_.all()
    assert np.median(est.radius_) > 1.9 * np.median(fixed.radius_)
    err = lambda e: score(e.targets_, e.success_, [], noisy)["err"]  # noqa: E731
    assert err(est) < 0.8 * err(fixed)
    c = est.radius_choice_
    assert c.candidates.shape == (len(noisy.references), len(RADIUS_STEPS))
    np.testing.assert_allclose(est.radius_ / est.radius_choice_.candidates[
        np.arange(len(c.choice)), c.choice], est.radius_[0] / c.candidates[0, c.choice[0]])

    clean = plane_pair(n=3000, grid=3, seed=1)
    est = MMCSA("two-planes", mesh=False, fit_sheets=False, radius="adaptive").fit(
        clean.points, clean.references)
    assert est.success_.all()
    assert score(est.targets_, est.success_, [], clean)["err"] < 1e-9


def test_a_given_radius_is_used_where_the_ball_holds_enough_points():
    ds = plane_pair(n=4000, noise_fraction=0.1, grid=3, seed=4)
    est = MMCSA("two-planes", mesh=False, fit_sheets=False, radius=0.12).fit(ds.points,
                                                                            ds.references)
    np.testing.assert_allclose(est.radius_, 0.12)
    assert est.radius_choice_ is None


def test_an_adaptive_radius_needs_a_fixed_model():
    ds = plane_pair(n=500, seed=1)
    with pytest.raises(InputError, match=r"'radius' parameter.*model='auto'"):
        MMCSA("auto", radius="adaptive").fit(ds.points)


def test_candidate_balls_whose_solves_meet_nan_trial_points_print_nothing(capfd):
    # The small candidate balls of this sparse bent wall send refits to IPOPT whose line
    # search meets NaN trial points; CasADi printed a warning for each (96 lines here).
    from mmcsa_sym.bench import walls

    d, spacing = 0.02, 0.02 / 1.2
    n = int(2 * (2 * 0.15 + np.pi / 2 * 3 * d) * 0.3 / spacing**2)
    w = walls.bent_sheet(n=n, bend_radius=3 * d, flange=0.15, width=0.3, d=d, noise=0.2,
                         density=1.0, seed=1)
    est = MMCSA("two-paraboloids", mesh=False, fit_sheets=False, radius="adaptive").fit(w.points)
    assert est.success_.all()
    right = max(np.mean(est.labels_ == w.side), np.mean(est.labels_ == 1 - w.side))
    assert right > 0.97
    out, err = capfd.readouterr()
    assert "NaN detected" not in out + err


@pytest.mark.parametrize(("n", "most"), [(5000, 0.6), (1000, 1.02)])
def test_adaptive_radius_on_a_clean_sphere_pair_shrinks_the_sagitta_or_holds_if_sparse(n, most):
    # Two planes on the sphere of Table 1: the error is the planes' sagitta, ∝ r², so the
    # smallest balls that determine the model are best. At 1,000 points per sheet the first
    # pass's ball lacks the points of a sheet's jet at a third of the reference points; it
    # must stay a candidate, or those take a ball twice as wide (1.09e-3 against 8.45e-4).
    import dataclasses

    from mmcsa_sym.bench.datasets import DATASETS
    from mmcsa_sym.bench.reproduce.experiments import FULL, TABLE_EXPERIMENTS

    exp = next(e for e in TABLE_EXPERIMENTS if e.key == "fig11-sphere-clean")
    ds = DATASETS[exp.dataset](**exp.dataset_kwargs(dataclasses.replace(FULL, n_per_sheet=n), 0))
    err = {}
    for radius in (None, "adaptive"):
        est = MMCSA(exp.model, mesh=False, fit_sheets=False, radius=radius).fit(
            ds.points, ds.references)
        assert est.success_.all()
        err[radius] = score(est.targets_, est.success_, [], ds)["err"]
    assert err["adaptive"] < most * err[None]
