"""PaperSettings is built from the shipped protocol objects, and cache keys hash the objects the computations get."""

from __future__ import annotations

import dataclasses

from analysis.runner import PaperSettings, settings_hash
from bayes_cliff import config
from bayes_cliff.prediction.settings import PRESETS


def test_paper_protocol_is_read_from_the_atc_paper_preset_and_the_lstm_toml():
    s = PaperSettings.full()
    preset = PRESETS["atc-paper"]
    assert (s.horizon, s.dt, s.samples, s.min_duration, s.radius) == (preset.horizon, preset.dt, preset.samples,
                                                                       preset.min_duration, preset.radius)
    assert s.horizons == preset.report_horizons and s.mode == PRESETS.mode("atc-paper")
    p = s.predict_settings()
    assert dataclasses.replace(p, observe=None, observe_s=3.2) == preset  # the window in points at 1 Hz
    toml = config.table(config.load("lstm-atc-paper"), "lstm")
    assert s.lstm_settings() == toml  # the full run trains with the TOML's recipe (issue 13), budget included
    assert s.fit_config()["grid"]["resolution"] == 1.0 and s.priors() == config.table(config.load("atc-paper"),
                                                                                       "priors")
    q = PaperSettings.quick()
    assert q.predict_settings().horizon == q.lstm_settings().horizon == 20.0


def test_cache_keys_see_every_field_of_the_job_objects():
    s = PaperSettings.full()
    for job in (s.predict_settings(), s.lstm_settings(), s.grid_settings(), s.priors()):
        base = settings_hash({"job": job})
        for f in dataclasses.fields(job):
            value = getattr(job, f.name)
            other = (None if value is not None else 1.0) if not isinstance(value, (int, float)) else value + 1
            if isinstance(value, bool):
                other = not value
            changed = dataclasses.replace(job, **{f.name: other})
            assert settings_hash({"job": changed}) != base, f"{type(job).__name__}.{f.name} is not in the key"
