"""`bayes-cliff kl` in-process: the NetCDF, the JSON summary and the heatmap's content."""

from __future__ import annotations

import json

import matplotlib.image
import numpy as np
import xarray as xr

from bayes_cliff.cli import main as cli
from tests.conftest import FIXTURES

MAP = FIXTURES / "maps" / "two_locations.csv"


def test_kl_of_a_map_with_itself_is_zero_with_a_heatmap(tmp_path, capsys):
    out, png = tmp_path / "kl.nc", tmp_path / "kl.png"
    assert cli.main(["kl", "--map-p", str(MAP), "--map-q", str(MAP), "--out", str(out), "--plot", str(png),
                     "--samples", "50", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["kl_pq_mean"] == 0.0 and summary["cells_both"] == 2 and summary["cells_p_only"] == 0
    ds = xr.open_dataset(out, engine="h5netcdf")
    np.testing.assert_array_equal(ds["kl_pq"].values, 0.0)
    pixels = matplotlib.image.imread(png)
    assert pixels.shape[0] > 100 and pixels[..., :3].std() > 0.05  # a drawn figure, not a blank page
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kl.nc", "kl.png"]


def test_kl_bad_options(tmp_path, capsys):
    for argv, text in [(["--out", str(tmp_path / "kl.txt")], "--out must end in .nc"),
                       (["--out", str(tmp_path / "kl.nc"), "--samples", "1"], "--samples must be at least 2")]:
        assert cli.main(["kl", "--map-p", str(MAP), "--map-q", str(MAP), *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and text in err[0]
    assert not list(tmp_path.iterdir())
