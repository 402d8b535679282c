"""The layout of the package (issue 13): the core apart from the bench."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import mmcsa_sym

PACKAGE = Path(mmcsa_sym.__file__).parent
CORE = [p for p in PACKAGE.rglob("*.py") if "bench" not in p.relative_to(PACKAGE).parts]
# The commands that run the bench (a demo on a synthetic sample, the paper's reproduction).
MAY_IMPORT_BENCH = {"cli.py"}


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_the_core_does_not_import_the_bench():
    assert len(CORE) > 10
    for path in CORE:
        if path.name in MAY_IMPORT_BENCH:
            continue
        bench = {m for m in _imports(path) if m.startswith("mmcsa_sym.bench")}
        assert not bench, f"{path.relative_to(PACKAGE)} imports {bench}"


@pytest.mark.parametrize("name", ["datasets", "metrics", "reproduce"])
def test_no_shim_of_the_bench_in_the_core_namespace(name):
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(f"mmcsa_sym.{name}")
    importlib.import_module(f"mmcsa_sym.bench.{name}")


def test_no_module_cites_a_file_outside_the_repository():
    # The design brief lives outside the repository; the package points to docs/ instead.
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        # Spelled in pieces, so that this file does not itself cite what it forbids.
        for word in ("DESIGN" + ".md", "../" + "shared", "/sha" + "red/"):
            assert word not in text, f"{path.relative_to(PACKAGE)} cites {word}"
    root = PACKAGE.parent
    assert (root / "docs" / "architecture.md").is_file()
    assert "docs/architecture.md" in (root / "README.md").read_text()
