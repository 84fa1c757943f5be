"""``predict``: CLiFF-LHMP, CVM or the LSTM for every selected person of a Trajectories.

One function, in four steps: resolve the settings (:mod:`bayes_cliff.prediction.settings`: preset, ``[rollout]`` table
of a configuration, explicit values), select the people and their start states
(:mod:`bayes_cliff.prediction.selection`), then hand them to the method: :mod:`bayes_cliff.prediction.cliff` for
CLiFF-LHMP and CVM, :mod:`bayes_cliff.prediction.lstm` for the LSTM baseline.

Modes: ``reference`` reproduces the published code (squared distance < r_s, the location with the highest
observation ratio, observed speed kept). ``default`` uses the true radius (distance < r_s); every other rule
is that of the reference unless docs/prediction-modes.md shows a measured gain (see
:data:`~bayes_cliff.prediction.settings.MODES`).
"""

from __future__ import annotations

import jax

from bayes_cliff.errors import SettingsError
from bayes_cliff.prediction.selection import describe, select_people, start_states
from bayes_cliff.prediction.settings import (
    METHODS,
    MODES,
    PredictSettings,
    resolve_mode,
    resolve_preset,
    resolve_settings,
)


def predict(
    cmap_or_none,
    trajectories,
    *,
    method: str = "cliff",
    mode: str | None = None,
    preset: str | None = None,
    config=None,
    settings: PredictSettings | None = None,
    dt: float | None = None,
    horizon: float | None = None,
    beta: float | None = None,
    radius: float | None = None,
    samples: int | None = None,
    observe: int | None = None,
    min_duration: float | None = None,
    key: jax.Array | None = None,
    progress: bool = False,
    batch_people: int | None = None,
):
    """Predict every selected person of ``trajectories``; returns a
    :class:`~bayes_cliff.prediction.predictions.Predictions`.

    Args:
        cmap_or_none: a :class:`~bayes_cliff.maps.cliffmap.CliffMap` (point or posterior) for ``method="cliff"``;
            ignored for ``"cvm"``; for ``"lstm"`` the weights file or a loaded model (``bayes_cliff.prediction.lstm``).
        method: ``"cliff"``, ``"cvm"`` (one deterministic sample) or ``"lstm"`` (one sample).
        mode: ``"default"`` or ``"reference"`` (default: the configuration's or the preset's, else ``"default"``).
        preset: ``"thor"`` or ``"atc-paper"`` (:data:`~bayes_cliff.prediction.settings.PRESETS`, the ``[rollout]``
            tables of ``models/*.toml``).
        config: a model configuration (TOML path, shipped name or loaded mapping) whose ``[rollout]`` table sets
            the settings over the preset's, as ``bc.fit(config=...)`` reads its ``[grid]``/``[priors]``/``[fit]``.
        settings: a complete :class:`PredictSettings` (instead of the preset's / the defaults); the configuration's
            table and explicit arguments still go over it.
        dt [s], horizon [s], beta [1/rad²], radius r_s [m], samples, observe [points], min_duration [s]: explicit
            values over all of the above.
        key: ``jax.random`` key (required for ``"cliff"``); same key, same predictions.
        batch_people: people per jitted rollout call (default
            :data:`~bayes_cliff.prediction.cliff.BATCH_PEOPLE`); numbers do not depend on it when one batch holds
            everybody.
    """
    if method not in METHODS:
        raise SettingsError(f"predict: unknown method {method!r}; choose from {', '.join(METHODS)}")
    if mode is not None and mode not in MODES:
        raise SettingsError(f"predict: unknown mode {mode!r}; choose from {', '.join(MODES)}")
    preset = resolve_preset(preset, config=config)
    mode = resolve_mode(mode, preset=preset, config=config)
    rules = MODES[mode]
    s = resolve_settings(preset, config=config, base=settings, dt=dt, horizon=horizon, beta=beta, radius=radius,
                         samples=samples, observe=observe, min_duration=min_duration)
    if method == "cliff":
        if cmap_or_none is None:
            raise SettingsError("predict: method 'cliff' needs a map (--map)")
        if key is None:
            raise SettingsError("predict: method 'cliff' samples: pass key=jax.random.key(N)")
    tr, obs, counts = select_people(trajectories, s, rules)
    if len(tr) == 0:
        raise SettingsError(f"predict: no track of {trajectories.name or 'the data'} is left to predict "
                            f"({describe(counts)})")
    attrs = {"mode": mode, "preset": preset or "", "dt": float(s.dt), "horizon": float(s.horizon),
             "observe": int(obs), "min_duration": float(s.min_duration or 0.0), **counts}
    if s.report_horizons:
        attrs["report_horizons"] = [float(h) for h in s.report_horizons]
    if method == "lstm":
        return _predict_lstm(cmap_or_none, tr, obs, s, attrs)

    from bayes_cliff.prediction.cliff import BATCH_PEOPLE, predict_cliff

    st = start_states(tr, obs, s, rules, counts)
    return predict_cliff(cmap_or_none, st, s, rules, attrs, key=key, method=method, progress=progress,
                         batch_people=BATCH_PEOPLE if batch_people is None else batch_people)


def _predict_lstm(model, tr, observe: int, s: PredictSettings, attrs: dict):
    if model is None:
        raise SettingsError("predict: method 'lstm' needs trained weights (--weights FILE)")
    from bayes_cliff.prediction import lstm

    trained = lstm.load(model) if not isinstance(model, lstm.TrainedLSTM) else model
    pred = lstm.predict(trained, tr, observe=observe, horizon=s.horizon, dt=s.dt)
    pred.ds.attrs.update({**attrs, "samples": 1})
    return pred
