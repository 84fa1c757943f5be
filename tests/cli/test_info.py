"""``bayes-cliff info`` in-process: the table, the JSON line, one-line errors with exit status 2."""

from __future__ import annotations

import json

import pytest

from bayes_cliff.cli import main as cli
from tests.conftest import FIXTURES, need

FORMATS = FIXTURES / "formats"
BAD = FIXTURES / "bad"


@pytest.fixture
def info(monkeypatch, capsys):
    """Run ``bayes-cliff info ARGS`` through the real dispatcher (only the info command registered)."""
    monkeypatch.setattr(cli, "COMMANDS", {"info": "info"})

    def run(*args: str) -> tuple[int, str, str]:
        code = cli.main(["info", *map(str, args)])
        out, err = capsys.readouterr()
        return code, out, err

    return run


def test_json_line(info):
    code, out, err = info("--data", FORMATS / "thor.csv", "--format", "thor", "--json")
    assert code == 0 and err == ""
    assert out.count("\n") == 1
    d = json.loads(out)
    assert {"people", "rows", "hz", "tracks_ge_60s", "duration_median_s"} <= set(d)
    assert (d["people"], d["rows"], d["tracks_ge_60s"], d["files"]) == (3, 7, 0, 1)
    assert d["hz"] == pytest.approx(2.5)
    assert d["duration_median_s"] == pytest.approx(0.4)
    assert d["duration_s"]["max"] == pytest.approx(1.2)
    assert d["extent_m"] == {"xmin": 0.0, "xmax": 3.0, "ymin": 0.0, "ymax": 3.0}


def test_table_and_warnings(info):
    code, out, err = info("--data", FORMATS / "positions.csv", "--format", "csv")
    assert code == 0
    labels = [line.split()[0] for line in out.splitlines()]
    assert labels == ["data", "people", "rows", "rate", "duration", "extent", ">="]
    assert "people    2" in out and "median 1.2 s" in out
    warning = f"warning: {FORMATS / 'positions.csv'}: dropped 1 one-point track(s) (no velocity from one point)"
    assert err.strip() == warning


@pytest.mark.parametrize(("args", "text"), [
    (("--data", BAD / "text_cell.csv", "--format", "atc-1hz"), "text_cell.csv, row 5, column 3 (x): x is not a number"),
    (("--data", BAD / "empty.csv", "--format", "thor"), "empty.csv: empty file (0 bytes)"),
    (("--data", BAD / "nothing-*.csv", "--format", "thor"), "nothing-*.csv: no file matches this pattern"),
    (("--data", FORMATS / "thor.csv", "--format", "thor3"), "--format: invalid choice: 'thor3' (choose from 'atc'"),
])
def test_bad_input_one_line_exit_2(info, args, text):
    code, out, err = info(*args)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("bayes-cliff info: error: ")
    assert text in err


REAL = [  # (path, format, people, rows, tracks >= 60 s)
    ("atc/atc-1024-*.csv", "atc-1hz", 10_374, 426_134, 1_784),
    ("atc/atc-1024-*_train.csv", "atc-1hz", 9_087, 374_669, 1_573),
    ("atc/atc-1024-*_test.csv", "atc-1hz", 1_299, 51_465, 212),
    ("thor1/exp-1-run-2.csv", "thor", 87, 2_180, 0),
    ("thor_magni/A.csv", "thor-magni", 355, 33_518, 63),
]


@pytest.mark.realdata
@pytest.mark.parametrize(("rel", "fmt", "people", "rows", "ge60"), REAL, ids=[r[0] for r in REAL])
def test_real_counts(info, data_dir, rel, fmt, people, rows, ge60):
    need(data_dir / rel.split("/")[0])
    code, out, _ = info("--data", data_dir / rel, "--format", fmt, "--json")
    assert code == 0
    d = json.loads(out)
    assert (d["people"], d["rows"], d["tracks_ge_60s"]) == (people, rows, ge60)
