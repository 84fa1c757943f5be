"""Time-of-day maps (analysis.time_of_day) on a case worked by hand: hour 0 walks east, hours 1 and 2 walk north
over the same floor. The all-day map gives the east flow weight ~1/3; hour 0's map of the other hours updated with
hour 0 at a small decay gives it almost all the weight, so it must score hour 0's held-out people better, by
about log(0.9 / 0.33) ≈ 1 nat per observation, and the gain must shrink as the decay goes to 1."""

from __future__ import annotations

import jax
import numpy as np
import pandas as pd
import pytest

import bayes_cliff as bc
from analysis import time_of_day
from bayes_cliff.data.trajectories import Trajectories


def _hour(rng, heading: float, people: int, first_id: int, t0: float) -> Trajectories:
    """``people`` straight walks at ~1.2 m/s with ``heading`` [rad] across a 6 m x 6 m floor, 1 Hz."""
    rows = []
    for i in range(people):
        start = rng.uniform(0.2, 5.8)
        speed = rng.normal(1.2, 0.05)
        h = heading + rng.normal(0.0, 0.05, 6)
        along = 0.1 + speed * np.arange(6) * 0.95
        x, y = (along, np.full(6, start)) if heading == 0.0 else (np.full(6, start), along)
        for k in range(6):
            rows.append((first_id + i, t0 + 10.0 * i + k, x[k], y[k], speed, h[k]))
    frame = pd.DataFrame(rows, columns=["person_id", "t", "x", "y", "speed", "heading"])
    return Trajectories(frame, name=f"hour-{t0:g}")


@pytest.mark.slow
def test_hour_conditioned_map_scores_its_hour_better_than_the_all_day_map():
    rng = np.random.default_rng(0)
    headings = {0: 0.0, 1: np.pi / 2, 2: np.pi / 2}
    train = {h: _hour(rng, a, 150, 10_000 * h, 3600.0 * h) for h, a in headings.items()}
    test = {h: _hour(rng, a, 40, 10_000 * h + 5_000, 3600.0 * h) for h, a in headings.items()}
    key = jax.random.key(0)
    all_day = bc.fit(Trajectories.concat(list(train.values())), key=key, progress=False, resolution=1.0)
    others = {h: Trajectories.concat([t for o, t in train.items() if o != h]) for h in train}
    maps = time_of_day.conditioned_maps(train, others, (1.0, 0.05), key, resolution=1.0)
    table = time_of_day.scores(maps, all_day, test)
    same = table[(table["hour"] == 0) & (table["scored_on"] == "same")].set_index("decay", drop=False)
    base = float(same[same["map"] == "all day"]["loglik"].iloc[0])
    gain_small = float(same[same["decay"] == 0.05]["loglik"].iloc[0]) - base
    gain_one = float(same[same["decay"] == 1.0]["loglik"].iloc[0]) - base
    assert 0.5 < gain_small < 1.5  # ~ log(0.9 / 0.33)
    assert abs(gain_one) < gain_small / 2  # decay 1: close to the all-day map
    summ = time_of_day.summary(table)
    assert set(summ["scored_on"]) == {"same", "next"}
    assert (summ["hours"] > 0).all()
