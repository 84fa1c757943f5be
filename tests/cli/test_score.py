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
    assert set(got) >= {"loglik_mean", "n_obs", "covered_share", "loglik_mean_penalised", "loglik_median",
                        "n_below_minus20"}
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


def test_score_reads_the_online_layout_and_says_so(tmp_path, capsys):
    """A 10-column map scores like the same map in the reference layout; the layout is named once on stderr."""
    from tests.conftest import FIXTURES

    online = FIXTURES / "maps" / "online_two_locations.csv"
    (tmp_path / "ref.csv").write_text("0,0,0.1,1.2,0.05,0.01,0.01,0.02,0.6,1,1\n"
                                      "0,0,3.2,1.0,0.2,-0.004,-0.004,0.03,0.4,1,1\n"
                                      "1,0,6.0,0.8,0.09,0,0,0.01,1.0,1,0.25\n")
    pd_tracks = "person_id,t,x,y,speed,heading\n" + "".join(
        f"{p},{t},{0.2 * t + p * 0.5},0.1,{1.0 + 0.1 * p},{0.1 + p}\n" for p in range(2) for t in range(4))
    (tmp_path / "tracks.csv").write_text(pd_tracks)
    lines = {}
    for name, path in (("online", online), ("reference", tmp_path / "ref.csv")):
        capsys.readouterr()
        assert cli.main(["score", "--map", str(path), "--data", str(tmp_path / "tracks.csv"), "--format", "csv",
                         "--json"]) == 0
        got = capsys.readouterr()
        lines[name] = json.loads(got.out)
        assert got.err.count("online CLiFF-map layout") == (name == "online")
    assert lines["online"] == lines["reference"] and lines["online"]["n_obs"] == 8
