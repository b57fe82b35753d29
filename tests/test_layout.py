"""The project's structural rules."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_pipeline_never_imports_the_twin():
    """No module of lpguide/ imports sim (the pipeline must not see ground truth)."""
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / "lpguide").rglob("*.py") if "sim" in _imports(p)]
    assert offenders == []


def test_top_level_layout():
    """The layout the foundation issue asks for exists."""
    for name in ["pyproject.toml", "README.md", "Makefile", ".ci/run", "sim", "lpguide", "phantoms",
                 "scenarios", "tests"]:
        assert (ROOT / name).exists(), name
