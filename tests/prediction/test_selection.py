"""Person selection and start states: what is skipped (and counted), point O, steps per mode, times."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.errors import DataWarning
from bayes_cliff.prediction.selection import describe, select_people, start_states
from bayes_cliff.prediction.settings import MODES, PredictSettings


def walk(pid, n, x0, vx, t0=0.0):
    t = t0 + np.arange(n, dtype=float)
    return pd.DataFrame({"person_id": pid, "t": t, "x": x0 + vx * (t - t0), "y": 0.0, "speed": abs(vx),
                         "heading": 0.0 if vx >= 0 else math.pi})


@pytest.fixture(scope="module")
def people():
    return Trajectories(pd.concat([walk(1, 20, 0.0, 1.0), walk(2, 4, 0.0, 1.0), walk(3, 20, 0.0, 0.02),
                                   walk(4, 6, 0.0, 1.0), walk(5, 60, 0.0, 1.2)]), "people")


def test_selection_counts_what_it_skips(people):
    s = PredictSettings(observe=3, dt=1.0, horizon=7.0)
    with pytest.warns(DataWarning) as rec:
        tr, observe, counts = select_people(people, s, MODES["default"])
    assert observe == 3 and tr.person_ids.tolist() == [1, 4, 5]
    assert counts == dict(n_input=5, n_min_duration=0, n_short=1, n_no_future=0, n_standing=1, n_people=3)
    assert len(rec) == 2
    tr, _, counts = select_people(people, PredictSettings(observe=3, dt=1.0, min_duration=30.0), MODES["default"],
                                  warn=False)
    assert tr.person_ids.tolist() == [5] and counts["n_min_duration"] == 4
    assert describe(counts) == "5 in the data, 4 shorter than min_duration"
    _, observe, _ = select_people(people, PredictSettings(observe=None, observe_s=3.2), MODES["default"], warn=False)
    assert observe == 3  # round(3.2 s x 1 Hz)


def test_start_states_and_steps_per_mode(people):
    s = PredictSettings(observe=3, dt=1.0, horizon=7.0)
    tr, observe, counts = select_people(people, s, MODES["default"], warn=False)
    st = start_states(tr, observe, s, MODES["default"], counts)
    np.testing.assert_allclose(st.xy[:, 0], [3.0, 3.0, 3.6])  # point O = 3
    np.testing.assert_allclose(st.speed, [1.0, 1.0, 1.2])
    assert st.n_steps.tolist() == [8, 8, 8] and st.t.shape == (3, 8)  # floor(7 / 1) + 1 for everybody
    np.testing.assert_allclose(st.t[0], 3.0 + np.arange(8))
    ref = start_states(tr, observe, s, MODES["reference"], counts)
    assert ref.n_steps.tolist() == [8, 3, 8]  # person 4: min(floor(5 - 3), 7) = 2 s -> 3 states
