"""Read tracking datasets into :class:`~bayes_cliff.data.trajectories.Trajectories`, and background images.

``read(path_or_glob, format)``: ``format`` is one of :data:`FORMATS`. A glob reads every matching file (in sorted
order) as one dataset. Person ids across files:

- ``atc``, ``atc-1hz``, ``csv``: ids are global; the same id in several files is the same person and its rows are
  joined (ATC's hourly files split people who cross the hour: 81 ids of 24 Oct 2012 continue, about 1 s later,
  in the next hour's file, and the published counts treat them as one track each).
- ``thor``, ``eth-ucy``: ids belong to one recording; if an id occurs in several files, file k (0-based, sorted
  order) adds ``k * 10**d`` to its ids, d = digits of the largest id (a DataWarning says so).
- ``thor-magni``: helmet ids are reused across runs, so each run of a helmet becomes one person with a fresh id
  1, 2, ... (numbered by start time, continuing across files). A run ends where the helmet's time jumps by more
  than :data:`MAGNI_MAX_GAP_S` or steps by less than half the file's median step (runs are joined back to back
  0.01 s apart, with the helmet elsewhere: no real 0.4 s-sampled step is that short).

Velocity: ``atc``, ``atc-1hz``, ``thor`` and a ``csv`` with ``speed`` and ``heading`` columns keep the file's
values; ``thor-magni``, ``eth-ucy`` and a ``csv`` without them use forward differences
(:func:`~bayes_cliff.data.trajectories.finite_difference_velocity`; THÖR-MAGNI's own ``x_speed``/``y_speed`` are
*backward* differences, 0 at each run's first row, so they are not used). A one-point track has no finite
difference and is dropped (DataWarning); with velocities from the file it is a valid observation and is kept.
Rows repeating a person's timestamp are dropped (DataWarning). Anything else that is wrong raises a one-line
:class:`~bayes_cliff.errors.InputError` naming the file, the physical line and the column.
"""

from __future__ import annotations

import io
import os
import re
import warnings
from dataclasses import dataclass
from glob import glob
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from bayes_cliff.angles import TWO_PI, wrap_pi
from bayes_cliff.data.trajectories import COLUMNS, Trajectories, finite_difference_velocity
from bayes_cliff.errors import DataWarning, InputError, SettingsError

#: format name -> what the file holds
FORMATS: dict[str, str] = {
    "atc": "raw ATC, 8 columns, no header: time [s], id, x, y, z [mm], speed [mm/s], motion angle, facing angle "
    "[rad]; about 30 Hz",
    "atc-1hz": "ATC at 1 Hz, 6 columns, no header: unix time [s], id, x, y [m], speed [m/s], motion angle [rad]",
    "thor": "THOR, 6 columns, no header: time [s], id, x, y [m], speed [m/s], motion angle [rad]",
    "thor-magni": "THOR-MAGNI, header Time,ag_id,x,y,... [s, m]; each run of a helmet becomes one track",
    "eth-ucy": "ETH/UCY, tab-separated frame, id, x, y [m]; 25 frames per second",
    "csv": "header with person_id, t [s], x, y [m] and optionally speed [m/s], heading [rad]",
}

#: THÖR-MAGNI: a helmet's track is split where its time jumps by more than this [s]
MAGNI_MAX_GAP_S = 1.0
#: THÖR-MAGNI: ... and where it steps by less than this fraction of the file's median step (0 turns it off and
#: gives the 320 runs of the data README's simpler rule; the 35 extra cuts are back-to-back run joins)
MAGNI_MIN_STEP_FRACTION = 0.5
#: ETH/UCY frames per second (frames step by 10 = 0.4 s)
ETH_UCY_FPS = 25.0
#: a median speed above this [m/s] means the positions are not in metres
_MAX_MEDIAN_SPEED = 20.0
#: positions beyond this [m] mean the file is not in metres (not checked for ``csv``: it may be in map coordinates)
_MAX_POSITION = 5000.0
#: a speed the file gives above this [m/s] is not a person walking (a corrupt cell, or another unit)
MAX_SPEED = 50.0
#: a heading the file gives outside [-this, this] [rad] is not radians (degrees?)
_MAX_ABS_HEADING = TWO_PI + 1e-6


@dataclass(frozen=True)
class _Spec:
    names: tuple[str, ...]  # headerless: one name per column; header files: the required names
    use: dict[str, str]  # our column -> the file's column
    header: bool = False
    sep: str = ","
    ids: str = "global"  # global | local | runs
    scale: float = 1.0  # file unit -> m (positions and speed)


_SPECS = {
    "atc": _Spec(("time", "id", "x", "y", "z", "speed", "motion_angle", "facing_angle"),
                 {"t": "time", "id": "id", "x": "x", "y": "y", "speed": "speed", "heading": "motion_angle"},
                 scale=1e-3),
    "atc-1hz": _Spec(("time", "id", "x", "y", "speed", "motion_angle"),
                     {"t": "time", "id": "id", "x": "x", "y": "y", "speed": "speed", "heading": "motion_angle"}),
    "thor": _Spec(("time", "id", "x", "y", "speed", "motion_angle"),
                  {"t": "time", "id": "id", "x": "x", "y": "y", "speed": "speed", "heading": "motion_angle"},
                  ids="local"),
    "thor-magni": _Spec(("Time", "ag_id", "x", "y"), {"t": "Time", "id": "ag_id", "x": "x", "y": "y"},
                        header=True, ids="runs"),
    "eth-ucy": _Spec(("frame", "id", "x", "y"), {"t": "frame", "id": "id", "x": "x", "y": "y"}, sep="\t",
                     ids="local"),
    "csv": _Spec(("person_id", "t", "x", "y"), {"t": "t", "id": "person_id", "x": "x", "y": "y"}, header=True),
}


# -- files ----------------------------------------------------------------------------------------------------------
def expand(path_or_glob: str | os.PathLike) -> list[Path]:
    """The files a path or glob names, sorted (InputError naming the pattern if a glob matches none)."""
    s = os.path.expanduser(str(path_or_glob))
    if not any(ch in s for ch in "*?["):
        return [Path(s)]
    files = sorted(Path(f) for f in glob(s) if os.path.isfile(f))
    if not files:
        raise InputError(s, "no file matches this pattern")
    return files


def _read_bytes(path: Path) -> bytes:
    if not path.exists():
        raise InputError(str(path), "file not found")
    if path.is_dir():
        raise InputError(str(path), "is a folder, not a file")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(str(path), f"cannot read: {err.strerror or err}") from None
    if not data:
        raise InputError(str(path), "empty file (0 bytes)")
    if not data.strip():
        raise InputError(str(path), "no data (only blank lines)")
    return data


class _Lines:
    """Physical-line bookkeeping of a file's bytes (numpy over the bytes: only used for messages)."""

    def __init__(self, data: bytes, sep: str):
        buf = np.frombuffer(data, np.uint8)
        nl = np.flatnonzero(buf == 10)
        starts = np.r_[0, nl + 1]
        ends = np.r_[nl, len(buf)]
        length = ends - starts
        length = length - ((length > 0) & (buf[np.maximum(ends - 1, 0)] == 13))  # CRLF
        self.nonempty = length > 0  # the lines the CSV parser reads (it skips empty ones)
        sep_line = np.searchsorted(nl, np.flatnonzero(buf == ord(sep)))
        self.fields = np.bincount(sep_line, minlength=len(starts)) + 1
        self.numbers = np.flatnonzero(self.nonempty) + 1  # 1-based physical line of each parsed line

    def first_with_fields_other_than(self, expected: int) -> tuple[int, int] | None:
        bad = np.flatnonzero(self.nonempty & (self.fields != expected))
        return (int(bad[0]) + 1, int(self.fields[bad[0]])) if len(bad) else None


class _Table:
    """One parsed file: its DataFrame and how to name a row and a column in a message."""

    def __init__(self, path: Path, fmt: str, spec: _Spec):
        self.path, self.fmt, self.spec = str(path), fmt, spec
        self.data = _read_bytes(path)
        self._lines: _Lines | None = None
        try:
            df = pd.read_csv(io.BytesIO(self.data), sep=spec.sep, header=0 if spec.header else None,
                             engine="pyarrow")
        except (ValueError, UnicodeError, _arrow_error()) as err:
            self._raise_shape()
            msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            row = None
            if isinstance(err, UnicodeDecodeError):  # name the line holding the first byte that is not text
                row = int(np.count_nonzero(np.frombuffer(self.data[: err.start], np.uint8) == 10)) + 1
            raise InputError(self.path, f"cannot parse as {fmt}: {msg}", row=row) from None
        if spec.header:
            df.columns = [str(c).strip() for c in df.columns]
            self.labels = {c: c for c in df.columns}
            missing = [c for c in spec.names if c not in df.columns]
            if missing:
                head = self.data.lstrip(b"\r\n").split(b"\n", 1)[0].decode(errors="replace").strip()
                head = head if len(head) <= 80 else head[:77] + "..."
                raise InputError(self.path, f"the header has no {', '.join(map(repr, missing))} column "
                                 f"(format {fmt} needs {', '.join(spec.names)}; the header is {head!r})",
                                 row=self.line(-1), column=missing[0])
        else:
            if df.shape[1] != len(spec.names):
                self._raise_shape()
                raise InputError(self.path, f"expected {len(spec.names)} columns ({', '.join(spec.names)}), "
                                 f"the parser found {df.shape[1]}")
            df.columns = list(spec.names)
            self.labels = {c: f"{j + 1} ({c})" for j, c in enumerate(spec.names)}
        if len(df) == 0:
            raise InputError(self.path, "no data rows after the header")
        self.df = df

    @property
    def lines(self) -> _Lines:
        if self._lines is None:
            self._lines = _Lines(self.data, self.spec.sep)
        return self._lines

    def line(self, i: int) -> int:
        """Physical 1-based line of data row ``i`` (-1: the header)."""
        return int(self.lines.numbers[i + (1 if self.spec.header else 0)])

    def error(self, message: str, i: int, column: str) -> InputError:
        return InputError(self.path, message, row=self.line(i), column=self.labels.get(column, column))

    def _raise_shape(self):
        """Raise for the first line whose number of fields differs from the expected one (if any)."""
        lines = self.lines
        if self.spec.header:
            expected = int(lines.fields[np.argmax(lines.nonempty)])
        else:
            expected = len(self.spec.names)
        bad = lines.first_with_fields_other_than(expected)
        if bad is None:
            return
        row, found = bad
        sep = {"\t": "tab", ",": "comma"}[self.spec.sep]
        what = f"{expected} {sep}-separated columns" + ("" if self.spec.header else f" ({', '.join(self.spec.names)})")
        hint = ""
        if self.fmt == "atc-1hz" and found == 8:
            hint = ": 8 columns look like raw ATC, try --format atc"
        elif self.fmt == "atc" and found == 6:
            hint = ": 6 columns look like 1 Hz ATC, try --format atc-1hz"
        raise InputError(self.path, f"expected {what}, found {found}{hint}", row=row,
                         column=min(found, expected) + 1)

    def numbers(self, column: str) -> np.ndarray:
        """A column as finite float64 (InputError at the first non-number, empty cell, NaN or inf)."""
        s = self.df[column]
        if not (pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s)):
            v = pd.to_numeric(s, errors="coerce")
            bad = (v.isna() & s.notna()).to_numpy()
            if bad.any():
                i = int(np.argmax(bad))
                raise self.error(f"{column} is not a number: {s.iloc[i]!r}", i, column)
            s = v
        v = s.to_numpy(dtype=np.float64, na_value=np.nan)
        bad = ~np.isfinite(v)
        if bad.any():
            i = int(np.argmax(bad))
            what = "missing (empty cell or NaN)" if np.isnan(v[i]) else f"{v[i]}"
            raise self.error(f"{column} is {what}: every cell must be a finite number", i, column)
        return v

    def ids(self, column: str) -> np.ndarray:
        """Integer person ids as int64."""
        v = self.numbers(column)
        bad = (v != np.round(v)) | (np.abs(v) > 2**53)
        if bad.any():
            i = int(np.argmax(bad))
            raise self.error(f"{column} must be a whole number, got {float(v[i])!r}", i, column)
        return v.astype(np.int64)

    def labels_of(self, column: str) -> np.ndarray:
        """Text ids (e.g. ``Helmet_3``) as integer codes in order of first appearance."""
        s = self.df[column]
        bad = s.isna().to_numpy()
        if bad.any():
            i = int(np.argmax(bad))
            raise self.error(f"{column} is empty", i, column)
        return pd.factorize(s.astype(str).str.strip())[0].astype(np.int64)


def _arrow_error():
    try:
        import pyarrow as pa

        return pa.ArrowException
    except ImportError:  # pragma: no cover
        return ValueError


# -- one file -------------------------------------------------------------------------------------------------------
def _read_file(path: Path, fmt: str) -> tuple[dict[str, np.ndarray], _Table]:
    """Columns id (int64; codes for text ids), t, x, y (and speed, heading) of one file, checked."""
    spec = _SPECS[fmt]
    tab = _Table(path, fmt, spec)
    use = dict(spec.use)
    if fmt == "csv":
        have = [c for c in ("speed", "heading") if c in tab.df.columns]
        if len(have) == 1:
            other = {"speed": "heading", "heading": "speed"}[have[0]]
            raise InputError(tab.path, f"has a {have[0]} column but no {other}: give both or neither",
                             row=tab.line(-1), column=have[0])
        if have:
            use.update(speed="speed", heading="heading")
    cols = {"id": tab.labels_of(use["id"]) if spec.ids == "runs" else tab.ids(use["id"])}
    for c in ("t", "x", "y", "speed", "heading"):
        if c in use:
            cols[c] = tab.numbers(use[c])
    if fmt == "eth-ucy":
        cols["t"] = cols["t"] / ETH_UCY_FPS
    if spec.scale != 1.0:
        for c in ("x", "y", "speed"):
            cols[c] = cols[c] * spec.scale
    _check_units(tab, fmt, cols, use)
    _check_velocity(tab, cols, use)
    keep = _check_time_order(tab, cols, use["t"], use["id"])
    if not keep.all():
        cols = {c: v[keep] for c, v in cols.items()}
    if spec.ids == "runs":
        cols["id"] = _runs(cols["id"], cols["t"])
    return cols, tab


def _check_units(tab: _Table, fmt: str, cols: dict[str, np.ndarray], use: dict[str, str]):
    """InputError when positions and speeds are obviously not metres."""
    x, y = cols["x"], cols["y"]
    if "speed" in cols:
        speed = cols["speed"]
    else:
        order = np.lexsort((cols["t"], cols["id"]))
        pid, t = cols["id"][order], cols["t"][order]
        ok = (pid[1:] == pid[:-1]) & (np.diff(t) > 0)
        speed = (np.hypot(np.diff(x[order]), np.diff(y[order])) / np.where(ok, np.diff(t), 1.0))[ok]
    median = float(np.median(speed)) if len(speed) else 0.0
    ax, ay = np.abs(x), np.abs(y)
    i_x, i_y = int(np.argmax(ax)), int(np.argmax(ay))
    i, column = (i_x, use["x"]) if ax[i_x] >= ay[i_y] else (i_y, use["y"])
    biggest = max(ax[i_x], ay[i_y])
    if fmt == "atc":
        if median < 0.02 and biggest < 1.0:
            raise tab.error(f"positions only up to {biggest:.3g} m and a median speed of {median:.2g} m/s after "
                            "converting from millimetres: is this file in metres? try --format atc-1hz", i, column)
        return
    if median > _MAX_MEDIAN_SPEED or (fmt != "csv" and biggest > _MAX_POSITION):
        hint = "try --format atc" if fmt == "atc-1hz" else f"format {fmt} expects metres"
        raise tab.error(f"positions up to {biggest:.0f} m, median speed {median:.0f} m/s: is this file in "
                        f"millimetres? {hint}", i, column)


def _check_velocity(tab: _Table, cols: dict[str, np.ndarray], use: dict[str, str]):
    """InputError at the first speed the file gives that is negative or absurd, or heading that is not radians."""
    if "speed" in cols:
        speed = cols["speed"]
        bad = (speed < 0) | (speed > MAX_SPEED)
        if bad.any():
            i = int(np.argmax(bad))
            what = "negative" if speed[i] < 0 else f"above {MAX_SPEED:g} m/s, not a walking speed"
            raise tab.error(f"speed {speed[i]:.6g} m/s is {what} (the speed column must be m/s >= 0)", i, use["speed"])
    if "heading" in cols:
        heading = cols["heading"]
        bad = np.abs(heading) > _MAX_ABS_HEADING
        if bad.any():
            i = int(np.argmax(bad))
            raise tab.error(f"heading {heading[i]:.6g} is outside [-2pi, 2pi] rad: is this column in degrees? "
                            "headings must be radians", i, use["heading"])


def _check_time_order(tab: _Table, cols: dict[str, np.ndarray], t_col: str, id_col: str) -> np.ndarray:
    """InputError if a person's time goes backwards (file order); mask dropping repeated timestamps."""
    pid, t = cols["id"], cols["t"]
    order = np.argsort(pid, kind="stable")
    same = pid[order][1:] == pid[order][:-1]
    dt = np.diff(t[order])
    back = same & (dt < 0)
    if back.any():
        rows = order[1:][back]
        k = int(np.argmin(rows))
        i, prev = int(rows[k]), int(order[np.flatnonzero(back)[k]])
        who = tab.df[id_col].iloc[i]
        who = int(who) if isinstance(who, float) and who.is_integer() else who
        raise tab.error(f"time goes backwards for person {who}: {t[i]:.10g} s after "
                        f"{t[prev]:.10g} s on line {tab.line(prev)}", i, t_col)
    keep = np.ones(len(t), bool)
    dup = same & (dt == 0)
    if dup.any():
        keep[order[1:][dup]] = False
        warnings.warn(f"{tab.path}: dropped {int(dup.sum())} row(s) repeating a person's timestamp", DataWarning,
                      stacklevel=4)
    return keep


def _runs(code: np.ndarray, t: np.ndarray) -> np.ndarray:
    """THÖR-MAGNI: run number 0, 1, ... (by start time) of every row of a helmet's time series."""
    order = np.lexsort((t, code))
    c, ts = code[order], t[order]
    same = c[1:] == c[:-1]
    dt = np.diff(ts)
    step = float(np.median(dt[same])) if same.any() else 0.0
    start = np.r_[True, ~same | (dt > MAGNI_MAX_GAP_S) | (dt < MAGNI_MIN_STEP_FRACTION * step)]
    run = np.cumsum(start) - 1
    first = np.flatnonzero(start)
    by_time = np.lexsort((c[first], ts[first]))  # runs ordered by start time, then helmet
    rank = np.empty(len(first), np.int64)
    rank[by_time] = np.arange(len(first))
    out = np.empty(len(t), np.int64)
    out[order] = rank[run]
    return out


# -- many files -----------------------------------------------------------------------------------------------------
def read(path_or_glob: str | os.PathLike, format: str) -> Trajectories:
    """Read one file or every file of a glob (one format) into a :class:`Trajectories`.

    See the module docstring for the person-id policy across files and where velocities come from.
    """
    if format not in FORMATS:
        raise SettingsError(f"unknown format {format!r}; known formats: {', '.join(FORMATS)}")
    spec = _SPECS[format]
    files = expand(path_or_glob)
    parts = []
    next_run_id = 1
    for path in files:
        cols, tab = _read_file(path, format)
        if spec.ids == "runs":
            cols["id"] = cols["id"] + next_run_id
            next_run_id = int(cols["id"].max()) + 1
        parts.append(cols)
    where = str(path_or_glob)
    if spec.ids == "local" and len(parts) > 1:
        _offset_local_ids(parts, where)
    cols = {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}
    order = np.lexsort((cols["t"], cols["id"]))
    cols = {c: v[order] for c, v in cols.items()}
    pid, t = cols["id"], cols["t"]
    if len(parts) > 1:  # the same person in two files (global ids) may repeat a timestamp
        dup = np.r_[False, (pid[1:] == pid[:-1]) & (np.diff(t) == 0)]
        if dup.any():
            warnings.warn(f"{where}: dropped {int(dup.sum())} row(s) repeating a person's timestamp across files",
                          DataWarning, stacklevel=2)
            cols = {c: v[~dup] for c, v in cols.items()}
    if "speed" not in cols:
        cols = _drop_one_point_tracks(cols, where)
        cols["speed"], cols["heading"] = finite_difference_velocity(cols["id"], cols["t"], cols["x"], cols["y"])
    cols["heading"] = wrap_pi(cols["heading"])
    frame = pd.DataFrame({"person_id": cols["id"], **{c: cols[c] for c in COLUMNS[1:]}})
    name = files[0].stem if len(files) == 1 else Path(where).name
    return Trajectories(frame, name)


def _offset_local_ids(parts: list[dict[str, np.ndarray]], where: str):
    """Make per-recording ids unique across files: file k adds k * 10**digits (only if some id repeats)."""
    uniq = [np.unique(p["id"]) for p in parts]
    allids = np.concatenate(uniq)
    if len(np.unique(allids)) == len(allids):
        return
    digits = len(str(int(np.abs(allids).max())))
    for k, p in enumerate(parts):
        p["id"] = p["id"] + k * 10**digits
    warnings.warn(f"{where}: person ids repeat across files; file k (0-based, sorted order) adds k*{10**digits} "
                  "to its ids", DataWarning, stacklevel=3)


def _drop_one_point_tracks(cols: dict[str, np.ndarray], where: str) -> dict[str, np.ndarray]:
    pid = cols["id"]
    single = np.r_[True, pid[1:] != pid[:-1]] & np.r_[pid[1:] != pid[:-1], True]
    if single.any():
        warnings.warn(f"{where}: dropped {int(single.sum())} one-point track(s) (no velocity from one point)",
                      DataWarning, stacklevel=3)
        cols = {c: v[~single] for c, v in cols.items()}
        if len(cols["id"]) == 0:
            raise InputError(where, "no track has two or more points")
    return cols


# -- backgrounds ----------------------------------------------------------------------------------------------------
class Background(NamedTuple):
    """An image to draw under a map: ``imshow(image, extent=extent, origin="upper")`` (row 0 is the top)."""

    image: np.ndarray  # (H, W) grey or (H, W, C) colour, as stored
    extent: tuple[float, float, float, float]  # (xmin, xmax, ymin, ymax) [m]


#: background images of the shipped datasets with no sidecar: file name -> extent (xmin, xmax, ymin, ymax) [m]
KNOWN_BACKGROUNDS: dict[str, tuple[float, float, float, float]] = {
    "atc-map.jpg": (-60.0, 80.0, -40.0, 20.0),
    "thor1.png": (-11.0, 12.0, -10.0, 13.5),
}

_IMAGE_SUFFIXES = (".png", ".pgm", ".jpg", ".jpeg")


def read_background(path: str | os.PathLike) -> Background:
    """A background image and its extent [m].

    ``path`` is a ROS map_server ``.yaml`` (``image``, ``resolution`` [m/pixel], ``origin`` [m]; if its image is
    missing, the image of the same name beside the yaml is used), or an image that has such a yaml beside it, is
    one of :data:`KNOWN_BACKGROUNDS`, or carries the ATC JPEG comment ``xmin X ymin Y xres R yres R`` [mm].
    """
    path = Path(os.path.expanduser(str(path)))
    if not path.is_file():
        raise InputError(str(path), "file not found")
    if path.suffix.lower() in (".yaml", ".yml"):
        return _read_map_yaml(path)
    image, info = _load_image(path)
    h, w = image.shape[:2]
    if path.name in KNOWN_BACKGROUNDS:
        return Background(image, KNOWN_BACKGROUNDS[path.name])
    for suffix in (".yaml", ".yml"):
        if path.with_suffix(suffix).is_file():
            return Background(image, _read_map_yaml(path.with_suffix(suffix), size=(h, w))[1])
    m = re.search(rb"xmin\s+(\S+)\s+ymin\s+(\S+)\s+xres\s+(\S+)\s+yres\s+(\S+)", _as_bytes(info.get("comment")))
    if m:
        xmin, ymin, xres, yres = (float(v) / 1000.0 for v in m.groups())
        return Background(image, (xmin, xmin + w * xres, ymin, ymin + h * yres))
    raise InputError(str(path), "unknown extent: put a map_server .yaml (resolution, origin) beside the image")


def _as_bytes(v) -> bytes:
    return v if isinstance(v, bytes) else str(v or "").encode()


def _load_image(path: Path) -> tuple[np.ndarray, dict]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im), dict(im.info)
    except (UnidentifiedImageError, OSError) as err:
        raise InputError(str(path), f"not an image ({err})") from None


def _read_map_yaml(path: Path, size: tuple[int, int] | None = None) -> Background:
    """The flat ``key: value`` map_server yaml (no YAML library needed)."""
    values: dict[str, tuple[str, int]] = {}
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        m = re.match(r"\s*([A-Za-z_]+)\s*:\s*(.*?)\s*(#.*)?$", line)
        if m:
            values[m.group(1)] = (m.group(2).strip("'\""), n)
    for key in ("resolution", "origin"):
        if key not in values:
            raise InputError(str(path), f"no {key!r} key (a map_server yaml needs image, resolution, origin)")

    def number_list(key: str) -> list[float]:
        text, n = values[key]
        try:
            return [float(v) for v in text.strip("[]").split(",")]
        except ValueError:
            raise InputError(str(path), f"{key} must be numbers, got {text!r}", row=n, column=key) from None

    (res,), origin = number_list("resolution"), number_list("origin")
    if not res > 0 or len(origin) < 2:
        raise InputError(str(path), "resolution must be > 0 and origin [x, y, yaw]", row=values["origin"][1])
    image = None
    if size is None:
        candidates = [path.parent / values["image"][0]] if "image" in values else []
        candidates += [path.with_suffix(s) for s in _IMAGE_SUFFIXES]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise InputError(str(path), f"image {values.get('image', ('?',))[0]!r} not found (nor an image named "
                             f"{path.stem}.png beside the yaml)")
        image = _load_image(found)[0]
        size = image.shape[:2]
    h, w = size
    x0, y0 = origin[0], origin[1]
    return Background(image, (x0, x0 + w * res, y0, y0 + h * res))
