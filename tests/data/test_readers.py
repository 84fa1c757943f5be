"""Readers: every format on small hand-written files and on the real data; every kind of bad input."""

from __future__ import annotations

import shutil
import time
import warnings

import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data import readers
from bayes_cliff.data.readers import read, read_background
from bayes_cliff.errors import DataWarning, InputError, SettingsError
from tests.conftest import FIXTURES, need

FORMATS = FIXTURES / "formats"
BAD = FIXTURES / "bad"


def quiet_read(path, fmt):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        return read(path, fmt)


# -- hand-written files: exact values -----------------------------------------------------------------------------
def test_atc_raw_converts_millimetres():
    tr = read(FORMATS / "atc_raw.csv", "atc")
    np.testing.assert_array_equal(tr.person_ids, [100, 200])
    p = tr.person(100)
    np.testing.assert_allclose(p["x"], [1.0, 1.033, 1.067, 1.1])
    np.testing.assert_allclose(p["y"], 2.0)
    np.testing.assert_allclose(p["speed"], 1.0)
    np.testing.assert_allclose(tr.person(200)["heading"], 1.5708)  # motion angle, not the (NaN) facing angle
    assert tr.hz == pytest.approx(30, rel=0.1)


def test_atc_1hz_glob_joins_a_person_across_hourly_files():
    tr = read(str(FORMATS / "atc-1hz-*.csv"), "atc-1hz")
    np.testing.assert_array_equal(tr.person_ids, [9000001, 9000002, 9000003, 9000004])
    np.testing.assert_allclose(tr.person(9000001)["x"], [10, 11, 12, 13, 14])  # 3 rows at 9 h, 2 at 10 h
    assert len(tr.person(9000003)) == 1  # one-point track with the file's velocity: kept
    np.testing.assert_allclose(tr.person(9000002)["heading"], 3.142 - 2 * np.pi)  # 3.142 > pi: wrapped
    assert tr.frame["t"].iloc[0] == 1351040397.0
    assert tr.name == "atc-1hz-*.csv"


def test_thor_keeps_file_velocity_and_one_point_tracks():
    tr = read(FORMATS / "thor.csv", "thor")
    np.testing.assert_array_equal(tr.person_ids, [12001, 12002, 12003])
    np.testing.assert_allclose(tr.person(12002)["speed"], 0.5)
    assert tr.person(12003)["heading"].item() == pytest.approx(-3.142 + 2 * np.pi)  # -3.142 < -pi: wrapped
    assert tr.hz == pytest.approx(2.5)


def test_thor_magni_splits_runs_and_uses_forward_differences():
    with pytest.warns(DataWarning, match="dropped 1 one-point"):
        tr = read(FORMATS / "thor_magni.csv", "thor-magni")
    # Helmet_1: 0.01-1.21 s, then a 3.8 s gap (new run), then a run joined 0.01 s later elsewhere (new run);
    # Helmet_2: 0.01-0.81 s and a one-point run at 10 s (dropped). Ids by start time, then helmet.
    np.testing.assert_array_equal(tr.person_ids, [1, 2, 3, 4])
    np.testing.assert_allclose(tr.person(1)["x"], [0.0, 0.4, 0.8, 1.2])
    np.testing.assert_allclose(tr.person(2)["y"], [5.0, 5.4, 5.8])
    np.testing.assert_allclose(tr.person(3)["t"], [5.01, 5.41])
    np.testing.assert_allclose(tr.person(4)["t"], [5.42, 5.82, 6.22])
    np.testing.assert_allclose(tr.frame["speed"], 1.0)  # forward differences (the file's own speed is 0 at run starts)
    np.testing.assert_allclose(tr.person(2)["heading"], np.pi / 2)
    np.testing.assert_allclose(tr.person(3)["heading"], -np.pi / 2)
    np.testing.assert_allclose(tr.person(4)["heading"], -np.pi)


def test_eth_ucy_frames_and_finite_differences():
    tr = read(FORMATS / "eth_ucy.txt", "eth-ucy")
    np.testing.assert_array_equal(tr.person_ids, [1, 2])
    np.testing.assert_allclose(tr.person(1)["t"], [0.0, 0.4, 0.8, 1.2])
    np.testing.assert_allclose(tr.person(1)["speed"], 1.0)
    np.testing.assert_allclose(tr.person(1)["heading"], 0.0)
    np.testing.assert_allclose(tr.person(2)["speed"], 0.5)
    np.testing.assert_allclose(tr.person(2)["heading"], np.pi / 2)


def test_csv_with_velocity_columns_by_name():
    tr = read(FORMATS / "tracks.csv", "csv")
    np.testing.assert_array_equal(tr.person_ids, [3, 7])
    np.testing.assert_allclose(tr.person(7)["heading"], -np.pi)  # pi wrapped to -pi
    np.testing.assert_allclose(tr.person(3)[["speed", "heading"]].to_numpy(), [[0.25, 0.5]])


def test_csv_positions_only():
    with pytest.warns(DataWarning, match="dropped 1 one-point"):
        tr = read(FORMATS / "positions.csv", "csv")
    np.testing.assert_array_equal(tr.person_ids, [1, 2])
    a = np.arctan(0.2)
    np.testing.assert_allclose(tr.person(1)["heading"], [-np.pi + a, np.pi - a, np.pi - a])
    np.testing.assert_allclose(tr.person(2)["speed"], 2.0)


def test_local_ids_are_offset_when_files_repeat_them(tmp_path):
    for name in ("run-a.csv", "run-b.csv"):
        shutil.copy(FORMATS / "thor.csv", tmp_path / name)
    with pytest.warns(DataWarning, match="adds k\\*100000"):
        tr = read(str(tmp_path / "run-*.csv"), "thor")
    np.testing.assert_array_equal(tr.person_ids, [12001, 12002, 12003, 112001, 112002, 112003])
    shutil.copy(FORMATS / "eth_ucy.txt", tmp_path / "a.txt")
    (tmp_path / "b.txt").write_text("0\t5.0\t0.0\t0.0\n10\t5.0\t0.4\t0.0\n")
    np.testing.assert_array_equal(read(str(tmp_path / "?.txt"), "eth-ucy").person_ids, [1, 2, 5])  # no clash


def test_global_ids_repeating_a_timestamp_across_files(tmp_path):
    shutil.copy(FORMATS / "atc-1hz-10.csv", tmp_path / "a.csv")
    shutil.copy(FORMATS / "atc-1hz-10.csv", tmp_path / "b.csv")
    with pytest.warns(DataWarning, match="dropped 4 row"):
        tr = read(str(tmp_path / "*.csv"), "atc-1hz")
    assert tr.n_rows == 4


def test_crlf_blank_lines_and_bom(tmp_path):
    p = tmp_path / "crlf.csv"
    p.write_bytes(b"\xef\xbb\xbfperson_id,t,x,y\r\n1,0,0,0\r\n\r\n1,1,1,0\r\n1,2,x2,0\r\n")
    with pytest.raises(InputError) as err:
        read(p, "csv")
    assert (err.value.row, err.value.column) == (5, "x")
    p.write_bytes(b"person_id,t,x,y\r\n1,0,0,0\r\n\r\n1,1,1,0\r\n")
    assert read(p, "csv").n_rows == 2


# -- bad input: one line, file, row, column ----------------------------------------------------------------------------
BAD_CASES = [
    ("short_row.csv", "atc-1hz", 3, 6, "expected 6 comma-separated columns"),
    ("text_cell.csv", "atc-1hz", 5, "3 (x)", "not a number: '1l.0'"),  # blank lines counted
    ("nan_cell.csv", "thor", 3, "4 (y)", "missing"),
    ("inf_cell.csv", "thor", 2, "3 (x)", "inf"),
    ("backwards.csv", "thor", 5, "1 (time)", "time goes backwards for person 12001"),
    ("atc_in_mm.csv", "atc-1hz", 3, "3 (x)", "positions up to 12000 m, median speed 1000 m/s: is this file in "
     "millimetres? try --format atc"),
    ("magni_no_ag_id.csv", "thor-magni", 1, "ag_id", "no 'ag_id' column"),
    ("csv_speed_only.csv", "csv", 1, "speed", "give both or neither"),
    ("csv_text_id.csv", "csv", 3, "person_id", "'p2'"),
    ("eth_spaces.txt", "eth-ucy", 1, 2, "expected 4 tab-separated columns"),
]


@pytest.mark.parametrize(("name", "fmt", "row", "column", "text"), BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_input(name, fmt, row, column, text):
    with pytest.raises(InputError) as err:
        read(BAD / name, fmt)
    e = err.value
    msg = str(e)
    assert "\n" not in msg
    assert (e.row, e.column) == (row, column)
    assert msg.startswith(f"{BAD / name}, row {row}, column {column}: ")
    assert text in msg


def test_wrong_format_hints():
    with pytest.raises(InputError, match="found 8: 8 columns look like raw ATC, try --format atc") as err:
        read(FORMATS / "atc_raw.csv", "atc-1hz")
    assert err.value.row == 1
    with pytest.raises(InputError, match="try --format atc-1hz"):
        read(FORMATS / "atc-1hz-09.csv", "atc")


def test_atc_raw_in_metres(tmp_path):
    p = tmp_path / "raw_m.csv"
    p.write_text("0.0,1,0.1,0.2,1.5,0.001,0,0\n0.033,1,0.101,0.2,1.5,0.001,0,0\n")
    with pytest.raises(InputError, match="in metres\\? try --format atc-1hz"):
        read(p, "atc")


def test_empty_missing_and_unknown():
    with pytest.raises(InputError, match="empty file \\(0 bytes\\)") as err:
        read(BAD / "empty.csv", "atc-1hz")
    assert err.value.path == str(BAD / "empty.csv")
    with pytest.raises(InputError, match="file not found"):
        read(BAD / "nope.csv", "csv")
    pattern = str(BAD / "nope-*.csv")
    with pytest.raises(InputError, match="no file matches this pattern") as err:
        read(pattern, "csv")
    assert err.value.path == pattern
    with pytest.raises(SettingsError, match="atc, atc-1hz, thor, thor-magni, eth-ucy, csv"):
        read(FORMATS / "thor.csv", "thor2")


def test_header_only_and_blank_only(tmp_path):
    (tmp_path / "h.csv").write_text("person_id,t,x,y\n")
    with pytest.raises(InputError, match="no data rows"):
        read(tmp_path / "h.csv", "csv")
    (tmp_path / "b.csv").write_text("\n\n")
    with pytest.raises(InputError, match="only blank lines"):
        read(tmp_path / "b.csv", "csv")


def test_dropped_rows_are_counted():
    with pytest.warns(DataWarning, match="dropped 2 row\\(s\\) repeating a person's timestamp"):
        tr = read(BAD / "duplicates.csv", "thor")
    np.testing.assert_allclose(tr.person(12001)["t"], [0.02, 0.42, 0.82])
    with pytest.warns(DataWarning, match="dropped 2 one-point"), pytest.raises(InputError, match="two or more"):
        read(BAD / "eth_one_point.txt", "eth-ucy")


def test_bad_cell_is_found_fast_in_a_big_file(tmp_path):
    n = 50_000
    i = np.arange(n)
    frame = pd.DataFrame({"t": i % 100 * 0.4, "id": 1 + i // 100, "x": i % 100 * 0.4, "y": 0.0, "speed": "1.0",
                          "angle": 0.0})
    frame.loc[n - 3, "speed"] = "one"
    p = tmp_path / "big.csv"
    frame.to_csv(p, header=False, index=False)
    start = time.perf_counter()
    with pytest.raises(InputError) as err:
        read(p, "thor")
    assert (err.value.row, err.value.column) == (n - 2, "5 (speed)")
    assert time.perf_counter() - start < 5.0


# -- backgrounds --------------------------------------------------------------------------------------------------
def test_background_from_yaml_and_png(tmp_path):
    from PIL import Image

    Image.fromarray(np.arange(12, dtype=np.uint8).reshape(3, 4)).save(tmp_path / "grid.png")
    (tmp_path / "grid.yaml").write_text("image: grid.png\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\n")
    bg = read_background(tmp_path / "grid.yaml")
    assert bg.image.shape == (3, 4) and bg.extent == (-1.0, 1.0, 2.0, 3.5)
    assert read_background(tmp_path / "grid.png").extent == (-1.0, 1.0, 2.0, 3.5)  # the yaml beside it
    Image.fromarray(np.zeros((2, 2), np.uint8)).save(tmp_path / "lone.png")
    with pytest.raises(InputError, match="unknown extent"):
        read_background(tmp_path / "lone.png")
    (tmp_path / "bad.yaml").write_text("image: grid.png\nresolution: fine\norigin: [0, 0, 0]\n")
    with pytest.raises(InputError, match="row 2, column resolution"):
        read_background(tmp_path / "bad.yaml")


# -- real data ---------------------------------------------------------------------------------------------------------
REAL = [  # (path under data_dir, format, people, rows, tracks >= 60 s, median duration [s], hz)
    ("atc/atc-1024-*.csv", "atc-1hz", 10_374, 426_134, 1_784, 28.13, 1.0),
    ("atc/atc-1024-*_train.csv", "atc-1hz", 9_087, 374_669, 1_573, 27.98, 1.0),
    ("atc/atc-1024-*_test.csv", "atc-1hz", 1_299, 51_465, 212, 28.93, 1.0),
    ("thor1/exp-1-run-2.csv", "thor", 87, 2_180, 0, 8.58, 2.44),
    ("thor_magni/A.csv", "thor-magni", 355, 33_520, 63, 25.2, 2.5),
    ("eth_ucy/biwi_eth.txt", "eth-ucy", 360, 5_492, 0, 5.6, 2.5),
    ("eth_ucy/biwi_hotel.txt", "eth-ucy", 389, 6_543, 0, 5.6, 2.5),
    ("eth_ucy/crowds_zara01.txt", "eth-ucy", 148, 5_153, 1, 12.4, 2.5),
    ("eth_ucy/students001.txt", "eth-ucy", 415, 21_813, 15, 16.0, 2.5),
    ("eth_ucy/uni_examples.txt", "eth-ucy", 118, 2_747, 0, 8.8, 2.5),
]


@pytest.mark.realdata
@pytest.mark.parametrize(("rel", "fmt", "people", "rows", "ge60", "median", "hz"), REAL, ids=[r[0] for r in REAL])
def test_real_datasets(data_dir, rel, fmt, people, rows, ge60, median, hz):
    path = data_dir / rel
    if "*" not in rel:
        need(path)
    elif not list(path.parent.glob(path.name)):
        pytest.skip(f"real data files not found: {path}")
    tr = read(str(path), fmt)
    d = tr.durations()
    assert (tr.n_people, tr.n_rows, int((d >= 60).sum())) == (people, rows, ge60)
    assert d.median() == pytest.approx(median, abs=0.01)
    assert tr.hz == pytest.approx(hz, rel=0.01)
    f = tr.frame
    assert f["heading"].between(-np.pi, np.pi, inclusive="left").all()
    assert np.isfinite(f[["t", "x", "y", "speed", "heading"]].to_numpy()).all()


@pytest.mark.realdata
def test_real_atc_ids_cross_hour_files(data_dir):
    need(data_dir / "atc" / "atc-1024-9_train.csv")
    per_file = sum(len(read(p, "atc-1hz")) for p in sorted((data_dir / "atc").glob("atc-1024-*.csv")))
    assert per_file == 10_455  # 81 people continue into the next hour's file; joined they are 10,374


@pytest.mark.realdata
def test_real_magni_runs(data_dir, monkeypatch):
    path = need(data_dir / "thor_magni" / "A.csv")
    tr = read(path, "thor-magni")
    assert tr.frame["speed"].max() < 15.0  # no jump across the 35 back-to-back run joins (those would be ~1,700 m/s)
    monkeypatch.setattr(readers, "MAGNI_MIN_STEP_FRACTION", 0.0)  # the data README's rule: gaps > 1 s only
    simple = read(path, "thor-magni")
    assert len(simple) == 320 and int((simple.durations() >= 60).sum()) == 63
    assert simple.frame["speed"].max() > 1000


@pytest.mark.realdata
def test_real_backgrounds(data_dir):
    for rel, extent in [("atc/atc-occupancy.yaml", (-60.0, 80.0, -40.0, 20.0)),
                        ("atc/atc-map.jpg", (-60.0, 80.0, -40.0, 20.0)),
                        ("thor1/thor1.png", (-11.0, 12.0, -10.0, 13.5))]:
        bg = read_background(need(data_dir / rel))
        assert bg.extent == pytest.approx(extent) and bg.image.ndim in (2, 3)
    assert read_background(data_dir / "atc/atc-occupancy.yaml").image.shape == (1200, 2800)
