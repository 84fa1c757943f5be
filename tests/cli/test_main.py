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
    with warnings.catch_warnings():
        cli.configure_process(types.SimpleNamespace(command="info"))
        assert matplotlib.get_backend().lower() == "agg"
        warnings.showwarning("repaired 3 rows", UserWarning, "f.py", 1)
    assert capsys.readouterr().err == "warning: repaired 3 rows\n"


def test_each_kind_of_warning_is_shown_once_and_counted(capsys):
    from bayes_cliff.errors import DataWarning

    with cli.command_state(types.SimpleNamespace(command="info")):
        for n in (3, 5, 3):  # the same kind (numbers aside) three times, identical text twice
            warnings.warn(f"f.csv: dropped {n} rows\nrepeating a timestamp", DataWarning, stacklevel=1)
        warnings.warn("f.csv: 2 tracks split", DataWarning, stacklevel=1)
    err = capsys.readouterr().err.splitlines()
    assert err == ["warning: f.csv: dropped 3 rows repeating a timestamp", "warning: f.csv: 2 tracks split",
                   "warning: 2 more like this one (not shown; 3 in all): f.csv: dropped 3 rows repeating a timestamp"]
    assert warnings.showwarning is not cli.WarningLog.show  # restored after the command


def test_quiet_is_on_every_command_and_keeps_errors_only(capsys):
    parser = cli.build_parser()
    subs = next(a for a in parser._actions if a.dest == "command").choices
    assert set(subs) == set(cli.COMMANDS)
    for name, sub in subs.items():
        assert any(a.dest == "quiet" for a in sub._actions), name
    map_csv = str(REPO / "tests" / "fixtures" / "maps" / "online_two_locations.csv")
    data = str(REPO / "tests" / "fixtures" / "formats" / "thor.csv")
    assert cli.main(["score", "--map", map_csv, "--data", data, "--format", "thor", "--json"]) == 0
    assert "online CLiFF-map layout" in capsys.readouterr().err
    assert cli.main(["score", "--map", map_csv, "--data", data, "--format", "thor", "--json", "--quiet"]) == 0
    got = capsys.readouterr()
    assert got.err == "" and got.out.startswith("{")
    assert cli.main(["score", "--map", map_csv, "--data", data, "--format", "thor", "--quiet",
                     "--map-format", "reference"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "expected 11 columns" in err[0]


def test_a_warning_during_a_progress_bar_starts_its_own_line(data, tmp_path, capsys):
    """predict draws a bar on stderr; the map's repair warnings come while it is open (reading the map)."""
    import re

    capsys.readouterr()
    rc = cli.main(["predict", "--map", str(REPO / "tests" / "fixtures" / "maps" / "non_psd.csv"), "--data",
                   str(data["test"]), "--format", "csv", "--out", str(tmp_path / "p.parquet"), "--samples", "2",
                   "--horizon", "2", "--dt", "1", "--observe", "3"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "predict:" in err and err.count("warning: ") >= 2  # a bar was drawn and the warnings came
    for m in re.finditer("warning: ", err):
        assert m.start() == 0 or err[m.start() - 1] in "\r\n", repr(err[max(0, m.start() - 60):m.end() + 20])


def test_compilation_cache_folder_per_command(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
    monkeypatch.setattr(cli, "enable_jax_cache", calls.append)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    with warnings.catch_warnings():
        cli.configure_process(types.SimpleNamespace(command="info", out=None))
        cli.configure_process(types.SimpleNamespace(command="paper", out=str(tmp_path), no_cache=True))
        assert calls == []
        cli.configure_process(types.SimpleNamespace(command="fit", out=str(tmp_path)))
        cli.configure_process(types.SimpleNamespace(command="paper", out=str(tmp_path), no_cache=False))
    assert calls == [tmp_path / "xdg" / "bayes-cliff" / "jax", tmp_path / "cache" / "jax"]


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
    allowed = {"bayes_cliff/cli/main.py"}
    assert [c for c in found if c.split(":")[0] not in allowed] == []


def test_seed_out_of_range_is_one_line(capsys):
    assert cli.main(["fit", "--data", "x", "--format", "csv", "--out", "m.csv", "--seed", str(2**64)]) == 2
    assert "--seed must be an integer" in capsys.readouterr().err


@pytest.mark.skipif(sys.platform != "linux", reason="argv of the installed script")
def test_entry_point_is_main():
    import tomllib

    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["bayes-cliff"] == "bayes_cliff.cli.main:main"


def test_jax_cache_folder_follows_the_environment(tmp_path):
    from bayes_cliff.cli.main import JAX_CACHED, jax_cache_folder

    assert jax_cache_folder({"BAYES_CLIFF_JAX_CACHE": "0", "JAX_COMPILATION_CACHE_DIR": "/x"}) is None
    assert jax_cache_folder({"JAX_COMPILATION_CACHE_DIR": str(tmp_path)}) == tmp_path
    assert jax_cache_folder({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "bayes-cliff" / "jax"
    assert jax_cache_folder({}).parts[-3:] == (".cache", "bayes-cliff", "jax")
    assert "predict" in JAX_CACHED and "info" not in JAX_CACHED  # info and evaluate never import JAX for it
