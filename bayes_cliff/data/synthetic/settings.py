"""Parameters of the synthetic scene (:class:`Settings`), their validation, and the sway amplitude they imply."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from bayes_cliff.angles import TWO_PI
from bayes_cliff.errors import SettingsError

__all__ = ["N_SWAY", "Settings", "resolve_settings", "sway_amplitude"]

#: sinusoids in the lateral sway (a model constant, not a setting: the truth's quadrature is built for it)
N_SWAY = 4


@dataclass(frozen=True)
class Settings:
    """Parameters of the simulator; ``simulate(n, key, **fields)`` overrides them (a ``[synthetic]`` config table).

    speed_*: preferred walking speed [m/s] ~ N(mean, std) clipped to [min, max]. speed_wobble: relative amplitude
    of each of two slow speed oscillations (periods 8..25 s). heading_noise_deg: std of the heading deviation
    from the route direction [deg]. sway_wavelength: range of the sway wavelengths [m]. goals_per_person:
    intermediate goals per person, drawn uniformly from these counts. max_turn_deg: at a goal, people go on only
    to destinations within this turn [deg] (to the gentlest turns when none is). arrival_rate: people entering
    per second (Poisson). clearance: distance routes keep from obstacles and walls [m]. turn_radius: largest
    radius of the rounded corners [m]. resolution, radius: ground-truth grid spacing and gathering radius [m]
    (radius defaults to resolution; as in :mod:`bayes_cliff.maps.cells`). pixel: occupancy image pixel size [m].

    Frozen and hashable: the route network and the truth table are cached per (layout, settings).
    """

    speed_mean: float = 1.25
    speed_std: float = 0.15
    speed_min: float = 0.8
    speed_max: float = 1.7
    speed_wobble: float = 0.03
    heading_noise_deg: float = 5.0
    sway_wavelength: tuple[float, float] = (4.0, 10.0)
    goals_per_person: tuple[int, ...] = (3, 4)
    max_turn_deg: float = 120.0
    arrival_rate: float = 0.25
    clearance: float = 1.0
    turn_radius: float = 1.5
    resolution: float = 1.0
    radius: float | None = None
    pixel: float = 0.1


def resolve_settings(settings: Settings | None, overrides: dict[str, Any]) -> Settings:
    """``settings`` (default: ``Settings()``) with ``overrides`` applied, checked (SettingsError naming the field).

    Sequence fields become tuples (a TOML table gives lists), so the result is hashable.
    """
    s = settings if settings is not None else Settings()
    known = {f.name for f in dataclasses.fields(Settings)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise SettingsError(f"unknown synthetic setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    s = dataclasses.replace(s, **overrides)
    s = dataclasses.replace(s, sway_wavelength=tuple(s.sway_wavelength), goals_per_person=tuple(s.goals_per_person))
    if not (0 < s.speed_min <= s.speed_mean <= s.speed_max) or s.speed_std < 0:
        raise SettingsError(f"need 0 < speed_min <= speed_mean <= speed_max and speed_std >= 0: {s}")
    if not 0 <= s.speed_wobble < 0.25 or s.arrival_rate <= 0 or s.resolution <= 0 or s.pixel <= 0:
        raise SettingsError(f"need 0 <= speed_wobble < 0.25, arrival_rate, resolution, pixel > 0: {s}")
    if s.radius is not None and not s.radius > 0:
        raise SettingsError(f"radius must be > 0 m, got {s.radius}")
    if not s.goals_per_person or min(s.goals_per_person) < 1:
        raise SettingsError(f"goals_per_person must be counts >= 1, got {s.goals_per_person}")
    return s


def sway_amplitude(s: Settings) -> tuple[float, float]:
    """Per-sinusoid sway amplitude a [m] and the sway slope's std (rad) for the heading noise setting."""
    lam1, lam2 = s.sway_wavelength
    if not 0 < lam1 <= lam2:
        raise SettingsError(f"sway_wavelength must be 0 < min <= max, got {s.sway_wavelength}")
    ek2 = TWO_PI**2 / (lam1 * lam2)  # E[k^2] for a wavelength uniform on [lam1, lam2]
    sigma = np.deg2rad(s.heading_noise_deg)
    return float(sigma / np.sqrt(N_SWAY * ek2 / 2.0)), float(sigma)
