"""Readers: every format on small hand-written files and on the real data; every kind of bad input."""

from __future__ import annotations

import math
import shutil
import warnings

import numpy as np
import pandas as pd
import pytest

from bayes_cliff.data.readers import RepairPolicy, read
from bayes_cliff.errors import DataWarning, InputError, SettingsError
from tests.conftest import FIXTURES, need

FORMATS = FIXTURES / "formats"
BAD = FIXTURES / "bad"
GLITCH = FIXTURES / "glitch"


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


def test_reader_options_are_parameters():
    """The THÖR-MAGNI run cuts and the ETH/UCY frame rate are keyword parameters (no module constants)."""
    def runs(**options):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DataWarning)
            tr = read(FORMATS / "thor_magni.csv", "thor-magni", **options)
        return [list(tr.person(i)["t"]) for i in tr.person_ids]

    # the run joined 0.01 s after another one is cut only by the short-step rule (and the position-jump repair) ...
    no_jumps = RepairPolicy(glitch_speed=math.inf)
    assert runs(magni_min_step_fraction=0.0, repair=no_jumps) == [[0.01, 0.41, 0.81, 1.21], [0.01, 0.41, 0.81],
                                                                  [5.01, 5.41, 5.42, 5.82, 6.22]]
    assert runs(magni_min_step_fraction=0.0) == runs()  # the 9.1 m jump in 0.01 s splits it all the same
    # ... and the 3.8 s gap (and the one-point run 9.2 s later) only by the gap rule
    assert runs(magni_max_gap_s=10.0) == [[0.01, 0.41, 0.81, 1.21, 5.01, 5.41], [0.01, 0.41, 0.81, 10.0],
                                          [5.42, 5.82, 6.22]]
    tr = read(FORMATS / "eth_ucy.txt", "eth-ucy", eth_ucy_fps=12.5)
    np.testing.assert_allclose(tr.person(1)["t"], [0.0, 0.8, 1.6, 2.4])
    np.testing.assert_allclose(tr.person(1)["speed"], 0.5)
    for bad in ({"eth_ucy_fps": 0.0}, {"magni_max_gap_s": -1.0}, {"magni_min_step_fraction": -0.5}):
        with pytest.raises(SettingsError, match="eth_ucy_fps > 0"):
            read(FORMATS / "eth_ucy.txt", "eth-ucy", **bad)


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
    with pytest.raises(InputError) as err:
        read(p, "thor")
    assert (err.value.row, err.value.column) == (n - 2, "5 (speed)")


# -- real data ---------------------------------------------------------------------------------------------------------
REAL = [  # (path under data_dir, format, people, rows, tracks >= 60 s, median duration [s], hz)
    ("atc/atc-1024-*.csv", "atc-1hz", 10_374, 426_134, 1_784, 28.13, 1.0),
    ("atc/atc-1024-*_train.csv", "atc-1hz", 9_087, 374_669, 1_573, 27.98, 1.0),
    ("atc/atc-1024-*_test.csv", "atc-1hz", 1_299, 51_465, 212, 28.93, 1.0),
    ("thor1/exp-1-run-2.csv", "thor", 87, 2_180, 0, 8.58, 2.44),
    ("thor_magni/A.csv", "thor-magni", 355, 33_518, 63, 25.2, 2.5),  # 2 rows of a tracker excursion dropped
    ("eth_ucy/biwi_eth.txt", "eth-ucy", 360, 5_492, 0, 5.6, 2.5),
    ("eth_ucy/biwi_hotel.txt", "eth-ucy", 389, 6_543, 0, 5.6, 2.5),
    ("eth_ucy/crowds_zara01.txt", "eth-ucy", 148, 5_153, 1, 12.4, 2.5),
    ("eth_ucy/students001.txt", "eth-ucy", 415, 21_813, 15, 16.0, 2.5),
    ("eth_ucy/uni_examples.txt", "eth-ucy", 118, 2_747, 0, 8.8, 2.5),
]

#: the warnings each real recording gives (none: every other one reads without a repair)
REAL_WARNINGS = {
    "thor_magni/A.csv": ["2 position jump(s) faster than glitch_speed 10 m/s + jump_tolerance 0.5 m (lines "
                         "6599->6608, 6615->6627): dropped 2 row(s) cut off by them (a piece of one row, or of at "
                         "most max_excursion_rows 3 beside a longer one)"],
}


@pytest.mark.realdata
@pytest.mark.parametrize(("rel", "fmt", "people", "rows", "ge60", "median", "hz"), REAL, ids=[r[0] for r in REAL])
def test_real_datasets(data_dir, rel, fmt, people, rows, ge60, median, hz):
    path = data_dir / rel
    if "*" not in rel:
        need(path)
    elif not list(path.parent.glob(path.name)):
        pytest.skip(f"real data files not found: {path}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tr = read(str(path), fmt)
    said = [str(w.message).removeprefix(f"{path}: ") for w in caught if issubclass(w.category, DataWarning)]
    assert said == REAL_WARNINGS.get(rel, [])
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
def test_real_magni_runs(data_dir):
    path = need(data_dir / "thor_magni" / "A.csv")
    with pytest.warns(DataWarning, match="dropped 2 row"):  # an excursion of a helmet (see REAL_WARNINGS)
        tr = read(path, "thor-magni")
    assert tr.frame["speed"].max() < 15.0  # no jump across the 35 back-to-back run joins (those would be ~1,700 m/s)
    # the data README's rule (gaps > 1 s only), with the position-jump repair off: 320 runs, joins of ~1,700 m/s
    simple = read(path, "thor-magni", magni_min_step_fraction=0.0, repair=RepairPolicy(glitch_speed=math.inf))
    assert len(simple) == 320 and int((simple.durations() >= 60).sum()) == 63
    assert simple.frame["speed"].max() > 1000
    # with it, the jump repair alone splits 33 of the 35 joins (the other two move less than jump_tolerance)
    with pytest.warns(DataWarning, match="35 position jump.*split 33 track"):
        jumps = read(path, "thor-magni", magni_min_step_fraction=0.0)
    assert len(jumps) == 353 and jumps.frame["speed"].max() < 20


# -- repairs: glitch rows, position jumps, unsorted files (tests/fixtures/glitch/, README.md there) ------------------
def read_warned(path, fmt, **options):
    """``(trajectories, [DataWarning texts without the leading 'PATH: '])``."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tr = read(path, fmt, **options)
    return tr, [str(w.message).removeprefix(f"{path}: ") for w in caught if issubclass(w.category, DataWarning)]


def lines_where(path, test, sep=",", header=False) -> list[int]:
    """Physical line numbers of the data rows (fields split) for which ``test(fields)`` holds."""
    rows = path.read_text().splitlines()
    return [i + 1 for i, line in enumerate(rows) if (i > 0 or not header) and test(line.split(sep))]


def test_thor_published_run_with_glitch_speeds_is_repaired():
    """THÖR's 6 columns, 12 walkers, 288 ordinary rows and 8 of 5.3-432 m/s (one a one-row track). Each walker
    moves at a constant velocity, so a glitch row's speed recomputed from positions is that velocity: e.g. 12003
    (line 6, 12.4 m/s) walks west 0.492 m per 0.41 s step = 1.2 m/s; 12012's glitch is its last row (line 288),
    which copies the step before it (0.328, 0.246 m back over 0.41 s = 1 m/s at atan2(-0.6, -0.8))."""
    path = GLITCH / "thor_glitch.csv"
    tr, said = read_warned(path, "thor")
    glitch_lines = lines_where(path, lambda f: float(f[4]) > 10)
    assert glitch_lines == [6, 136, 143, 247, 288, 289]
    assert said == ["6 speed(s) negative or above glitch_speed 10 m/s (lines 6, 136, 143, 247, 288 and 1 more): "
                    "5 recomputed from positions, 1 dropped with their one-row track (nothing to recompute from)"]
    assert (tr.n_people, tr.n_rows) == (12, 288) and 12013 not in tr.person_ids  # 12013: one row at 310 m/s
    expected = {(12003, 0): (1.2, -np.pi), (12005, 13): (1.0, np.arctan2(0.8, 0.6)), (12007, 20): (1.0, 0.0),
                (12010, 7): (1.0, np.arctan2(0.6, 0.8)), (12012, 23): (1.0, np.arctan2(-0.6, -0.8))}
    for (pid, k), (speed, heading) in expected.items():
        row = tr.person(pid).iloc[k]
        assert row["speed"] == pytest.approx(speed, rel=1e-9), pid
        assert row["heading"] == pytest.approx(heading, abs=1e-9), pid
    # 5.3 and 7.9 m/s are below glitch_speed (a runner is possible): kept as the file gives them
    assert tr.person(12001)["speed"].iloc[5] == 5.3 and tr.person(12002)["speed"].iloc[9] == 7.9
    assert (tr.frame["speed"] <= 7.9).all()


def test_glitch_speed_is_a_parameter():
    path = GLITCH / "thor_glitch.csv"
    tr, said = read_warned(path, "thor", repair=RepairPolicy(glitch_speed=5.0))
    first = ", ".join(map(str, lines_where(path, lambda f: float(f[4]) > 5)[:5]))
    assert said == [f"8 speed(s) negative or above glitch_speed 5 m/s (lines {first} and 3 more): 7 recomputed from "
                    "positions, 1 dropped with their one-row track (nothing to recompute from)"]
    assert tr.person(12001)["speed"].iloc[5] == pytest.approx(1.0)  # 0.41 m east in 0.41 s
    assert tr.person(12002)["speed"].iloc[9] == pytest.approx(1.0) and tr.person(12002)["heading"].iloc[9] == \
        pytest.approx(np.pi / 2)
    tr, said = read_warned(path, "thor", repair=RepairPolicy(glitch_speed=math.inf))  # negative speeds only
    assert said == [] and tr.n_people == 13 and tr.frame["speed"].max() == 432.128


def test_atc_1hz_glitches_and_a_teleport():
    """9000001 at 1 m/s east has 432.128 m/s on line 38; 9000002 (0.8 m/s south) is 40 m east for one row (line
    46: dropped; the rows before and after it get 1.6 m / 2 s = 0.8 m/s at -pi/2, not the file's -1.571) and
    -1 m/s on line 64; 9000003 is one row at 48 m/s (line 11: dropped)."""
    path = GLITCH / "atc-1hz_glitch.csv"
    tr, said = read_warned(path, "atc-1hz")
    assert said == [
        "3 speed(s) negative or above glitch_speed 10 m/s (lines 11, 38, 64): 2 recomputed from positions, 1 dropped "
        "with their one-row track (nothing to recompute from)",
        "2 position jump(s) faster than glitch_speed 10 m/s + jump_tolerance 0.5 m (lines 43->46, 46->49): dropped 1 "
        "row(s) cut off by them (a piece of one row, or of at most max_excursion_rows 3 beside a longer one); "
        "recomputed the speed and heading of 2 row(s) next to dropped ones from positions"]
    np.testing.assert_array_equal(tr.person_ids, [9000001, 9000002, 9000004])
    a, b = tr.person(9000001), tr.person(9000002)
    assert (a["speed"].iloc[12], a["heading"].iloc[12]) == (pytest.approx(1.0), 0.0)
    assert len(b) == 29 and 1351040411.5 not in b["t"].to_numpy()
    for k in (13, 14, 19):  # before the teleport, after it (its row 15), and the -1 m/s row (its row 20)
        assert b["speed"].iloc[k] == pytest.approx(0.8) and b["heading"].iloc[k] == pytest.approx(-np.pi / 2,
                                                                                                  abs=1e-12)
    assert b["heading"].iloc[0] == -1.571  # untouched rows keep the file's values


def test_atc_raw_glitches():
    """Raw ATC (mm): person 100 steps 40 mm per 0.032 s (1.25 m/s), 50 mm from row 21 (1.5625 m/s); rows 20, 21
    say 95 m/s. Person 200 (32 mm north per step) has a motion angle of 12.5 on line 63; 300 is one row at
    60 m/s."""
    path = GLITCH / "atc_raw_glitch.csv"
    tr, said = read_warned(path, "atc")
    assert said == ["3 speed(s) negative or above glitch_speed 10 m/s (lines 33, 42, 44): 2 recomputed from "
                    "positions, 1 dropped with their one-row track (nothing to recompute from)",
                    "1 heading(s) outside [-2pi, 2pi] rad (line 63): 1 recomputed from positions"]
    a, b = tr.person(100), tr.person(200)
    np.testing.assert_allclose(a["speed"].iloc[19:23], [1.25, 1.25, 1.5625, 1.25], rtol=1e-9)  # 22: the file's
    assert (b["speed"].iloc[30], b["heading"].iloc[30]) == (pytest.approx(1.0), pytest.approx(np.pi / 2))
    np.testing.assert_array_equal(tr.person_ids, [100, 200])


def test_thor_magni_teleport_and_id_switch():
    """Helmet_1 (1 m/s east) is at x = 30 for one row (line 32): dropped, row 9 gets 0.8 m / 0.8 s. Helmet_2 is
    20 m east from its row 20 on: split, the rest is person 4 (the largest id + 1)."""
    path = GLITCH / "thor_magni_glitch.csv"
    tr, said = read_warned(path, "thor-magni")
    assert said == ["3 position jump(s) faster than glitch_speed 10 m/s + jump_tolerance 0.5 m (lines 29->32, 32->35, "
                    "60->63): dropped 1 row(s) cut off by them (a piece of one row, or of at most max_excursion_rows "
                    "3 beside a longer one); split 1 track(s) where the jump persists (the part after it has a new "
                    "person id)"]
    np.testing.assert_array_equal(tr.person_ids, [1, 2, 3, 4])
    one = tr.person(1)
    assert len(one) == 39 and one["speed"].iloc[9] == pytest.approx(1.0) and one["x"].max() == 15.6
    np.testing.assert_allclose(tr.person(2)["t"], 0.01 + 0.4 * np.arange(20))
    four = tr.person(4)
    np.testing.assert_allclose(four["t"], 8.01 + 0.4 * np.arange(20))
    np.testing.assert_allclose(four["x"], 20.0)
    np.testing.assert_allclose(tr.frame["speed"], 1.0)


def test_eth_ucy_teleport_and_one_point_track():
    path = GLITCH / "eth_ucy_glitch.txt"
    tr, said = read_warned(path, "eth-ucy")
    assert said == ["2 position jump(s) faster than glitch_speed 10 m/s + jump_tolerance 0.5 m (lines 10->12, "
                    "12->14): dropped 1 row(s) cut off by them (a piece of one row, or of at most max_excursion_rows "
                    "3 beside a longer one)", "dropped 1 one-point track(s) (no velocity from one point)"]
    one = tr.person(1)
    assert len(one) == 19 and 3.2 not in one["t"].to_numpy()  # frame 80, y = -25
    assert one["speed"].iloc[7] == pytest.approx(1.0)  # (4.6 - 3.8) m / 0.8 s
    np.testing.assert_array_equal(tr.person_ids, [1, 2])  # 3: one row


def test_csv_speed_and_heading_glitches():
    path = GLITCH / "csv_glitch.csv"
    tr, said = read_warned(path, "csv")
    assert said == ["1 speed(s) negative or above glitch_speed 10 m/s (line 8): 1 recomputed from positions",
                    "1 heading(s) outside [-2pi, 2pi] rad (line 33): 1 recomputed from positions"]
    assert tr.person(1)["speed"].iloc[6] == pytest.approx(1.0) and tr.person(1)["heading"].iloc[6] == 0.0
    assert tr.person(2)["heading"].iloc[11] == pytest.approx(-np.pi / 2)
    assert tr.person(2)["speed"].iloc[11] == pytest.approx(1.0)


def test_the_old_bad_speed_files_are_repaired():
    """One absurd or negative speed among 4 rows 1 m apart at 1 Hz: recomputed (no longer refused)."""
    for name in ("absurd_speed.csv", "negative_speed.csv"):
        tr, said = read_warned(BAD / name, "atc-1hz")
        assert said == ["1 speed(s) negative or above glitch_speed 10 m/s (line 3): 1 recomputed from positions"]
        np.testing.assert_allclose(tr.frame["speed"], 1.0)


#: file, format, header, separator, id column, time column
UNSORTED = [
    ("atc_raw_unsorted.csv", "atc", False, ",", 1, 0),
    ("atc-1hz_unsorted.csv", "atc-1hz", False, ",", 1, 0),
    ("thor_unsorted.csv", "thor", False, ",", 1, 0),
    ("thor_magni_unsorted.csv", "thor-magni", True, ",", 1, 0),
    ("eth_ucy_unsorted.txt", "eth-ucy", False, "\t", 1, 0),
    ("csv_unsorted.csv", "csv", True, ",", 0, 1),
    ("../bad/backwards.csv", "thor", False, ",", 1, 0),
]


@pytest.mark.parametrize(("name", "fmt", "header", "sep", "id_col", "t_col"), UNSORTED, ids=[u[0] for u in UNSORTED])
def test_unsorted_file_is_sorted_with_one_warning(name, fmt, header, sep, id_col, t_col, tmp_path):
    """Reading the shuffled file equals reading its lines sorted stably by (id, time) here; one warning counts the
    rows whose time is before the previous row of the same person in the file."""
    path = GLITCH / name
    lines = path.read_text().splitlines()
    head, body = (lines[:1], lines[1:]) if header else ([], lines)
    fields = [line.split(sep) for line in body]
    ids = [f[id_col] for f in fields] if fmt == "thor-magni" else [float(f[id_col]) for f in fields]
    t = np.array([float(f[t_col]) for f in fields])
    code = np.unique(ids, return_inverse=True)[1]
    order = np.lexsort((t, code))  # stable
    back = [i for i in range(len(body)) if any(code[j] == code[i] for j in range(i)) and
            t[i] < t[max(j for j in range(i) if code[j] == code[i])]]
    first = [i + 1 + len(head) for i in back[:5]]
    more = f" and {len(back) - 5} more" if len(back) > 5 else ""
    s = "s" if len(back) > 1 else ""
    sorted_path = tmp_path / path.name
    sorted_path.write_text("\n".join(head + [body[i] for i in order]) + "\n")
    tr, said = read_warned(path, fmt)
    ref, ref_said = read_warned(sorted_path, fmt)
    assert said[0] == f"{len(back)} row(s) earlier than the row before them of the same person (line{s} " \
                      f"{', '.join(map(str, first))}{more}): sorted by person and time"
    assert len(back) >= 1 and not any("earlier than" in w for w in ref_said)
    assert [w.split(" (")[0] for w in said[1:]] == [w.split(" (")[0] for w in ref_said]  # the same other repairs
    pd.testing.assert_frame_equal(tr.frame, ref.frame)


def test_backwards_file_sorted_values():
    tr, said = read_warned(BAD / "backwards.csv", "thor")
    assert said == ["1 row(s) earlier than the row before them of the same person (line 5): sorted by person and time"]
    np.testing.assert_allclose(tr.person(12001)["t"], [0.02, 0.30, 0.42])
    np.testing.assert_allclose(tr.person(12001)["x"], [0.0, 0.8, 0.4])


def test_repeated_timestamps_exact_or_conflicting():
    """csv_unsorted.csv repeats one row exactly and has a row at a person's time with x 0.5 m off (after the
    original in the file): both dropped, counted apart, the first kept."""
    path = GLITCH / "csv_unsorted.csv"
    tr, said = read_warned(path, "csv")
    raw = pd.read_csv(path)
    twins = raw[raw.duplicated(["person_id", "t"], keep=False) & ~raw.duplicated(keep=False)]
    assert len(twins) == 2
    first, second = twins.index
    assert said[1:] == ["dropped 1 row(s) repeating a person's timestamp",
                        f"dropped 1 row(s) repeating a person's timestamp with other values (line {second + 2}): kept "
                        "the first row of each timestamp in file order"]
    p, t = int(twins.loc[first, "person_id"]), twins.loc[first, "t"]
    kept = tr.person(p).set_index("t")
    assert kept.loc[t, "x"] == twins.loc[first, "x"] != twins.loc[second, "x"]
    assert tr.n_rows == len(raw) - 2


# -- still errors: a whole column in another unit, or too many glitches to be isolated ones --------------------------
def _scaled(path, tmp_path, columns, factor, header=False, sep=","):
    """A copy of ``path`` with the 0-based ``columns`` multiplied by ``factor``."""
    df = pd.read_csv(path, header=0 if header else None, sep=sep)
    for c in columns:
        df[df.columns[c]] = df.iloc[:, c].astype(float) * factor
    out = tmp_path / path.name
    df.to_csv(out, header=header, index=False, sep=sep)
    return out


#: file, format, header, separator, columns scaled, factor, line, column, text
WRONG_UNIT = [
    ("thor_glitch.csv", "thor", False, ",", [4], 100.0, 1, "5 (speed)", "is the speed column in another unit"),
    ("atc-1hz_glitch.csv", "atc-1hz", False, ",", [2, 3, 4], 1000.0, None, None, "try --format atc"),
    ("atc_raw_glitch.csv", "atc", False, ",", [2, 3, 5], 0.001, 2, None, "in metres? try --format atc-1hz"),
    ("thor_magni_glitch.csv", "thor-magni", True, ",", [2, 3], 1000.0, None, None, "format thor-magni expects metres"),
    ("eth_ucy_glitch.txt", "eth-ucy", False, "\t", [2, 3], 1000.0, None, None, "format eth-ucy expects metres"),
    ("csv_glitch.csv", "csv", True, ",", [2, 3], 100.0, 3, "x", "are times in seconds and positions in metres?"),
    ("csv_glitch.csv", "csv", True, ",", [5], 180 / np.pi, 22, "heading", "is this column in degrees?"),  # 1st: -90
]


@pytest.mark.parametrize(("name", "fmt", "header", "sep", "columns", "factor", "line", "column", "text"), WRONG_UNIT,
                         ids=[f"{w[0]}-x{w[5]:g}" for w in WRONG_UNIT])
def test_a_whole_column_in_another_unit_is_still_an_error(name, fmt, header, sep, columns, factor, line, column,
                                                          text, tmp_path):
    path = _scaled(GLITCH / name, tmp_path, columns, factor, header, sep)
    with pytest.raises(InputError) as err:
        read(path, fmt)
    e = err.value
    assert text in str(e) and "\n" not in str(e) and e.path == str(path)
    assert e.row is not None and (line is None or e.row == line) and (column is None or e.column == column)


def test_too_many_glitches_of_one_kind_are_an_error(tmp_path):
    """Above max_glitch_share (5 %) of a file's rows a glitch kind is not isolated: another unit, or ids that do
    not name one person."""
    df = pd.read_csv(GLITCH / "thor_glitch.csv", header=None)
    df.iloc[40:60, 4] = 50.0  # 20 more rows at 50 m/s: 26 of 289 (9 %), the median speed is fine
    df.to_csv(tmp_path / "fast.csv", header=False, index=False)
    with pytest.raises(InputError, match="like 26 of 289 rows \\(9%; isolated glitches are at most max_glitch_share "
                                         "5%\\): is this column in another unit\\?") as err:
        read(tmp_path / "fast.csv", "thor")
    assert (err.value.row, err.value.column) == (6, "5 (speed)")
    with pytest.warns(DataWarning, match="26 speed"):
        assert read(tmp_path / "fast.csv", "thor", repair=RepairPolicy(max_glitch_share=0.1)).n_people == 12
    # two people 6 m apart under one id, in the same frames (conflicting repeats) or in alternate ones (jumps)
    same = "".join(f"{10 * k}\t1\t{0.4 * k:.1f}\t{y}\n" for k in range(20) for y in (0.0, 6.0))
    (tmp_path / "same.txt").write_text(same)
    with pytest.raises(InputError, match="20 rows repeat a person's timestamp with other positions") as err:
        read(tmp_path / "same.txt", "eth-ucy")
    assert (err.value.row, err.value.column) == (2, "2 (id)")
    # every 10th row 30 m off: 20 jumps in 100 rows (the median speed is 1 m/s)
    teleports = "".join(f"{10 * k}\t1\t{0.4 * k + 30 * (k % 10 == 5):.1f}\t0.0\n" for k in range(100))
    (tmp_path / "teleports.txt").write_text(teleports)
    with pytest.raises(InputError, match="position jumps 30.* m in 0.4 s, like 20 steps of this file; isolated "
                                         "glitches are at most max_glitch_share 5% of the rows: do the ids name "
                                         "one person each") as err:
        read(tmp_path / "teleports.txt", "eth-ucy")
    assert (err.value.row, err.value.column) == (6, "3 (x)")


def test_repair_policy_checks_its_values():
    for bad in ({"glitch_speed": 0.0}, {"glitch_speed": math.nan}, {"jump_tolerance": -1.0},
                {"max_excursion_rows": 0}, {"max_excursion_rows": 2.5}, {"max_glitch_share": 1.5},
                {"max_median_speed": 0.0}, {"max_position": -1.0}, {"max_abs_heading": 1.0}):
        with pytest.raises(SettingsError, match="RepairPolicy: need"):
            RepairPolicy(**bad)
    with pytest.raises(SettingsError, match="repair must be a RepairPolicy"):
        read(FORMATS / "thor.csv", "thor", repair={"glitch_speed": 5.0})
    assert RepairPolicy() == RepairPolicy(glitch_speed=10.0, jump_tolerance=0.5, max_excursion_rows=3,
                                          max_glitch_share=0.05, max_median_speed=20.0, max_position=5000.0,
                                          max_abs_heading=2 * np.pi)


def test_info_reads_the_glitch_file_with_one_warning_line(capsys):
    from bayes_cliff.cli import main as cli

    path = GLITCH / "thor_glitch.csv"
    assert cli.main(["info", "--data", str(path), "--format", "thor", "--json"]) == 0
    out, err = capsys.readouterr()
    assert '"people":12,"rows":288' in out
    assert err.splitlines() == [f"warning: {path}: 6 speed(s) negative or above glitch_speed 10 m/s (lines 6, 136, "
                                "143, 247, 288 and 1 more): 5 recomputed from positions, 1 dropped with their one-row "
                                "track (nothing to recompute from)"]
