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


def _offenders(package: str, forbidden: set[str]) -> list[str]:
    return [f"{p.relative_to(ROOT)} imports {sorted(_imports(p) & forbidden)}"
            for p in (ROOT / package).rglob("*.py") if _imports(p) & forbidden]


def test_pipeline_never_imports_the_twin():
    """No module of lpguide/ imports sim (the pipeline must not see ground truth), the
    experiments or the CLI."""
    assert _offenders("lpguide", {"sim", "experiments", "lpguide_cli", "tests"}) == []


def test_import_rules_point_one_way():
    """The twin never imports the experiments or the CLI; the experiments never import the CLI;
    nothing but the CLI and tests import the CLI."""
    assert _offenders("sim", {"experiments", "lpguide_cli", "tests"}) == []
    assert _offenders("experiments", {"lpguide_cli", "tests"}) == []


def test_cli_only_dispatches():
    """The CLI imports only public names (entry points), never a module's private helpers, and
    holds no experiment: its functions parse, call one entry point and print."""
    for p in (ROOT / "lpguide_cli").rglob("*.py"):
        tree = ast.parse(p.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in (
                    "lpguide", "sim", "experiments"):
                private = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
                assert not private, (p, node.module, private)
            if isinstance(node, ast.FunctionDef) and node.name != "build_parser":
                assert node.end_lineno - node.lineno < 40, f"{p.name}:{node.name} is long"


def test_every_package_says_what_it_is_for():
    """Each package's __init__ has a docstring (what the room is for, what it may import)."""
    for init in sorted(ROOT.glob("*/**/__init__.py")):
        if any(part in (".venv", "tests", "build") or part.endswith(".egg-info") for part in init.parts):
            continue
        tree = ast.parse(init.read_text())
        assert ast.get_docstring(tree), init.relative_to(ROOT)


def test_top_level_layout():
    """The layout the foundation issue asks for exists."""
    for name in ["pyproject.toml", "README.md", "Makefile", ".ci/run", "sim", "lpguide", "experiments",
                 "lpguide_cli", "phantoms", "scenarios", "sweeps", "tests"]:
        assert (ROOT / name).exists(), name
