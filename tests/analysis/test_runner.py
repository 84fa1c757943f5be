"""The paper pipeline: cache / resume, nested draws, report writing, and one tiny stage end to end (synthetic)."""

from __future__ import annotations

import json
import types
import warnings

import matplotlib.image
import numpy as np
import pandas as pd
import pytest

from analysis import runner as paper
from analysis.runner import Cache, PaperSettings, StageRecord, StageResult, settings_hash
from bayes_cliff.errors import DataWarning


# ------------------------------------------------------------------------------------------------ cache
class Counter:
    def __init__(self, value):
        self.value, self.calls = value, 0

    def __call__(self):
        self.calls += 1
        return self.value


def test_cached_result_is_not_recomputed(tmp_path):
    cache = Cache(tmp_path)
    compute = Counter({"a": 1})
    settings = {"n": 100, "repetition": 0, "sizes": (100, 200)}
    assert cache.get("thing", settings, compute) == {"a": 1}
    assert cache.get("thing", settings, compute) == {"a": 1}
    assert compute.calls == 1
    # a fresh Cache over the same folder (a rerun after a crash) finds it too
    again = Cache(tmp_path)
    again.stage = "s"
    assert again.get("thing", dict(settings), compute) == {"a": 1}
    assert compute.calls == 1 and again.stats["s"][:2] == [1, 0]


def test_changed_setting_invalidates(tmp_path):
    cache = Cache(tmp_path)
    compute = Counter([1, 2])
    cache.get("thing", {"n": 100, "steps": 10}, compute)
    cache.get("thing", {"n": 100, "steps": 11}, compute)
    cache.get("thing", {"steps": 10, "n": 100}, compute)  # key order does not matter
    assert compute.calls == 2
    assert settings_hash({"a": (1, 2)}) == settings_hash({"a": [1, 2]})
    assert settings_hash({"a": 1.0}) != settings_hash({"a": 1.5})
    assert settings_hash({"a": np.float64(2.0)}) == settings_hash({"a": 2.0})


def test_cache_kinds_roundtrip_and_damaged_file(tmp_path):
    import xarray as xr

    cache = Cache(tmp_path)
    frame = pd.DataFrame({"method": ["cliff", "lstm"], "horizon_s": [10.0, 20.0], "ade_mean": [1.5, 2.5]})
    got = cache.get("f", {"k": 1}, lambda: frame, kind="frame")
    again = cache.get("f", {"k": 1}, lambda: pytest.fail("recomputed"), kind="frame")
    pd.testing.assert_frame_equal(again.astype({"method": object}), frame.astype({"method": object}))
    assert got is frame
    ds = xr.Dataset({"kl": ("cell", np.arange(3.0))}, coords={"x": ("cell", [0.0, 1.0, 2.0])})
    cache.get("d", {"k": 1}, lambda: ds, kind="dataset")
    np.testing.assert_array_equal(cache.get("d", {"k": 1}, lambda: None, kind="dataset")["kl"].values, ds["kl"].values)
    # a damaged file is recomputed, not trusted
    path = cache.path("f", {"k": 1}, "frame")
    path.write_bytes(b"not parquet")
    compute = Counter(frame)
    with pytest.warns(UserWarning, match="could not read"):
        cache.get("f", {"k": 1}, compute, kind="frame")
    assert compute.calls == 1
    assert (path.parent / (path.name + ".meta.json")).is_file()


def test_disabled_cache_always_computes(tmp_path):
    cache = Cache(None)
    compute = Counter(3)
    cache.get("x", {}, compute)
    cache.get("x", {}, compute)
    assert compute.calls == 2 and not any(tmp_path.iterdir())


def test_stage_resumes_from_cache(tmp_path):
    """A stage run twice: the second run reuses every result (what a rerun after a crash does)."""
    calls = []

    def stage(ctx):
        for n in (1, 2, 3):
            ctx.cache.get(f"item-{n}", {"n": n, "seed": ctx.settings.seed}, lambda n=n: calls.append(n) or n)
        return StageResult(name="fake", title="Fake", tables={"t": pd.DataFrame({"n": [1, 2, 3]})})

    ctx = paper.make_context(PaperSettings.quick(), tmp_path, progress=False)
    rec1, _ = paper.run_stage(ctx, "fake", stage)
    rec2, _ = paper.run_stage(ctx, "fake", stage)
    assert calls == [1, 2, 3]
    assert (rec1.hits, rec1.misses) == (0, 3) and (rec2.hits, rec2.misses) == (3, 0)
    assert rec1.reused_s == 0 and rec2.reused_s >= 0  # compute time of the reused results, from their meta files
    assert (tmp_path / "tables" / "t.csv").is_file() and (tmp_path / "tables" / "t.md").is_file()
    # a crashing stage is recorded, not raised
    rec3, res3 = paper.run_stage(ctx, "boom", lambda c: 1 / 0)
    assert rec3.status == "failed" and "ZeroDivisionError" in rec3.error and res3 is None


# ------------------------------------------------------------------------------------------------ nested draws
def test_nested_draws_are_nested():
    from analysis.common import nested_ids

    ids = np.arange(1000, 2500)
    for rep in range(3):
        previous = set()
        for n in (100, 200, 500, 900, 1000):
            draw = nested_ids(ids, n, rep, seed=7)
            assert len(draw) == n == len(set(draw.tolist()))
            assert previous <= set(draw.tolist())
            previous = set(draw.tolist())
    np.testing.assert_array_equal(nested_ids(ids, 300, 1, 7), nested_ids(ids, 300, 1, 7))
    assert set(nested_ids(ids, 300, 0, 7)) != set(nested_ids(ids, 300, 1, 7))
    assert set(nested_ids(ids, 300, 0, 7)) != set(nested_ids(ids, 300, 0, 8))
    with pytest.raises(ValueError):
        nested_ids(ids, 2000, 0, 7)


# ------------------------------------------------------------------------------------------------ report
def fake_results():
    summary = pd.DataFrame({"n_train": [100, 100, 200, 200], "method": ["cliff", "lstm"] * 2,
                            "ade_mean": [6.0, 9.0, 5.9, 8.0], "ade_mean_std": [0.1, 0.8, 0.1, 0.5]})
    de = StageResult(name="data_efficiency", title="Data efficiency", text="Some words.",
                     tables={"data_efficiency": summary, "long": pd.DataFrame({"i": np.arange(100)})},
                     figures=[("figures/data_efficiency.png", "ADE against N")],
                     claims=[{"claim": "CLiFF beats LSTM", "paper": "yes", "this_run": "2/2 N", "holds": True}],
                     numbers={"x": np.float64(1.5)})
    return {"data_efficiency": de}


def test_report_from_fake_results(tmp_path):
    records = [StageRecord("data_efficiency", 12.34, hits=3, misses=5, reused_s=40.0),
               StageRecord("map_kl", 0.5, status="failed", error="RuntimeError: nope")]
    info = {"synthetic": True, "looked_for": "/nowhere/atc", "source": "synthetic mall", "notes": ["1 Hz note"]}
    report = paper.write_report(tmp_path, PaperSettings.quick(), info, records, fake_results(), total_s=99.0,
                                command="bayes-cliff paper --quick")
    text = report.read_text()
    for needle in ("# CLiFF-LHMP", "bayes-cliff paper --quick", "synthetic scene", "`atc`", "1 Hz note",
                   "| CLiFF beats LSTM | yes | 2/2 N | yes |", "![ADE against N](figures/data_efficiency.png)",
                   "| data_efficiency | 12.3 | 3 | 5 | 40.0 | ok |", "stage `map_kl` failed (RuntimeError: nope)",
                   "Some words.", "| 100 | cliff | 6 | 0.1 |", "[long](tables/long.csv) (100 rows)",
                   "| repetitions | `2` |", "| numpyro |"):
        assert needle in text, needle
    summary = json.loads((tmp_path / "results.json").read_text())
    assert summary["numbers"]["data_efficiency"]["x"] == 1.5 and summary["stages"][1]["status"] == "failed"


def test_markdown_table():
    md = paper.markdown_table(pd.DataFrame({"a": [1.23456, np.nan], "b": ["x|y", "z"], "c": [True, False]}))
    assert md.splitlines() == ["| a | b | c |", "| --- | --- | --- |", "| 1.23 | x\\|y | yes |", "|  | z | no |"]


def test_run_orchestrates_stages(tmp_path, monkeypatch):
    """run() imports each stage module, times it, keeps going after a failure and writes the report."""
    modules = {
        "data_efficiency": types.SimpleNamespace(run=lambda ctx: fake_results()["data_efficiency"]),
        "horizons": types.SimpleNamespace(run=lambda ctx: (_ for _ in ()).throw(RuntimeError("broken"))),
    }
    monkeypatch.setattr(paper, "analysis_module", lambda name: modules[name])
    result = paper.run(PaperSettings.quick(), tmp_path, stages=["data_efficiency", "horizons"], progress=False,
                       loader=lambda ctx: types.SimpleNamespace(info={"source": "fake"}))
    assert not result.ok and [r.status for r in result.records] == ["ok", "failed"]
    assert "source: fake" in result.report.read_text()
    again = paper.run(PaperSettings.quick(), tmp_path, stages=["data_efficiency"], progress=False,
                      loader=lambda ctx: types.SimpleNamespace(info={}))
    assert again.ok and len((tmp_path / "runs.jsonl").read_text().splitlines()) == 2
    assert "Runs into this folder" in again.report.read_text()
    with pytest.raises(paper.SettingsError):
        paper.run(PaperSettings.quick(), tmp_path, stages=["nope"])


def test_settings_presets_and_cli_parser():
    q, f = PaperSettings.quick(), PaperSettings.full()
    assert q.quick_run and not f.quick_run and f.repetitions >= 5 and f.sizes == tuple(range(100, 1001, 100))
    assert f.kl_pairs == ((1000, 100), (200, 100), (600, 500), (1000, 900)) and f.horizon == 60.0
    with pytest.raises(paper.SettingsError):
        PaperSettings.quick(kl_pairs=((100, 400),))
    import argparse

    from bayes_cliff.cli import paper as command

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args(["--quick", "--out", "x", "--stages", "map_kl"])
    assert args.quick and args.out == "x" and args.stages == "map_kl"


# ------------------------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def tiny_synthetic_run(tmp_path_factory):
    """The map-KL stage on a tiny synthetic scene (no real data), run twice."""
    out = tmp_path_factory.mktemp("paper")
    settings = PaperSettings.quick(sizes=(20, 40), repetitions=1, kl_pairs=((40, 20),), kl_samples=200,
                                   horizon_sizes=(20,), uncertainty_sizes=(20,), synthetic_people=90,
                                   min_duration=30.0, horizon=10.0, horizons=(5.0, 10.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)  # the stages let the repairs of the input through
        first = paper.run(settings, out, data_dir=out / "no-data-here", stages=["map_kl"], progress=False)
        second = paper.run(settings, out, data_dir=out / "no-data-here", stages=["map_kl"], progress=False)
    return out, first, second


def test_tiny_stage_end_to_end_on_synthetic(tiny_synthetic_run):
    out, first, second = tiny_synthetic_run
    assert first.ok, first.records
    rec1, rec2 = first.records[0], second.records[0]
    assert rec1.misses >= 3 and rec1.hits == 0  # two maps + one KL dataset computed
    assert rec2.misses == 0 and rec2.hits >= 1  # the rerun only reloads
    table = pd.read_csv(out / "tables" / "map_kl_summary.csv")
    assert table["kl_pq"].iloc[0] >= 0 and table["cells_both"].iloc[0] > 0
    pixels = matplotlib.image.imread(out / "figures" / "map_kl.png")
    assert pixels.shape[0] > 200 and pixels[..., :3].std() > 0.05  # drawn, not blank
    grey = np.abs(pixels[..., 0] - pixels[..., 2]) < 0.01
    warm = (pixels[..., 0] - pixels[..., 2]) > 0.3  # YlOrRd squares over the grey floor plan
    assert grey.mean() > 0.2 and warm.sum() > 100
    assert (out / "figures" / "map_kl.pdf").read_bytes().startswith(b"%PDF")
    text = first.report.read_text()
    assert "synthetic" in text and "![" in text


def test_a_json_cached_table_with_nan_reads_back_numeric(tmp_path):
    from analysis.uncertainty import numeric_frame

    cache = Cache(tmp_path)
    table = {"parameter": ["mu_theta[0]", "mu_theta[1]"], "r_hat": [1.002, float("nan")], "ess_bulk": [512.0, None]}
    cache.get("t", {"a": 1}, lambda: table, kind="json")
    again = cache.get("t", {"a": 1}, lambda: pytest.fail("recomputed"), kind="json")  # from disk: NaN is "nan"
    frame = numeric_frame(again, text=("parameter",))
    assert frame["r_hat"].dtype == float and frame["ess_bulk"].dtype == float
    assert frame["r_hat"].max() == 1.002 and frame["r_hat"].isna().sum() == 1 and frame["ess_bulk"].isna().sum() == 1
    assert list(frame["parameter"]) == table["parameter"]
