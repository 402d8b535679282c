"""The generated objective: exact CasADi derivatives against finite differences."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import sympy

from mmcsa_sym.errors import SpecError
from mmcsa_sym.local import LocalSolver
from mmcsa_sym.spec import builtin_model_names, load_model
from mmcsa_sym.symbolic import build_model, frame_vectors, sympy_to_casadi

MODELS = builtin_model_names()


@pytest.mark.parametrize("name", MODELS)
def test_gradient_and_hessian_match_central_differences(name, rng):
    model = build_model(name)
    size = 16
    prob = LocalSolver(model).problem(size)
    x, p, f = prob["x"], prob["p"], prob["f"]
    grad = ca.Function("g", [x, p], [ca.gradient(f, x)])
    hess = ca.Function("h", [x, p], [ca.hessian(f, x)[0]])
    fun = ca.Function("f", [x, p], [f])
    for _ in range(3):
        q = rng.uniform(-1, 1, (size, model.dim))
        w = rng.uniform(0, 1, size)
        pv = np.concatenate([q.ravel(order="F"), w, [1.0]])
        n = rng.normal(size=model.dim)
        n[-1] = abs(n[-1]) + 1.0  # stay away from the frame's singularity at n_d = -1
        xv = np.concatenate(
            [n / np.linalg.norm(n), rng.normal(scale=0.3, size=model.n_variables - model.dim)]
        )
        h = 1e-6
        eye = np.eye(len(xv))
        fd_grad = np.array(
            [(float(fun(xv + h * e, pv)) - float(fun(xv - h * e, pv))) / (2 * h) for e in eye]
        )
        g = np.asarray(grad(xv, pv)).ravel()
        np.testing.assert_allclose(g, fd_grad, rtol=1e-6, atol=1e-8)
        fd_hess = np.column_stack(
            [
                (
                    np.asarray(grad(xv + h * e, pv)).ravel()
                    - np.asarray(grad(xv - h * e, pv)).ravel()
                )
                / (2 * h)
                for e in eye
            ]
        )
        np.testing.assert_allclose(np.asarray(hess(xv, pv)), fd_hess, rtol=1e-5, atol=1e-6)


def test_objective_is_the_weighted_product_of_squared_residuals(rng):
    """Eq. (10) written out by hand for two planes equals the generated objective."""
    model = build_model("two-planes")
    size = 10
    prob = LocalSolver(model).problem(size)
    fun = ca.Function("f", [prob["x"], prob["p"]], [prob["f"]])
    q = rng.normal(size=(size, 3))
    w = rng.uniform(size=size)
    n = np.array([0.1, -0.2, 0.97])
    xi, a, b, c = 0.05, 0.3, -0.1, 0.4
    u, v = frame_vectors(n)
    h = q @ n - xi
    expected = np.sum(w * h**2 * (h - a * (q @ u) - b * (q @ v) - c) ** 2)
    got = float(fun(np.array([*n, xi, a, b, c]), np.concatenate([q.ravel(order="F"), w, [1.0]])))
    assert got == pytest.approx(expected, rel=1e-13)


def test_frame_is_orthonormal_on_the_unit_sphere(rng):
    for _ in range(20):
        n = rng.normal(size=3)
        n[2] = abs(n[2])
        n /= np.linalg.norm(n)
        u, v = frame_vectors(n)
        basis = np.array([u, v, n])
        np.testing.assert_allclose(basis @ basis.T, np.eye(3), atol=1e-12)
    (t,) = frame_vectors(np.array([0.6, 0.8]))
    assert t @ np.array([0.6, 0.8]) == pytest.approx(0, abs=1e-15) and np.linalg.norm(
        t
    ) == pytest.approx(1)


def test_anchoring_removes_offset_and_slope():
    model = build_model("two-parabolas")
    t = model.coords[0]
    g1, _g2 = model.graphs
    assert g1.subs(t, 0) == 0 and sympy.diff(g1, t).subs(t, 0) == 0
    assert model.offsets[0] == 0 and model.offsets[1] == sympy.Symbol("c_2", real=True)
    assert model.variable_names == ["n1", "n2", "xi", "a_1", "a_2", "b_2", "c_2"]
    assert build_model("two-planes").graphs[0] == 0  # the anchored plane is h = 0, eq. (10)


def test_polynomial_families_are_scale_free_and_others_keep_world_units(tmp_path):
    assert not build_model("two-paraboloids").uses_length
    spec = tmp_path / "sine.toml"
    spec.write_text(
        'kind = "curve"\n[[component]]\nfamily = "line"\n'
        '[[component]]\nexpr = "a*sin(t) + c"\nparams = ["a", "c"]\n'
    )
    assert build_model(load_model(spec)).uses_length


def test_unconvertible_expression_is_an_error_not_a_wrong_result():
    x = sympy.Symbol("x")
    with pytest.raises(SpecError, match="cannot convert"):
        sympy_to_casadi(sympy.gamma(x), {x: ca.SX.sym("x")})
    with pytest.raises(SpecError, match="has no value"):
        sympy_to_casadi(x + 1, {})
