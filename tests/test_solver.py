"""The local IPOPT solve: exact recovery, padding, rigid motion, result fields."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import FAMILIES, exact_neighbourhood, match_targets, random_rotation

from mmcsa_sym.local import STATUS_MESSAGES, LocalSolver, padded_size
from mmcsa_sym.spec import builtin_model_names, load_model


def test_every_builtin_model_has_a_recovery_case():
    assert set(builtin_model_names()) == set(FAMILIES)


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_exact_recovery_on_clean_neighbourhoods(name, rng):
    solver = LocalSolver(name)
    fams = FAMILIES[name]
    # With one family for every sheet the solver may anchor any sheet. The target
    # points are then the same set only if every sheet meets the normal line at
    # its vertex (zero slope): parallel lines/planes (the paper's tilted plane
    # pair at a known offset), or coaxial parabolas/paraboloids of different
    # curvatures. Mixed families fix the anchor, so those get random slopes.
    slope = 0.0 if len(set(fams)) == 1 else 0.15
    for trial in range(3):
        nb = exact_neighbourhood(rng, fams, slope=slope)
        res = solver.solve(nb.reference, nb.points, nb.weights)
        assert res.success, (trial, res.message)
        assert match_targets(res.targets, nb.targets) < 1e-8
        assert abs(abs(res.normal @ nb.normal) - 1) < 1e-10
        assert res.nit >= 0 and res.fun < 1e-20


def test_custom_cubic_family_from_a_spec_file(tmp_path, rng):
    spec = tmp_path / "cubic.toml"
    spec.write_text(
        'name = "my-cubics"\nkind = "curve"\n'
        '[[component]]\nexpr = "a*t**2/2 + b*t + c + d*t**3"\nparams = ["a", "b", "c", "d"]\n'
        '[[component]]\nexpr = "c + b*t + a*t**2/2 + d*t**3"\nparams = ["a", "b", "c", "d"]\n'
    )
    solver = LocalSolver(load_model(spec))
    nb = exact_neighbourhood(rng, ["cubic", "cubic"], slope=0.0)
    res = solver.solve(nb.reference, nb.points, nb.weights)
    assert res.success and match_targets(res.targets, nb.targets) < 1e-8


def test_space_curves_are_projected_and_lifted(rng):
    nb = exact_neighbourhood(rng, ["parabola", "parabola"], dim=3)
    res = LocalSolver("two-parabolas").solve(nb.reference, nb.points, nb.weights)
    assert res.success and res.targets.shape == (2, 3)
    assert match_targets(res.targets, nb.targets) < 1e-8


@pytest.mark.parametrize("name", ["two-planes", "two-parabolas"])
def test_zero_weight_padding_changes_nothing(name, rng):
    solver = LocalSolver(name)
    nb = exact_neighbourhood(rng, FAMILIES[name], slope=0.0, k=150)
    base = solver.solve(nb.reference, nb.points, nb.weights)
    extra = nb.reference + rng.normal(scale=0.03, size=(90, len(nb.reference)))
    pts = np.vstack([nb.points, extra])
    w = np.concatenate([nb.weights, np.zeros(len(extra))])
    scale = np.max(np.linalg.norm(nb.points - nb.reference, axis=1))
    padded = solver.solve(nb.reference, pts, w, scale=scale)
    assert padded_size(len(pts)) > padded_size(len(nb.points))
    np.testing.assert_allclose(padded.targets, base.targets, atol=1e-12)


@pytest.mark.parametrize(
    "name", ["two-planes", "two-paraboloids", "two-parabolas", "four-parabolas"]
)
def test_rigid_motion_moves_the_solution(name, rng):
    solver = LocalSolver(name)
    nb = exact_neighbourhood(rng, FAMILIES[name])
    noisy = nb.points + rng.normal(scale=1e-3, size=nb.points.shape)  # not exact: a real optimum
    base = solver.solve(nb.reference, noisy, nb.weights)
    d = len(nb.reference)
    rot, shift = random_rotation(rng, d), rng.uniform(-5, 5, d)
    moved = solver.solve(nb.reference @ rot.T + shift, noisy @ rot.T + shift, nb.weights)
    assert base.success and moved.success
    assert match_targets(moved.targets, base.targets @ rot.T + shift) < 1e-8


def test_too_few_points_is_a_status_not_a_crash(rng):
    nb = exact_neighbourhood(rng, ["paraboloid", "paraboloid"], k=8)
    res = LocalSolver("two-paraboloids").solve(nb.reference, nb.points, nb.weights)
    assert not res.success and res.status == 5
    assert res.message.startswith(STATUS_MESSAGES[5]) and np.isnan(res.targets).all()


def test_both_initialisation_schemes_recover_two_planes(rng):
    nb = exact_neighbourhood(rng, ["plane", "plane"], slope=0.0)
    for init in ("paper", "cluster"):
        res = LocalSolver("two-planes", init=init).solve(nb.reference, nb.points, nb.weights)
        assert res.success and match_targets(res.targets, nb.targets) < 1e-8


def test_solver_is_built_once_per_bucket():
    a, b = LocalSolver("two-planes"), LocalSolver("two-planes")
    assert a.nlp(64) is b.nlp(64)
    assert a.nlp(64) is not a.nlp(96)
