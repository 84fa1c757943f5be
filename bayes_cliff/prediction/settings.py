"""Prediction settings: the rollout protocol (:class:`PredictSettings`), the modes (:data:`MODES`) and the presets.

The presets are the ``[rollout]`` tables of the shipped model configurations (``models/thor.toml``,
``models/atc-paper.toml``): :data:`PRESETS` reads them, so a preset is changed in one place. Settings resolve in
this order, later over earlier: the defaults of :class:`PredictSettings`, the preset (named by the argument, else
by the configuration's ``[rollout] preset``), the configuration's ``[rollout]`` table, explicit values. A table
or an explicit value that gives ``observe_s`` [s] without ``observe`` [points] clears ``observe`` (and the other
way round).

Importable without JAX (the command line builds its parser from :data:`MODES` and :data:`PRESETS`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from bayes_cliff import config as config_mod
from bayes_cliff.errors import SettingsError

METHODS = ("cliff", "cvm", "lstm")


@dataclass(frozen=True)
class Rules:
    """What a mode does. ``squared_radius``: neighbours at squared distance < r_s (reference) instead of
    distance < r_s; ``select``/``speed_rule``: see :mod:`bayes_cliff.prediction.rollout`; ``per_person_horizon``: the
    reference's min(floor(t_last − t_O), horizon) per person; ``round_errors``: metrics round errors and
    per-person values to 3 decimals; ``step``: ``"reference"`` (the published step) or ``"lasting"`` (the default
    mode's step, :func:`bayes_cliff.prediction.rollout.lasting_step`: ``tries`` draws per step kept on the map, the
    speed pulled toward the map's, a turn noise); ``component``: ``"weight"`` or ``"responsibility"`` (given the
    particle's current velocity); ``resample``: particles that would leave the map take a surviving sibling's state
    (sequential Monte Carlo); ``keep_speed``: a resampled particle keeps its own speed (pace)."""

    squared_radius: bool
    select: str
    speed_rule: str
    per_person_horizon: bool
    round_errors: bool
    step: str = "reference"
    component: str = "weight"
    resample: bool = False
    keep_speed: bool = False


MODES = {
    "default": Rules(squared_radius=False, select="ratio", speed_rule="pull", per_person_horizon=False,
                     round_errors=False, step="lasting", component="responsibility", resample=True,
                     keep_speed=True),
    "reference": Rules(squared_radius=True, select="ratio", speed_rule="observed", per_person_horizon=True,
                       round_errors=True),
}


@dataclass(frozen=True)
class PredictSettings:
    """Rollout settings (units: s, m, 1/rad²). ``observe`` [points], or ``observe_s`` [s] converted with the
    data's rate (round(observe_s · hz), at least 1) when ``observe`` is None; ``radius`` None → the map's
    resolution; ``report_horizons`` [s] are the horizons ``evaluate`` reports by default; a track is standing
    when a point is less than ``standing_distance`` [m] from the point ``standing_window`` samples later.
    Only the default mode's step reads ``speed_pull`` (share of the way toward the map's speed per second, in
    [0, 1]; per step 1 − (1 − speed_pull)^Δt), ``heading_sd`` [rad/√s] (turn noise), ``speed_sd`` [m/s/√s]
    (speed noise), ``pace_sd`` (spread of a particle's speed factor), ``pace_mean`` (its mean: a speed-bias
    correction, the people's future pace over their observed speed), ``follow_share`` (share of each person's
    samples, in [0, 1], that blend their heading with ``follow_beta`` [1/rad²] instead of β: map followers; 0: none),
    ``search_sd`` [rad] (extra turn of the later tries), ``memory_s`` [s] (memory time of a particle's deviation
    from its component; 0: none), ``resp_temp`` (temperature of the component responsibilities, ≥ 1; 1: the
    posterior responsibility), ``blend_s`` [s] (the time the heading blend's λ = exp(−β Δ²) is defined for: a step
    of Δt blends 1 − (1 − λ)^(Δt / blend_s); 0: per step, as the reference) and ``tries`` (draws per particle and
    step kept on the map); the defaults are the values picked on the ATC validation split
    (docs/prediction-modes.md, fifth round; ``models/thor.toml`` keeps the fourth round's speed rule).
    ``reference`` ignores them."""

    observe: int | None = 8
    observe_s: float | None = None
    dt: float = 0.4
    horizon: float = 12.0
    beta: float = 1.0
    radius: float | None = None
    samples: int = 20
    min_duration: float | None = None
    report_horizons: tuple[float, ...] | None = None
    standing_distance: float = 1.0
    standing_window: int = 10
    speed_pull: float = 0.0
    heading_sd: float = 0.05
    speed_sd: float = 0.045
    pace_sd: float = 0.1
    search_sd: float = 0.7
    memory_s: float = 0.0
    resp_temp: float = 1.0
    blend_s: float = 1.0
    pace_mean: float = 1.04
    follow_share: float = 0.0
    follow_beta: float = 0.0
    tries: int = 8


def _rollout_table_fields():
    fields = [("preset", str | None, None), ("mode", str | None, None)]
    hints = {"int": int, "float": float, "tuple[float, ...]": tuple[float, ...]}
    for f in dataclasses.fields(PredictSettings):
        base = str(f.type).replace(" | None", "")
        fields.append((f.name, hints[base] | None, None))
    return fields


#: the ``[rollout]`` table of a model TOML: ``preset`` and ``mode`` plus every :class:`PredictSettings` field, each
#: ``None`` (not given) by default; built from :class:`PredictSettings`, so a new setting is a table key at once
RolloutTable = dataclasses.make_dataclass("RolloutTable", _rollout_table_fields(), frozen=True,
                                          module=__name__)


# ------------------------------------------------------------------------------------------------ presets
class _Presets(Mapping):
    """Preset name -> :class:`PredictSettings`: the shipped model configurations that have a ``[rollout]`` table."""

    def __getitem__(self, name: str) -> PredictSettings:
        return _presets()[name][0]

    def __iter__(self) -> Iterator[str]:
        return iter(_presets())

    def __len__(self) -> int:
        return len(_presets())

    def mode(self, name: str) -> str:
        """The mode the preset's table names (``"default"`` when it names none)."""
        return _presets()[name][1]


@functools.cache
def _presets() -> dict[str, tuple[PredictSettings, str]]:
    out = {}
    for name in config_mod.model_names():
        cfg = config_mod.load(name)
        if "rollout" not in cfg:
            continue
        where = config_mod.source_of(name)
        table = config_mod.table(cfg, "rollout", RolloutTable(), where)
        if table.preset is not None:
            raise SettingsError(f"{where}: a preset's [rollout] table cannot name another preset")
        out[name] = (_over(PredictSettings(), table), _check_mode(table.mode or "default", where))
    return out


#: the paper's protocols (explicit arguments override them), read from models/<name>.toml
PRESETS: Mapping[str, PredictSettings] = _Presets()


def _over(base: PredictSettings, values) -> PredictSettings:
    """``base`` with the non-None values (a RolloutTable or a dict) put over it; ``observe_s`` without ``observe``
    clears ``observe`` and ``observe`` clears ``observe_s``."""
    if not isinstance(values, Mapping):
        values = dataclasses.asdict(values)
    known = {f.name for f in dataclasses.fields(PredictSettings)}
    given = {k: v for k, v in values.items() if v is not None and k in known}
    if "observe" in given:
        given.setdefault("observe_s", None)
        given["observe_s"] = None
    elif "observe_s" in given:
        given["observe"] = None
    if "report_horizons" in given:
        given["report_horizons"] = tuple(float(h) for h in given["report_horizons"])
    return dataclasses.replace(base, **given)


def _check_mode(mode: str, where: str = "predict") -> str:
    if mode not in MODES:
        raise SettingsError(f"{where}: unknown mode {mode!r}; choose from {', '.join(MODES)}")
    return mode


# ------------------------------------------------------------------------------------------------ resolving
def rollout_table(config=None):
    """The ``[rollout]`` table (a :class:`RolloutTable`) of a configuration: a path, a shipped name, a loaded mapping
    or ``None`` (every key unset)."""
    if config is None:
        return RolloutTable()
    return config_mod.table(config_mod.load(config), "rollout", RolloutTable(), config_mod.source_of(config))


def resolve_settings(preset: str | None = None, *, config=None, base: PredictSettings | None = None,
                     **overrides) -> PredictSettings:
    """The settings of a protocol: ``base`` (default: the preset's or the defaults), then the ``[rollout]`` table
    of ``config``, then the non-None ``overrides`` (fields of :class:`PredictSettings`); checked."""
    known = {f.name for f in dataclasses.fields(PredictSettings)}
    unknown = set(overrides) - known
    if unknown:
        raise SettingsError(f"unknown setting(s) {', '.join(sorted(unknown))}")
    table = rollout_table(config)
    preset = preset if preset is not None else table.preset
    if base is None:
        base = preset_settings(preset) if preset is not None else PredictSettings()
    s = _over(_over(base, table), overrides)
    check_settings(s)
    return s


def resolve_mode(mode: str | None = None, *, preset: str | None = None, config=None) -> str:
    """The mode: explicit, else the configuration's ``[rollout] mode``, else the preset's, else ``"default"``."""
    table = rollout_table(config)
    preset = preset if preset is not None else table.preset
    chosen = mode or table.mode or (PRESETS.mode(preset_name(preset)) if preset is not None else "default")
    return _check_mode(chosen)


def resolve_preset(preset: str | None = None, *, config=None) -> str | None:
    """The preset in force: explicit, else the configuration's ``[rollout] preset``."""
    return preset if preset is not None else rollout_table(config).preset


def preset_name(preset: str) -> str:
    """``preset`` if it is a known preset, else SettingsError listing them."""
    if preset not in PRESETS:
        raise SettingsError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    return preset


def preset_settings(preset: str) -> PredictSettings:
    """The :class:`PredictSettings` of a preset (``models/<preset>.toml``'s ``[rollout]``)."""
    return PRESETS[preset_name(preset)]


def check_settings(s: PredictSettings) -> None:
    """SettingsError for a value that cannot run (before any data are read)."""
    def positive(name, v):
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise SettingsError(f"predict: {name} must be a positive number, got {v}")

    positive("dt [s]", s.dt)
    positive("horizon [s]", s.horizon)
    if s.horizon < s.dt:
        raise SettingsError(f"predict: horizon {s.horizon:g} s is shorter than one step dt = {s.dt:g} s")
    if s.radius is not None:
        positive("radius [m]", s.radius)
    if not (isinstance(s.beta, int | float) and s.beta >= 0 and not math.isnan(s.beta)):
        raise SettingsError(f"predict: beta must be >= 0 (inf allowed), got {s.beta}")
    if not (isinstance(s.samples, numbers.Integral) and s.samples >= 1):
        raise SettingsError(f"predict: samples must be an integer >= 1, got {s.samples}")
    if s.observe is not None and not (isinstance(s.observe, numbers.Integral) and s.observe >= 1):
        raise SettingsError(f"predict: observe must be an integer >= 1 (points), got {s.observe}")
    if s.observe is None and s.observe_s is None:
        raise SettingsError("predict: give observe (points) or observe_s (seconds)")
    if s.observe is None and not (math.isfinite(s.observe_s) and s.observe_s > 0):
        raise SettingsError(f"predict: observe_s must be > 0 s, got {s.observe_s}")
    if s.min_duration is not None and not (math.isfinite(s.min_duration) and s.min_duration >= 0):
        raise SettingsError(f"predict: min_duration must be >= 0 s, got {s.min_duration}")
    if s.report_horizons is not None and not all(math.isfinite(h) and h > 0 for h in s.report_horizons):
        raise SettingsError(f"predict: report_horizons must be positive [s], got {s.report_horizons}")
    if not (isinstance(s.speed_pull, int | float) and 0 <= s.speed_pull <= 1):
        raise SettingsError(f"predict: speed_pull must be a number in [0, 1], got {s.speed_pull}")
    for name, low, unit in (("heading_sd", 0, " [rad/sqrt(s)]"), ("speed_sd", 0, " [m/s/sqrt(s)]"), ("pace_sd", 0, ""),
                            ("search_sd", 0, " [rad]"), ("memory_s", 0, " [s]"), ("resp_temp", 1, ""),
                            ("blend_s", 0, " [s]"), ("pace_mean", 0, ""),
                            ("follow_share", 0, ""), ("follow_beta", 0, " [1/rad^2]")):
        value = getattr(s, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= low):
            raise SettingsError(f"predict: {name} must be a finite number >= {low}{unit}, got {value}")
    if s.follow_share > 1:
        raise SettingsError(f"predict: follow_share must be a share in [0, 1], got {s.follow_share}")
    if not (isinstance(s.tries, numbers.Integral) and 1 <= s.tries <= 64):
        raise SettingsError(f"predict: tries must be an integer in 1..64, got {s.tries}")
    if not (isinstance(s.standing_window, numbers.Integral) and s.standing_window >= 1 and s.standing_distance >= 0):
        raise SettingsError("predict: standing_window must be an integer >= 1 and standing_distance >= 0 m")
