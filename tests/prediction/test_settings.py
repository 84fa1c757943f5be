"""Prediction settings: the presets are the shipped [rollout] tables; defaults < preset < table < explicit; checks."""

from __future__ import annotations

import dataclasses
import sys
import tomllib
from pathlib import Path

import pytest

from bayes_cliff.errors import InputError, SettingsError
from bayes_cliff.prediction import settings as ps

ROOT = Path(__file__).resolve().parents[2]


def test_presets_are_the_rollout_tables_of_the_shipped_models():
    assert set(ps.PRESETS) == {"atc-paper", "thor"}
    a = ps.PRESETS["atc-paper"]
    assert (a.observe, a.observe_s, a.dt, a.horizon, a.beta, a.radius, a.samples, a.min_duration) == (
        None, 3.2, 1.0, 60.0, 1.0, 1.0, 20, 60.0)
    assert a.report_horizons == (10.0, 20.0, 30.0, 40.0, 50.0, 60.0)
    t = ps.resolve_settings("thor")
    assert (t.observe, t.dt, t.radius, t.horizon, t.samples, t.min_duration, t.report_horizons) == (
        8, 0.4, 0.5, 12.0, 20, None, (4.0, 8.0, 12.0))
    raw = tomllib.loads((ROOT / "models" / "atc-paper.toml").read_text())["rollout"]
    assert raw["dt"] == a.dt and raw["radius"] == a.radius  # nowhere else holds these numbers
    assert ps.PRESETS.mode("atc-paper") == "default"
    with pytest.raises(SettingsError, match="unknown preset"):
        ps.resolve_settings("nope")


def test_settings_resolve_defaults_preset_table_explicit(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text('[rollout]\npreset = "thor"\nbeta = 3.0\nsamples = 7\nmode = "reference"\nobserve_s = 2.0\n')
    s = ps.resolve_settings(config=f, samples=2)
    assert (s.beta, s.samples, s.dt, s.observe, s.observe_s) == (3.0, 2, 0.4, None, 2.0)
    assert ps.resolve_mode(config=f) == "reference" and ps.resolve_mode("default", config=f) == "default"
    assert ps.resolve_settings(config=f, observe=5).observe == 5  # explicit points clear the table's seconds
    assert ps.resolve_settings(config={"rollout": {"dt": 0.8}}).dt == 0.8  # a loaded mapping
    f.write_text("[rollout]\nspeed = 1\n")
    with pytest.raises(InputError, match="unknown key"):
        ps.resolve_settings(config=f)


def test_settings_module_does_not_import_jax():
    import subprocess

    code = "import sys, bayes_cliff.prediction.settings as s; dict(s.PRESETS); print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


@pytest.mark.parametrize("bad", [dict(horizon=0.0), dict(dt=-0.4), dict(samples=0), dict(samples=2.5),
                                 dict(radius=0.0), dict(beta=-1.0), dict(horizon=0.5, dt=1.0), dict(observe=0),
                                 dict(min_duration=-1.0)])
def test_values_that_cannot_run_are_settings_errors(bad):
    with pytest.raises(SettingsError):
        ps.resolve_settings(**bad)
    with pytest.raises(SettingsError, match="unknown setting"):
        ps.resolve_settings(speed=1.0)
    with pytest.raises(SettingsError):
        ps.check_settings(dataclasses.replace(ps.PredictSettings(), observe=None, observe_s=None))


def test_rollout_table_has_every_setting_plus_preset_and_mode():
    fields = {f.name for f in dataclasses.fields(ps.RolloutTable)}
    assert fields == {f.name for f in dataclasses.fields(ps.PredictSettings)} | {"preset", "mode"}
    assert all(v is None for v in dataclasses.asdict(ps.RolloutTable()).values())


@pytest.mark.parametrize("name", ["speed_pull", "heading_sd", "speed_sd", "pace_sd", "search_sd", "memory_s",
                                  "resp_temp", "blend_s", "pace_mean", "follow_share", "follow_beta"])
def test_nan_or_negative_step_parameters_are_refused(name):
    from bayes_cliff.errors import SettingsError
    from bayes_cliff.prediction.settings import resolve_settings

    for bad in (float("nan"), -0.1):
        with pytest.raises(SettingsError, match=name):
            resolve_settings("atc-paper", **{name: bad})


@pytest.mark.parametrize("name", ["heading_sd", "pace_sd", "blend_s", "resp_temp", "pace_mean", "follow_share"])
def test_nan_step_parameter_in_a_model_file_is_refused_by_name(name, tmp_path):
    # learned / tuned parameters come from a model TOML: a NaN there is a clear error naming it, never a NaN rollout
    from bayes_cliff.errors import SettingsError
    from bayes_cliff.prediction.settings import resolve_settings

    path = tmp_path / "bad.toml"
    path.write_text(f'name = "bad"\n[rollout]\npreset = "atc-paper"\n{name} = nan\n')
    with pytest.raises(SettingsError, match=name):
        resolve_settings(config=str(path))


def test_follow_share_above_one_is_refused():
    from bayes_cliff.errors import SettingsError
    from bayes_cliff.prediction.settings import resolve_settings

    with pytest.raises(SettingsError, match="follow_share"):
        resolve_settings("atc-paper", follow_share=1.5)
    assert resolve_settings("atc-paper", follow_share=1.0).follow_share == 1.0


def test_thor_keeps_its_speed_rule_and_atc_gets_the_persistent_speed():
    # the fifth round changed the ATC preset only (docs/prediction-modes.md); THÖR pins the fourth round's values
    from bayes_cliff.prediction.settings import resolve_settings

    atc, thor = resolve_settings("atc-paper"), resolve_settings("thor")
    assert (atc.speed_pull, atc.speed_sd, atc.pace_sd, atc.pace_mean) == (0.0, 0.045, 0.1, 1.04)
    assert (thor.speed_pull, thor.speed_sd, thor.pace_sd, thor.pace_mean) == (0.02, 0.05, 0.075, 1.0)
