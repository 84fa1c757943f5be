"""Read tracking datasets into :class:`~bayes_cliff.data.trajectories.Trajectories` (backgrounds: :mod:`.background`).

``read(path_or_glob, format)``: ``format`` is one of :data:`FORMATS`. A glob reads every matching file (in sorted
order) as one dataset. Person ids across files:

- ``atc``, ``atc-1hz``, ``csv``: ids are global; the same id in several files is the same person and its rows are
  joined (ATC's hourly files split people who cross the hour: 81 ids of 24 Oct 2012 continue, about 1 s later,
  in the next hour's file, and the published counts treat them as one track each).
- ``thor``, ``eth-ucy``: ids belong to one recording; if an id occurs in several files, file k (0-based, sorted
  order) adds ``k * 10**d`` to its ids, d = digits of the largest id (a DataWarning says so).
- ``thor-magni``: helmet ids are reused across runs, so each run of a helmet becomes one person with a fresh id
  1, 2, ... (numbered by start time, then helmet label, continuing across files). A run ends where the helmet's
  time jumps by more than ``magni_max_gap_s`` (1 s) or steps by less than ``magni_min_step_fraction`` (half) of
  the file's median step (runs are joined back to back 0.01 s apart, with the helmet elsewhere: no real 0.4
  s-sampled step is that short). ``magni_min_step_fraction=0`` turns the second rule off: with the position-jump
  repair off too (``repair=RepairPolicy(glitch_speed=math.inf)``) that gives the 320 runs of the data README's
  simpler rule on ``thor_magni/A.csv`` (the 35 extra cuts are back-to-back run joins; the jump repair alone
  splits 33 of them).
- ``eth-ucy``: frame numbers are divided by ``eth_ucy_fps`` (25 frames per second; frames step by 10 = 0.4 s).

Velocity: ``atc``, ``atc-1hz``, ``thor`` and a ``csv`` with ``speed`` and ``heading`` columns keep the file's
values; ``thor-magni``, ``eth-ucy`` and a ``csv`` without them use forward differences
(:func:`~bayes_cliff.data.trajectories.finite_difference_velocity`; THÖR-MAGNI's own ``x_speed``/``y_speed`` are
*backward* differences, 0 at each run's first row, so they are not used). A one-point track has no finite
difference and is dropped (DataWarning); with velocities from the file it is a valid observation and is kept
(unless its speed or heading is a glitch: then there is nothing to recompute it from, and it is dropped).

Repairs (:class:`RepairPolicy`, the table in ``docs/data-repair.md``), each counted in one DataWarning per kind
that names the first rows by their line in the file:

- rows out of time order for their person are sorted (stably, by person and time);
- a row repeating a person's timestamp is dropped, the first in file order kept (exact repeats and repeats with
  other values are counted apart);
- a speed the file gives that is negative or above ``glitch_speed``, or a heading outside +-2 pi, is recomputed
  from positions (a one-row track with such a value is dropped);
- a position jump (a step faster than ``glitch_speed`` plus ``jump_tolerance`` of noise) cuts a track: pieces of
  at most ``max_excursion_rows`` rows that it cuts off are dropped (the track is joined again where it returns;
  the velocities next to the dropped rows are recomputed); where the jump persists the track is split and the
  part after it gets a new person id.

What is too much to be isolated glitches (a median speed above ``max_median_speed``, positions beyond
``max_position``, one kind of glitch in more than ``max_glitch_share`` of a file's rows) and anything else that is
wrong raises a one-line :class:`~bayes_cliff.errors.InputError` naming the file, the physical line and the column.
"""

from __future__ import annotations

import io
import math
import os
import warnings
from collections import Counter
from dataclasses import dataclass
from glob import glob
from pathlib import Path

import numpy as np
import pandas as pd

from bayes_cliff.angles import TWO_PI, wrap_pi
from bayes_cliff.data.trajectories import COLUMNS, Trajectories, finite_difference_velocity, repair_jumps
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


@dataclass(frozen=True)
class RepairPolicy:
    """What :func:`read` repairs, drops or refuses: every threshold of ``docs/data-repair.md``.

    glitch_speed [m/s]: faster than a person walks or runs in these scenes. A speed the file gives that is above
        it (or negative) is a glitch of that row: speed and heading are recomputed from positions. A step between
        consecutive positions of a person longer than ``glitch_speed * dt + jump_tolerance`` is a position jump.
        ``math.inf`` turns both off (negative speeds are still glitches).
    jump_tolerance [m]: position noise allowed on top of ``glitch_speed * dt`` (short steps at 30 Hz or at a
        track's last, shorter step are not jumps).
    max_excursion_rows: a piece of a track of at most this many rows cut off by jumps is dropped (an excursion
        that returns, or a track's first or last rows beyond a jump); longer pieces become tracks of their own.
    max_glitch_share: more than this share of a file's rows (and more than one row) with the same kind of glitch
        (speed, heading, position jumps, repeated timestamps with other values) is not isolated glitches but a
        column in another unit, or ids that do not name one person: InputError.
    max_median_speed [m/s]: a file whose median speed (given, or between positions) is above this is not in metres
        and seconds: InputError.
    max_position [m]: a position farther from the origin than this (not checked for ``csv``, which may be in map
        coordinates) means the file is not in metres: InputError.
    max_abs_heading [rad]: headings the file gives outside +-this (1e-6 allowed for rounding) are glitches; in
        more than ``max_glitch_share`` of the rows the column is in degrees: InputError.
    """

    glitch_speed: float = 10.0
    jump_tolerance: float = 0.5
    max_excursion_rows: int = 3
    max_glitch_share: float = 0.05
    max_median_speed: float = 20.0
    max_position: float = 5000.0
    max_abs_heading: float = TWO_PI

    def __post_init__(self):
        checks = {
            "glitch_speed > 0": self.glitch_speed > 0,
            "jump_tolerance >= 0 (finite)": 0 <= self.jump_tolerance < math.inf,
            "max_excursion_rows a whole number >= 1": isinstance(self.max_excursion_rows, int | np.integer)
            and not isinstance(self.max_excursion_rows, bool) and self.max_excursion_rows >= 1,
            "0 <= max_glitch_share <= 1": 0 <= self.max_glitch_share <= 1,
            "max_median_speed > 0": self.max_median_speed > 0,
            "max_position > 0": self.max_position > 0,
            "max_abs_heading >= pi": self.max_abs_heading >= math.pi,
        }
        bad = [rule for rule, ok in checks.items() if not ok]
        if bad:
            raise SettingsError(f"RepairPolicy: need {'; '.join(bad)} (got {self})")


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
        """Text ids (e.g. ``Helmet_3``) as integer codes in sorted order of the labels (not of the rows)."""
        s = self.df[column]
        bad = s.isna().to_numpy()
        if bad.any():
            i = int(np.argmax(bad))
            raise self.error(f"{column} is empty", i, column)
        return pd.factorize(s.astype(str).str.strip(), sort=True)[0].astype(np.int64)


def _arrow_error():
    try:
        import pyarrow as pa

        return pa.ArrowException
    except ImportError:  # pragma: no cover
        return ValueError


# -- one file -------------------------------------------------------------------------------------------------------
def _read_file(path: Path, fmt: str, eth_ucy_fps: float, policy: RepairPolicy, notes: _Notes,
               k: int) -> tuple[dict[str, np.ndarray], _Table]:
    """Columns of one file (file ``k`` of the read), checked, sorted by (id, t), repeated timestamps dropped.

    id (int64; codes for text ids), t, x, y (and speed, heading, and the masks bad_speed, bad_heading of the
    glitches to recompute), src (= k) and row (the data row in the file, for messages).
    """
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
    tab.use = use
    cols = {"id": tab.labels_of(use["id"]) if spec.ids == "runs" else tab.ids(use["id"])}
    for c in ("t", "x", "y", "speed", "heading"):
        if c in use:
            cols[c] = tab.numbers(use[c])
    tab.df = None  # parsed: free the table
    if fmt == "eth-ucy":
        cols["t"] = cols["t"] / eth_ucy_fps
    if spec.scale != 1.0:
        for c in ("x", "y", "speed"):
            cols[c] = cols[c] * spec.scale
    _check_units(tab, fmt, cols, use, policy)
    if "speed" in cols:
        cols["bad_speed"], cols["bad_heading"] = _velocity_glitches(tab, cols, use, policy, notes, k)
    cols["src"] = np.full(len(cols["t"]), k, np.int64)
    cols["row"] = np.arange(len(cols["t"]))
    cols = _sort(cols, notes)
    return _drop_repeats(cols, {k: tab}, notes, policy), tab


def _check_units(tab: _Table, fmt: str, cols: dict[str, np.ndarray], use: dict[str, str], policy: RepairPolicy):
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
    hint = "try --format atc" if fmt == "atc-1hz" else f"format {fmt} expects metres"
    far = fmt != "csv" and biggest > policy.max_position
    if "speed" in cols and median > policy.max_median_speed and not far:  # positions fine: the speed column
        i = int(np.argmax(cols["speed"] > policy.max_median_speed))
        raise tab.error(f"median speed {median:.4g} m/s (above max_median_speed {policy.max_median_speed:g} m/s) "
                        f"with positions up to {biggest:.0f} m: is the speed column in another unit (cm/s, mm/s)? "
                        f"it must be m/s; {hint}", i, use["speed"])
    if median > policy.max_median_speed or far:
        raise tab.error(f"positions up to {biggest:.0f} m, median speed {median:.0f} m/s: is this file in "
                        f"millimetres? {hint}", i, column)


def _too_many(policy: RepairPolicy, count, rows):
    """More glitches of one kind than isolated ones can be: over ``max_glitch_share`` of the rows and over one."""
    return (count > 1) & (count > policy.max_glitch_share * rows)


def _velocity_glitches(tab: _Table, cols: dict[str, np.ndarray], use: dict[str, str], policy: RepairPolicy,
                       notes: _Notes, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Masks of the speeds and headings the file gives that are glitches (recomputed later from positions).

    InputError at the first one when there are too many to be isolated glitches (another unit, degrees).
    """
    speed, heading = cols["speed"], cols["heading"]
    n = len(speed)
    bad_speed = (speed < 0) | (speed > policy.glitch_speed)
    bad_heading = np.abs(heading) > policy.max_abs_heading + 1e-6
    for bad, column in ((bad_speed, use["speed"]), (bad_heading, use["heading"])):
        count = int(bad.sum())
        if not _too_many(policy, count, n):
            continue
        i = int(np.argmax(bad))
        share = f"{count} of {n} rows ({count / n:.0%}; isolated glitches are at most max_glitch_share " \
                f"{policy.max_glitch_share:.0%})"
        if bad is bad_speed:
            what = "negative" if speed[i] < 0 else f"above glitch_speed {policy.glitch_speed:g} m/s"
            raise tab.error(f"speed {speed[i]:.6g} m/s is {what}, like {share}: is this column in another unit? "
                            "(the speed column must be m/s >= 0)", i, column)
        raise tab.error(f"heading {heading[i]:.6g} is outside {_heading_range(policy)} rad, like {share}: is this "
                        "column in degrees? headings must be radians", i, column)
    notes.add("speed", k, np.flatnonzero(bad_speed))
    notes.add("heading", k, np.flatnonzero(bad_heading))
    return bad_speed, bad_heading


def _heading_range(policy: RepairPolicy) -> str:
    return "[-2pi, 2pi]" if policy.max_abs_heading == TWO_PI else f"[-{policy.max_abs_heading:g}, " \
                                                                   f"{policy.max_abs_heading:g}]"


def _sort(cols: dict[str, np.ndarray], notes: _Notes) -> dict[str, np.ndarray]:
    """Rows sorted stably by (id, t); rows whose time is before their person's previous row in the file counted."""
    pid, t = cols["id"], cols["t"]
    by_person = np.argsort(pid, kind="stable")
    back = (pid[by_person][1:] == pid[by_person][:-1]) & (np.diff(t[by_person]) < 0)
    if back.any():
        rows = by_person[1:][back]
        notes.add("order", cols["src"][rows], cols["row"][rows])
    order = np.lexsort((t, pid))
    return {c: v[order] for c, v in cols.items()}


def _drop_repeats(cols: dict[str, np.ndarray], tabs: dict[int, _Table], notes: _Notes,
                  policy: RepairPolicy) -> dict[str, np.ndarray]:
    """Rows (sorted) repeating a person's timestamp dropped: the first in file order is kept.

    Exact repeats and repeats with other positions or velocities are counted apart; InputError when a file has
    too many of the second kind (ids that do not name one person each).
    """
    pid, t = cols["id"], cols["t"]
    rep = np.r_[False, (pid[1:] == pid[:-1]) & (np.diff(t) == 0)]
    if not rep.any():
        return cols
    first = np.maximum.accumulate(np.where(rep, 0, np.arange(len(t))))
    values = [c for c in ("x", "y", "speed", "heading") if c in cols]
    same = np.logical_and.reduce([cols[c] == cols[c][first] for c in values])
    src, row = cols["src"], cols["row"]
    conflict = rep & ~same
    per_file = np.bincount(src[conflict], minlength=max(tabs) + 1)
    too_many = _too_many(policy, per_file, np.bincount(src, minlength=max(tabs) + 1))
    if too_many.any():
        i = int(np.flatnonzero(conflict & too_many[src])[0])
        tab, count = tabs[src[i]], int(per_file[src[i]])
        raise tab.error(f"{count} rows repeat a person's timestamp with other positions or velocities (the first "
                        f"at {t[i]:.10g} s); isolated ones are at most max_glitch_share {policy.max_glitch_share:.0%} "
                        f"of the rows: does this id name one person?", int(row[i]), tab.use["id"])
    notes.add("repeat", src[rep & same], row[rep & same])
    notes.add("conflict", src[conflict], row[conflict])
    return {c: v[~rep] for c, v in cols.items()}


def _runs(code: np.ndarray, t: np.ndarray, max_gap_s: float, min_step_fraction: float) -> np.ndarray:
    """THÖR-MAGNI: run number 0, 1, ... (by start time) of every row of a helmet's time series.

    A run ends where the helmet's time jumps by more than ``max_gap_s`` [s] or steps by less than
    ``min_step_fraction`` of the median step (over all helmets of the file).
    """
    order = np.lexsort((t, code))
    c, ts = code[order], t[order]
    same = c[1:] == c[:-1]
    dt = np.diff(ts)
    step = float(np.median(dt[same])) if same.any() else 0.0
    start = np.r_[True, ~same | (dt > max_gap_s) | (dt < min_step_fraction * step)]
    run = np.cumsum(start) - 1
    first = np.flatnonzero(start)
    by_time = np.lexsort((c[first], ts[first]))  # runs ordered by start time, then helmet
    rank = np.empty(len(first), np.int64)
    rank[by_time] = np.arange(len(first))
    out = np.empty(len(t), np.int64)
    out[order] = rank[run]
    return out


# -- repairs of the whole dataset -----------------------------------------------------------------------------------
def _repair_jumps(cols: dict[str, np.ndarray], tabs: dict[int, _Table], notes: _Notes,
                  policy: RepairPolicy) -> dict[str, np.ndarray]:
    """Position jumps (rows sorted by id, t): short excursions dropped, tracks split where a jump persists.

    Adds ``near_drop``: rows next to a dropped row of the same track (their velocity is recomputed).
    InputError when a file has too many jumps to be glitches (ids that switch people, another unit).
    """
    pid, src, row = cols["id"], cols["src"], cols["row"]
    fix = repair_jumps(pid, cols["t"], cols["x"], cols["y"], max_speed=policy.glitch_speed,
                       tolerance=policy.jump_tolerance, max_rows=policy.max_excursion_rows,
                       first_new_id=int(pid.max()) + 1 if len(pid) else 0)
    if not len(fix.jumps):
        return cols
    per_file = np.bincount(src[fix.jumps], minlength=max(tabs) + 1)
    too_many = _too_many(policy, per_file, np.bincount(src, minlength=max(tabs) + 1))
    if too_many.any():
        i = int(fix.jumps[too_many[src[fix.jumps]]][0])
        tab, count = tabs[src[i]], int(per_file[src[i]])
        step = float(np.hypot(cols["x"][i] - cols["x"][i - 1], cols["y"][i] - cols["y"][i - 1]))
        raise tab.error(f"position jumps {step:.4g} m in {cols['t'][i] - cols['t'][i - 1]:.4g} s, like {count} "
                        f"steps of this file; isolated glitches are at most max_glitch_share "
                        f"{policy.max_glitch_share:.0%} of the rows: do the ids name one person each, and are "
                        "times in seconds and positions in metres?", int(row[i]), tab.use["x"])
    notes.add("jump", src[fix.jumps], row[fix.jumps], prev=(src[fix.jumps - 1], row[fix.jumps - 1]))
    dropped = ~fix.keep
    same = pid[1:] == pid[:-1]
    near = np.r_[False, dropped[:-1] & same] | np.r_[dropped[1:] & same, False]
    notes.count["jump_dropped"] += int(dropped.sum())
    notes.count["jump_split"] += len(fix.splits)
    out = {c: v[fix.keep] for c, v in cols.items()}
    out["id"] = fix.person_id[fix.keep]
    out["near_drop"] = near[fix.keep]
    return out


def _recompute_velocity(cols: dict[str, np.ndarray], notes: _Notes) -> dict[str, np.ndarray]:
    """Given velocities: glitches and the neighbours of dropped rows get forward differences from positions.

    A one-row track has nothing to recompute from: such a row is dropped.
    """
    redo = cols["bad_speed"] | cols["bad_heading"] | cols.get("near_drop", False)
    if not redo.any():
        return cols
    speed, heading = finite_difference_velocity(cols["id"], cols["t"], cols["x"], cols["y"])
    lone = redo & np.isnan(speed)
    ok = redo & ~lone
    cols = {**cols, "speed": np.where(ok, speed, cols["speed"]), "heading": np.where(ok, heading, cols["heading"])}
    for kind in ("speed", "heading"):
        notes.count[f"{kind}_fixed"] += int((ok & cols[f"bad_{kind}"]).sum())
        notes.count[f"{kind}_lone"] += int((lone & cols[f"bad_{kind}"]).sum())
    notes.count["near_fixed"] += int((ok & ~cols["bad_speed"] & ~cols["bad_heading"]).sum())
    return {c: v[~lone] for c, v in cols.items()} if lone.any() else cols


class _Notes:
    """Repairs counted while reading: one DataWarning per kind at the end, naming the first rows."""

    KINDS = ("order", "repeat", "conflict", "speed", "heading", "jump")

    def __init__(self):
        self.rows: dict[str, list[tuple[np.ndarray, ...]]] = {k: [] for k in self.KINDS}
        self.count: Counter[str] = Counter()

    def add(self, kind: str, src, row: np.ndarray, prev: tuple[np.ndarray, np.ndarray] | None = None):
        """Rows ``row`` of files ``src`` (and for a jump the rows ``prev`` it leaves from)."""
        if len(row):
            src = np.broadcast_to(np.asarray(src, np.int64), np.shape(row))
            self.rows[kind].append((src, np.asarray(row)) + (prev if prev is not None else (src, row)))

    def warn(self, where: str, tabs: dict[int, _Table], policy: RepairPolicy):
        for kind in self.KINDS:
            if not self.rows[kind]:
                continue
            src, row, prev_src, prev_row = (np.concatenate(a) for a in zip(*self.rows[kind], strict=True))
            named = _first_rows(tabs, src, row, prev=(prev_src, prev_row) if kind == "jump" else None)
            text = self._text(kind, len(row), named, policy)
            warnings.warn(f"{where}: {text}", DataWarning, stacklevel=3)

    def _text(self, kind: str, n: int, rows: str, policy: RepairPolicy) -> str:
        c, g = self.count, policy.glitch_speed
        if kind == "order":
            return f"{n} row(s) earlier than the row before them of the same person ({rows}): sorted by person " \
                   "and time"
        if kind == "repeat":
            return f"dropped {n} row(s) repeating a person's timestamp"
        if kind == "conflict":
            return f"dropped {n} row(s) repeating a person's timestamp with other values ({rows}): kept the first " \
                   "row of each timestamp in file order"
        if kind in ("speed", "heading"):
            fixed, lone = c[f"{kind}_fixed"], c[f"{kind}_lone"]
            what = f"speed(s) negative or above glitch_speed {g:g} m/s" if kind == "speed" else \
                f"heading(s) outside {_heading_range(policy)} rad"
            done = [f"{fixed} recomputed from positions"]
            if lone:
                done.append(f"{lone} dropped with their one-row track (nothing to recompute from)")
            if n - fixed - lone:
                done.append(f"{n - fixed - lone} dropped with a position jump or a repeated timestamp")
            return f"{n} {what} ({rows}): {', '.join(done)}"
        done = [f"dropped {c['jump_dropped']} row(s) cut off by them (a piece of one row, or of at most "
                f"max_excursion_rows {policy.max_excursion_rows} beside a longer one)"] if c["jump_dropped"] else []
        if c["jump_split"]:
            done.append(f"split {c['jump_split']} track(s) where the jump persists (the part after it has a new "
                        "person id)")
        if c["near_fixed"]:
            done.append(f"recomputed the speed and heading of {c['near_fixed']} row(s) next to dropped ones from "
                        "positions")
        return (f"{n} position jump(s) faster than glitch_speed {g:g} m/s + jump_tolerance {policy.jump_tolerance:g} "
                f"m ({rows}): {'; '.join(done)}")


def _first_rows(tabs: dict[int, _Table], src: np.ndarray, row: np.ndarray, k: int = 5, prev=None) -> str:
    """``lines 3, 7 and 2 more`` (one file) or ``a.csv line 3, b.csv line 7`` naming the first ``k`` rows.

    ``prev``: (src, row) of the row before each (a jump from it): ``lines 2->3, ...``.
    """
    first = np.lexsort((row, src))[:k]
    more = f" and {len(row) - len(first)} more" if len(row) > len(first) else ""
    single = len(tabs) == 1

    def name(s, r, with_file=True):
        tab = tabs[int(s)]
        return f"{Path(tab.path).name} line {tab.line(int(r))}" if with_file and not single else str(tab.line(int(r)))

    labels = []
    for i in first:
        label = name(src[i], row[i])
        if prev is not None:
            ps, pr = prev[0][i], prev[1][i]
            label = f"{name(ps, pr)}->{name(src[i], row[i], with_file=ps != src[i])}"
        labels.append(label)
    if single:
        return f"line{'s' if len(row) > 1 else ''} {', '.join(labels)}{more}"
    return ", ".join(labels) + more


# -- many files -----------------------------------------------------------------------------------------------------
def read(path_or_glob: str | os.PathLike, format: str, *, magni_max_gap_s: float = 1.0,
         magni_min_step_fraction: float = 0.5, eth_ucy_fps: float = 25.0,
         repair: RepairPolicy | None = None) -> Trajectories:
    """Read one file or every file of a glob (one format) into a :class:`Trajectories`.

    See the module docstring for the person-id policy across files and where velocities come from.
    magni_max_gap_s [s], magni_min_step_fraction: where ``thor-magni`` helmet series are cut into runs.
    eth_ucy_fps: frames per second of ``eth-ucy`` files.
    repair: what is repaired, dropped or refused (:class:`RepairPolicy`; None: its defaults).
    """
    if format not in FORMATS:
        raise SettingsError(f"unknown format {format!r}; known formats: {', '.join(FORMATS)}")
    if not (magni_max_gap_s > 0 and magni_min_step_fraction >= 0 and eth_ucy_fps > 0):
        raise SettingsError(f"need magni_max_gap_s > 0, magni_min_step_fraction >= 0 and eth_ucy_fps > 0, got "
                            f"{magni_max_gap_s}, {magni_min_step_fraction}, {eth_ucy_fps}")
    policy = RepairPolicy() if repair is None else repair
    if not isinstance(policy, RepairPolicy):
        raise SettingsError(f"repair must be a RepairPolicy, not {type(policy).__name__}")
    spec = _SPECS[format]
    files = expand(path_or_glob)
    parts, tabs, notes = [], {}, _Notes()
    next_run_id = 1
    for k, path in enumerate(files):
        cols, tab = _read_file(path, format, eth_ucy_fps, policy, notes, k)
        if spec.ids == "runs":
            cols["id"] = _runs(cols["id"], cols["t"], magni_max_gap_s, magni_min_step_fraction) + next_run_id
            next_run_id = int(cols["id"].max()) + 1
        parts.append(cols)
        tabs[k] = tab
    where = str(path_or_glob)
    if spec.ids == "local" and len(parts) > 1:
        _offset_local_ids(parts, where)
    cols = {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}
    order = np.lexsort((cols["t"], cols["id"]))  # stable: a timestamp repeated across files keeps file order
    cols = {c: v[order] for c, v in cols.items()}
    if len(parts) > 1:  # the same person in two files (global ids) may repeat a timestamp
        cols = _drop_repeats(cols, tabs, notes, policy)
    cols = _repair_jumps(cols, tabs, notes, policy)
    given = "speed" in cols
    if given:
        cols = _recompute_velocity(cols, notes)
    notes.warn(where, tabs, policy)
    if len(cols["id"]) == 0:
        raise InputError(where, "no row is left after the repairs (see the warnings)")
    if not given:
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
