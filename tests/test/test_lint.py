"""One ruff configuration at the repository root serves every package."""

import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.linter
def test_ruff_is_clean():
    ruff = shutil.which("ruff")
    assert ruff, "ruff is not installed; run 'make setup'"
    result = subprocess.run([ruff, "check", "--no-cache", str(REPO)], capture_output=True,
                            text=True, cwd=REPO)
    assert result.returncode == 0, result.stdout + result.stderr


def _product_modules() -> list[Path]:
    """The installed packages' modules (tests and setup.py aside)."""
    return [p for p in sorted((REPO / "src").rglob("*.py"))
            if "test" not in p.relative_to(REPO / "src").parts and p.name != "setup.py"]


def test_no_function_in_the_packages_is_longer_than_80_lines():
    """CONTRIBUTING.md: a long function is split into named steps."""
    import ast

    long = [f"{p.relative_to(REPO)}:{n.lineno} {n.name} ({n.end_lineno - n.lineno + 1} lines)"
            for p in _product_modules() for n in ast.walk(ast.parse(p.read_text()))
            if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)
            and n.end_lineno - n.lineno + 1 > 80]
    assert not long, "\n".join(long)


def test_module_docstrings_are_at_most_15_lines():
    """CONTRIBUTING.md: history and numbers go to cards and docs, not module docstrings."""
    import ast

    long = []
    for path in _product_modules():
        doc = ast.get_docstring(ast.parse(path.read_text()), clean=False)
        if doc and len(doc.strip().splitlines()) > 15:
            long.append(f"{path.relative_to(REPO)} ({len(doc.strip().splitlines())} lines)")
    assert not long, "\n".join(long)
