"""Committed reports name no machine: data relative to the data root, outputs relative, commands as typed."""

from __future__ import annotations

import json
import re

from analysis import runner as paper
from analysis.runner import PaperSettings, StageRecord, StageResult, portable_paths

#: what an absolute path looks like in a report (a URL's // and the / of m/s are not)
ABSOLUTE = re.compile(r"(?<![\w.:/~$-])/(?:work|tmp|home|root|usr|opt|var|Users)\b")


def test_portable_paths_by_hand(tmp_path):
    data, cwd = tmp_path / "shared" / "data", tmp_path / "main"
    text = (f"bayes-cliff paper --out {cwd}/paper/results --data {data}; source (`{data}/atc`), "
            f"background `{data}/atc/atc-map.jpg`, venv {tmp_path}/venv/bin/python, speed 1.2 m/s, 1/4, "
            "https://example.org/a/b, 205 new / 0 reused")
    got = portable_paths(text, data_root=data, cwd=cwd)
    assert got == ("bayes-cliff paper --out paper/results --data ../shared/data; source (`../shared/data/atc`), "
                   "background `../shared/data/atc/atc-map.jpg`, venv python, speed 1.2 m/s, 1/4, "
                   "https://example.org/a/b, 205 new / 0 reused")


def test_report_and_results_of_a_run_name_no_machine_path(tmp_path, monkeypatch):
    """The writer on a tiny fake run whose data info, figures and command carry absolute paths."""
    data = tmp_path / "elsewhere" / "shared" / "data"
    out = tmp_path / "work" / "main" / "paper" / "build"
    out.mkdir(parents=True)
    monkeypatch.chdir(out.parents[1])  # the checkout: outputs are named relative to it
    info = {"source": f"ATC (`{data / 'atc'}`), format `atc-1hz`", "background": f"`{data / 'atc' / 'atc-map.jpg'}`",
            "notes": [f"cache in {out / 'cache'}"]}
    result = StageResult(name="data_efficiency", title="Data efficiency", text=f"Maps under {out}/cache/maps.",
                         tables={}, figures=[("figures/x.png", "x")], numbers={"where": str(out / "tables")})
    command = f"bayes-cliff paper --quick --out {out} --data {data}"
    paper.append_history(out, [StageRecord("data_efficiency", 1.0, 0, 1)], 1.0, command)
    report = paper.write_report(out, PaperSettings.quick(), info, [StageRecord("data_efficiency", 1.0, 0, 1)],
                                {"data_efficiency": result}, total_s=1.0, command=command, data_root=data)
    monkeypatch.chdir(tmp_path)
    for path in (report, out / "results.json"):
        text = path.read_text()
        assert str(tmp_path) not in text and not ABSOLUTE.search(text), path.name
    text = report.read_text()
    assert "`../shared/data/atc/atc-map.jpg`" in text and "(`../shared/data/atc`)" in text
    assert "--quick --out paper/build --data ../shared/data" in text and "Maps under paper/build/cache/maps." in text
    assert json.loads((out / "results.json").read_text())["data"]["background"] == "`../shared/data/atc/atc-map.jpg`"


def test_committed_results_name_no_machine_path():
    from pathlib import Path

    results = Path(__file__).resolve().parents[2] / "paper" / "results"
    for path in sorted(results.rglob("*")):
        if path.suffix in (".md", ".json", ".csv"):
            assert not ABSOLUTE.search(path.read_text()), path
