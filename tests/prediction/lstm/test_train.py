"""LSTM training: fits straight tracks, deterministic, stops on NaN, too few tracks, the paper TOML and CLI."""

from __future__ import annotations

import argparse
import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from bayes_cliff import config
from bayes_cliff.errors import SettingsError
from bayes_cliff.prediction import lstm
from tests.prediction.lstm.conftest import SMALL, _leaves, straight_tracks


def test_loss_falls_to_near_zero_on_straight_tracks(trained):
    history = trained.info["history"]
    assert history[0][0] == 0 and history[0][2] > 1.0  # validation loss before training
    assert trained.info["best_val_loss"] < 0.01 and min(h[1] for h in history[1:]) < 0.01
    new = straight_tracks(n=5, seed=7)  # unseen tracks
    pred = lstm.predict(trained, new, observe=3, horizon=8.0, dt=1.0)
    truth = new.padded(columns=("x", "y"))[0]
    err = np.hypot(pred.ds["x"].values[:, 0] - truth[:, 3:12, 0], pred.ds["y"].values[:, 0] - truth[:, 3:12, 1])
    assert err.max() < 0.5, err.max()  # metres, after 8 s at about 1 m/s


def test_record_says_what_ended_training_and_keeps_the_best_check(trained):
    info = trained.info
    assert info["stop_reason"] in ("patience", "budget")
    assert (info["stop_reason"] == "budget") == (info["steps"] == SMALL.max_steps)
    table = lstm.curves_table(info)
    assert list(table.columns) == [*lstm.curves.COLUMNS, "best"]
    best = table[table["best"]]
    assert len(best) == 1 and best["val_loss"].iloc[0] == table["val_loss"].min() == info["best_val_loss"]
    assert int(best["step"].iloc[0]) == info["best_step"]
    lr = table["learning_rate"].to_numpy()
    assert lr[0] == SMALL.learning_rate and np.all(np.diff(lr) <= 0) and lr.min() >= SMALL.min_learning_rate
    # a row's rate is the one used up to its check: a cut decided at a check shows in the next row
    cut_steps = [int(s) for s, a, b in zip(table["step"][:-1], lr[:-1], lr[1:], strict=True) if b < a]
    assert cut_steps == info["lr_cuts"]


def test_patience_stops_training_on_a_flat_validation_curve(tracks):
    flat = dataclasses.replace(SMALL, learning_rate=1e-9, min_learning_rate=1e-9, max_steps=200, eval_every=10,
                               patience=3, min_improvement=0.01)
    info = lstm.train(tracks, flat, key=jax.random.key(5), progress=False).info
    # the check at step 10 sets the reference, the next 3 checks are stale (< 1% better): stop at step 40
    assert info["stop_reason"] == "patience" and info["steps"] == 40 and info["lr_cuts"] == []


def test_same_seed_same_weights_and_other_seed_differs(tracks):
    quick = dataclasses.replace(SMALL, max_steps=20, eval_every=10)
    a = lstm.train(tracks, quick, key=jax.random.key(5), progress=False)
    b = lstm.train(tracks, quick, key=jax.random.key(5), progress=False)
    c = lstm.train(tracks, quick, key=jax.random.key(6), progress=False)
    assert all(np.array_equal(x, y) for x, y in zip(_leaves(a.model), _leaves(b.model), strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(_leaves(a.model), _leaves(c.model), strict=True))
    assert a.info["history"] == b.info["history"]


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

    paper = Path(__file__).resolve().parents[3] / "models" / "lstm-atc-paper.toml"
    s = config.table(config.load(paper), "lstm", source=str(paper)).check()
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
    assert loaded.info["stop_reason"] == "budget" and loaded.info["steps"] == 3  # 3 steps < any patience
    curves = pd.read_csv(tmp_path / "out" / "w.curves.csv")
    assert list(curves["step"]) == [0, 3] and curves["best"].sum() == 1 and np.isnan(curves["train_loss"][0])
    import matplotlib.image

    png = matplotlib.image.imread(tmp_path / "out" / "w.curves.png")  # a drawn figure, not a blank canvas
    assert png.shape[0] > 100 and png[..., :3].std() > 0.05
    assert loaded.info["tracks"] == 10 and loaded.info["train_tracks"] + loaded.info["val_tracks"] == 10
    args = parser.parse_args(["--data", str(csv), "--format", "csv", "--out", str(out), "--horizon", "30"])
    with pytest.raises(SettingsError, match="found 0 track"):
        train_lstm.run(args)
