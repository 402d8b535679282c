"""The assignment refit and the sides' fits are unbiased on a noisy wall (weights of the
tangential distance), where the weights of the 3-D distance pull each side inward."""

from __future__ import annotations

import numpy as np
from conftest import SEED

from mmcsa_sym import MMCSA
from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.local.stage import solve_rows
from mmcsa_sym.neighbourhoods import padded_rho, padded_weights
from mmcsa_sym.spec import load_model
from mmcsa_sym.symbolic import build_model

D = 0.02
SIGMA = 0.225 * D


def _balls(rng, m=48, k=200):
    """m balls of k points of the planes z = ±D/2 (noise SIGMA), centred on z = 0."""
    xy = rng.uniform(-0.05, 0.05, (m, k, 2))
    side = rng.integers(0, 2, (m, k))
    z = np.where(side == 1, D / 2, -D / 2) + rng.normal(scale=SIGMA, size=(m, k))
    refs = np.zeros((m, 3))
    return refs, np.concatenate([xy, z[..., None]], axis=2)


def _sheet_heights(weight):
    rng = np.random.default_rng(SEED)
    refs, nbs = _balls(rng)
    count = np.full(len(refs), nbs.shape[1])
    rho = padded_rho(nbs, count)
    ws = padded_weights("gauss", nbs, refs, count, rho=rho)
    res = solve_rows(build_model(load_model("two-planes")), refs, nbs, ws, counts=count,
                     refine=3, weight=weight, rho=rho)  # fmt: skip
    assert res.success.all()
    z = np.sort(res.targets[:, :, 2], axis=1)
    return z.mean(axis=0), z.std(axis=0) / np.sqrt(len(z))


def test_the_refit_with_tangential_weights_is_unbiased():
    mean, se = _sheet_heights("gauss")
    # Each side within 4 standard errors (about 0.02 d) of the truth, and so is the gap.
    np.testing.assert_array_less(np.abs(mean - [-D / 2, D / 2]), 4 * se)
    assert abs(mean[1] - mean[0] - D) < 4 * np.hypot(*se)


def test_the_refit_with_the_weights_of_the_solve_is_pulled_inward():
    """The bias the tangential weights remove (weight=None keeps the solve's weights)."""
    mean, se = _sheet_heights(None)
    inward = np.array([mean[0] + D / 2, D / 2 - mean[1]])
    assert np.all(inward > 0)
    # The gap between the sides, 0.05 d (about 0.025 d per side) too small: 6 standard errors.
    assert inward.sum() > 0.03 * D
    assert inward.sum() > 4 * np.hypot(*se)


def test_wall_thickness_of_a_noisy_plane_pair_is_unbiased():
    # The 25 grid references are 0.2 apart and the balls' radius is ~0.086: the balls are
    # disjoint, so the thickness errors are independent and their mean has standard error
    # rms(std) / 5. The weights of the 3-D distance gave -2.5 % here (z ~ -5.6).
    ds = plane_pair(n=20000, noise_fraction=0.225, grid=5, seed=1)
    est = MMCSA("two-planes", fit_sheets=False).fit(ds.points, ds.references)
    t, sd = est.thickness_[:, 0], est.thickness_std_[:, 0]
    assert np.all(np.isfinite(t))
    assert 2 * np.max(est.radius_) < 0.2
    se = np.sqrt(np.mean(sd**2) / len(t))
    assert abs(np.mean(t) - D) < 3 * se
