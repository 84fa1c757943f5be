"""Vanilla LSTM baseline: fits what it should fit, deterministic, round trip, bad input (small shapes, one compile)."""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import zipfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from bayes_cliff import config
from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.errors import InputError, SettingsError
from bayes_cliff.predict import lstm

#: one set of settings for every test, so the jitted train step compiles once (hidden 16, 3 + 8 steps)
SMALL = lstm.LSTMSettings(
    observe=3, dt=1.0, horizon=8.0, hidden_size=16, learning_rate=0.01, batch_size=32, max_steps=1000,
    eval_every=50, patience=100,
)  # fmt: skip


def straight_tracks(n: int = 128, points: int = 12, seed: int = 0, jitter: float = 0.0) -> Trajectories:
    """Constant-velocity tracks at 1 Hz with headings spread over the circle and speeds 0.6..1.6 m/s."""
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(n):
        v, h = rng.uniform(0.6, 1.6), -np.pi + 2 * np.pi * (p + 0.5) / n
        x0, y0 = rng.uniform(-20, 20, 2)
        tau = np.arange(points, dtype=float) + jitter * rng.uniform(-1, 1, points)
        rows.append(
            pd.DataFrame(
                {"person_id": p + 1, "t": 1000.0 + tau, "x": x0 + v * np.cos(h) * tau, "y": y0 + v * np.sin(h) * tau,
                 "speed": v, "heading": h}
            )
        )  # fmt: skip
    return Trajectories(pd.concat(rows, ignore_index=True), "straight")


@pytest.fixture(scope="module")
def tracks() -> Trajectories:
    return straight_tracks()


@pytest.fixture(scope="module")
def trained(tracks) -> lstm.TrainedLSTM:
    return lstm.train(tracks, SMALL, key=jax.random.key(0), progress=False)


@pytest.fixture(scope="module")
def saved(trained, tmp_path_factory):
    path = tmp_path_factory.mktemp("lstm") / "w.npz"
    lstm.save(trained, path)
    return path


def _leaves(model):
    return [np.asarray(a) for a in jax.tree.leaves(eqx.filter(model, eqx.is_array))]


def test_windows_interpolate_on_the_dt_grid():
    tr = straight_tracks(n=2, points=14, jitter=0.2)
    (t, xy), _ = lstm.tracks_of(tr)
    v = (xy[1] - xy[0]) / (t[1] - t[0])
    inputs, targets, groups = lstm.windows([(t, xy)], observe=3, n_steps=8, dt=1.0)
    assert inputs.shape[1:] == (3, 2) and targets.shape[1:] == (8, 2) and (groups == 0).all()
    np.testing.assert_allclose(targets[0], np.arange(1, 9)[:, None] * v, atol=1e-4)
    np.testing.assert_allclose(inputs[1:], np.broadcast_to(v, inputs[1:].shape), atol=1e-4)  # first may clamp
    assert lstm.is_complete(t, observe=3, n_steps=8, dt=1.0) and not lstm.is_complete(t, observe=3, n_steps=11, dt=1.0)


def test_scan_rollout_matches_the_python_loop(trained):
    inputs = np.random.default_rng(3).normal(size=(lstm.PREDICT_CHUNK, 3, 2)).astype(np.float32)
    fast = lstm.rollout_jit(trained.model, trained.norm, inputs, 8)  # the compilation prediction uses
    slow = eqx.filter_jit(lstm.rollout_loop)(trained.model, trained.norm, inputs, 8)  # jit: eager is slow here
    np.testing.assert_allclose(np.asarray(fast), np.asarray(slow), rtol=1e-5, atol=1e-5)


def test_loss_falls_to_near_zero_on_straight_tracks(trained):
    history = trained.info["history"]
    assert history[0][0] == 0 and history[0][2] > 1.0  # validation loss before training
    assert trained.info["best_val_loss"] < 0.01 and min(h[1] for h in history[1:]) < 0.01
    new = straight_tracks(n=5, seed=7)  # unseen tracks
    pred = lstm.predict(trained, new, observe=3, horizon=8.0, dt=1.0)
    truth = new.padded(columns=("x", "y"))[0]
    err = np.hypot(pred.ds["x"].values[:, 0] - truth[:, 3:12, 0], pred.ds["y"].values[:, 0] - truth[:, 3:12, 1])
    assert err.max() < 0.5, err.max()  # metres, after 8 s at about 1 m/s


def test_same_seed_same_weights_and_other_seed_differs(tracks):
    quick = dataclasses.replace(SMALL, max_steps=20, eval_every=10)
    a = lstm.train(tracks, quick, key=jax.random.key(5), progress=False)
    b = lstm.train(tracks, quick, key=jax.random.key(5), progress=False)
    c = lstm.train(tracks, quick, key=jax.random.key(6), progress=False)
    assert all(np.array_equal(x, y) for x, y in zip(_leaves(a.model), _leaves(b.model), strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(_leaves(a.model), _leaves(c.model), strict=True))
    assert a.info["history"] == b.info["history"]


def test_predictions_layout(trained, tracks):
    pred = lstm.predict(trained, tracks, observe=3, horizon=8.0, dt=1.0)
    ds = pred.ds
    assert dict(ds.sizes) == {"person": len(tracks), "sample": 1, "step": 9} and pred.method == "lstm"
    values, _ = tracks.padded(columns=("t", "x", "y"))
    np.testing.assert_allclose(ds["t"].values, values[:, 3:4, 0] + np.arange(9.0))  # step 0 = point `observe`
    np.testing.assert_allclose(ds["x"].values[:, 0, 0], values[:, 3, 1], rtol=1e-6)
    assert ds["alive"].values.all() and np.isfinite(ds["x"].values).all()
    short = lstm.predict(trained, tracks, observe=3, horizon=4.0, dt=1.0)  # a shorter horizon is a prefix
    np.testing.assert_allclose(short.ds["x"].values, ds["x"].values[..., :5], rtol=1e-6)


def test_short_tracks_are_predicted_to_the_full_horizon_and_tiny_ones_dropped(trained):
    f = straight_tracks(n=3, points=6).frame
    tr = Trajectories(f[(f["person_id"] < 3) | (f["t"] < 1003.0)], "mixed")  # person 3 has only 3 points
    with pytest.warns(UserWarning, match="dropped 1 track"):
        pred = lstm.predict(trained, tr, observe=3, horizon=8.0, dt=1.0)
    assert list(pred.ds["person"].values) == [1, 2] and pred.n_steps == 9


def test_save_load_round_trip_gives_identical_predictions(trained, saved, tracks):
    loaded = lstm.load(saved)
    assert loaded.settings == trained.settings and loaded.path == str(saved)
    a = lstm.predict(trained, tracks, observe=3, horizon=8.0, dt=1.0)
    b = lstm.predict(saved, tracks, observe=3, horizon=8.0, dt=1.0)
    assert np.array_equal(a.ds["x"].values, b.ds["x"].values) and np.array_equal(a.ds["y"].values, b.ds["y"].values)
    assert b.ds.attrs["weights"] == str(saved)


@pytest.mark.parametrize(("observe", "horizon", "dt"), [(4, 8.0, 1.0), (3, 8.0, 0.5), (3, 12.0, 1.0)])
def test_weights_from_another_configuration_name_the_file(saved, tracks, observe, horizon, dt):
    with pytest.raises(InputError, match="trained for observe=3") as err:
        lstm.predict(saved, tracks, observe=observe, horizon=horizon, dt=dt)
    assert str(saved) in str(err.value)


def _rewrite(src, dst, header=None, weights=None):
    with np.load(src) as npz:
        h, w = json.loads(str(npz["header"])), npz["weights"]
    if header:
        header(h)
    with open(dst, "wb") as fh:
        np.savez(fh, header=np.array(json.dumps(h)), weights=w if weights is None else weights)
    return dst


def test_bad_weights_files_raise_input_error_naming_the_file(saved, tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(saved.read_bytes()[:200])
    cases = {
        tmp_path / "missing.npz": "not found",
        garbage: "not a readable",
        truncated: "not a readable",
        _rewrite(saved, tmp_path / "v99.npz", header=lambda h: h.update(version=99)): "version 99",
        _rewrite(saved, tmp_path / "fmt.npz", header=lambda h: h.update(format="other")): "not a bayes-cliff",
        _rewrite(saved, tmp_path / "hid.npz", header=lambda h: h["settings"].update(hidden_size=32)): "do not match",
        _rewrite(saved, tmp_path / "cut.npz", weights=np.zeros(10, np.uint8)): "do not match",
    }
    for path, message in cases.items():
        with pytest.raises(InputError, match=message) as err:
            lstm.load(path)
        assert str(path) in str(err.value)
    with zipfile.ZipFile(tmp_path / "nohdr.npz", "w") as zf:
        buf = io.BytesIO()
        np.save(buf, np.zeros(3))
        zf.writestr("weights.npy", buf.getvalue())
    with pytest.raises(InputError, match="nohdr.npz"):
        lstm.load(tmp_path / "nohdr.npz")


def test_nan_loss_stops_and_nothing_is_saved(tmp_path, tracks, trained):
    inputs, targets, groups = lstm.windows(lstm.tracks_of(tracks), observe=3, n_steps=8, dt=1.0)
    targets[:, 2, 0] = np.nan  # same shapes as the fixture's training: no new compilation
    with pytest.raises(lstm.TrainingDiverged, match="loss became nan"):
        lstm.fit_arrays(inputs, targets, groups, SMALL, key=jax.random.key(0), progress=False)
    nan_model = eqx.tree_at(lambda m: m.head.bias, trained.model, jnp.full(2, jnp.nan))
    bad = dataclasses.replace(trained, model=nan_model)
    with pytest.raises(SettingsError, match="non-finite"):
        lstm.save(bad, tmp_path / "nan.npz")
    assert not (tmp_path / "nan.npz").exists()


def test_too_few_long_tracks_is_a_settings_error(tracks):
    short = straight_tracks(n=4, points=10)
    with pytest.raises(SettingsError, match="found 0 track.*need 2"):
        lstm.train(short, SMALL, key=jax.random.key(0))
    with pytest.raises(SettingsError, match=f"found {len(tracks)} track.*need {len(tracks) + 1}"):
        lstm.train(tracks, SMALL, key=jax.random.key(0), tracks=len(tracks) + 1)
    with pytest.raises(SettingsError, match="at least 2"):
        lstm.train(tracks, SMALL, key=jax.random.key(0), tracks=1)


def test_paper_model_toml_and_cli(tmp_path, tracks):
    from pathlib import Path

    from bayes_cliff.cli import train_lstm

    paper = Path(__file__).resolve().parents[2] / "models" / "lstm-atc-paper.toml"
    s = config.section(config.load(paper), "lstm", lstm.LSTMSettings(), str(paper)).check()
    assert (s.hidden_size, s.learning_rate, s.observe, s.dt, s.horizon) == (128, 0.003, 3, 1.0, 60.0)

    csv = tmp_path / "tracks.csv"
    tracks.frame[["person_id", "t", "x", "y"]].to_csv(csv, index=False)
    model = tmp_path / "small.toml"
    model.write_text(
        "[lstm]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in dataclasses.asdict(SMALL).items()) + "\n"
    )
    parser = argparse.ArgumentParser()
    train_lstm.add_arguments(parser)
    out = tmp_path / "out" / "w.npz"
    args = parser.parse_args(
        ["--data", str(csv), "--format", "csv", "--out", str(out), "--model", str(model), "--max-steps", "3",
         "--seed", "1", "--tracks", "10"]
    )  # fmt: skip
    assert train_lstm.run(args) == 0
    loaded = lstm.load(out)
    assert loaded.settings.max_steps == 3 and loaded.settings.hidden_size == 16 and loaded.info["seed"] == 1
    assert loaded.info["tracks"] == 10 and loaded.info["train_tracks"] + loaded.info["val_tracks"] == 10
    args = parser.parse_args(["--data", str(csv), "--format", "csv", "--out", str(out), "--horizon", "30"])
    with pytest.raises(SettingsError, match="found 0 track"):
        train_lstm.run(args)


def test_data_at_another_rate_is_resampled_to_dt(trained):
    f = straight_tracks(n=4, points=23).frame
    fast = Trajectories(f.assign(t=1000.0 + (f["t"] - 1000.0) / 2), "2 Hz")  # 2 Hz, 11 s per track
    with pytest.warns(UserWarning, match="resampled 4 tracks from 2 Hz"):
        assert len(lstm.training_candidates(fast, SMALL)) == 4
    with pytest.warns(UserWarning, match="resampled"):
        pred = lstm.predict(trained, fast, observe=3, horizon=8.0, dt=1.0)
    np.testing.assert_allclose(pred.ds["t"].values[:, 0], 1003.0)  # point 3 of the 1 Hz track
