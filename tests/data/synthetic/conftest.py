"""Fixtures of the synthetic-scene tests: one simulated default scene, and a small custom hall."""

from __future__ import annotations

import jax
import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data import synthetic as sy

#: people in the shared default scene
N_PEOPLE = 400


@pytest.fixture(scope="package")
def scene() -> sy.Scene:
    """``N_PEOPLE`` people in the default mall (key 0); read-only for the tests."""
    return sy.simulate(N_PEOPLE, jax.random.key(0))


@pytest.fixture(scope="package")
def frame(scene) -> pd.DataFrame:
    return scene.trajectories.frame


@pytest.fixture
def hall() -> sy.FloorPlan:
    """A 24 m x 12 m hall with one square obstacle, one entrance (west), one exit (east) and three goals."""
    return sy.FloorPlan(
        bounds=(0.0, 24.0, 0.0, 12.0),
        obstacles=(np.array([[10.0, 4.0], [14.0, 4.0], [14.0, 8.0], [10.0, 8.0]]),),
        entrances=np.array([[1.0, 6.0]]),
        exits=np.array([[23.0, 6.0]]),
        goals=np.array([[6.0, 10.0], [18.0, 2.0], [12.0, 10.5]]),
        name="hall",
    )
