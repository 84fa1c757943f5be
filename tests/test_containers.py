"""Predictions container, atomic writes, model configuration loading."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from bayes_cliff import config
from bayes_cliff.atomic import atomic_path
from bayes_cliff.errors import InputError
from bayes_cliff.prediction.predictions import Predictions


def _pred():
    rng = np.random.default_rng(0)
    p, s, n = 3, 2, 4
    t = 100.0 + np.arange(n)[None, :] + np.arange(p)[:, None]
    alive = np.ones((p, s, n), bool)
    alive[1, 0, 2:] = False
    return Predictions.from_arrays([7, 9, 11], t, rng.normal(size=(p, s, n)), rng.normal(size=(p, s, n)), alive,
                                   method="cliff", attrs={"dt": 1.0, "mode": "reference"})


def test_predictions_parquet_round_trip(tmp_path):
    pred = _pred()
    pred.to_parquet(tmp_path / "p.parquet")
    back = Predictions.read_parquet(tmp_path / "p.parquet")
    assert back.method == "cliff" and back.ds.attrs["dt"] == 1.0 and back.ds.attrs["mode"] == "reference"
    for v in ("x", "y", "alive", "t"):
        np.testing.assert_array_equal(back.ds[v].values, pred.ds[v].values, err_msg=v)
    np.testing.assert_array_equal(back.ds["person"].values, [7, 9, 11])


def test_predictions_long_frame_order():
    df = _pred().to_frame()
    assert list(df.columns) == ["method", "person", "sample", "step", "t", "x", "y", "alive"]
    assert len(df) == 3 * 2 * 4
    row = df[(df.person == 9) & (df["sample"] == 0) & (df.step == 3)].iloc[0]
    assert not row.alive and row.t == 104.0


def test_predictions_bad_file(tmp_path):
    bad = tmp_path / "x.parquet"
    bad.write_text("not parquet")
    with pytest.raises(InputError, match="x.parquet"):
        Predictions.read_parquet(bad)


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.csv"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with atomic_path(target) as tmp:
        tmp.write_text("whole")
    assert target.read_text() == "whole" and list(tmp_path.iterdir()) == [target]


@dataclass(frozen=True)
class _Defaults:
    a: int = 1
    b: float = 2.0


def test_config_section_merges_and_rejects_unknown_keys(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text("[s]\na = 5\n")
    cfg = config.load(f)
    assert config.section(cfg, "s", _Defaults()) == _Defaults(a=5, b=2.0)
    assert config.section(cfg, "other", _Defaults()) == _Defaults()
    f.write_text("[s]\nc = 5\n")
    with pytest.raises(InputError, match="unknown key"):
        config.section(config.load(f), "s", _Defaults(), str(f))
    f.write_text("[s\n")
    with pytest.raises(InputError, match="TOML"):
        config.load(f)
