"""CLiFF-LHMP prediction: ``predict`` runs CLiFF-LHMP, CVM or the LSTM for every person of a Trajectories.

Per person, with O observed points (indices 0..O-1, the dataset's own speed and heading columns):

- *selection*: tracks shorter than ``min_duration`` [s] are left out (a protocol choice, not a warning); tracks
  with at most O + 1 points, with less than Δt of track after point O, or standing (a point < 1 m from the point
  10 samples later: the reference filter) are skipped, each kind counted in a :class:`DataWarning`;
- *start*: position and time of point O; speed and heading from :mod:`bayes_cliff.predict.observed_velocity`;
- *rollout*: :func:`bayes_cliff.predict.rollout.rollout`, S samples per person in one jitted call (batched over people);
- *steps*: ``reference`` mode: horizon_p = min(floor(t_last − t_O), horizon), int(horizon_p / Δt) + 1 recorded
  states, times by repeated addition of Δt (as the published code); ``default`` mode: floor(horizon / Δt) + 1
  states for everybody (the predictor does not peek at the track's end; evaluation stops at the track's end).

Modes: ``reference`` reproduces the published code (squared distance < r_s, the location with the highest
observation ratio, observed speed kept). ``default`` uses the true radius (distance < r_s); every other rule
is that of the reference unless docs/prediction-modes.md shows a measured gain (see :data:`MODES`).
A person whose start point has no map location within the radius gets an empty prediction (alive all False),
counted in a DataWarning.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.predict.observed_velocity import observed_velocity

METHODS = ("cliff", "cvm", "lstm")


@dataclass(frozen=True)
class Rules:
    """What a mode does. ``squared_radius``: neighbours at squared distance < r_s (reference) instead of
    distance < r_s; ``select``/``speed_rule``: see :mod:`bayes_cliff.predict.rollout`; ``per_person_horizon``: the
    reference's min(floor(t_last − t_O), horizon) per person; ``round_errors``: metrics round errors and
    per-person values to 3 decimals."""

    squared_radius: bool
    select: str
    speed_rule: str
    per_person_horizon: bool
    round_errors: bool


MODES = {
    "reference": Rules(squared_radius=True, select="ratio", speed_rule="observed", per_person_horizon=True,
                       round_errors=True),
    "default": Rules(squared_radius=False, select="ratio", speed_rule="observed", per_person_horizon=False,
                     round_errors=False),
}


@dataclass(frozen=True)
class PredictSettings:
    """Rollout settings (units: s, m, 1/rad²). ``observe`` [points], or ``observe_s`` [s] converted with the
    data's rate (round(observe_s · hz), at least 1) when ``observe`` is None; ``radius`` None → the map's
    resolution; ``report_horizons`` [s] are the horizons ``evaluate`` reports by default."""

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


#: the paper's protocols (explicit arguments override them)
PRESETS = {
    "thor": PredictSettings(observe=8, dt=0.4, horizon=12.0, beta=1.0, radius=0.5, samples=20, min_duration=None,
                            report_horizons=(4.0, 8.0, 12.0)),
    "atc-paper": PredictSettings(observe=None, observe_s=3.2, dt=1.0, horizon=60.0, beta=1.0, radius=1.0,
                                 samples=20, min_duration=60.0,
                                 report_horizons=(10.0, 20.0, 30.0, 40.0, 50.0, 60.0)),
}

#: people per jitted rollout call (one compilation per batch shape; memory stays bounded)
BATCH_PEOPLE = 4096


def resolve_settings(preset: str | None = None, **overrides) -> PredictSettings:
    """The preset's settings (or the defaults) with the non-None ``overrides`` put over them."""
    if preset is None:
        base = PredictSettings()
    elif preset in PRESETS:
        base = PRESETS[preset]
    else:
        raise SettingsError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    known = {f.name for f in dataclasses.fields(PredictSettings)}
    unknown = set(overrides) - known
    if unknown:
        raise SettingsError(f"unknown setting(s) {', '.join(sorted(unknown))}")
    values = {k: v for k, v in overrides.items() if v is not None}
    if "observe" in values:
        values["observe_s"] = None
    s = dataclasses.replace(base, **values)
    _check(s)
    return s


def _check(s: PredictSettings) -> None:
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
    if not (isinstance(s.samples, int | np.integer) and s.samples >= 1):
        raise SettingsError(f"predict: samples must be an integer >= 1, got {s.samples}")
    if s.observe is not None and not (isinstance(s.observe, int | np.integer) and s.observe >= 1):
        raise SettingsError(f"predict: observe must be an integer >= 1 (points), got {s.observe}")
    if s.observe is None and s.observe_s is None:
        raise SettingsError("predict: give observe (points) or observe_s (seconds)")
    if s.min_duration is not None and not (math.isfinite(s.min_duration) and s.min_duration >= 0):
        raise SettingsError(f"predict: min_duration must be >= 0 s, got {s.min_duration}")


# ------------------------------------------------------------------------------------------------ start states
@dataclass(frozen=True)
class Starts:
    """Selected people and their start states (host arrays). ``n_steps`` (P,) recorded states per person;
    ``t`` (P, T) [s] absolute times of the steps; ``counts`` what the selection dropped."""

    person_ids: np.ndarray
    xy: np.ndarray
    speed: np.ndarray
    heading: np.ndarray
    t: np.ndarray
    n_steps: np.ndarray
    observe: int
    counts: dict


def select_people(trajectories, s: PredictSettings, rules: Rules, *, warn: bool = True):
    """Apply the selection of the protocol; returns ``(trajectories kept, observe, counts)``."""
    tr = trajectories
    counts = {"n_input": len(tr)}
    if s.min_duration:
        tr = tr.min_duration(s.min_duration)
    counts["n_min_duration"] = counts["n_input"] - len(tr)
    observe = s.observe if s.observe is not None else max(1, int(round(s.observe_s * tr.hz))) if len(tr) else 1
    lengths = tr.lengths.to_numpy()
    if len(tr):
        values, _ = tr.padded(("t",))
        t = values[..., 0]
        t_o = t[np.arange(len(tr)), np.minimum(observe, lengths - 1)]
        t_last = t[np.arange(len(tr)), lengths - 1]
    else:
        t_o = t_last = np.zeros(0)
    short = lengths <= observe + 1
    no_future = ~short & (t_last - t_o < s.dt)
    keep = ~short & ~no_future
    ids = tr.person_ids
    moving_ids = set(tr.moving(s.standing_distance, s.standing_window).person_ids.tolist()) if len(tr) else set()
    standing = keep & ~np.isin(ids, list(moving_ids))
    keep &= ~standing
    counts.update(n_short=int(short.sum()), n_no_future=int(no_future.sum()), n_standing=int(standing.sum()))
    if warn:
        if short.any():
            warnings.warn(f"predict: skipped {int(short.sum())} track(s) with at most {observe} + 1 points (the "
                          f"observation window, the start point and one point to score are needed)", DataWarning,
                          stacklevel=3)
        if no_future.any():
            warnings.warn(f"predict: skipped {int(no_future.sum())} track(s) with less than dt = {s.dt:g} s of "
                          "track after the observation window", DataWarning, stacklevel=3)
        if standing.any():
            warnings.warn(f"predict: skipped {int(standing.sum())} standing track(s) (a point less than "
                          f"{s.standing_distance:g} m from the point {s.standing_window} samples later; the "
                          "reference filter)", DataWarning, stacklevel=3)
    tr = tr.select(ids[keep]) if keep.any() else tr.select([])
    counts["n_people"] = len(tr)
    return tr, observe, counts


def start_states(tr, observe: int, s: PredictSettings, rules: Rules, counts: dict) -> Starts:
    """Start states and step times of the (already selected) people of ``tr``."""
    values, lengths = tr.padded(("t", "x", "y", "speed", "heading"))
    p = len(tr)
    idx = np.arange(p)
    speed, heading = observed_velocity(values[:, :observe, 3], values[:, :observe, 4])
    t_o = values[idx, observe, 0]
    t_last = values[idx, lengths - 1, 0]
    if rules.per_person_horizon:
        h = np.minimum(np.floor(t_last - t_o), s.horizon)
        n_steps = (h / s.dt).astype(np.int64) + 1
    else:
        n_steps = np.full(p, int(math.floor(s.horizon / s.dt + 1e-9)) + 1, np.int64)
    n_max = int(n_steps.max())
    if rules.per_person_horizon:  # the reference advances time by repeated addition
        inc = np.full((p, n_max), float(s.dt))
        inc[:, 0] = t_o
        t = np.cumsum(inc, axis=1)
    else:
        t = t_o[:, None] + s.dt * np.arange(n_max)[None, :]
    return Starts(tr.person_ids, values[idx, observe, 1:3], speed, heading, t, n_steps, observe, counts)


# ------------------------------------------------------------------------------------------------ predict
def predict(
    cmap_or_none,
    trajectories,
    *,
    method: str = "cliff",
    mode: str = "default",
    preset: str | None = None,
    dt: float | None = None,
    horizon: float | None = None,
    beta: float | None = None,
    radius: float | None = None,
    samples: int | None = None,
    observe: int | None = None,
    min_duration: float | None = None,
    key: jax.Array | None = None,
    progress: bool = False,
):
    """Predict every selected person of ``trajectories``; returns :class:`~bayes_cliff.predict.predictions.Predictions`.

    Args:
        cmap_or_none: a :class:`~bayes_cliff.maps.cliffmap.CliffMap` (point or posterior) for ``method="cliff"``;
            ignored for ``"cvm"``; for ``"lstm"`` the weights file or a loaded model (``bayes_cliff.predict.lstm``).
        method: ``"cliff"``, ``"cvm"`` (one deterministic sample) or ``"lstm"`` (one sample).
        mode: ``"default"`` or ``"reference"`` (see the module docstring).
        preset: ``"thor"`` or ``"atc-paper"`` (:data:`PRESETS`); explicit arguments override it.
        dt [s], horizon [s], beta [1/rad²], radius r_s [m], samples, observe [points], min_duration [s].
        key: ``jax.random`` key (required for ``"cliff"``); same key, same predictions.
    """
    from bayes_cliff.predict.predictions import Predictions

    if method not in METHODS:
        raise SettingsError(f"predict: unknown method {method!r}; choose from {', '.join(METHODS)}")
    if mode not in MODES:
        raise SettingsError(f"predict: unknown mode {mode!r}; choose from {', '.join(MODES)}")
    rules = MODES[mode]
    s = resolve_settings(preset, dt=dt, horizon=horizon, beta=beta, radius=radius, samples=samples,
                         observe=observe, min_duration=min_duration)
    if method == "cliff":
        if cmap_or_none is None:
            raise SettingsError("predict: method 'cliff' needs a map (--map)")
        if key is None:
            raise SettingsError("predict: method 'cliff' samples: pass key=jax.random.key(N)")
    tr, obs, counts = select_people(trajectories, s, rules)
    if len(tr) == 0:
        raise SettingsError(f"predict: no track of {trajectories.name or 'the data'} is left to predict "
                            f"({_describe(counts)})")
    attrs = {"mode": mode, "preset": preset or "", "dt": float(s.dt), "horizon": float(s.horizon),
             "observe": int(obs), "min_duration": float(s.min_duration or 0.0), **counts}
    if s.report_horizons:
        attrs["report_horizons"] = [float(h) for h in s.report_horizons]
    if method == "lstm":
        return _predict_lstm(cmap_or_none, tr, obs, s, attrs)

    st = start_states(tr, obs, s, rules, counts)
    n_max = st.t.shape[1]
    if method == "cvm":
        n_samples, rmap = 1, None
        attrs.update(samples=1, beta=float(s.beta))
        key = jax.random.key(0) if key is None else key
    else:
        from bayes_cliff.predict.rollout import prepare_map

        r = float(s.radius if s.radius is not None else cmap_or_none.resolution)
        radius_sq = r if rules.squared_radius else r * r
        rmap = prepare_map(cmap_or_none, radius_sq, rules.select)
        n_samples = int(s.samples)
        attrs.update(samples=n_samples, beta=float(s.beta), radius=r, radius_sq=radius_sq, select=rules.select,
                     speed_rule=rules.speed_rule, map_draws=int(cmap_or_none.n_draws or 0),
                     posterior_rule="sample s uses draw s mod D" if cmap_or_none.n_draws else "")
    out = _rollout_batches(key, st, rmap, n_max, n_samples, s, rules, progress)
    alive = out["alive"] & (np.arange(n_max)[None, None, :] < st.n_steps[:, None, None])
    if method == "cliff":
        outside = ~alive[:, :, 0].any(1)
        if outside.any():
            warnings.warn(f"predict: {int(outside.sum())} of {len(outside)} people start where the map has no "
                          f"location within r_s = {attrs['radius']:g} m: their predictions are empty (alive = "
                          "False at every step)", DataWarning, stacklevel=2)
        attrs["n_outside_map"] = int(outside.sum())
    attrs["n_steps"] = st.n_steps.astype(int).tolist()
    return Predictions.from_arrays(st.person_ids, st.t, out["x"], out["y"], alive, method=method, attrs=attrs)


def _describe(counts: dict) -> str:
    parts = [f"{counts['n_input']} in the data"]
    for k, what in (("n_min_duration", "shorter than min_duration"), ("n_short", "too few points"),
                    ("n_no_future", "less than dt after the window"), ("n_standing", "standing")):
        if counts.get(k):
            parts.append(f"{counts[k]} {what}")
    return ", ".join(parts)


def _rollout_batches(key, st: Starts, rmap, n_max: int, n_samples: int, s: PredictSettings, rules: Rules,
                     progress: bool) -> dict:
    """Rollouts in batches of :data:`BATCH_PEOPLE` people (the last batch padded to the same shape)."""
    from bayes_cliff.predict.rollout import rollout

    p = len(st.person_ids)
    b = min(p, BATCH_PEOPLE)
    n_batches = -(-p // b)
    outs = []
    batches = range(n_batches)
    if progress and n_batches > 1:
        from tqdm import tqdm

        batches = tqdm(batches, desc="rollouts", unit="batch")
    for i in batches:
        sl = slice(i * b, min(p, (i + 1) * b))
        pad = b - (sl.stop - sl.start)
        def take(a, sl=sl, pad=pad):
            return np.concatenate([a[sl], np.repeat(a[sl][-1:], pad, 0)]) if pad else a[sl]

        k = key if n_batches == 1 else jax.random.fold_in(key, i)
        o = rollout(k, jnp.asarray(take(st.xy), jnp.float32), jnp.asarray(take(st.speed), jnp.float32),
                    jnp.asarray(take(st.heading), jnp.float32), rmap, n_steps=n_max, samples=n_samples,
                    dt=float(s.dt), beta=float(s.beta), speed_rule=rules.speed_rule)
        outs.append({k2: np.asarray(v)[: sl.stop - sl.start] for k2, v in o.items()})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def _predict_lstm(model, tr, observe: int, s: PredictSettings, attrs: dict):
    if model is None:
        raise SettingsError("predict: method 'lstm' needs trained weights (--weights FILE)")
    from bayes_cliff.predict import lstm

    trained = lstm.load(model) if not isinstance(model, lstm.TrainedLSTM) else model
    pred = lstm.predict(trained, tr, observe=observe, horizon=s.horizon, dt=s.dt)
    pred.ds.attrs.update({**attrs, "samples": 1})
    return pred
