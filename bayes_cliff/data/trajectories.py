"""People's tracks: a validated long table, one row per (person, time).

Conventions used everywhere in bayes-cliff:

- positions ``x``, ``y`` in metres, time ``t`` in seconds, ``speed`` in m/s;
- ``heading`` is the direction of motion in radians, counter-clockwise from the +x axis, wrapped to [-pi, pi);
- finite-difference velocity (:func:`finite_difference_velocity`) is the *forward* difference: speed and heading at
  point i come from the displacement to point i + 1 over t[i+1] - t[i]; a track's last point copies the value of
  the point before it. A point that does not move gets heading 0.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from typing import NamedTuple

import numpy as np
import pandas as pd

from bayes_cliff.angles import wrap_pi
from bayes_cliff.errors import InputError, SettingsError

#: the columns of :attr:`Trajectories.frame`, in order
COLUMNS = ("person_id", "t", "x", "y", "speed", "heading")
_FLOATS = COLUMNS[1:]


def track_bounds(person_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(starts, lengths)`` of the runs of equal ids in a sorted id array."""
    n = len(person_id)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    starts = np.flatnonzero(np.r_[True, person_id[1:] != person_id[:-1]])
    lengths = np.diff(np.r_[starts, n])
    return starts.astype(np.int64), lengths.astype(np.int64)


def finite_difference_velocity(person_id, t, x, y) -> tuple[np.ndarray, np.ndarray]:
    """Forward-difference speed [m/s] and heading [rad, [-pi, pi)] of rows sorted by (person_id, t).

    Point i uses the step to point i + 1; the last point of a track copies the point before it.
    One-point tracks have no velocity: their rows are NaN (callers drop them or keep given values).
    """
    person_id = np.asarray(person_id)
    t, x, y = (np.asarray(v, dtype=np.float64) for v in (t, x, y))
    n = len(t)
    speed = np.full(n, np.nan)
    heading = np.full(n, np.nan)
    if n < 2:
        return speed, heading
    same = person_id[1:] == person_id[:-1]
    dx, dy, dt = np.diff(x), np.diff(y), np.diff(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        step_speed = np.hypot(dx, dy) / dt
    step_heading = wrap_pi(np.arctan2(dy, dx))
    fwd = np.flatnonzero(same)  # rows with a next point in the same track
    speed[fwd] = step_speed[fwd]
    heading[fwd] = step_heading[fwd]
    last = np.flatnonzero(same) + 1  # rows with a previous point in the same track
    is_last = np.r_[~same, True]
    last = last[is_last[last]]  # ... that are the last point of their track
    speed[last] = speed[last - 1]
    heading[last] = heading[last - 1]
    return speed, heading


def position_jumps(person_id, t, x, y, max_speed: float, tolerance: float = 0.0) -> np.ndarray:
    """Steps i -> i + 1 of one person (rows sorted by (person_id, t)) that are position jumps: bool, length n - 1.

    A jump moves farther than ``max_speed * dt + tolerance`` [m/s, s, m]: faster than ``max_speed`` once a
    position noise of ``tolerance`` is allowed for (a short step of a few centimetres is not a jump).
    """
    person_id = np.asarray(person_id)
    t, x, y = (np.asarray(v, dtype=np.float64) for v in (t, x, y))
    if len(t) < 2:
        return np.zeros(0, bool)
    step = np.hypot(np.diff(x), np.diff(y))
    with np.errstate(invalid="ignore"):  # max_speed = inf times a step of 0 s between two people
        return (person_id[1:] == person_id[:-1]) & (step > max_speed * np.diff(t) + tolerance)


class JumpRepair(NamedTuple):
    """What :func:`repair_jumps` decided, per row of its (sorted) input."""

    keep: np.ndarray  #: bool: the row survives
    person_id: np.ndarray  #: int64: the row's person after splitting (only meaningful where ``keep``)
    jumps: np.ndarray  #: int: rows that a jump lands on (the row after each jump step)
    splits: np.ndarray  #: int: rows where a track was split (each starts a new person)


def repair_jumps(person_id, t, x, y, *, max_speed: float, tolerance: float, max_rows: int,
                 first_new_id: int) -> JumpRepair:
    """Drop short excursions cut off by position jumps, split tracks where a jump persists.

    Rows sorted by (person_id, t). The :func:`position_jumps` cut each track into pieces. A piece of at most
    ``max_rows`` rows is a glitch and is dropped where its track has a longer piece (more than ``max_rows`` rows)
    for it to be an excursion from (one that returns to the track, or a track's first or last rows beyond a
    jump); a piece of one row beside a jump is always dropped. On what is left the jumps are found again: where
    the track came back (the rows on both sides of the dropped ones are close enough) it stays one track; where a
    jump remains (the person carries on from the new place, or a track of short pieces only) the track is split
    and the part after the jump gets a fresh id, ``first_new_id``, ``first_new_id + 1``, ... in (person_id, t)
    order. Every piece left beside a jump has at least two rows; a one-row track without jumps is kept.
    """
    pid = np.asarray(person_id, dtype=np.int64)
    t, x, y = (np.asarray(v, dtype=np.float64) for v in (t, x, y))
    n = len(pid)
    jump = position_jumps(pid, t, x, y, max_speed, tolerance)
    track_start = np.r_[True, pid[1:] != pid[:-1]] if n else np.zeros(0, bool)
    piece_start = track_start | np.r_[False, jump] if n else track_start
    starts = np.flatnonzero(piece_start)
    lengths = np.diff(np.r_[starts, n])
    first_piece = track_start[starts]
    alone = first_piece & np.r_[first_piece[1:], True]  # the only piece of its track
    track_of = np.cumsum(first_piece) - 1
    longest = np.maximum.reduceat(lengths, np.flatnonzero(first_piece))[track_of] if n else lengths
    drop_piece = ~alone & ((lengths == 1) | ((lengths <= max_rows) & (longest > max_rows)))
    keep = ~np.repeat(drop_piece, lengths)
    kept = np.flatnonzero(keep)
    again = position_jumps(pid[kept], t[kept], x[kept], y[kept], max_speed, tolerance)
    split = np.r_[False, again] if len(kept) else np.zeros(0, bool)
    new_pid = pid.copy()
    if split.any():
        kp = pid[kept]
        start = np.r_[True, kp[1:] != kp[:-1]] | split
        first = np.flatnonzero(start)
        fresh = np.where(split[first], first_new_id + np.cumsum(split[first]) - 1, kp[first])
        new_pid[kept] = np.repeat(fresh, np.diff(np.r_[first, len(kept)]))
    return JumpRepair(keep, new_pid, np.flatnonzero(jump) + 1, kept[split])


class Trajectories:
    """Tracks of people: ``frame`` with columns :data:`COLUMNS`, sorted by (person_id, t).

    ``person_id`` int64; ``t`` [s], ``x``, ``y`` [m], ``speed`` [m/s], ``heading`` [rad, wrapped to [-pi, pi)]
    float64; strictly increasing ``t`` within a person; no NaN/inf. The constructor sorts the rows, wraps headings
    and raises :class:`~bayes_cliff.errors.InputError` for anything else. To build one from positions only, pass
    ``speed=0, heading=0`` and call :meth:`with_velocity_from_positions`.
    """

    def __init__(self, frame: pd.DataFrame, name: str = ""):
        self.name = str(name)
        where = self.name or "<DataFrame>"
        missing = [c for c in COLUMNS if c not in frame.columns]
        extra = [c for c in frame.columns if c not in COLUMNS]
        if missing or extra:
            raise InputError(where, f"Trajectories needs columns exactly {', '.join(COLUMNS)}; "
                             f"missing: {missing or 'none'}, extra: {extra or 'none'}")
        pid = frame["person_id"].to_numpy()
        if len(pid) == 0:
            pid = pid.astype(np.int64)
        if not np.issubdtype(pid.dtype, np.integer):
            raise InputError(where, f"person_id must be integers, not {pid.dtype}", column="person_id")
        cols = {"person_id": pid.astype(np.int64, copy=False)}
        for c in _FLOATS:
            try:
                v = frame[c].to_numpy(dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(where, f"{c} must be numbers", column=c) from None
            bad = ~np.isfinite(v)
            if bad.any():
                i = int(np.argmax(bad))
                raise InputError(where, f"{c} is {v[i]} for person {pid[i]} ({int(bad.sum())} such rows)", column=c)
            cols[c] = v
        pid, t = cols["person_id"], cols["t"]
        if len(pid) > 1 and not _is_sorted(pid, t):
            order = np.lexsort((t, pid))
            cols = {c: v[order] for c, v in cols.items()}
            pid, t = cols["person_id"], cols["t"]
        if len(pid) > 1:
            same = pid[1:] == pid[:-1]
            bad = same & (np.diff(t) <= 0)
            if bad.any():
                i = int(np.argmax(bad)) + 1
                raise InputError(where, f"time {t[i]} s repeats for person {pid[i]}: t must be strictly increasing "
                                 "within a person", column="t")
        cols["heading"] = wrap_pi(cols["heading"])
        self._frame = pd.DataFrame(cols, columns=list(COLUMNS))
        self._starts, self._lengths = track_bounds(pid)
        self._ids = pid[self._starts] if len(pid) else np.zeros(0, np.int64)

    # -- basic views ------------------------------------------------------------------------------------------------
    @property
    def frame(self) -> pd.DataFrame:
        """The long table (a copy-on-write view: changing it does not change this object)."""
        return self._frame.copy(deep=False)

    @property
    def person_ids(self) -> np.ndarray:
        """Sorted int64 ids, one per person."""
        return self._ids.copy()

    @property
    def n_people(self) -> int:
        return len(self._ids)

    @property
    def n_rows(self) -> int:
        return len(self._frame)

    def __len__(self) -> int:
        return self.n_people

    def __repr__(self) -> str:
        return f"Trajectories({self.name!r}, {self.n_people} people, {self.n_rows} rows, {self.hz:.3g} Hz)"

    def _col(self, c: str) -> np.ndarray:
        return self._frame[c].to_numpy()

    @property
    def lengths(self) -> pd.Series:
        """Number of rows per person, indexed by person_id."""
        return pd.Series(self._lengths, index=pd.Index(self._ids, name="person_id"), name="rows")

    @property
    def hz(self) -> float:
        """Median sampling rate [Hz] over all consecutive samples of a person (NaN if there are none)."""
        pid, t = self._col("person_id"), self._col("t")
        if len(t) < 2:
            return math.nan
        dt = np.diff(t)[pid[1:] == pid[:-1]]
        return float(1.0 / np.median(dt)) if len(dt) else math.nan

    def durations(self) -> pd.Series:
        """Last minus first time [s] per person, indexed by person_id."""
        t = self._col("t")
        d = t[self._starts + self._lengths - 1] - t[self._starts] if len(t) else np.zeros(0)
        return pd.Series(d, index=pd.Index(self._ids, name="person_id"), name="duration_s")

    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` [m] of all positions."""
        if self.n_rows == 0:
            raise SettingsError(f"extent of {self.name or 'trajectories'}: there are no tracks")
        x, y = self._col("x"), self._col("y")
        return float(x.min()), float(x.max()), float(y.min()), float(y.max())

    def observations(self) -> dict[str, np.ndarray]:
        """Every row's ``x``, ``y`` [m], ``speed`` [m/s], ``heading`` [rad] as flat float64 arrays."""
        return {c: self._col(c).copy() for c in ("x", "y", "speed", "heading")}

    # -- people -----------------------------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[tuple[int, pd.DataFrame]]:
        for pid, s, n in zip(self._ids, self._starts, self._lengths, strict=True):
            yield int(pid), self._frame.iloc[s : s + n]

    def _index_of(self, ids) -> np.ndarray:
        ids = np.atleast_1d(np.asarray(ids, dtype=np.int64))
        pos = np.searchsorted(self._ids, ids)
        pos_c = np.minimum(pos, max(len(self._ids) - 1, 0))
        found = (pos < len(self._ids)) & (self._ids[pos_c] == ids) if len(self._ids) else np.zeros(len(ids), bool)
        if not found.all():
            miss = ids[~found]
            raise KeyError(f"person id(s) not in {self.name or 'trajectories'}: {', '.join(map(str, miss[:5]))}"
                           + (f" and {len(miss) - 5} more" if len(miss) > 5 else ""))
        return pos

    def person(self, pid: int) -> pd.DataFrame:
        """The rows of one person (KeyError if absent)."""
        i = int(self._index_of(pid)[0])
        s = self._starts[i]
        return self._frame.iloc[s : s + self._lengths[i]]

    def _take_people(self, idx: np.ndarray, name: str | None = None) -> Trajectories:
        """A new object with the people at sorted positions ``idx``."""
        idx = np.unique(np.asarray(idx, dtype=np.int64))
        keep = np.zeros(self.n_people, bool)
        keep[idx] = True
        rows = np.repeat(keep, self._lengths)
        return self._new(self._frame.loc[rows], name)

    def _new(self, frame: pd.DataFrame, name: str | None = None) -> Trajectories:
        return Trajectories(frame.reset_index(drop=True), self.name if name is None else name)

    def select(self, ids: Iterable[int]) -> Trajectories:
        """The given people (KeyError for an unknown id), in person_id order."""
        return self._take_people(self._index_of(list(ids)))

    def min_duration(self, seconds: float) -> Trajectories:
        """The people whose track lasts at least ``seconds`` [s]."""
        return self._take_people(np.flatnonzero(self.durations().to_numpy() >= seconds))

    def moving(self, min_distance: float = 1.0, window: int = 10) -> Trajectories:
        """Drop every track with a point closer than ``min_distance`` [m] to the point ``window`` samples later.

        The reference CLiFF-LHMP standing-person filter; tracks with at most ``window`` points have no such pair
        and are kept.
        """
        if window < 1:
            raise SettingsError(f"moving: window must be >= 1 sample, got {window}")
        pid, x, y = self._col("person_id"), self._col("x"), self._col("y")
        if len(pid) <= window:
            return self._take_people(np.arange(self.n_people))
        same = pid[window:] == pid[:-window]
        close = same & (np.hypot(x[window:] - x[:-window], y[window:] - y[:-window]) < min_distance)
        owner = np.repeat(np.arange(self.n_people), self._lengths)
        standing = np.zeros(self.n_people, bool)
        standing[owner[:-window][close]] = True
        return self._take_people(np.flatnonzero(~standing))

    def subset(self, n: int, key) -> Trajectories:
        """``n`` people drawn without replacement with the JAX key ``key`` (same key, same people)."""
        import jax

        n = int(n)
        if not 0 <= n <= self.n_people:
            raise SettingsError(f"subset: asked for {n} tracks, {self.name or 'the data'} has {self.n_people}")
        idx = jax.random.choice(key, self.n_people, shape=(n,), replace=False) if n else np.zeros(0, np.int64)
        return self._take_people(np.asarray(idx))

    # -- transforms -------------------------------------------------------------------------------------------------
    def with_velocity_from_positions(self) -> Trajectories:
        """Speed and heading recomputed by forward differences (one-point tracks keep theirs)."""
        f = self._frame
        speed, heading = finite_difference_velocity(f["person_id"].to_numpy(), self._col("t"), self._col("x"),
                                                    self._col("y"))
        keep = np.isnan(speed)
        return self._new(f.assign(speed=np.where(keep, self._col("speed"), speed),
                                  heading=np.where(keep, self._col("heading"), heading)))

    def resample(self, hz: float) -> Trajectories:
        """Every track sampled at ``hz`` [Hz] from its first time to its last.

        Linear interpolation of x, y and speed; heading is unwrapped along the track, interpolated and wrapped
        again. Gaps are interpolated across (call :meth:`split_gaps` first to avoid that). A track already
        sampled at ``hz`` comes back unchanged (up to rounding).
        """
        hz = float(hz)
        if not (math.isfinite(hz) and hz > 0):
            raise SettingsError(f"resample: rate must be a positive number of Hz, got {hz}")
        if self.n_rows == 0:
            return self._new(self._frame)
        t = self._col("t")
        first, last = self._starts, self._starts + self._lengths - 1
        t0, dur = t[first], t[last] - t[first]
        # new samples per track; the slack covers the rounding of large (unix) times, ~1e-7 s at 1e9 s, which at
        # 30 Hz is 4e-6 of a sample: a track sampled at hz must keep its last point
        slack = 1e-6 + 8.0 * np.spacing(np.maximum(np.abs(t[first]), np.abs(t[last]))) * hz
        m = np.floor(dur * hz + slack).astype(np.int64) + 1
        owner = np.repeat(np.arange(self.n_people), self._lengths)
        # lay the tracks end to end on one increasing axis, 1 s apart, so that one np.interp does them all
        base = np.r_[0.0, np.cumsum(dur + 1.0)[:-1]]
        axis = base[owner] + (t - t0[owner])
        new_owner = np.repeat(np.arange(self.n_people), m)
        k = np.arange(len(new_owner)) - np.repeat(np.r_[0, np.cumsum(m)[:-1]], m)
        tau = np.minimum(k / hz, dur[new_owner])
        t_new = t0[new_owner] + tau
        # interpolate at the times reported (t_new - t0 is exact), not at t0 + tau's unrounded value: with unix
        # times (~1e9 s) the two differ by up to 1e-7 s, enough to move a resampled heading by 1e-6 rad
        at = base[new_owner] + (t_new - t0[new_owner])
        out = {"person_id": self._ids[new_owner], "t": t_new}
        for c in ("x", "y", "speed"):
            out[c] = np.interp(at, axis, self._col(c))
        # unwrapping the whole column adds a constant multiple of 2 pi per track, which the final wrap removes
        out["heading"] = wrap_pi(np.interp(at, axis, np.unwrap(self._col("heading"))))
        return self._new(pd.DataFrame(out))

    def split_gaps(self, max_gap_s: float) -> Trajectories:
        """Split every track where consecutive samples are more than ``max_gap_s`` [s] apart.

        The first piece keeps the person's id; later pieces get fresh ids above the largest id, numbered in
        (person_id, t) order. Speeds and headings are kept (call :meth:`with_velocity_from_positions` to recompute
        finite differences that spanned a gap).
        """
        pid, t = self._col("person_id"), self._col("t")
        if len(pid) < 2:
            return self._new(self._frame)
        cut = np.r_[False, (pid[1:] == pid[:-1]) & (np.diff(t) > max_gap_s)]
        if not cut.any():
            return self._new(self._frame)
        fresh = int(self._ids.max()) + 1 + np.cumsum(cut) - 1  # id of the piece starting at each cut row
        new_start = np.where(cut, fresh, -1)
        # carry each piece's id forward to its rows; rows before a person's first cut keep the original id
        piece = np.maximum.accumulate(np.where(cut | np.r_[True, pid[1:] != pid[:-1]], np.arange(len(pid)), 0))
        new_pid = np.where(new_start[piece] >= 0, new_start[piece], pid)
        return self._new(self._frame.assign(person_id=new_pid.astype(np.int64)))

    def padded(self, columns: Sequence[str] = ("t", "x", "y", "speed", "heading")) -> tuple[np.ndarray, np.ndarray]:
        """``(values, lengths)``: values (P, T_max, C) float64, rows past ``lengths[p]`` repeat the last row.

        Memory is P * T_max * C * 8 bytes: filter (e.g. :meth:`min_duration`) before padding a whole dataset.
        """
        columns = list(columns)
        unknown = [c for c in columns if c not in _FLOATS]
        if unknown:
            raise SettingsError(f"padded: unknown column(s) {unknown}; choose from {', '.join(_FLOATS)}")
        vals = self._frame[columns].to_numpy(dtype=np.float64)
        p, tmax = self.n_people, int(self._lengths.max()) if self.n_people else 0
        out = np.empty((p, tmax, len(columns)))
        if p:
            out[:] = vals[self._starts + self._lengths - 1][:, None, :]
            owner = np.repeat(np.arange(p), self._lengths)
            pos = np.arange(len(vals)) - self._starts[owner]
            out[owner, pos] = vals
        return out, self._lengths.copy()

    @staticmethod
    def concat(parts: Sequence[Trajectories], name: str | None = None) -> Trajectories:
        """One object from several with disjoint person ids (SettingsError if an id is in two parts)."""
        parts = list(parts)
        ids = np.concatenate([p._ids for p in parts]) if parts else np.zeros(0, np.int64)
        uniq, counts = np.unique(ids, return_counts=True)
        if (counts > 1).any():
            dup = uniq[counts > 1]
            raise SettingsError(f"Trajectories.concat: person id(s) {', '.join(map(str, dup[:5]))} occur in more "
                                "than one part")
        if name is None:
            name = "+".join(dict.fromkeys(p.name for p in parts if p.name))
        frames = [p._frame for p in parts] or [pd.DataFrame({c: np.zeros(0) for c in COLUMNS}).astype(
            {"person_id": np.int64})]
        return Trajectories(pd.concat(frames, ignore_index=True), name)


def _is_sorted(pid: np.ndarray, t: np.ndarray) -> bool:
    dp = np.diff(pid)
    return bool((dp >= 0).all() and (np.diff(t)[dp == 0] >= 0).all())
