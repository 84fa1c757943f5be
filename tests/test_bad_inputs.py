"""The bad-input corpus (tests/fixtures/bad/) through the command line, in-process.

Every fatal case: exit status 2, exactly one error line that names the file (and the row and column where the
problem has one), no traceback, and nothing written (neither the --out file nor a ``.part`` temporary).
Every repairable case (duplicate rows, gaps, jumps, a reused id, a BOM, maps with non-PSD or singular
covariances, weights summing to 0, one location, ...): exit status 0, the repair named in a warning, and
downstream numbers that are finite (predicted positions, KL, log-likelihoods, samples).
docs/hardening.md lists every case with what it gets.
"""

from __future__ import annotations

import errno
import os
import re
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from bayes_cliff.cli import main as cli
from bayes_cliff.errors import DataWarning
from bayes_cliff.maps.io import read as read_map
from bayes_cliff.prediction.predictions import Predictions
from tests.conftest import FIXTURES

HERE = Path(__file__).parent
BAD = FIXTURES / "bad"
MAPS = FIXTURES / "maps"
GOOD_MAP = MAPS / "two_locations.csv"

#: predict flags small enough to share one compiled rollout between the cases (3 people, 4 samples, 6 steps)
PREDICT = ["--observe", "3", "--dt", "1", "--horizon", "5", "--samples", "4", "--seed", "1"]


@pytest.fixture(autouse=True)
def _show_every_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        yield


def run(capsys, *argv) -> tuple[int, str, str]:
    rc = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def lines(err: str) -> list[str]:
    """stderr as lines (progress bars redraw with carriage returns)."""
    return [part.strip() for part in re.split(r"[\r\n]", err) if part.strip()]


def assert_failed_cleanly(rc, err, command, path, row=None, column=None, text="", out_dir=None, out=None):
    assert rc == 2, err
    assert "Traceback" not in err
    errors = [line for line in lines(err) if ": error: " in line]
    assert len(errors) == 1, err
    line = errors[0]
    where = str(path) + (f", row {row}" if row is not None else "") + (f", column {column}" if column is not None
                                                                      else "")
    assert line.startswith(f"bayes-cliff {command}: error: {where}: "), line
    if row is None:
        assert ", row " not in line.split(": error: ", 1)[1].split(": ", 1)[0]
    assert text in line, line
    if out is not None:
        assert not Path(out).exists(), f"{out} was written"
    if out_dir is not None:
        assert not list(Path(out_dir).rglob("*.part")), "a temporary file was left behind"


def assert_alive_monotone_and_finite(pred: Predictions):
    x, y, alive = (pred.ds[v].values for v in ("x", "y", "alive"))
    assert np.isfinite(x).all() and np.isfinite(y).all()
    assert (np.diff(alive.astype(np.int8), axis=-1) <= 0).all(), "alive went from False back to True"


def good_tracks(path: Path) -> Path:
    """3 people walking east at 1 m/s, 1 Hz, 14 points each, through x = 0 (speed and heading given); 3 people like
    the repairable track files, so that every predict here shares one compiled rollout."""
    rows = [(p + 1, float(i), -3.0 + i, y, 1.0, 0.0) for p, y in enumerate((0.0, 0.2, -0.2)) for i in range(14)]
    pd.DataFrame(rows, columns=["person_id", "t", "x", "y", "speed", "heading"]).to_csv(path, index=False)
    return path


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_inputs")
    tracks = good_tracks(d / "good.csv")
    t = 3.0 + np.arange(4.0)
    pred = Predictions.from_arrays([1], t[None], np.zeros((1, 2, 4)), np.zeros((1, 2, 4)), np.ones((1, 2, 4), bool),
                                   method="cvm", attrs={"dt": 1.0, "horizon": 3.0, "mode": "default"})
    pred.to_parquet(d / "pred.parquet")
    model = d / "k1.toml"  # one component per cell: every map fitted here has K = 1, like map_one_location.csv
    model.write_text("[priors]\nn_components = 1\n")
    return {"tracks": tracks, "pred": d / "pred.parquet", "k1": model}


# ------------------------------------------------------------------------------------------------ fatal track files
#: file, format, row, column, text of the message
FATAL_TRACKS = [
    ("truncated.csv", "atc-1hz", 3, 5, "expected 6 comma-separated columns (time, id, x, y, speed, motion_angle), "
     "found 4"),
    ("short_row.csv", "atc-1hz", 3, 6, "found 5"),
    ("extra_column.csv", "atc-1hz", 2, 7, "found 7"),
    ("text_cell.csv", "atc-1hz", 5, "3 (x)", "x is not a number: '1l.0'"),
    ("nan_cell.csv", "thor", 3, "4 (y)", "y is missing (empty cell or NaN)"),
    ("inf_cell.csv", "thor", 2, "3 (x)", "x is inf"),
    ("heading_degrees.csv", "atc-1hz", 1, "6 (motion_angle)", "is this column in degrees?"),
    ("float_id.csv", "atc-1hz", 1, "2 (id)", "id must be a whole number, got 9000001.5"),
    ("atc_in_mm.csv", "atc-1hz", 3, "3 (x)", "is this file in millimetres? try --format atc"),
    ("huge_position.csv", "csv", 4, "x", "is this file in millimetres?"),
    ("binary.csv", "csv", 1, None, "cannot parse as csv"),
    ("csv_text_id.csv", "csv", 3, "person_id", "person_id is not a number: 'p2'"),
    ("csv_speed_only.csv", "csv", 1, "speed", "give both or neither"),
    ("eth_spaces.txt", "eth-ucy", 1, 2, "expected 4 tab-separated columns"),
    ("magni_no_ag_id.csv", "thor-magni", 1, "ag_id", "the header has no 'ag_id' column"),
    ("empty.csv", "atc-1hz", None, None, "empty file (0 bytes)"),
    ("header_only.csv", "csv", None, None, "no data rows after the header"),
    ("blank_only.csv", "csv", None, None, "no data (only blank lines)"),
    ("eth_one_point.txt", "eth-ucy", None, None, "no track has two or more points"),
    ("no_such_file.csv", "csv", None, None, "file not found"),
]


def _command(name, data, fmt, tmp_path, fx):
    """argv and output path of one command reading ``data``."""
    src = ["--data", data, "--format", fmt]
    if name == "info":
        return ["info", *src], None
    if name == "fit":
        out = tmp_path / "map.csv"
        return ["fit", *src, "--out", out, "--quiet"], out
    if name == "score":
        return ["score", "--map", GOOD_MAP, *src], None
    if name == "predict":
        out = tmp_path / "pred.parquet"
        return ["predict", "--method", "cvm", *src, "--out", out, *PREDICT], out
    if name == "evaluate":
        out = tmp_path / "metrics.csv"
        return ["evaluate", "--pred", fx["pred"], *src, "--out", out], out
    if name == "train-lstm":
        out = tmp_path / "w.npz"
        return ["train-lstm", *src, "--out", out], out
    raise AssertionError(name)


TRACK_COMMANDS = ("info", "fit", "score", "predict", "evaluate", "train-lstm")


@pytest.mark.parametrize("command", TRACK_COMMANDS)
@pytest.mark.parametrize(("name", "fmt", "row", "column", "text"), FATAL_TRACKS, ids=[c[0] for c in FATAL_TRACKS])
def test_fatal_track_file(name, fmt, row, column, text, command, tmp_path, capsys, fixtures):
    argv, out = _command(command, BAD / name, fmt, tmp_path, fixtures)
    rc, _, err = run(capsys, *argv)
    assert_failed_cleanly(rc, err, command, BAD / name, row, column, text, out_dir=tmp_path, out=out)


def test_glob_and_folder(tmp_path, capsys):
    pattern = BAD / "nope-*.csv"
    rc, _, err = run(capsys, "fit", "--data", pattern, "--format", "csv", "--out", tmp_path / "m.csv")
    assert_failed_cleanly(rc, err, "fit", pattern, text="no file matches this pattern", out_dir=tmp_path,
                          out=tmp_path / "m.csv")
    rc, _, err = run(capsys, "info", "--data", BAD, "--format", "csv")
    assert_failed_cleanly(rc, err, "info", BAD, text="is a folder, not a file")


def test_unknown_format(capsys):
    rc, _, err = run(capsys, "info", "--data", BAD / "gap.csv", "--format", "thor2")
    assert rc == 2 and "--format: invalid choice: 'thor2'" in err and "Traceback" not in err


# ------------------------------------------------------------------------------------------------ repairable tracks
#: file, format, text of the expected warning ("" = none)
REPAIRABLE_TRACKS = [
    ("gap.csv", "csv", ""),
    ("jump.csv", "csv", ""),
    ("id_reused.csv", "atc-1hz", ""),
    ("bom_crlf.csv", "csv", ""),
    ("interleaved_duplicates.csv", "thor", "dropped 1 row(s) repeating a person's timestamp"),
]


@pytest.mark.parametrize(("name", "fmt", "warning"), REPAIRABLE_TRACKS, ids=[c[0] for c in REPAIRABLE_TRACKS])
def test_repairable_track_file_goes_through_the_pipeline(name, fmt, warning, tmp_path, capsys, fixtures):
    data = ["--data", BAD / name, "--format", fmt]
    rc, _, err = run(capsys, "fit", *data, "--out", tmp_path / "map.csv", "--model", fixtures["k1"])
    assert rc == 0, err
    assert warning in err  # (--quiet would leave errors only)
    cmap = read_map(tmp_path / "map.csv")
    assert cmap.n_locations > 0 and np.isfinite(np.asarray(cmap.covs)).all()
    for method in ("cliff", "cvm"):
        out = tmp_path / f"{method}.parquet"
        rc, _, err = run(capsys, "predict", "--map", tmp_path / "map.csv", "--method", method, *data, "--out", out,
                         *PREDICT)
        assert rc == 0, err
        pred = Predictions.read_parquet(out)
        assert_alive_monotone_and_finite(pred)
        rc, _, err = run(capsys, "evaluate", "--pred", out, *data, "--out", tmp_path / f"{method}.csv")
        assert rc == 0, err
        table = pd.read_csv(tmp_path / f"{method}.csv")
        scored = table["n_people"] > 0
        assert scored.any() and np.isfinite(table.loc[scored, ["ade_mean", "fde_mean"]].to_numpy()).all()
    assert not list(tmp_path.rglob("*.part"))


def test_a_track_far_away_does_not_overflow_the_grid(tmp_path, capsys):
    """One track 1e10 m from the others (csv: positions are not bounded): the grid's int64 bin keys would overflow;
    a one-line error naming the extent instead (and info still works)."""
    data = ["--data", BAD / "far_outlier.csv", "--format", "csv"]
    out = tmp_path / "map.csv"
    rc, _, err = run(capsys, "fit", *data, "--out", out, "--quiet")
    assert rc == 2 and "Traceback" not in err and not out.exists()
    errors = [line for line in lines(err) if ": error: " in line]
    assert len(errors) == 1 and "x 0 .. 1e+10 m" in errors[0] and "an outlying position?" in errors[0], err
    assert run(capsys, "info", *data)[0] == 0


def test_duplicate_rows_are_dropped_with_a_count(capsys):
    rc, _, err = run(capsys, "info", "--data", BAD / "duplicates.csv", "--format", "thor", "--json")
    assert rc == 0
    assert f"warning: {BAD / 'duplicates.csv'}: dropped 2 row(s) repeating a person's timestamp" in lines(err)


# ------------------------------------------------------------------------------------------------ maps
#: file, row, column, text
FATAL_MAPS = [
    (BAD / "map_extra_column.csv", 2, None, "expected 11 columns"),
    (BAD / "map_header.csv", 1, "x (1)", "value 'x' is not a number"),
    (BAD / "map_inf_cov.csv", 2, "c_tt (5)", "value 'inf' is not a finite number"),
    (BAD / "map_negative_weight.csv", 2, "weight (9)", "negative mixture weight"),
    (BAD / "map_theta_degrees.csv", 2, "theta (3)", "in degrees?"),
    (BAD / "map_not_netcdf.nc", None, None, "not a bayes-cliff map NetCDF"),
    (MAPS / "nan_cell.csv", 2, "rho (4)", "value 'nan' is not a finite number"),
    (MAPS / "text_cell.csv", 2, "theta (3)", "value 'abc' is not a number"),
    (MAPS / "short_row.csv", 2, None, "found 10"),
    (MAPS / "empty.csv", None, None, "map file is empty"),
    (BAD / "no_such_map.csv", None, None, "map file not found"),
]


def _map_command(name, path, tmp_path, fx):
    if name == "score":
        return ["score", "--map", path, "--data", fx["tracks"], "--format", "csv"], None
    if name == "predict":
        out = tmp_path / "pred.parquet"
        return ["predict", "--map", path, "--data", fx["tracks"], "--format", "csv", "--out", out, *PREDICT], out
    out = tmp_path / "kl.nc"
    pair = ["--map-p", path, "--map-q", GOOD_MAP] if name == "kl-p" else ["--map-p", GOOD_MAP, "--map-q", path]
    return ["kl", *pair, "--out", out, "--plot", tmp_path / "kl.png", "--samples", "100"], out


@pytest.mark.parametrize("command", ("score", "predict", "kl-p", "kl-q"))
@pytest.mark.parametrize(("path", "row", "column", "text"), FATAL_MAPS, ids=[c[0].name for c in FATAL_MAPS])
def test_fatal_map_file(path, row, column, text, command, tmp_path, capsys, fixtures):
    argv, out = _map_command(command, path, tmp_path, fixtures)
    rc, _, err = run(capsys, *argv)
    assert_failed_cleanly(rc, err, argv[0], path, row, column, text, out_dir=tmp_path, out=out)
    assert not (tmp_path / "kl.png").exists()


#: file, text of the expected warning ("" = none)
REPAIRABLE_MAPS = [
    ("map_non_psd.csv", "2 covariance matrix(es) were not positive definite"),
    ("map_singular.csv", "2 covariance matrix(es) were not positive definite"),
    ("map_asymmetric.csv", "1 covariance matrix(es) were not positive definite"),
    ("map_zero_weights.csv", "1 location(s) with weights summing to 0 got equal weights"),
    ("map_one_location.csv", ""),
    ("map_spaces.csv", ""),
]


@pytest.mark.parametrize(("name", "warning"), REPAIRABLE_MAPS, ids=[c[0] for c in REPAIRABLE_MAPS])
def test_repairable_map_is_used_with_a_warning(name, warning, tmp_path, capsys, fixtures, monkeypatch):
    path = BAD / name
    rc, out, err = run(capsys, "score", "--map", path, "--data", fixtures["tracks"], "--format", "csv", "--json")
    assert rc == 0, err
    assert warning in err
    assert '"loglik_mean":null' not in out and "nan" not in out.lower()
    pred_path = tmp_path / "pred.parquet"
    rc, _, err = run(capsys, "predict", "--map", path, "--data", fixtures["tracks"], "--format", "csv", "--out",
                     pred_path, *PREDICT)
    assert rc == 0, err
    pred = Predictions.read_parquet(pred_path)
    assert_alive_monotone_and_finite(pred)
    assert pred.ds["alive"].values[..., 0].all()  # every start point (x = 0) lies within 1 m of location (0, 0)
    if name == "map_one_location.csv":
        return  # K = 1: a KL compilation of its own (~10 s here) for nothing the K = 2 maps do not show
    renamed = {}
    real_replace = os.replace

    def spy(src, dst, *args, **kwargs):  # the kl command's two files arrive by renaming their .part temporaries
        real_replace(src, dst, *args, **kwargs)
        renamed[Path(dst).name] = Path(src).name

    monkeypatch.setattr(os, "replace", spy)
    rc, _, err = run(capsys, "kl", "--map-p", path, "--map-q", GOOD_MAP, "--out", tmp_path / "kl.nc", "--samples",
                     "200", "--plot", tmp_path / "kl.png")
    assert rc == 0, err
    assert set(renamed) == {"kl.nc", "kl.png"} and all(v.endswith(".part") for v in renamed.values())
    import xarray as xr

    with xr.open_dataset(tmp_path / "kl.nc", engine="h5netcdf") as ds:
        both = ds["coverage"].values == "both"
        assert both.any()
        assert np.isfinite(ds["kl_pq"].values[both]).all() and np.isfinite(ds["kl_qp"].values[both]).all()


#: every map below is padded to these shapes, so one compiled sampler serves them all
L_PAD, K_PAD, N_DRAWS = 256, 2, 1024


@jax.jit
def _draw_and_score(weights, means, covs, mask, idx, key):
    from bayes_cliff.maps.distributions import swgmm

    mix = swgmm(weights[idx], means[idx], covs[idx], mask[idx])
    v = mix.sample(key)
    return v, mix.log_prob(v)


def draw_and_score(cmap, key):
    """(θ, ρ) draws at every location of ``cmap`` (round robin) and their log-densities (float32, padded shapes)."""
    n_loc, k = cmap.weights.shape
    assert n_loc <= L_PAD and k <= K_PAD
    pad = {"weights": np.zeros((L_PAD, K_PAD)), "means": np.zeros((L_PAD, K_PAD, 2)),
           "covs": np.tile(np.eye(2), (L_PAD, K_PAD, 1, 1)), "mask": np.zeros((L_PAD, K_PAD), bool)}
    for name, a in pad.items():
        a[:n_loc, :k] = np.asarray(getattr(cmap, name))
    idx = np.arange(N_DRAWS) % n_loc
    v, lp = _draw_and_score(*(jnp.asarray(pad[n], jnp.float32 if n != "mask" else bool) for n in pad),
                            jnp.asarray(idx), key)
    return np.asarray(v), np.asarray(lp)


@pytest.mark.parametrize("name", [c[0] for c in REPAIRABLE_MAPS])
def test_repaired_map_samples_and_densities_are_finite(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        cmap = read_map(BAD / name)
    covs = np.asarray(cmap.covs, np.float64)[np.asarray(cmap.mask)]
    assert (np.linalg.eigvalsh(covs) > 0).all()
    np.testing.assert_allclose(np.asarray(cmap.weights, np.float64).sum(1), 1.0, rtol=1e-6)
    v, lp = draw_and_score(cmap, jax.random.key(0))
    assert np.isfinite(v).all() and (v[:, 0] >= 0).all() and (v[:, 0] < 2 * np.pi).all()
    assert np.isfinite(lp).all()


def test_near_singular_float32_covariances_stay_finite():
    """A repaired covariance that is positive definite in float64 but not in float32 (eigenvalues up to 30 beside
    1e-9 .. 1e-5, θ and ρ correlated) gave NaN log-densities (jnp.linalg.cholesky) and a ValueError when sampling,
    before distributions.cholesky_2x2."""
    from bayes_cliff.maps.cliffmap import CliffMap

    rng = np.random.default_rng(0)
    rows = []
    for i in range(L_PAD):
        a = rng.uniform(0, np.pi)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        c = rot @ np.diag([10 ** rng.uniform(-1, 1.5), 10 ** rng.uniform(-9, -5)]) @ rot.T
        rows.append(dict(x=float(i), y=0.0, theta=1.0, rho=1.2, c_tt=c[0, 0], c_tr=c[0, 1], c_rt=c[1, 0],
                         c_rr=c[1, 1], weight=1.0, motion_ratio=1.0, observation_ratio=1.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        cmap = CliffMap.from_table(pd.DataFrame(rows))
    v, lp = draw_and_score(cmap, jax.random.key(1))
    assert np.isfinite(v).all() and np.isfinite(lp).all()


# ------------------------------------------------------------------------------------------------ other inputs
def _bad_predictions(kind: str, good: Path, path: Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(good)
    if kind == "text":
        path.write_text("person,sample,step\n1,0,0\n")
    elif kind == "truncated":
        data = good.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "missing_column":
        pq.write_table(table.drop(["alive"]), path)
    elif kind == "nan_x":
        x = table.column("x").to_numpy().copy()
        x[5] = np.nan
        pq.write_table(table.set_column(table.column_names.index("x"), "x", pa.array(x)), path)
    elif kind == "ragged":
        pq.write_table(table.slice(0, table.num_rows - 1), path)
    elif kind == "two_methods":
        m = table.column("method").to_pylist()
        m[0] = "lstm"
        pq.write_table(table.set_column(0, "method", pa.array(m, pa.string())), path)


#: kind, row, column, text
BAD_PREDICTIONS = [
    ("text", None, None, "not a Parquet predictions file"),
    ("truncated", None, None, "not a Parquet predictions file"),
    ("empty", None, None, "not a Parquet predictions file"),
    ("missing_column", None, None, "lacks column(s) alive"),
    ("nan_x", 6, "x", "x is nan: predicted times and positions must be finite"),
    ("ragged", None, None, "do not form a full person × sample × step grid"),
    ("two_methods", None, None, "expected one method per file"),
]


@pytest.mark.parametrize(("kind", "row", "column", "text"), BAD_PREDICTIONS, ids=[c[0] for c in BAD_PREDICTIONS])
def test_bad_predictions_file(kind, row, column, text, tmp_path, capsys, fixtures):
    path = tmp_path / f"{kind}.parquet"
    _bad_predictions(kind, fixtures["pred"], path)
    out = tmp_path / "metrics.csv"
    rc, _, err = run(capsys, "evaluate", "--pred", path, "--data", fixtures["tracks"], "--format", "csv", "--out",
                     out)
    assert_failed_cleanly(rc, err, "evaluate", path, row, column, text, out_dir=tmp_path, out=out)


@pytest.mark.parametrize("weights", [BAD / "empty.csv", BAD / "binary.csv", BAD / "gap.csv", BAD / "nope.npz"])
def test_bad_lstm_weights(weights, tmp_path, capsys, fixtures):
    out = tmp_path / "pred.parquet"
    rc, _, err = run(capsys, "predict", "--method", "lstm", "--weights", weights, "--data", fixtures["tracks"],
                     "--format", "csv", "--out", out, *PREDICT)
    text = "not found" if weights.name == "nope.npz" else "not a readable bayes-cliff LSTM weights file"
    assert_failed_cleanly(rc, err, "predict", weights, text=text, out_dir=tmp_path, out=out)


#: model file, command, text
BAD_MODELS = [
    ("model_syntax.toml", "fit", "not valid TOML"),
    ("model_unknown_key.toml", "fit", "[grid] has unknown key(s) resolutoin"),
    ("model_wrong_type.toml", "fit", "[grid] resolution = 'fine' is not of type float"),
    ("model_not_table.toml", "fit", "top-level key 'grid' must be a table like [grid]"),
    ("model_bad_value.toml", "fit", "[priors] cov_df must be > 3"),
    ("model_lstm_wrong_type.toml", "train-lstm", "[lstm] hidden_size = 12.5 is not of type int"),
    ("model_rollout_wrong_type.toml", "predict", "[rollout] samples = 2.5 is not of type int"),
    ("no_such_model.toml", "fit", "model configuration not found"),
]


@pytest.mark.parametrize(("name", "command", "text"), BAD_MODELS, ids=[c[0] for c in BAD_MODELS])
def test_bad_model_file(name, command, text, tmp_path, capsys, fixtures):
    out = tmp_path / {"fit": "map.csv", "train-lstm": "w.npz", "predict": "pred.parquet"}[command]
    extra = ["--method", "cvm"] if command == "predict" else []
    rc, _, err = run(capsys, command, *extra, "--data", fixtures["tracks"], "--format", "csv", "--out", out,
                     "--model", BAD / name)
    assert_failed_cleanly(rc, err, command, BAD / name, text=text, out_dir=tmp_path, out=out)


# ------------------------------------------------------------------------------------------------ outputs, options
def test_output_paths_that_cannot_be_written(tmp_path, capsys, fixtures):
    src = ["--data", fixtures["tracks"], "--format", "csv"]
    rc, _, err = run(capsys, "fit", *src, "--out", tmp_path, "--quiet")  # a folder (no suffix check first)
    assert rc == 2 and "Traceback" not in err
    folder = tmp_path / "pred_folder.parquet"
    folder.mkdir()
    rc, _, err = run(capsys, "predict", "--method", "cvm", *src, "--out", folder, *PREDICT)
    assert_failed_cleanly(rc, err, "predict", folder, text="is a folder; give a file name to write")
    # checked before any work: with missing data too, the output is what the message names
    rc, _, err = run(capsys, "predict", "--method", "cvm", "--data", BAD / "no_such_file.csv", "--format", "csv",
                     "--out", folder, *PREDICT)
    assert_failed_cleanly(rc, err, "predict", folder, text="is a folder")
    rc, _, err = run(capsys, "kl", "--map-p", GOOD_MAP, "--map-q", GOOD_MAP, "--out", tmp_path / "kl.nc", "--plot",
                     fixtures["tracks"] / "kl.png")
    assert_failed_cleanly(rc, err, "kl", fixtures["tracks"] / "kl.png", text="is a file, not a folder")
    assert not (tmp_path / "kl.nc").exists()
    under_a_file = fixtures["tracks"] / "m.csv"
    rc, _, err = run(capsys, "fit", *src, "--out", under_a_file, "--quiet")
    assert_failed_cleanly(rc, err, "fit", under_a_file, text="is a file, not a folder")
    assert not list(tmp_path.rglob("*.part")) and not list(fixtures["tracks"].parent.rglob("*.part"))


def test_disk_full_while_writing_leaves_nothing(tmp_path, capsys, fixtures, monkeypatch):
    """The writer writes half the file, then the disk is full: one error line, no file, no temporary."""
    real = pd.DataFrame.to_csv

    def half_then_full(self, path=None, *args, **kwargs):
        real(self.iloc[: len(self) // 2], path, *args, **kwargs)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pd.DataFrame, "to_csv", half_then_full)
    out = tmp_path / "map.csv"
    rc, _, err = run(capsys, "fit", "--data", fixtures["tracks"], "--format", "csv", "--out", out, "--quiet")
    assert_failed_cleanly(rc, err, "fit", out, text="cannot write: No space left on device", out_dir=tmp_path,
                          out=out)


def test_interrupt_while_writing_leaves_the_old_file(tmp_path, capsys, fixtures, monkeypatch):
    out = tmp_path / "map.csv"
    out.write_text("the previous map\n")
    real = pd.DataFrame.to_csv

    def half_then_interrupt(self, path=None, *args, **kwargs):
        real(self.iloc[: len(self) // 2], path, *args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(pd.DataFrame, "to_csv", half_then_interrupt)
    rc, _, err = run(capsys, "fit", "--data", fixtures["tracks"], "--format", "csv", "--out", out, "--quiet")
    assert rc == 130 and "interrupted" in err and "Traceback" not in err
    assert out.read_text() == "the previous map\n"
    assert not list(tmp_path.rglob("*.part"))


@pytest.mark.parametrize(("argv", "text"), [
    (["fit", "--seed", str(2**70)], "--seed must be an integer in"),
    (["predict", "--method", "cvm", "--seed", str(-(2**64))], "--seed must be an integer in"),
    (["fit", "--radius", "1e6"], "radius 1e+06 m is 1e+06 grid steps of 1 m; at most 50"),
    (["fit", "--resolution", "nan"], "--resolution must be > 0 m (got nan)"),
    (["predict", "--method", "cvm", "--horizon", "nan"], "horizon [s] must be a positive number, got nan"),
    (["predict", "--method", "cvm", "--observe", "50"], "no track of good is left to predict"),
    (["predict", "--method", "cvm", "--radius", "inf"], "radius [m] must be a positive number, got inf"),
    (["score", "--map", str(GOOD_MAP), "--radius", "-1"], "--radius must be > 0 m"),
], ids=["seed-huge", "seed-negative-huge", "radius-huge", "resolution-nan", "horizon-nan", "observe-too-many",
        "radius-inf", "score-radius-negative"])
def test_bad_options(argv, text, tmp_path, capsys, fixtures):
    extra = [] if argv[0] == "score" else ["--out", tmp_path / ("m.csv" if argv[0] == "fit" else "p.parquet")]
    rc, _, err = run(capsys, *argv, "--data", fixtures["tracks"], "--format", "csv", *extra)
    assert rc == 2 and "Traceback" not in err
    errors = [line for line in lines(err) if ": error: " in line]
    assert len(errors) == 1 and text in errors[0], err
    assert not [p for p in tmp_path.iterdir()]


# ------------------------------------------------------------------------------------------------ atomic, static
#: calls that write a file named by their first argument (DataFrame / xarray / matplotlib / pathlib / numpy / arrow)
RAW_WRITERS = {"to_csv", "to_netcdf", "savefig", "write_text", "write_bytes", "write_table", "savez",
               "savez_compressed", "to_json", "to_excel", "imsave", "to_zarr", "to_hdf", "to_pickle", "dump"}


def _writes_outside_atomic(path: Path) -> list[str]:
    """``file:line call`` of every raw write in ``path`` that does not target a name bound by an enclosing
    ``with atomic_path(...) as NAME`` (or a file opened on such a name)."""
    import ast

    tree = ast.parse(path.read_text(), filename=str(path))
    problems: list[str] = []

    def names_in(node) -> set[str]:
        return {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}

    def is_atomic_call(node) -> bool:
        f = node.func if isinstance(node, ast.Call) else None
        return (isinstance(f, ast.Name) and f.id == "atomic_path") or (
            isinstance(f, ast.Attribute) and f.attr == "atomic_path")

    def mode_writes(call) -> bool:
        modes = [a for a in call.args[1:2]] + [k.value for k in call.keywords if k.arg == "mode"]
        if isinstance(call.func, ast.Attribute):  # Path.open(mode)
            modes = [a for a in call.args[:1]] + [k.value for k in call.keywords if k.arg == "mode"]
        return any(isinstance(m, ast.Constant) and isinstance(m.value, str) and set(m.value) & set("wax")
                   for m in modes)

    def visit(node, safe: frozenset):
        if isinstance(node, ast.With | ast.AsyncWith):
            bound = set(safe)
            for item in node.items:
                if is_atomic_call(item.context_expr) or (names_in(item.context_expr) & bound):
                    if isinstance(item.optional_vars, ast.Name):
                        bound.add(item.optional_vars.id)
            for child in node.body:
                visit(child, frozenset(bound))
            return
        if isinstance(node, ast.Call):
            f = node.func
            raw = isinstance(f, ast.Attribute) and f.attr in RAW_WRITERS
            opened = (isinstance(f, ast.Name) and f.id == "open" and mode_writes(node)) or (
                isinstance(f, ast.Attribute) and f.attr == "open" and mode_writes(node))
            if raw or opened:
                if isinstance(f, ast.Attribute) and f.attr in ("write_text", "write_bytes", "open"):
                    used = names_in(f.value)  # Path(...).write_text(): the receiver is the file
                else:  # the file is one of the arguments (first for pandas/xarray/numpy, second for pq.write_table)
                    used = set().union(*(names_in(a) for a in [*node.args, *(k.value for k in node.keywords)]))
                if not used & safe:
                    problems.append(f"{path.name}:{node.lineno} {ast.unparse(node)[:80]}")
        for child in ast.iter_child_nodes(node):
            visit(child, safe)

    visit(tree, frozenset())
    return problems


def test_every_file_the_package_writes_goes_through_atomic_path(tmp_path):
    """Static check of bayes_cliff/ and analysis/ (the paper pipeline): the commands' own outputs are also checked
    while they run (tests/test_determinism.py watches os.replace). Predictions.to_parquet, maps.io.write and
    lstm.save are atomic themselves; a bare DataFrame.to_parquet is not scanned (it shares the method name)."""
    root = HERE.parent
    files = sorted((root / "bayes_cliff").rglob("*.py")) + sorted((root / "analysis").glob("*.py"))
    problems = [p for f in files if f.name != "atomic.py" for p in _writes_outside_atomic(f)]
    assert not problems, "writes not through atomic_path:\n" + "\n".join(problems)
    # the checker does catch a bare write
    sample = tmp_path / "not_atomic.py"
    sample.write_text("def f(df, out, fig):\n    df.to_csv(out)\n    with atomic_path(out) as tmp:\n"
                      "        fig.savefig(tmp)\n        out.write_text('x')\n")
    assert _writes_outside_atomic(sample) == ["not_atomic.py:2 df.to_csv(out)", "not_atomic.py:5 out.write_text('x')"]
