"""``bayes-cliff diagnose``: NUTS on two cells vs a Laplace posterior map; JSON keys, files, point maps, bad input."""

from __future__ import annotations

import json

import pytest
import xarray as xr

from bayes_cliff.cli import main as cli

FAST = ["--cells", "2", "--warmup", "60", "--samples", "60", "--seed", "1", "--quiet"]


@pytest.fixture(scope="module")
def laplace_nc(data):
    out = data["dir"] / "laplace.nc"
    rc = cli.main(["fit", "--data", str(data["train"]), "--format", "csv", "--out", str(out), "--engine", "laplace",
                   "--seed", "2", "--quiet"])
    assert rc == 0
    return out


@pytest.mark.slow
def test_diagnose_json_and_files(laplace_nc, data, tmp_path, capsys):
    out = tmp_path / "diag"
    rc = cli.main(["diagnose", "--map", str(laplace_nc), "--data", str(data["train"]), "--format", "csv",
                   "--heldout", str(data["test"]), "--json", "--out", str(out), "--tempering", "1,0.5",
                   "--rerun-length", "2", *FAST])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("cells", "share_r_hat_ok", "ess_bulk_min", "sd_ratio_median", "sd_ratio_within_1_5", "ppc_cover90",
              "likelihood_power", "rerun_cells", "swap_accept"):
        assert k in res
    assert all(0.0 < s <= 1.0 for s in res["likelihood_power"])  # the map's people-counted power s = n_eff / n
    assert len(res["cells"]) == 2 and res["map_posterior"] is True
    assert set(res["rerun_cells"]) <= set(res["cells"])  # unmixed cells rerun longer, with replica exchange
    assert len(res["swap_accept"]) == (1 if res["rerun_cells"] else 0)
    assert 0.0 <= res["share_r_hat_ok"] <= 1.0 and res["ess_bulk_min"] > 0
    assert 0.1 < res["sd_ratio_median"] < 10 and 0.5 < res["ppc_cover90"] <= 1.0
    dt = xr.open_datatree(out / "diagnose.nc")
    assert {"posterior", "comparison"} <= set(dt.children)
    assert (out / "diagnose.png").stat().st_size > 0


@pytest.mark.slow
def test_point_map_gives_nuts_only_diagnostics(fitted_csv, data, capsys):
    rc = cli.main(["diagnose", "--map", str(fitted_csv), "--data", str(data["train"]), "--format", "csv", "--json",
                   "--tempering", "1", *FAST])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["map_posterior"] is False and res["sd_ratio_median"] is None and res["share_r_hat_ok"] is not None
    assert res["rerun_cells"] == []  # --tempering 1 with --rerun-length 1: no rerun


@pytest.mark.parametrize("option", [("--cells", "0"), ("--per-person", "-1"), ("--tempering", "1,0.5,0.7"),
                                    ("--tempering", "0.5"), ("--tempering", "1,x"), ("--rerun-length", "0")])
def test_bad_options_are_one_line_errors(fitted_csv, data, capsys, option):
    rc = cli.main(["diagnose", "--map", str(fitted_csv), "--data", str(data["train"]), "--format", "csv", *option])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and option[0] in err[0]
