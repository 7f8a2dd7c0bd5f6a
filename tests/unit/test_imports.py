"""Nothing outside `tests/` imports the tests: the benchmarks, load tests, the CLI and the
services take what they share from `hypereyes_harness` or another package of ours (issue 33)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _sources() -> list[Path]:
    """The repository's Python files outside `tests/` (and outside the environments)."""
    folders = [
        path
        for path in ROOT.iterdir()
        if path.is_dir() and not path.name.startswith(".") and path.name != "tests"
    ]
    return [
        *ROOT.glob("*.py"),
        *(source for folder in folders for source in folder.rglob("*.py")),
    ]


def _imports_tests(tree: ast.AST) -> list[int]:
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        if any(name == "tests" or name.startswith("tests.") for name in names):
            lines.append(node.lineno)
    return lines


def test_no_file_outside_tests_imports_the_tests() -> None:
    sources = _sources()
    assert len(sources) > 100, "git lists the repository's files"
    found = {
        str(path.relative_to(ROOT)): lines
        for path in sources
        if (lines := _imports_tests(ast.parse(path.read_text(encoding="utf-8"))))
    }
    assert not found, f"these import `tests` (take it from hypereyes_harness instead): {found}"
