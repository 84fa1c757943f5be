"""Gathering velocity observations into the cells of a regular grid, and bucketing cells for batched fits.

A cell is a grid point (centres at ``origin + (i, j)·resolution`` [m]) that gathers every observation within
``radius`` [m] of it (default ``radius = resolution``, so neighbouring cells overlap). Gathering is vectorised:
observations are binned to their nearest grid point, then each candidate cell looks up the bins of its
``(2m+1)²`` stencil (``m = floor(radius/resolution + 1/2)``) in the sorted bin table; no loop over observations.

Rules (each drop is counted in a :class:`~bayes_cliff.errors.DataWarning`):

* rows with a non-finite x, y, speed or heading, a negative speed, or a heading outside [-π, 2π) rad (likely
  degrees) are dropped before gathering;
* samples with ``speed < min_speed`` [m/s] do not move: they are not fitted but count in the motion ratio;
* a cell keeps its observations only if it has at least ``min_count`` moving samples (otherwise it is left out);
* ``observation_ratio = count / max(count)`` over kept cells; ``motion_ratio = moving / all`` samples of the cell.

Two layouts: :class:`RaggedCells` (flat observations + offsets; memory ∝ observations) and
:class:`CellObservations` (padded ``(C, N_max)``, the layout of the NumPyro model). Bucketing helpers keep the
padding cheap: :func:`size_buckets` (cells grouped by the power of two of their size) and :func:`pack_rows` /
:func:`row_buckets` (cells cut into fixed-length rows, rows grouped into fixed-shape buckets, as EM uses).
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import jax
import numpy as np

from bayes_cliff.angles import TWO_PI, wrap_positive
from bayes_cliff.errors import DataWarning, SettingsError

#: default fewest moving samples for a cell to be fitted
MIN_COUNT = 5
#: default speed [m/s] below which a sample counts as not moving
MIN_SPEED = 0.05


class CellObservations(NamedTuple):
    """Padded per-cell observations (the NumPyro model's layout).

    Attributes:
        centres: (C, 2) cell centres [m] (float64).
        values: (C, N_max, 2) float32 (θ [rad, 0..2π), ρ [m/s]); padding is 0.
        mask: (C, N_max) bool, real observations.
        counts: (C,) int, moving observations gathered by each cell.
        observation_ratio: (C,) counts / max counts.
        motion_ratio: (C,) moving / all samples within the radius.
        resolution: grid spacing [m].
        radius: gathering radius [m].
    """

    centres: np.ndarray
    values: np.ndarray
    mask: np.ndarray
    counts: np.ndarray
    observation_ratio: np.ndarray
    motion_ratio: np.ndarray
    resolution: float = 1.0
    radius: float = 1.0

    @property
    def n_cells(self) -> int:
        return int(self.centres.shape[0])

    def ragged(self) -> RaggedCells:
        """The same cells as flat observations + offsets."""
        counts = np.asarray(self.mask).sum(1)
        return RaggedCells(
            centres=np.asarray(self.centres, np.float64),
            values=np.asarray(self.values, np.float32)[np.asarray(self.mask, bool)],
            offsets=np.r_[0, np.cumsum(counts)].astype(np.int64),
            counts=counts.astype(np.int64),
            observation_ratio=np.asarray(self.observation_ratio, np.float32),
            motion_ratio=np.asarray(self.motion_ratio, np.float32),
            resolution=float(self.resolution),
            radius=float(self.radius),
        )


class RaggedCells(NamedTuple):
    """Per-cell observations stored flat: cell ``c`` owns ``values[offsets[c]:offsets[c + 1]]``.

    Same fields as :class:`CellObservations`, with ``values`` (M, 2) float32 and ``offsets`` (C + 1,) int64, and
    ``people``: (C,) int64, distinct people among each cell's moving observations (``None`` where the gathering
    had no person ids; EM does not use it, the Laplace posterior counts evidence by it).
    """

    centres: np.ndarray
    values: np.ndarray
    offsets: np.ndarray
    counts: np.ndarray
    observation_ratio: np.ndarray
    motion_ratio: np.ndarray
    resolution: float = 1.0
    radius: float = 1.0
    people: np.ndarray | None = None

    @property
    def n_cells(self) -> int:
        return int(self.centres.shape[0])

    def ragged(self) -> RaggedCells:
        return self

    def cell(self, i: int) -> np.ndarray:
        """(n_i, 2) observations of cell ``i``."""
        return self.values[self.offsets[i] : self.offsets[i + 1]]

    def take(self, index) -> RaggedCells:
        """The cells at ``index`` (in that order); ratios are kept as they are."""
        index = np.asarray(index, np.int64).reshape(-1)
        counts = self.counts[index]
        starts = self.offsets[index]
        flat = _ranges(starts, counts)
        return self._replace(
            centres=self.centres[index],
            values=self.values[flat],
            offsets=np.r_[0, np.cumsum(counts)].astype(np.int64),
            counts=counts,
            observation_ratio=self.observation_ratio[index],
            motion_ratio=self.motion_ratio[index],
            people=None if self.people is None else np.asarray(self.people)[index],
        )

    def padded(self, n_max: int | None = None) -> CellObservations:
        """The padded layout, ``N_max = max(counts)`` (or ``n_max``, at least that)."""
        c = self.n_cells
        width = int(self.counts.max(initial=0)) if n_max is None else max(int(n_max), int(self.counts.max(initial=0)))
        values = np.zeros((c, width, 2), np.float32)
        mask = np.zeros((c, width), bool)
        cell = np.repeat(np.arange(c), self.counts)
        pos = np.arange(len(self.values)) - np.repeat(self.offsets[:-1], self.counts)
        values[cell, pos] = self.values
        mask[cell, pos] = True
        return CellObservations(
            centres=self.centres,
            values=values,
            mask=mask,
            counts=self.counts,
            observation_ratio=self.observation_ratio,
            motion_ratio=self.motion_ratio,
            resolution=self.resolution,
            radius=self.radius,
        )


def numpy_rng(key) -> np.random.Generator:
    """A NumPy generator seeded by a ``jax.random`` key (typed or legacy uint32): same key, same stream."""
    if jax.dtypes.issubdtype(getattr(key, "dtype", None), jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.random.default_rng(np.asarray(key, np.uint32).ravel().tolist())


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, s + n)`` for each (s, n), vectorised."""
    lengths = np.asarray(lengths, np.int64)
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    run_start = np.repeat(np.cumsum(lengths) - lengths, lengths)
    return np.repeat(np.asarray(starts, np.int64), lengths) + (np.arange(total) - run_start)


def empty_cells(resolution: float = 1.0, radius: float | None = None) -> RaggedCells:
    """A set of zero cells."""
    return RaggedCells(
        centres=np.zeros((0, 2)),
        values=np.zeros((0, 2), np.float32),
        offsets=np.zeros(1, np.int64),
        counts=np.zeros(0, np.int64),
        observation_ratio=np.zeros(0, np.float32),
        motion_ratio=np.zeros(0, np.float32),
        resolution=float(resolution),
        radius=float(radius if radius is not None else resolution),
    )


def clean_observations(x, y, heading, speed, *, source: str = "observations", return_keep: bool = False):
    """Drop unusable rows (counted :class:`DataWarning`); return float64 (x, y, θ in [0, 2π), ρ) (and, with
    ``return_keep``, the (N,) bool mask of the rows kept)."""
    x, y, heading, speed = (np.asarray(v, np.float64).reshape(-1) for v in (x, y, heading, speed))
    if not (len(x) == len(y) == len(heading) == len(speed)):
        raise SettingsError("x, y, heading and speed must have the same length")
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(heading) & np.isfinite(speed)
    negative = finite & (speed < 0)
    with np.errstate(invalid="ignore"):
        out_of_range = finite & ~negative & ((heading < -np.pi) | (heading >= TWO_PI))
    for n, what in (
        ((~finite).sum(), "with a non-finite x, y, speed or heading"),
        (negative.sum(), "with a negative speed"),
        (out_of_range.sum(), "with a heading outside [-pi, 2pi) rad (degrees?)"),
    ):
        if n:
            warnings.warn(f"{source}: dropped {int(n)} of {len(x)} observation(s) {what}", DataWarning, stacklevel=3)
    keep = finite & ~negative & ~out_of_range
    theta = wrap_positive(heading[keep])
    theta = np.where(theta >= TWO_PI, 0.0, theta)
    return (x[keep], y[keep], theta, speed[keep]) + ((keep,) if return_keep else ())


def as_ragged(cells, who: str = "this fit") -> RaggedCells:
    """The :class:`RaggedCells` view of :class:`CellObservations` / :class:`RaggedCells`; ``who`` names the caller
    in the :class:`~bayes_cliff.errors.SettingsError` for anything else."""
    if isinstance(cells, (RaggedCells, CellObservations)):
        return cells.ragged()
    raise SettingsError(f"{who} needs CellObservations or RaggedCells, got {type(cells).__name__}")


class _Bins(NamedTuple):
    """Observations binned to their nearest grid point: bin key (i − i0)·ny + (j − j0), sorted."""

    order: np.ndarray  # observations sorted by key
    bins: np.ndarray  # the distinct keys
    starts: np.ndarray  # first position of each bin in ``order``
    counts: np.ndarray  # observations per bin
    i0: int
    j0: int
    ny: int


def _bin_observations(x, y, resolution: float, origin: tuple[float, float], m: int) -> _Bins:
    """Bin observations to their nearest grid point, with a margin of ``m`` bins on every side."""
    ox, oy = origin
    bi = np.floor((x - ox) / resolution + 0.5).astype(np.int64)
    bj = np.floor((y - oy) / resolution + 0.5).astype(np.int64)
    i0, j0 = bi.min() - m, bj.min() - m
    ny = int(bj.max() - j0 + m + 1)
    key = (bi - i0) * ny + (bj - j0)
    order = np.argsort(key, kind="stable")
    bins, starts, counts = np.unique(key[order], return_index=True, return_counts=True)
    return _Bins(order, bins, starts, counts, int(i0), int(j0), ny)


def _stencil(m: int, ny: int, resolution: float, radius: float) -> np.ndarray:
    """Key offsets of the (2m+1)² stencil bins that can hold a point within ``radius`` of the centre bin's centre."""
    offs = np.arange(-m, m + 1)
    di, dj = np.meshgrid(offs, offs, indexing="ij")
    near = (np.maximum(np.abs(di) - 0.5, 0) ** 2 + np.maximum(np.abs(dj) - 0.5, 0) ** 2) * resolution**2 <= radius**2
    return (di[near] * ny + dj[near]).astype(np.int64)


def _gather(x, y, moving_sample, b: _Bins, stencil, candidates, *, resolution, radius, origin, min_count, max_pairs):
    """Members of each candidate cell with at least ``min_count`` moving samples within ``radius``.

    Returns (cell keys, samples of each, moving samples of each, moving sample indices grouped by cell).
    """
    ox, oy = origin
    r2 = radius**2 * (1 + 1e-9)
    members = []
    per_cell = max(1, int(b.counts.mean() * len(stencil)))
    step = max(1, max_pairs // per_cell)
    for lo in range(0, len(candidates), step):
        cand = candidates[lo : lo + step]
        nb = (cand[:, None] + stencil[None, :]).reshape(-1)
        pos = np.searchsorted(b.bins, nb).clip(0, len(b.bins) - 1)
        hit = b.bins[pos] == nb
        cell_of_pair = np.repeat(np.arange(len(cand)), len(stencil))[hit]
        pos = pos[hit]
        lengths = b.counts[pos]
        sample = b.order[_ranges(b.starts[pos], lengths)]
        cell = np.repeat(cell_of_pair, lengths)
        ci, cj = np.divmod(cand, b.ny)
        cx = ox + (ci + b.i0) * resolution
        cy = oy + (cj + b.j0) * resolution
        inside = (x[sample] - cx[cell]) ** 2 + (y[sample] - cy[cell]) ** 2 <= r2
        cell, sample = cell[inside], sample[inside]
        n_all = np.bincount(cell, minlength=len(cand))
        mov = moving_sample[sample]
        n_mov = np.bincount(cell[mov], minlength=len(cand))
        keep_cell = n_mov >= min_count
        sel = mov & keep_cell[cell]
        # `cell` is sorted (pairs are generated cell by cell), so members stay grouped by cell
        members.append((cand[keep_cell], n_all[keep_cell], n_mov[keep_cell], sample[sel]))
    return tuple(np.concatenate([mm[i] for mm in members]) for i in range(4))


def _check_grid(x, y, resolution: float, radius: float, m: int, max_radius_steps: int) -> None:
    if radius / resolution > max_radius_steps:
        raise SettingsError(f"radius {radius:g} m is {radius / resolution:.3g} grid steps of {resolution:g} m; at most "
                            f"{max_radius_steps} (use a coarser resolution or a smaller radius)")
    span = max(float(np.ptp(x)), float(np.ptp(y))) / resolution + 2 * m + 2
    if span**2 >= 2.0**62:  # bin keys (i * ny + j) must fit in int64
        raise SettingsError(f"a {resolution:g} m grid over x {x.min():.6g} .. {x.max():.6g} m, y {y.min():.6g} .. "
                            f"{y.max():.6g} m has too many cells (an outlying position? or use a coarser resolution)")


def gather_cells(
    x,
    y,
    heading,
    speed,
    *,
    resolution: float,
    radius: float | None = None,
    min_count: int = MIN_COUNT,
    min_speed: float = MIN_SPEED,
    origin: tuple[float, float] = (0.0, 0.0),
    max_pairs: int = 4_000_000,
    max_radius_steps: int = 50,
    person=None,
) -> RaggedCells:
    """Gather observations into grid cells (flat layout). See the module docstring for the rules.

    :param x, y: positions [m]; ``heading`` [rad], ``speed`` [m/s]; 1-D arrays of equal length.
    :param resolution: grid spacing [m]; ``radius`` [m] defaults to it.
    :param origin: a grid point [m]; centres are ``origin + (i, j)·resolution``.
    :param max_pairs: bounds the temporary (cell, candidate sample) pairs held at once (memory).
    :param max_radius_steps: largest ``radius / resolution`` accepted (the stencil of (2·radius/resolution + 1)²
        bins is held in memory).
    :param person: optional (N,) person id of each row: the cells then count their distinct people
        (``RaggedCells.people``); the observations gathered do not depend on it.
    """
    resolution = float(resolution)
    radius = resolution if radius is None else float(radius)
    if not resolution > 0 or not radius > 0:
        raise SettingsError(f"resolution and radius must be > 0 m (got {resolution}, {radius})")
    if min_count < 1:
        raise SettingsError(f"min_count must be >= 1 (got {min_count})")
    x, y, theta, rho, kept = clean_observations(x, y, heading, speed, return_keep=True)
    if person is not None:
        person = np.asarray(person).reshape(-1)
        if len(person) != len(kept):
            raise SettingsError(f"person has {len(person)} ids for {len(kept)} observations")
        person = np.unique(person[kept], return_inverse=True)[1].reshape(-1)
    if len(x) == 0:
        return empty_cells(resolution, radius)

    m = int(math.floor(radius / resolution + 0.5))
    _check_grid(x, y, resolution, radius, m, max_radius_steps)
    origin = (float(origin[0]), float(origin[1]))
    b = _bin_observations(x, y, resolution, origin, m)
    stencil = _stencil(m, b.ny, resolution, radius)
    chunk = max(1, max_pairs // len(stencil))  # bins x stencil pairs, a chunk of bins at a time (bounded memory)
    candidates = np.unique(np.concatenate([np.unique((b.bins[lo : lo + chunk, None] + stencil[None, :]).reshape(-1))
                                           for lo in range(0, len(b.bins), chunk)]))
    keys, n_all, counts, sample = _gather(x, y, rho >= min_speed, b, stencil, candidates, resolution=resolution,
                                          radius=radius, origin=origin, min_count=min_count, max_pairs=max_pairs)
    if len(keys) == 0:
        return empty_cells(resolution, radius)
    counts = counts.astype(np.int64)
    ci, cj = np.divmod(keys, b.ny)
    centres = np.stack([origin[0] + (ci + b.i0) * resolution, origin[1] + (cj + b.j0) * resolution], -1)
    values = np.stack([theta[sample], rho[sample]], -1).astype(np.float32)
    values[:, 0] = np.where(values[:, 0] >= np.float32(TWO_PI), np.float32(0.0), values[:, 0])
    people = None if person is None else count_people(counts, person[sample])
    return RaggedCells(
        centres=centres,
        values=values,
        offsets=np.r_[0, np.cumsum(counts)].astype(np.int64),
        counts=counts,
        observation_ratio=(counts / counts.max()).astype(np.float32),
        motion_ratio=(counts / n_all).astype(np.float32),
        resolution=resolution,
        radius=radius,
        people=people,
    )


def count_people(counts, person) -> np.ndarray:
    """(C,) int64 distinct ids per cell, from each cell's ``counts`` (C,) and the flat ids ``person`` (M,) of its
    observations, grouped by cell (the :class:`RaggedCells` layout)."""
    counts = np.asarray(counts, np.int64)
    cell = np.repeat(np.arange(len(counts)), counts)
    person = np.asarray(person).reshape(-1)
    if len(person) != len(cell):
        raise SettingsError(f"count_people: {len(person)} ids for {len(cell)} observations")
    if len(cell) == 0:
        return np.zeros(len(counts), np.int64)
    _, ids = np.unique(person, return_inverse=True)
    pairs = np.unique(cell * np.int64(ids.max() + 1) + ids.reshape(-1))
    return np.bincount(pairs // np.int64(ids.max() + 1), minlength=len(counts)).astype(np.int64)


def grid_observations(
    x,
    y,
    heading,
    speed,
    *,
    resolution: float,
    radius: float | None = None,
    min_count: int = MIN_COUNT,
    min_speed: float = MIN_SPEED,
    origin: tuple[float, float] = (0.0, 0.0),
) -> CellObservations:
    """Gather observations into grid cells, padded layout ``(C, N_max)``; see :func:`gather_cells`.

    For large data prefer :func:`gather_cells` + :func:`size_buckets` (padding to the largest cell costs
    ``C × N_max``).
    """
    return gather_cells(
        x, y, heading, speed, resolution=resolution, radius=radius, min_count=min_count, min_speed=min_speed,
        origin=origin,
    ).padded()


def size_buckets(
    cells: RaggedCells | CellObservations, *, min_size: int = 16
) -> list[tuple[np.ndarray, CellObservations]]:
    """Group cells by the power of two of their size: ``[(cell_index, padded CellObservations), ...]``.

    Each bucket is padded to its own power of two ``N_b >= min_size``, so padding is under 2× the data.
    """
    cells = cells.ragged()
    if cells.n_cells == 0:
        return []
    size = np.maximum(cells.counts, 1)
    level = np.maximum(np.ceil(np.log2(size)).astype(int), int(math.ceil(math.log2(max(min_size, 1)))))
    out = []
    for lv in np.unique(level):
        idx = np.flatnonzero(level == lv)
        out.append((idx, cells.take(idx).padded(n_max=2**int(lv))))
    return out


class PackedRows(NamedTuple):
    """Cells cut into rows of a fixed length (the EM layout).

    Cell ``c`` owns rows ``first_row[c] .. first_row[c] + n_rows[c] - 1``, consecutive.

    Attributes:
        values: (R, L, 2) float32 observations (θ, ρ); padding 0.
        mask: (R, L) bool.
        row_cell: (R,) int32, the cell of each row.
        first_row: (C,) int64; n_rows: (C,) int64.
    """

    values: np.ndarray
    mask: np.ndarray
    row_cell: np.ndarray
    first_row: np.ndarray
    n_rows: np.ndarray


def pack_rows(cells: RaggedCells, row_length: int, key: jax.Array | None = None) -> PackedRows:
    """Cut each cell's observations into rows of ``row_length`` (the last row of a cell is padded).

    With ``key``, each cell's observations are shuffled first (so a cell's first row is a random subsample,
    used to initialise EM); same key, same order.
    """
    cells = cells.ragged()
    counts = cells.counts.astype(np.int64)
    values = cells.values
    if key is not None and len(values):
        u = numpy_rng(key).random(len(values))
        cell_of = np.repeat(np.arange(cells.n_cells), counts)
        values = values[np.lexsort((u, cell_of))]
    n_rows = np.maximum(-(-counts // row_length), 1)
    first_row = np.r_[0, np.cumsum(n_rows)[:-1]].astype(np.int64)
    total_rows = int(n_rows.sum())
    out = np.zeros((total_rows * row_length, 2), np.float32)
    mask = np.zeros(total_rows * row_length, bool)
    pos = _ranges(first_row * row_length, counts)
    out[pos] = values
    mask[pos] = True
    return PackedRows(
        values=out.reshape(total_rows, row_length, 2),
        mask=mask.reshape(total_rows, row_length),
        row_cell=np.repeat(np.arange(cells.n_cells), n_rows).astype(np.int32),
        first_row=first_row,
        n_rows=n_rows,
    )


def row_buckets(n_rows: np.ndarray, rows_per_bucket: int) -> list[np.ndarray]:
    """Split consecutive cells into buckets of at most ``rows_per_bucket`` rows (a cell is never split).

    Returns a list of cell-index arrays. A cell with more rows than ``rows_per_bucket`` gets a bucket of its own.
    """
    buckets, current, used = [], [], 0
    for c, n in enumerate(np.asarray(n_rows, np.int64).tolist()):
        if current and used + n > rows_per_bucket:
            buckets.append(np.asarray(current, np.int64))
            current, used = [], 0
        current.append(c)
        used += n
    if current:
        buckets.append(np.asarray(current, np.int64))
    return buckets
