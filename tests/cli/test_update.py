"""`bayes-cliff update` and `fit --stream/--dask` options in-process (fixtures: tests/cli/conftest.py)."""

from __future__ import annotations

import numpy as np

from bayes_cliff.cli import main as cli
from bayes_cliff.maps.io import read_online
from tests.cli.conftest import corridor_tracks


def _fit_nc(data, name="start.nc", extra=()):
    out = data["dir"] / name
    rc = cli.main(["fit", "--data", str(data["train"]), "--format", "csv", "--out", str(out), "--seed", "3",
                   "--quiet", *extra])
    assert rc == 0
    return out


def test_update_writes_a_map_with_statistics(data, capsys):
    start = _fit_nc(data)
    new = data["dir"] / "new.nc"
    rc = cli.main(["update", "--map", str(start), "--data", str(data["test"]), "--format", "csv", "--out", str(new),
                   "--decay", "0.8", "--seed", "1", "--quiet"])
    assert rc == 0
    assert "update 1, decay 0.8" in capsys.readouterr().out
    a, b = read_online(start), read_online(new)
    assert b.stats.updates == 1 and b.map.n_locations >= a.map.n_locations
    assert b.stats.count.sum() > a.stats.count.sum()


def test_update_errors_are_one_line(data, fitted_csv, capsys):
    start = _fit_nc(data)
    out = data["dir"] / "bad.nc"
    base = ["update", "--data", str(data["test"]), "--format", "csv", "--out", str(out)]
    for argv, msg in (
        (["--map", str(fitted_csv)], "has no sufficient statistics"),
        (["--map", str(start), "--decay", "0"], "--decay must be in (0, 1]"),
        (["--map", str(start), "--resolution", "0.5"], "not the map's (resolution 1 m"),
    ):
        capsys.readouterr()
        assert cli.main(base + argv) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1 and "Traceback" not in err
        assert not out.exists()


def test_update_with_nothing_new_says_so(data, capsys):
    start = _fit_nc(data)
    standing = corridor_tracks(data["dir"] / "standing.csv", 5, standing=True)
    out = data["dir"] / "same.nc"
    # standing people fall in cells, but none moves: no cell is visited
    assert cli.main(["update", "--map", str(start), "--data", str(standing), "--format", "csv", "--out", str(out)]) == 0
    a, b = read_online(start), read_online(out)
    assert b.map.n_locations == a.map.n_locations
    np.testing.assert_array_equal(np.asarray(a.map.means), np.asarray(b.map.means))


def test_fit_stream_matches_cells_of_the_in_memory_fit(data):
    mem = read_online(_fit_nc(data, "mem.nc"))
    streamed = read_online(_fit_nc(data, "stream.nc", ["--stream", "--chunk-rows", "50"]))
    np.testing.assert_array_equal(np.asarray(mem.map.centres), np.asarray(streamed.map.centres))
    np.testing.assert_array_equal(np.asarray(mem.map.counts), np.asarray(streamed.map.counts))


def test_fit_dask_options_are_checked(data, capsys):
    out = data["dir"] / "never.nc"
    base = ["fit", "--data", str(data["train"]), "--format", "csv", "--out", str(out)]
    assert cli.main(base + ["--workers", "2"]) == 2
    assert "--workers and --scheduler go with --dask" in capsys.readouterr().err
    assert cli.main(base + ["--dask", "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err
    assert not out.exists()
