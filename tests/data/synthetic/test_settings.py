"""Settings of the synthetic scene: overrides, validation, the sway amplitude they imply."""

from __future__ import annotations

import numpy as np
import pytest

from bayes_cliff.data.synthetic.settings import N_SWAY, Settings, resolve_settings, sway_amplitude
from bayes_cliff.errors import SettingsError


def test_overrides_and_unknown_names():
    s = resolve_settings(None, {"heading_noise_deg": 3.0})
    assert s == Settings(heading_noise_deg=3.0)
    base = Settings(speed_mean=1.3)
    assert resolve_settings(base, {}) == base
    with pytest.raises(SettingsError, match="unknown synthetic setting"):
        resolve_settings(None, {"walking_speed": 2.0})


def test_lists_become_tuples_so_settings_stay_hashable():
    s = resolve_settings(None, {"goals_per_person": [2, 3], "sway_wavelength": [5.0, 9.0]})  # as a TOML table gives
    assert s.goals_per_person == (2, 3) and s.sway_wavelength == (5.0, 9.0)
    assert hash(s) == hash(Settings(goals_per_person=(2, 3), sway_wavelength=(5.0, 9.0)))


@pytest.mark.parametrize(("field", "value", "match"), [
    ("speed_min", 1.5, "speed_min <= speed_mean"),
    ("speed_std", -0.1, "speed_std >= 0"),
    ("speed_wobble", 0.3, "speed_wobble < 0.25"),
    ("arrival_rate", 0.0, "arrival_rate"),
    ("radius", -1.0, "radius must be > 0"),
    ("goals_per_person", (0, 2), "counts >= 1"),
])
def test_bad_values_are_refused(field, value, match):
    with pytest.raises(SettingsError, match=match):
        resolve_settings(None, {field: value})


def test_sway_amplitude_of_the_defaults():
    a, sigma = sway_amplitude(Settings())
    assert sigma == pytest.approx(np.deg2rad(5.0))
    assert N_SWAY * a == pytest.approx(0.25, abs=0.01)  # |d| <= 4a: the sway stays within 0.25 m of the route
    # slope std: a * sqrt(N_SWAY * E[k^2] / 2) = sigma, with k = 2 pi / wavelength, wavelength ~ U(4, 10) m
    assert a * np.sqrt(N_SWAY * (2 * np.pi) ** 2 / (4.0 * 10.0) / 2) == pytest.approx(sigma)
    with pytest.raises(SettingsError, match="sway_wavelength"):
        sway_amplitude(Settings(sway_wavelength=(10.0, 4.0)))
