"""The entry point: the only place that sets process-wide state (backend, warnings, JAX compilation cache)."""

from __future__ import annotations

import ast
import sys
import types
import warnings
from pathlib import Path

import pytest

from bayes_cliff.cli import main as cli

REPO = Path(__file__).resolve().parents[2]


def test_configure_process_sets_the_backend_and_one_line_warnings(monkeypatch, capsys):
    import matplotlib

    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    cli.configure_process(types.SimpleNamespace(command="info"))
    assert matplotlib.get_backend().lower() == "agg"
    warnings.showwarning("repaired 3 rows", UserWarning, "f.py", 1)
    assert capsys.readouterr().err == "warning: repaired 3 rows\n"


def test_only_paper_enables_the_compilation_cache(monkeypatch, tmp_path):
    import analysis.runner as runner

    calls = []
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    monkeypatch.setattr(runner, "enable_compilation_cache", calls.append)
    cli.configure_process(types.SimpleNamespace(command="fit", out=str(tmp_path)))
    cli.configure_process(types.SimpleNamespace(command="paper", out=str(tmp_path), no_cache=True))
    assert calls == []
    cli.configure_process(types.SimpleNamespace(command="paper", out=str(tmp_path), no_cache=False))
    assert calls == [tmp_path / "cache" / "jax"]


def _process_state_calls(path: Path) -> list[str]:
    """``file:line`` of every call that changes process-wide state in ``path``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            f, owner = node.func, ast.unparse(node.func.value)
            if (owner == "matplotlib" and f.attr == "use") or (owner == "jax.config" and f.attr == "update") or (
                    owner == "os" and f.attr == "umask"):
                found.append(f"{path.relative_to(REPO)}:{node.lineno}")
        if isinstance(node, ast.Assign) and any(ast.unparse(t) == "warnings.showwarning" for t in node.targets):
            found.append(f"{path.relative_to(REPO)}:{node.lineno}")
    return found


def test_library_code_changes_no_process_state():
    files = sorted((REPO / "bayes_cliff").rglob("*.py")) + sorted((REPO / "analysis").glob("*.py"))
    found = [c for f in files for c in _process_state_calls(f)]
    allowed = {"bayes_cliff/cli/main.py", "analysis/runner.py"}  # runner: enable_compilation_cache, called by main
    assert [c for c in found if c.split(":")[0] not in allowed] == []


def test_seed_out_of_range_is_one_line(capsys):
    assert cli.main(["fit", "--data", "x", "--format", "csv", "--out", "m.csv", "--seed", str(2**64)]) == 2
    assert "--seed must be an integer" in capsys.readouterr().err


@pytest.mark.skipif(sys.platform != "linux", reason="argv of the installed script")
def test_entry_point_is_main():
    import tomllib

    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["bayes-cliff"] == "bayes_cliff.cli.main:main"
