"""Fixtures of the command tests: corridor tracks (train / test CSV) and the map ``fit`` makes of them."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bayes_cliff.cli import main as cli


def corridor_tracks(path, seed, n_people=24, standing=False):
    """People walking along a 3 m wide corridor, half east (θ = 0) and half west (θ = π), 1 Hz."""
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(n_people):
        east = p % 2 == 0
        v = 0.0 if standing else rng.normal(1.2, 0.1)
        y = rng.uniform(0.0, 3.0)
        x0 = rng.uniform(0.0, 2.0) if east else rng.uniform(10.0, 12.0)
        for i in range(10):
            heading = (0.0 if east else np.pi) + rng.normal(0, 0.1)
            x = x0 + (1 if east else -1) * v * i
            rows.append((p, float(i), x, y + rng.normal(0, 0.05), v, np.mod(heading + np.pi, 2 * np.pi) - np.pi))
    pd.DataFrame(rows, columns=["person_id", "t", "x", "y", "speed", "heading"]).to_csv(path, index=False)
    return path


@pytest.fixture(scope="session")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("fitcli")
    return {"train": corridor_tracks(d / "train.csv", 0), "test": corridor_tracks(d / "test.csv", 1), "dir": d}


@pytest.fixture(scope="session")
def fitted_csv(data):
    out = data["dir"] / "map.csv"
    rc = cli.main(["fit", "--data", str(data["train"]), "--format", "csv", "--out", str(out), "--seed", "3",
                   "--quiet"])
    assert rc == 0
    return out
