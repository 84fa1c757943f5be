"""predict(): selection, start states, modes, presets, bad input; the predict/evaluate CLI; the THÖR check."""

from __future__ import annotations

import json
import math
import warnings

import jax
import matplotlib.image
import numpy as np
import pandas as pd
import pytest

from bayes_cliff.cli import main as cli
from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.evaluation.metrics import evaluate
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.io import write_csv
from bayes_cliff.plot import COLORS
from bayes_cliff.prediction.methods import predict
from bayes_cliff.prediction.settings import PRESETS, resolve_settings
from tests.conftest import need
from tests.plot.conftest import has_colour

# 2 people predicted x 4 samples x 8 steps: the shapes of tests/test_rollout.py, so the compilation is shared
KW = dict(dt=1.0, horizon=7.0, samples=4, observe=3, beta=1.0, radius=1.0)


def walk(pid, n, x0, y0, vx, vy=0.0, t0=0.0):
    t = t0 + np.arange(n, dtype=float)
    return pd.DataFrame({"person_id": pid, "t": t, "x": x0 + vx * (t - t0), "y": y0 + vy * (t - t0),
                         "speed": math.hypot(vx, vy), "heading": math.atan2(vy, vx)})


@pytest.fixture(scope="module")
def scene():
    """A 1 m field of locations over x in [0, 30], y in [-3, 3], two components each (mostly +x at 1.2 m/s)."""
    xs, ys = np.meshgrid(np.arange(0.0, 31.0), np.arange(-3.0, 4.0), indexing="ij")
    rows = []
    for x, y in zip(xs.ravel(), ys.ravel(), strict=True):
        rows.append(dict(x=x, y=y, theta=0.0, rho=1.2, c_tt=0.05, c_tr=0.0, c_rt=0.0, c_rr=0.01, weight=0.8,
                         motion_ratio=1.0, observation_ratio=0.5))
        rows.append(dict(x=x, y=y, theta=0.3, rho=1.0, c_tt=0.05, c_tr=0.0, c_rt=0.0, c_rr=0.01, weight=0.2,
                         motion_ratio=1.0, observation_ratio=0.5))
    cmap = CliffMap.from_table(pd.DataFrame(rows))
    tracks = pd.concat([
        walk(1, 20, 1.0, 0.0, 1.0),  # walks through the map
        walk(2, 20, 1.0, 50.0, 1.0),  # starts far outside the map: empty prediction
        walk(3, 4, 2.0, 1.0, 1.0),  # 4 points <= observe + 1: skipped
        walk(4, 20, 5.0, -1.0, 0.02),  # standing (moves 0.2 m in 10 samples): skipped
    ])
    return cmap, Trajectories(tracks, "scene")


def test_predict_selects_people_and_fills_predictions(scene):
    cmap, tr = scene
    with pytest.warns(DataWarning) as rec:
        pred = predict(cmap, tr, key=jax.random.key(0), **KW)
    text = " ".join(str(w.message) for w in rec)
    assert "skipped 1 track(s) with at most 3 + 1 points" in text
    assert "skipped 1 standing track(s)" in text
    assert "1 of 2 people start where the map has no location" in text
    assert pred.ds["x"].shape == (2, 4, 8) and list(pred.ds["person"].values) == [1, 2]
    a = pred.ds.attrs
    assert (a["n_short"], a["n_standing"], a["n_outside_map"], a["observe"]) == (1, 1, 1, 3)
    alive = pred.ds["alive"].values
    assert not alive[1].any() and alive[0, :, 0].all()
    # start state: point O = 3 (t = 3, x = 4); positions never NaN
    np.testing.assert_allclose(pred.ds["t"].values[0, :2], [3.0, 4.0])
    np.testing.assert_allclose(pred.ds["x"].values[0, :, 0], 4.0)
    assert np.isfinite(pred.ds["x"].values).all()
    # same key, same predictions
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        again = predict(cmap, tr, key=jax.random.key(0), **KW)
    np.testing.assert_array_equal(again.ds["x"].values, pred.ds["x"].values)
    table = evaluate(pred, tr, horizons=[1, 7])
    assert table["n_people"].tolist() == [1, 1] and table["alive_share"].iloc[0] == 0.5


def test_cvm_and_reference_steps(scene):
    cmap, tr = scene
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        cvm = predict(None, tr, method="cvm", **KW)
        ref = predict(cmap, tr, mode="reference", key=jax.random.key(1), **KW)
    assert cvm.ds["x"].shape == (2, 1, 8) and cvm.ds["alive"].values.all()
    np.testing.assert_allclose(cvm.ds["x"].values[0, 0], 4.0 + np.arange(8), atol=1e-5)
    # reference: horizon min(floor(19 - 3), 7) = 7 -> int(7 / 1) + 1 = 8 states; times by repeated addition
    assert ref.ds.attrs["n_steps"] == [8, 8] and ref.ds.attrs["radius_sq"] == 1.0
    assert evaluate(cvm, tr, horizons=[7])["ade_mean"].iloc[0] < 1e-5


def test_settings_and_bad_input(scene):
    cmap, tr = scene
    s = resolve_settings("thor")
    assert (s.observe, s.dt, s.radius, s.beta, s.horizon, s.samples, s.min_duration) == (8, 0.4, 0.5, 1.0, 12.0,
                                                                                          20, None)
    assert resolve_settings("thor", dt=0.8).dt == 0.8
    a = PRESETS["atc-paper"]
    assert (a.observe_s, a.dt, a.radius, a.horizon, a.min_duration) == (3.2, 1.0, 1.0, 60.0, 60.0)
    from bayes_cliff.cli import predict as command

    assert set(command.PRESETS) == set(PRESETS) and set(command.MODES) == {"default", "reference"}
    bad = [dict(horizon=0.0), dict(horizon=-1.0), dict(dt=0.0), dict(dt=-0.4), dict(samples=0), dict(radius=0.0),
           dict(beta=-1.0), dict(horizon=0.5, dt=1.0)]
    for kw in bad:
        with pytest.raises(SettingsError):
            predict(cmap, tr, key=jax.random.key(0), **{**KW, **kw})
    with pytest.raises(SettingsError, match="preset"):
        predict(cmap, tr, preset="nope", key=jax.random.key(0))
    with pytest.raises(SettingsError, match="key"):
        predict(cmap, tr, **KW)
    with pytest.raises(SettingsError, match="map"):
        predict(None, tr, key=jax.random.key(0), **KW)
    with pytest.raises(SettingsError, match="weights"), warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        predict(None, tr, method="lstm", **KW)
    with pytest.raises(SettingsError, match="no track"), warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        predict(cmap, tr, key=jax.random.key(0), **{**KW, "min_duration": 100.0})


@pytest.fixture()
def only_our_commands(monkeypatch):
    monkeypatch.setattr(cli, "COMMANDS", {"predict": "predict", "evaluate": "evaluate"})


def test_cli_predict_evaluate(scene, tmp_path, capsys, only_our_commands):
    cmap, tr = scene
    write_csv(cmap, tmp_path / "map.csv")
    tr.frame[["person_id", "t", "x", "y"]].to_csv(tmp_path / "tracks.csv", index=False)
    data = ["--data", str(tmp_path / "tracks.csv"), "--format", "csv"]
    flags = ["--dt", "1", "--horizon", "7", "--samples", "4", "--observe", "3", "--radius", "1", "--seed", "3"]
    out = tmp_path / "pred.parquet"
    assert cli.main(["predict", "--map", str(tmp_path / "map.csv"), *data, "--out", str(out), *flags,
                     "--plot", str(tmp_path / "pred.png")]) == 0
    assert out.is_file()
    pixels = matplotlib.image.imread(tmp_path / "pred.png")  # the figure shows the observed part and the samples
    assert has_colour(pixels, COLORS["observed"]) and has_colour(pixels, COLORS["cliff"])
    assert "predicted 2 people x 4 samples x 8 steps" in capsys.readouterr().out
    metrics = tmp_path / "metrics.csv"
    assert cli.main(["evaluate", "--pred", str(out), *data, "--out", str(metrics), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    table = pd.read_csv(metrics)
    assert list(table.columns[:10]) == ["method", "horizon_s", "n_people", "ade_mean", "fde_mean", "ade_min5",
                                        "fde_min5", "ade_min20", "fde_min20", "alive_share"]
    assert [r["horizon_s"] for r in rows] == table["horizon_s"].tolist() == [1.0, 2, 3, 4, 5, 6, 7]
    assert rows[0]["n_people"] == 1 and isinstance(rows[0]["n_people"], int)
    # one-line errors, exit status 2
    for argv, msg in [(["predict", *data, "--out", str(out)], "--map"),
                      (["predict", *data, "--out", str(out), "--method", "lstm"], "--weights"),
                      (["predict", "--map", str(tmp_path / "map.csv"), *data, "--out", str(out), "--horizon", "0"],
                       "horizon"),
                      (["predict", "--map", str(tmp_path / "nope.csv"), *data, "--out", str(out)], "not found")]:
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert msg in err[-1] and err[-1].startswith("bayes-cliff predict: error:")


@pytest.mark.realdata
def test_thor_reference_mode_matches_the_published_numbers(data_dir):
    from bayes_cliff.data.readers import read
    from bayes_cliff.maps.io import read_csv

    tr = read(str(need(data_dir / "thor1" / "exp-1-run-2.csv")), "thor")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        cmap = read_csv(need(data_dir / "thor1" / "thor1_cliff.csv"))
        runs = [evaluate(predict(cmap, tr, mode="reference", preset="thor", key=jax.random.key(s)), tr)
                for s in range(3)]
        cvm = evaluate(predict(None, tr, method="cvm", mode="reference", preset="thor"), tr).set_index("horizon_s")
    mean = pd.concat(runs).drop(columns="method").groupby("horizon_s").mean()
    assert runs[0]["n_people"].iloc[0] == 44 and len(tr.moving()) >= 62
    readme = {4.0: (0.63, 1.21, 0.32, 0.52, 1.02), 8.0: (1.19, 2.32, 0.77, 1.14, 2.37)}
    for h, (ade, fde, best, cvm_ade, cvm_fde) in readme.items():
        assert mean.loc[h, "ade_mean"] == pytest.approx(ade, rel=0.06)
        assert mean.loc[h, "fde_mean"] == pytest.approx(fde, rel=0.07)
        assert mean.loc[h, "ade_min20"] == pytest.approx(best, rel=0.06)
        assert cvm.loc[h, "ade_mean"] == pytest.approx(cvm_ade, abs=0.006)  # deterministic: to the rounding
        assert cvm.loc[h, "fde_mean"] == pytest.approx(cvm_fde, abs=0.006)


def test_lstm_is_wired_through_predict(scene, monkeypatch):
    """predict(method="lstm") selects the same people, then calls bayes_cliff.prediction.lstm.load and .predict."""
    from bayes_cliff.prediction import lstm
    from bayes_cliff.prediction.predictions import Predictions

    calls = {}

    def fake_predict(model, trajectories, *, observe, horizon, dt):
        calls.update(model=model, ids=list(trajectories.person_ids), observe=observe, horizon=horizon, dt=dt)
        p, n = len(trajectories), int(horizon / dt) + 1
        xy = np.zeros((p, 1, n))
        return Predictions.from_arrays(trajectories.person_ids, np.zeros((p, n)), xy, xy, np.ones((p, 1, n)), "lstm")

    class Loaded:  # stands for lstm.TrainedLSTM
        pass

    monkeypatch.setattr(lstm, "TrainedLSTM", Loaded)
    monkeypatch.setattr(lstm, "load", lambda path: ("loaded", path))
    monkeypatch.setattr(lstm, "predict", fake_predict)
    _, tr = scene
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        pred = predict("weights.lstm", tr, method="lstm", **{k: KW[k] for k in ("dt", "horizon", "observe")})
    assert calls == dict(model=("loaded", "weights.lstm"), ids=[1, 2], observe=3, horizon=7.0, dt=1.0)
    assert pred.method == "lstm" and pred.ds.attrs["n_standing"] == 1 and pred.ds.attrs["mode"] == "default"
