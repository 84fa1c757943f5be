"""`bayes-cliff score` in-process (the JSON line, the table) and the score() API against a manual computation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bayes_cliff.cli import main as cli
from bayes_cliff.data.readers import read
from bayes_cliff.maps.io import read as read_map
from bayes_cliff.maps.score import score


def test_score_json(data, fitted_csv, capsys):
    capsys.readouterr()
    rc = cli.main(["score", "--map", str(fitted_csv), "--data", str(data["test"]), "--format", "csv", "--json"])
    assert rc == 0
    line = capsys.readouterr().out.strip().splitlines()
    assert len(line) == 1
    got = json.loads(line[0])
    assert set(got) == {"loglik_mean", "n_obs", "covered_share"}
    assert np.isfinite(got["loglik_mean"]) and got["loglik_mean"] > -3.0
    assert got["n_obs"] > 100 and 0.8 < got["covered_share"] <= 1.0
    assert cli.main(["score", "--map", str(fitted_csv), "--data", str(data["test"]), "--format", "csv"]) == 0
    assert "nats per observation" in capsys.readouterr().out


def test_score_api_matches_manual(data, fitted_csv):
    cmap = read_map(fitted_csv)
    te = read(str(data["test"]), "csv")
    res = score(cmap, te)
    obs = te.observations()
    d = np.hypot(obs["x"][:, None] - np.asarray(cmap.centres[:, 0])[None], obs["y"][:, None]
                 - np.asarray(cmap.centres[:, 1])[None])
    idx = d.argmin(1)
    ok = d.min(1) <= cmap.radius
    lp = np.asarray(cmap.log_prob(obs["heading"][ok], obs["speed"][ok], idx[ok]))
    assert res["n_obs"] == ok.sum() and res["n_total"] == len(d)
    assert res["loglik_mean"] == pytest.approx(lp.mean(), rel=1e-5)
    # far outside the map nothing is covered
    far = {k: v.copy() for k, v in obs.items()}
    far["x"] = far["x"] + 1000.0
    out = score(cmap, far)
    assert out["n_obs"] == 0 and out["covered_share"] == 0.0
