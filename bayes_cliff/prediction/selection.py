"""Who is predicted and from where: the protocol's person selection and each person's start state.

Per person, with O observed points (indices 0..O-1, the dataset's own speed and heading columns):

- *selection*: tracks shorter than ``min_duration`` [s] are left out (a protocol choice, not a warning); tracks
  with at most O + 1 points, with less than Δt of track after point O, or standing (a point < 1 m from the point
  10 samples later: the reference filter) are skipped, each kind counted in a :class:`DataWarning`;
- *start*: position and time of point O; speed and heading from :mod:`bayes_cliff.prediction.observed_velocity`;
- *steps*: ``reference`` mode: horizon_p = min(floor(t_last − t_O), horizon), int(horizon_p / Δt) + 1 recorded
  states, times by repeated addition of Δt (as the published code); ``default`` mode: floor(horizon / Δt) + 1
  states for everybody (the predictor does not peek at the track's end; evaluation stops at the track's end).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from bayes_cliff.errors import DataWarning
from bayes_cliff.prediction.observed_velocity import observed_velocity
from bayes_cliff.prediction.settings import PredictSettings, Rules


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


def describe(counts: dict) -> str:
    """What the selection dropped, in words (for the error when nobody is left)."""
    parts = [f"{counts['n_input']} in the data"]
    for k, what in (("n_min_duration", "shorter than min_duration"), ("n_short", "too few points"),
                    ("n_no_future", "less than dt after the window"), ("n_standing", "standing")):
        if counts.get(k):
            parts.append(f"{counts[k]} {what}")
    return ", ".join(parts)
