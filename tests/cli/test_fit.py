"""`bayes-cliff fit` in-process, the fit() API, settings and the SVI wiring (fixtures: tests/cli/conftest.py)."""

from __future__ import annotations

import dataclasses
import sys

import jax
import numpy as np
import pytest

from bayes_cliff.cli import main as cli
from bayes_cliff.data.readers import read
from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.fit import FitSettings, GridSettings, Settings, fit, settings
from bayes_cliff.maps.io import read as read_map
from bayes_cliff.maps.priors import Priors
from tests.cli.conftest import corridor_tracks


def test_fit_writes_a_readable_map(fitted_csv):
    cmap = read_map(fitted_csv)
    assert cmap.n_locations > 20
    m = np.asarray(cmap.mask)
    theta = np.asarray(cmap.means[..., 0])[m]
    near = np.minimum(np.abs(np.angle(np.exp(1j * theta))), np.abs(np.angle(np.exp(1j * (theta - np.pi)))))
    w = np.asarray(cmap.weights)[m]
    assert (w[near < 0.3].sum() / w.sum()) > 0.9  # the mass sits on the two walking directions
    assert np.isfinite(np.asarray(cmap.covs)).all()


def test_fit_is_deterministic_and_nc_matches(data, fitted_csv):
    again = data["dir"] / "again.csv"
    nc = data["dir"] / "map.nc"
    base = ["fit", "--data", str(data["train"]), "--format", "csv", "--seed", "3", "--quiet", "--out"]
    assert cli.main(base + [str(again)]) == 0
    assert again.read_bytes() == fitted_csv.read_bytes()
    assert cli.main(base + [str(nc)]) == 0
    a, b = read_map(fitted_csv), read_map(nc)
    assert b.counts.sum() > 0 and a.n_locations == b.n_locations
    np.testing.assert_allclose(np.sort(np.asarray(a.weights[a.mask])), np.sort(np.asarray(b.weights[b.mask])),
                               rtol=1e-5)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--out", "MAP.txt"], "end in .csv"),
        (["--out", "MAP.csv", "--resolution", "0"], "--resolution must be > 0"),
    ],
)
def test_fit_bad_options(data, capsys, extra, message, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    rc = cli.main(["fit", "--data", str(data["train"]), "--format", "csv", "--quiet"] + extra)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0]
    assert not list(tmp_path.iterdir())  # nothing written


def test_fit_without_moving_people_is_an_error(tmp_path, capsys):
    standing = corridor_tracks(tmp_path / "standing.csv", 2, standing=True)
    rc = cli.main(["fit", "--data", str(standing), "--format", "csv", "--out", str(tmp_path / "m.csv"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "no grid cell" in err
    assert not (tmp_path / "m.csv").exists()


def test_bad_model_file(data, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[fit]\nengine = 'mcmc'\n")
    rc = cli.main(["fit", "--data", str(data["train"]), "--format", "csv", "--out", str(tmp_path / "m.csv"),
                   "--model", str(bad)])
    assert rc == 2 and "engine" in capsys.readouterr().err
    bad.write_text("[grid]\nresolutoin = 2.0\n")
    rc = cli.main(["fit", "--data", str(data["train"]), "--format", "csv", "--out", str(tmp_path / "m.csv"),
                   "--model", str(bad)])
    assert rc == 2 and "unknown key" in capsys.readouterr().err


def test_default_model_file_is_the_defaults():
    from pathlib import Path

    from bayes_cliff.data.paths import shared_data_dir  # noqa: F401  (import check only)

    toml = Path(__file__).resolve().parents[2] / "models" / "default.toml"
    assert settings(str(toml)) == Settings(GridSettings(), Priors(), FitSettings())


def test_fit_api_options(data):
    tr = read(str(data["train"]), "csv")
    with pytest.raises(SettingsError):
        fit(tr, engine="em")  # no key
    with pytest.raises(SettingsError):
        fit(tr, engine="nuts", key=jax.random.key(0))
    cmap = fit(tr, resolution=2.0, key=jax.random.key(0), progress=False)
    assert cmap.resolution == 2.0 and cmap.radius == 2.0
    centres = np.asarray(cmap.centres)
    np.testing.assert_allclose(centres / 2.0, np.round(centres / 2.0), atol=1e-6)


def test_svi_engine_wiring(data, monkeypatch):
    import bayes_cliff.maps.svi as svi

    tr = read(str(data["train"]), "csv")
    seen = {}

    def fake_fit_svi(cells, init, priors, key, **kw):
        seen.update(cells=cells, init=init, priors=priors, key=key, kw=kw)
        return init

    monkeypatch.setattr(svi, "fit_svi", fake_fit_svi)
    out = fit(tr, engine="svi", key=jax.random.key(0), progress=False, config={"fit": {"svi_steps": 7}})
    assert isinstance(seen["init"], CliffMap) and out is seen["init"]
    assert seen["cells"].n_cells == seen["init"].n_locations
    # SVI starts from the BIC-selected EM map, in its K_max = [fit] max_components slots
    assert seen["priors"] == dataclasses.replace(Priors(), n_components=FitSettings().max_components)
    assert seen["kw"]["steps"] == 7 and seen["kw"]["num_draws"] == 100
    monkeypatch.setitem(sys.modules, "bayes_cliff.maps.svi", None)  # as if svi.py were missing
    with pytest.raises(SettingsError, match="SVI engine is not installed"):
        fit(tr, engine="svi", key=jax.random.key(0), progress=False)
