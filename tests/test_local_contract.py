"""The local stage's contract: backends by name or callable, Status codes, no import cycles."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from mmcsa_sym import MMCSA
from mmcsa_sym.bench.datasets import plane_pair
from mmcsa_sym.cli import main
from mmcsa_sym.errors import InputError
from mmcsa_sym.local import (
    STATUS_MESSAGES,
    LocalProblem,
    ProblemResult,
    Status,
    backend_names,
    get_backend,
    register_backend,
    unregister_backend,
)
from mmcsa_sym.local.kernels import model_kernels

PACKAGE = Path(__file__).resolve().parent.parent / "mmcsa_sym"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _import_graph() -> dict[str, set[str]]:
    """module -> the mmcsa_sym modules it imports (anywhere in it, also inside functions).

    ``from a.b import c`` counts as importing the module ``a.b.c`` when that is a
    module, else ``a.b``. The parent packages Python initialises on the way are not
    edges (a package's ``__init__`` re-exporting its modules is not a layer).
    """
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {name: set() for name in files}
    for name, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    targets.append(sub if sub in files else base)
            for target in targets:
                if target in files and target != name:
                    graph[name].add(target)
    return graph


def test_the_module_graph_of_the_package_has_no_cycle():
    graph = _import_graph()
    # The graph is the real one: the layers of the local stage are in it.
    assert "mmcsa_sym.local.kernels" in graph["mmcsa_sym.local.ipopt"]
    assert "mmcsa_sym.local.registry" in graph["mmcsa_sym.local.stage"]
    try:
        order = list(graphlib.TopologicalSorter(graph).static_order())
    except graphlib.CycleError as exc:
        pytest.fail(f"import cycle: {' -> '.join(exc.args[1])}")
    assert set(order) == set(graph)


def test_codegen_and_the_kernel_cache_are_a_leaf_of_the_local_stage():
    graph = _import_graph()
    below = {m for m in graph["mmcsa_sym.local.kernels"] if m.startswith("mmcsa_sym.local")}
    assert below <= {"mmcsa_sym.local.problem", "mmcsa_sym.local.polynomial"}
    for leaf in ("mmcsa_sym.local.problem", "mmcsa_sym.local.polynomial"):
        assert not {m for m in graph[leaf] if m.startswith("mmcsa_sym.local")}


# ----------------------------------------------------------------------------- a toy backend


def slsqp_backend(problem: LocalProblem) -> ProblemResult:
    """A toy backend: SciPy's SLSQP on the compiled kernels' value and exact gradient."""
    kern = model_kernels(problem.model)
    d = problem.model.dim
    out = ProblemResult.empty(problem.m, problem.model.n_variables)
    lo, hi, q, w = problem.flat()
    for j in range(problem.m):
        args = ([lo[j]], [hi[j]])

        def fg(x, args=args, j=j):
            f, g, _ = kern.derivatives(*args, x[None], q, w, problem.length[j:j + 1],
                                       problem.objective)  # fmt: skip
            return f[0], g[0]

        f0 = max(fg(problem.x0[j])[0], 1e-300)  # SLSQP's ftol is absolute
        res = minimize(
            lambda x, f0=f0: tuple(v / f0 for v in fg(x)), problem.x0[j], jac=True,
            method="SLSQP", options={"ftol": 1e-14, "maxiter": 200},
            constraints={"type": "eq", "fun": lambda x: x[:d] @ x[:d] - 1.0,
                         "jac": lambda x: np.concatenate([2 * x[:d], np.zeros(len(x) - d)])},
        )  # fmt: skip
        out.x[j], out.fun[j], out.nit[j] = res.x, res.fun * f0, res.nit
        out.success[j] = bool(res.success)
        out.status[j] = Status.CONVERGED if res.success else Status.DEFERRED
        out.message[j] = STATUS_MESSAGES[Status(out.status[j])]
    return out


class Counting:
    """Wraps a backend; counts the rows of the product problems it is given."""

    def __init__(self, backend) -> None:
        self.backend = backend
        self.rows = 0
        self.deferred = 0
        self.__name__ = "counting"

    def __call__(self, problem: LocalProblem) -> ProblemResult:
        res = self.backend(problem)
        if problem.objective == "product":
            self.rows += problem.m
            self.deferred += int(np.count_nonzero(res.status == Status.DEFERRED))
        return res


@pytest.fixture(scope="module")
def clean_pair():
    return plane_pair(n=1200, noise_fraction=0.0, grid=3, seed=2)


@pytest.fixture(scope="module")
def noisy_pair():
    return plane_pair(n=1500, noise_fraction=0.05, grid=3, seed=2)


def test_a_registered_toy_backend_runs_a_fit(noisy_pair, tmp_path, capsys):
    data = noisy_pair
    toy = Counting(slsqp_backend)
    register_backend("toy-slsqp", toy)
    try:
        assert "toy-slsqp" in backend_names()
        assert get_backend("toy-slsqp") == ("toy-slsqp", toy)
        est = MMCSA("two-planes", solver="toy-slsqp", fit_sheets=False).fit(
            data.points, references=data.references
        )
        rows, deferred = toy.rows, toy.deferred
        # Through the CLI, by name, too.
        np.save(tmp_path / "cloud.npy", data.points)
        code = main(["fit", str(tmp_path / "cloud.npy"), "--model", "two-planes", "--out",
                     str(tmp_path / "out"), "--quiet", "--no-preview", "--solver", "toy-slsqp"])
        assert code == 0, capsys.readouterr().err  # fmt: skip
    finally:
        unregister_backend("toy-slsqp")
    m = len(data.references)
    assert rows == m and deferred == 0  # every reference point was the toy's own
    assert toy.rows > rows and toy.deferred == 0  # the CLI's run too
    assert est.success_.all() and set(est.status_.tolist()) == {Status.CONVERGED}
    # The same local minima as the reference backend.
    ref = MMCSA("two-planes", solver="ipopt", fit_sheets=False).fit(
        data.points, references=data.references
    )
    np.testing.assert_allclose(est.targets_, ref.targets_, rtol=0, atol=1e-8)
    # Planes z = 0.02 and z = 0.04 under noise 5 % of the offset.
    np.testing.assert_allclose(np.sort(est.targets_[..., 2], axis=1), [[0.02, 0.04]] * m,
                               atol=0.05 * data.offset)  # fmt: skip
    assert "toy-slsqp" not in backend_names()


def test_a_backend_callable_is_accepted_like_scipy_minimize_accepts_one(noisy_pair):
    data = noisy_pair
    toy = Counting(slsqp_backend)
    a = MMCSA("two-planes", solver=toy, refine=0, fit_sheets=False).fit(
        data.points, references=data.references
    )
    b = MMCSA("two-planes", solver="ipopt", refine=0, fit_sheets=False).fit(
        data.points, references=data.references
    )
    assert toy.rows == len(data.references) and toy.deferred == 0
    np.testing.assert_allclose(a.targets_, b.targets_, rtol=0, atol=1e-8)


def test_deferred_rows_go_to_the_reference_backend(clean_pair):
    # A backend that vouches for nothing: IPOPT solves everything, as the contract says.
    def nothing(problem: LocalProblem) -> ProblemResult:
        return ProblemResult.empty(problem.m, problem.model.n_variables, Status.DEFERRED)

    data = clean_pair
    a = MMCSA("two-planes", solver=nothing, fit_sheets=False).fit(
        data.points, references=data.references
    )
    b = MMCSA("two-planes", solver="ipopt", fit_sheets=False).fit(
        data.points, references=data.references
    )
    np.testing.assert_array_equal(a.targets_, b.targets_)
    assert Status.DEFERRED not in set(a.status_.tolist())


def test_backend_names_are_checked():
    with pytest.raises(ValueError, match="already registered"):
        register_backend("ipopt", slsqp_backend)
    with pytest.raises(ValueError, match="already registered"):
        register_backend("batch", slsqp_backend)
    with pytest.raises(ValueError, match="callable"):
        register_backend("x", "not a function")
    assert get_backend("batch")[0] == "newton"
    with pytest.raises(InputError, match="solver"):
        MMCSA("two-planes", solver="no-such-solver").fit(np.random.default_rng(0).random((50, 3)))
    assert main(["fit", "nothing.npy", "--solver", "no-such-solver"]) == 2


def test_status_is_an_int_enum_with_a_message_for_every_code():
    assert [int(s) for s in Status] == list(range(len(Status)))
    assert set(STATUS_MESSAGES) == set(Status)
    assert Status(5) is Status.TOO_FEW_NEIGHBOURS and Status.TOO_FEW_NEIGHBOURS == 5
