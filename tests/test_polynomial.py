"""Objectives from moments (mmcsa_sym.local.polynomial): the same f, gradient and Hessian
as the per-point kernels, for every built-in model and a custom polynomial family."""

from __future__ import annotations

import numpy as np
import pytest

from mmcsa_sym.local.kernels import Kernels, model_kernels
from mmcsa_sym.local.polynomial import MAX_COST
from mmcsa_sym.spec import builtin_model_names, load_model
from mmcsa_sym.symbolic import build_model


def _data(rng, model, m=4, k=120):
    d, nv = model.dim, model.n_variables
    q = rng.uniform(-0.7, 0.7, (m * k, d))
    lo = np.arange(m) * k
    x = rng.normal(0.0, 0.3, (m, nv))
    n = np.zeros((m, d))
    n[:, -1] = 1.0
    n += rng.normal(0.0, 0.1, (m, d))
    x[:, :d] = n / np.linalg.norm(n, axis=1)[:, None]
    return lo, lo + k, q, x, rng.uniform(0.5, 2.0, m)


def _weights(rng, model, objective, n):
    if objective == "product":
        return rng.uniform(0.0, 1.0, n)
    # the refit's hard assignment: one nonzero weight per point, some points padding
    w = np.zeros((n, model.s))
    w[np.arange(n), rng.integers(0, model.s, n)] = rng.uniform(0.0, 1.0, n)
    w[rng.uniform(size=n) < 0.1] = 0.0
    return w


@pytest.mark.parametrize("name", sorted(builtin_model_names()))
def test_moments_give_the_per_point_sums(name, rng):
    model = build_model(name)
    kern = model_kernels(model)
    lo, hi, q, x, length = _data(rng, model)
    assert "refit" in kern.defs.moments  # every built-in family is a polynomial
    for objective, mom in kern.defs.moments.items():
        assert mom.cost <= MAX_COST
        w = _weights(rng, model, objective, len(q))
        f, g, h = kern.derivatives(lo, hi, x, q, w, length, objective)
        moments = kern.moments(lo, hi, q, w, objective)
        fm, gm, hm, rounding = kern.from_moments(x, length, moments, objective)
        np.testing.assert_allclose(fm, f, rtol=1e-12)
        np.testing.assert_allclose(gm, g, rtol=0, atol=1e-12 * np.max(np.abs(g)))
        np.testing.assert_allclose(hm, h, rtol=0, atol=1e-12 * np.max(np.abs(h)))
        assert np.all(rounding >= fm * (1 - 1e-12))  # a bound on |f|'s terms
        fv, rv = kern.from_moments(x, length, moments, objective, full=False)
        np.testing.assert_array_equal(fv, fm)
        np.testing.assert_array_equal(rv, rounding)
        # Interpreted CasADi: the same moments and values to rounding.
        slow = Kernels(model, None)
        np.testing.assert_allclose(slow.moments(lo, hi, q, w, objective), moments,
                                   rtol=1e-13, atol=1e-13)  # fmt: skip
        np.testing.assert_allclose(slow.from_moments(x, length, moments, objective)[0], fm,
                                   rtol=1e-13)  # fmt: skip


def test_moment_gradient_against_finite_differences(rng):
    model = build_model("two-planes")
    kern = model_kernels(model)
    lo, hi, q, x, length = _data(rng, model, m=1)
    moments = kern.moments(lo, hi, q, rng.uniform(size=len(q)))
    _, g, h, _ = kern.from_moments(x, length, moments)
    hess = kern.dense_hessian(h)[0]
    step = 1e-6
    for i in range(model.n_variables):
        e = np.zeros_like(x)
        e[0, i] = step
        fp, gp, _, _ = kern.from_moments(x + e, length, moments)
        fm, gm, _, _ = kern.from_moments(x - e, length, moments)
        assert (fp[0] - fm[0]) / (2 * step) == pytest.approx(g[0, i], rel=1e-6, abs=1e-9)
        np.testing.assert_allclose((gp[0] - gm[0]) / (2 * step), hess[:, i], rtol=1e-5,
                                   atol=1e-8)  # fmt: skip


def test_a_row_is_evaluated_the_same_whatever_rows_are_bound_with_it(rng):
    # The moments or the per-point sums are chosen per row (by its number of points), so
    # a row's values do not depend on its batch: here a 3-point ball, on the per-point
    # path, beside a 120-point one, on the moments.
    model = build_model("two-planes")
    kern = model_kernels(model)
    mom = kern.moment_defs("product")
    assert mom.pays(120) and not mom.pays(3)
    lo, hi, q, x, length = _data(rng, model, m=2)
    hi = hi.copy()
    hi[0] = lo[0] + 3
    w = rng.uniform(size=len(q))
    both = kern.bind(lo, hi, q, w, length)
    assert list(both.poly) == [False, True]
    for j in range(2):
        alone = kern.bind(lo[j : j + 1], hi[j : j + 1], q, w, length[j : j + 1])
        a = alone.derivatives(np.array([0]), x[j : j + 1])
        b = both.derivatives(np.array([j]), x[j : j + 1])
        for u, v in zip(a, b, strict=True):
            np.testing.assert_array_equal(u, v)


def test_no_moments_for_a_family_that_is_not_a_polynomial(tmp_path):
    spec = tmp_path / "wave.toml"
    spec.write_text(
        'name = "wave"\nkind = "curve"\n[[component]]\nfamily = "line"\n'
        '[[component]]\nexpr = "a*sin(t) + c"\nparams = ["a", "c"]\n'
    )
    kern = model_kernels(build_model(load_model(spec)), compiled=False)
    assert kern.defs.moments == {}


@pytest.mark.parametrize(
    ("kind", "families"),
    [("surface", ["plane"] * 3), ("curve", ["line"] * 4), ("curve", ["parabola", "line", "line"])],
)
def test_moments_of_three_and_four_sheets(kind, families, tmp_path, rng):
    # No built-in model has s >= 3, but auto's candidates do (three planes, four lines): the
    # cross blocks of _product_derivatives for l != m with a third sheet's square between.
    spec = tmp_path / "many.toml"
    spec.write_text(f'name = "many"\nkind = "{kind}"\n'
                    + "".join(f'[[component]]\nfamily = "{f}"\n' for f in families))  # fmt: skip
    model = build_model(load_model(spec))
    kern = model_kernels(model)
    assert "product" in kern.defs.moments
    lo, hi, q, x, length = _data(rng, model)
    w = rng.uniform(size=len(q))
    f, g, h = kern.derivatives(lo, hi, x, q, w, length)
    fm, gm, hm, _ = kern.from_moments(x, length, kern.moments(lo, hi, q, w))
    np.testing.assert_allclose(fm, f, rtol=1e-12)
    np.testing.assert_allclose(gm, g, rtol=0, atol=1e-12 * np.max(np.abs(g)))
    np.testing.assert_allclose(hm, h, rtol=0, atol=1e-12 * np.max(np.abs(h)))
