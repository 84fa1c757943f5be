"""Fitting a map to more data than fits in memory: gather once to disk, then fit blocks of whole cells.

Design (``docs/scaling.md``):

1. **Gather pass** (one read of the data). Each source chunk (a file, or ``chunk_rows`` rows of an in-memory
   :class:`~bayes_cliff.data.trajectories.Trajectories`) is gathered into cells on the global grid
   (origin + (i, j)·resolution) and written to a scratch folder as a *piece*: its cell memberships
   (cell key, θ, ρ: 16 bytes each) sorted by cell key. Per cell the pass keeps only counts (moving samples,
   all samples), reduced over pieces: memory ∝ cells.
2. **Plan**. Cells with at least ``min_count`` moving samples are kept (as :func:`~.cells.gather_cells` does on
   the whole data); in key order they are cut into *blocks* of whole cells holding at most ``block_obs``
   memberships (a larger cell is a block of its own). The plan depends only on the per-cell counts, never on
   how the data were chunked or how many workers there are.
3. **Fit pass**. A block reads its cells' memberships from every piece (a key range: one ``searchsorted`` and
   one slice of a memory map per piece), sorts each cell's observations canonically (by θ, then ρ), runs the
   in-memory EM (:func:`~.em.fit_em`) on it with the key ``fold_in(key, block)`` and takes the E-step
   statistics of its cells under the fitted mixtures (:func:`cell_stats`, for online updates). Blocks are
   independent: they run one after another here, or on Dask workers (:mod:`.distributed`).

Memory is bounded by the largest block plus per-cell arrays, not by the rows; time is one read of the data, one
write and one read of the memberships, and the same EM work as the in-memory fit. The result is a deterministic
function of the data's per-cell multisets of observations, ``block_obs`` and the key: the chunking, the file
order and the number of workers do not change it. It differs from the in-memory :func:`bayes_cliff.fit` only in
the order of the observations inside a cell (canonical here, gathering order there), which changes the
k-means++ subsample EM starts from; given the same start, the two agree to float32 round-off.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from collections.abc import Callable, Iterable
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bayes_cliff.angles import TWO_PI
from bayes_cliff.arrays import to_device
from bayes_cliff.errors import SettingsError
from bayes_cliff.maps import cells as cells_mod
from bayes_cliff.maps.cells import RaggedCells, pack_rows, row_buckets
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.em import EMParams, empty_fit, fit_em
from bayes_cliff.maps.mapstats import MapStats, OnlineMap
from bayes_cliff.maps.select import _stats_bucket, fit_selected

#: grid indices are stored as (i + OFFSET) << 31 | (j + OFFSET) in one int64 key
_OFFSET = 2**30
#: default most cell memberships per block (16 bytes each in the scratch files; ~0.1 GB of EM working memory)
BLOCK_OBS = 2**21
#: default rows of in-memory observations gathered at once
CHUNK_ROWS = 500_000


class Members(NamedTuple):
    """Cell memberships of one chunk sorted by cell key, and per-cell counts of that chunk."""

    keys: np.ndarray  # (M,) int64
    values: np.ndarray  # (M, 2) float32 (θ [rad, 0..2π), ρ [m/s])
    cell_keys: np.ndarray  # (U,) int64, sorted, every cell with >= 1 sample within the radius
    moving: np.ndarray  # (U,) int64 moving samples
    samples: np.ndarray  # (U,) int64 all samples


class Plan(NamedTuple):
    """The kept cells (key order) with their global counts, and the blocks (lists of cell positions)."""

    keys: np.ndarray
    moving: np.ndarray
    samples: np.ndarray
    blocks: list[np.ndarray]


def encode(i, j) -> np.ndarray:
    """int64 cell keys of grid indices (i, j), ordered like (i, j) lexicographically."""
    i, j = np.asarray(i, np.int64), np.asarray(j, np.int64)
    if i.size and (np.abs(i).max() >= _OFFSET or np.abs(j).max() >= _OFFSET):
        raise SettingsError("grid indices beyond ±2^30 cells from the origin (an outlying position?)")
    return ((i + _OFFSET) << 31) | (j + _OFFSET)


def decode(keys) -> tuple[np.ndarray, np.ndarray]:
    keys = np.asarray(keys, np.int64)
    return (keys >> 31) - _OFFSET, (keys & (2**31 - 1)) - _OFFSET


def centres_of(keys, grid) -> np.ndarray:
    """(C, 2) cell centres [m], computed as :func:`~.cells.gather_cells` does (same float64 values)."""
    i, j = decode(keys)
    return np.stack([grid.origin_x + i * float(grid.resolution), grid.origin_y + j * float(grid.resolution)], -1)


def _radius(grid) -> float:
    return float(grid.resolution if grid.radius is None else grid.radius)


def gather_members(obs: dict, grid, *, max_pairs: int = 4_000_000) -> Members:
    """Gather flat observations (``x``, ``y`` [m], ``heading`` [rad], ``speed`` [m/s]) into cells of ``grid``
    (:class:`~bayes_cliff.maps.fit.GridSettings`), keeping every cell (the ``min_count`` rule is applied to the
    totals later). Rows are cleaned and velocities wrapped exactly as :func:`~.cells.gather_cells` does."""
    res, radius = float(grid.resolution), _radius(grid)
    empty = Members(np.zeros(0, np.int64), np.zeros((0, 2), np.float32), np.zeros(0, np.int64),
                    np.zeros(0, np.int64), np.zeros(0, np.int64))
    x, y, theta, rho = cells_mod.clean_observations(obs["x"], obs["y"], obs["heading"], obs["speed"],
                                                    source="observations")
    if len(x) == 0:
        return empty
    m = int(math.floor(radius / res + 0.5))
    cells_mod._check_grid(x, y, res, radius, m, 50)
    origin = (float(grid.origin_x), float(grid.origin_y))
    b = cells_mod._bin_observations(x, y, res, origin, m)
    stencil = cells_mod._stencil(m, b.ny, res, radius)
    chunk = max(1, max_pairs // len(stencil))
    candidates = np.unique(np.concatenate([np.unique((b.bins[lo: lo + chunk, None] + stencil[None, :]).reshape(-1))
                                           for lo in range(0, len(b.bins), chunk)]))
    moving = rho >= grid.min_speed
    cand, n_all, n_mov, sample = cells_mod._gather(x, y, moving, b, stencil, candidates, resolution=res,
                                                   radius=radius, origin=origin, min_count=0, max_pairs=max_pairs)
    ci, cj = np.divmod(cand, b.ny)
    keys_of_cell = encode(ci + b.i0, cj + b.j0)  # candidates are sorted bin keys, so these are sorted too
    values = np.stack([theta[sample], rho[sample]], -1).astype(np.float32)
    values[:, 0] = np.where(values[:, 0] >= np.float32(TWO_PI), np.float32(0.0), values[:, 0])
    keys = np.repeat(keys_of_cell, n_mov)
    seen = n_all > 0
    return Members(keys, values, keys_of_cell[seen], n_mov[seen].astype(np.int64), n_all[seen].astype(np.int64))


def merge_counts(a: tuple, b: tuple) -> tuple:
    """Sum two (cell keys, moving, samples) count tables (keys sorted, unique)."""
    keys = np.concatenate([a[0], b[0]])
    uniq, inv = np.unique(keys, return_inverse=True)
    moving = np.bincount(inv, np.concatenate([a[1], b[1]]), len(uniq)).astype(np.int64)
    samples = np.bincount(inv, np.concatenate([a[2], b[2]]), len(uniq)).astype(np.int64)
    return uniq, moving, samples


def _empty_counts() -> tuple:
    return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)


# ------------------------------------------------------------------------------------------------ pass 1
def chunk_tasks(source, format: str | None, chunk_rows: int) -> list[tuple]:
    """The gather tasks of a source: ``("file", path, format)`` per file of a path / glob / list of paths, or
    ``("rows", obs)`` per ``chunk_rows`` rows of a Trajectories / dict of flat observations."""
    from bayes_cliff.data.readers import expand

    if chunk_rows < 1:
        raise SettingsError(f"chunk_rows must be >= 1 (got {chunk_rows})")
    if isinstance(source, (str, os.PathLike)) or (isinstance(source, (list, tuple)) and source
                                                  and isinstance(source[0], (str, os.PathLike))):
        if format is None:
            raise SettingsError("streaming from files needs format= (one of bayes_cliff.data.readers.FORMATS)")
        paths = [p for s in ([source] if isinstance(source, (str, os.PathLike)) else source) for p in expand(s)]
        return [("file", str(p), format, chunk_rows) for p in paths]
    obs = source.observations() if hasattr(source, "observations") else source
    n = len(obs["x"])
    return [("rows", {c: np.asarray(obs[c])[lo: lo + chunk_rows] for c in ("x", "y", "heading", "speed")})
            for lo in range(0, max(n, 1), chunk_rows)]


def spill(task: tuple, grid, scratch: str, index: int) -> tuple[str, tuple]:
    """Run one gather task: write its piece ``scratch/piece-<index>`` (keys.npy, values.npy); return (piece
    folder, count table)."""
    if task[0] == "file":
        from bayes_cliff.data.readers import read

        obs = read(task[1], task[2]).observations()
        step = task[3]
    else:
        obs, step = task[1], max(len(task[1]["x"]), 1)
    n = len(obs["x"])
    parts = [gather_members({c: obs[c][lo: lo + step] for c in obs}, grid) for lo in range(0, max(n, 1), step)]
    keys = np.concatenate([p.keys for p in parts])
    values = np.concatenate([p.values for p in parts])
    order = np.argsort(keys, kind="stable")
    counts = _empty_counts()
    for p in parts:
        counts = merge_counts(counts, (p.cell_keys, p.moving, p.samples))
    folder = Path(scratch) / f"piece-{index:06d}"
    folder.mkdir(parents=True, exist_ok=True)
    np.save(folder / "keys.npy", keys[order])
    np.save(folder / "values.npy", values[order])
    return str(folder), counts


def make_plan(counts: tuple, min_count: int, block_obs: int) -> Plan:
    """Keep cells with >= ``min_count`` moving samples; cut them (key order) into blocks of <= ``block_obs``."""
    keys, moving, samples = counts
    keep = moving >= min_count
    keys, moving, samples = keys[keep], moving[keep], samples[keep]
    blocks = row_buckets(moving, max(1, int(block_obs))) if len(keys) else []
    return Plan(keys, moving, samples, blocks)


# ------------------------------------------------------------------------------------------------ pass 2
def read_block(pieces: Iterable[str], keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Memberships of the cells ``keys`` (sorted) from every piece: (values (M, 2), cell position (M,)),
    each cell's observations in canonical order (θ, then ρ)."""
    lo, hi = int(keys[0]), int(keys[-1])
    vals, where = [], []
    for folder in pieces:
        pk = np.load(Path(folder) / "keys.npy", mmap_mode="r")
        a, b = np.searchsorted(pk, [lo, hi + 1])
        if b <= a:
            continue
        k = np.asarray(pk[a:b])
        pos = np.searchsorted(keys, k)
        hit = (pos < len(keys)) & (keys[np.minimum(pos, len(keys) - 1)] == k)
        v = np.load(Path(folder) / "values.npy", mmap_mode="r")[a:b]
        vals.append(np.asarray(v)[hit])
        where.append(pos[hit])
    values = np.concatenate(vals) if vals else np.zeros((0, 2), np.float32)
    cell = np.concatenate(where) if where else np.zeros(0, np.int64)
    order = np.lexsort((values[:, 1], values[:, 0], cell))
    return values[order], cell[order]


def block_cells(values, cell, keys, moving, samples, obs_ratio, grid) -> RaggedCells:
    counts = np.bincount(cell, minlength=len(keys)).astype(np.int64)
    if not np.array_equal(counts, moving):
        raise RuntimeError("scratch pieces do not hold the counted memberships (was the scratch folder changed?)")
    return RaggedCells(
        centres=centres_of(keys, grid), values=values, offsets=np.r_[0, np.cumsum(counts)].astype(np.int64),
        counts=counts, observation_ratio=obs_ratio.astype(np.float32),
        motion_ratio=(moving / samples).astype(np.float32), resolution=float(grid.resolution), radius=_radius(grid),
    )


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


def _pad_rows(a, n):
    return np.concatenate([a, np.zeros((n - len(a),) + a.shape[1:], a.dtype)])


def cell_stats(cells: RaggedCells, cmap: CliffMap, *, windings: int = 1, row_length: int = 64,
               bucket_rows: int = 512) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """E-step statistics (n, s1, s2) of each cell's observations under the map's mixture at the same position
    (float64 sums of float32 E-steps over fixed-shape buckets of ``bucket_rows`` rows, a cell's rows possibly
    spread over several; memory ∝ a bucket). Each bucket passes only its own cells' mixtures, padded to
    ``bucket_rows`` cells: the one compiled program of :func:`~.select.cell_stats` (the BIC choice's E-step), so a
    process that has fitted a map has it already."""
    c, k = cmap.n_locations, cmap.n_components
    par = [np.asarray(cmap.weights, np.float32), np.asarray(cmap.means, np.float32),
           np.asarray(cmap.covs, np.float32), np.asarray(cmap.mask, bool)]
    dummy = [np.full((bucket_rows, k), 1.0 / k, np.float32), np.zeros((bucket_rows, k, 2), np.float32),
             np.broadcast_to(np.eye(2, dtype=np.float32), (bucket_rows, k, 2, 2)), np.ones((bucket_rows, k), bool)]
    n, s1, s2 = np.zeros((c, k)), np.zeros((c, k, 2)), np.zeros((c, k, 2, 2))
    packed = pack_rows(cells, row_length)
    padr = partial(_pad_rows, n=bucket_rows)
    for lo in range(0, len(packed.row_cell), bucket_rows):
        sl = slice(lo, lo + bucket_rows)
        here, local = np.unique(packed.row_cell[sl], return_inverse=True)  # the bucket's cells, numbered 0..
        params = EMParams(*(np.concatenate([a[here], d[len(here):]]) for a, d in zip(par, dummy, strict=True)))
        out = _stats_bucket(padr(packed.values[sl]), padr(packed.mask[sl]), padr(local.astype(np.int32)), params,
                            n_cells=bucket_rows, windings=int(windings))
        n[here] += np.asarray(out.n, np.float64)[: len(here)]
        s1[here] += np.asarray(out.s1, np.float64)[: len(here)]
        s2[here] += np.asarray(out.s2, np.float64)[: len(here)]
    return n, s1, s2


def match_locations(cmap: CliffMap, centres: np.ndarray) -> np.ndarray:
    """Positions in ``centres`` of the map's locations (EM may drop a cell whose fit was not finite)."""
    if cmap.n_locations == len(centres):
        return np.arange(len(centres))
    have = {tuple(cc): i for i, cc in enumerate(np.asarray(centres, np.float32).astype(np.float64).round(6).tolist())}
    return np.asarray([have[tuple(cc)] for cc in np.asarray(cmap.centres, np.float64).round(6).tolist()], np.int64)


def with_stats(cells: RaggedCells, cmap: CliffMap, fit_settings, origin=(0.0, 0.0), samples=None) -> OnlineMap:
    """The map and the E-step statistics of the cells' data under it (an :class:`OnlineMap`).

    ``samples``: all samples (moving or not) per cell; default from the counts and motion ratios.
    """
    if samples is None:
        samples = np.round(cells.counts / np.maximum(np.asarray(cells.motion_ratio, np.float64), 1e-30))
    keep = match_locations(cmap, cells.centres)
    kept = cells.take(keep) if len(keep) != cells.n_cells else cells
    n, s1, s2 = cell_stats(kept, cmap, windings=fit_settings.windings, row_length=fit_settings.row_length)
    stats = MapStats(n=n, s1=s1, s2=s2, count=kept.counts.astype(np.float64),
                     samples=np.asarray(samples, np.float64)[keep], origin=(float(origin[0]), float(origin[1])))
    return OnlineMap(cmap, keep_small(stats, kept, int(getattr(fit_settings, "keep_samples", 0))))


def keep_small(stats: MapStats, cells: RaggedCells, cap: int) -> MapStats:
    """``stats`` (of ``cells``, same order) with the moving samples of the cells that have at most ``cap`` of them
    (:class:`~.mapstats.MapStats` ``kept``); the other cells keep none."""
    small = np.asarray(cells.counts) <= cap if cap > 0 else np.zeros(cells.n_cells, bool)
    idx = np.flatnonzero(small)
    sub = cells.take(idx)
    return stats.with_kept().put_kept(idx, sub.values, sub.counts)


def fit_cells(cells: RaggedCells, samples: np.ndarray, priors, fit_settings, key, *, progress: bool = False,
              origin=(0.0, 0.0), first_windings: int | None = 1, min_bucket_rows: int = 128) -> OnlineMap:
    """EM on in-memory cells (the ``[fit]`` settings: :func:`~.em.fit_em`, or with ``select = "bic"`` the
    per-cell choice of :func:`~.select.fit_selected`, as :func:`bayes_cliff.fit`) and the statistics of their data.
    ``first_windings``: of the BIC selection's first pass (:func:`~.select.fit_selected`); ``min_bucket_rows``: the
    smallest row bucket for little data (:func:`~.em.fit_em`)."""
    f = fit_settings
    em_fit = fit_em
    if getattr(f, "select", "fixed") == "bic":  # as bc.fit: K_max slots, then BIC per cell (maps/select.py)
        em_fit = partial(fit_selected, first_windings=first_windings)
        priors = dataclasses.replace(priors, n_components=int(f.max_components))
    cmap = em_fit(cells, priors, key, max_iter=f.max_iter, tol=f.tol, windings=f.windings, row_length=f.row_length,
                  bucket_slots=f.bucket_slots, init_size=f.init_size, lloyd_iters=f.lloyd_iters,
                  round_steps=f.round_steps, progress=progress, min_bucket_rows=min_bucket_rows)
    return with_stats(cells, cmap, f, origin, samples)


def fit_block(pieces: list[str], plan_part: tuple, grid, priors, fit_settings, key_data, block: int) -> OnlineMap:
    """Read and fit one block (a task: plain arguments, so it can run on a Dask worker)."""
    keys, moving, samples, obs_ratio = plan_part
    values, cell = read_block(pieces, keys)
    cells = block_cells(values, cell, keys, moving, samples, obs_ratio, grid)
    key = jax.random.fold_in(jax.random.wrap_key_data(jnp.asarray(key_data, jnp.uint32)), block)
    return fit_cells(cells, samples, priors, fit_settings, key, origin=(grid.origin_x, grid.origin_y))


def concat_online(parts: list[OnlineMap]) -> OnlineMap:
    """One map from the maps of disjoint blocks (in block order)."""
    maps = [p.map for p in parts]
    first = maps[0]
    cat = lambda f: to_device(np.concatenate([np.asarray(getattr(m, f)) for m in maps]))  # noqa: E731
    cmap = dataclasses.replace(first, **{f: cat(f) for f in ("centres", "weights", "means", "covs", "mask",
                                                            "observation_ratio", "motion_ratio", "counts")})
    return OnlineMap(cmap, MapStats.concat([p.stats for p in parts]))


# ------------------------------------------------------------------------------------------------ driver
Mapper = Callable[[Callable, list[tuple], str], Iterable[tuple[int, Any]]]


def serial_map(fn: Callable, args: list[tuple], desc: str, progress: bool = True):
    """Run ``fn(*a)`` for each ``a`` in order, yielding ``(index, result)`` (the single-process mapper)."""
    from tqdm.auto import tqdm

    for i, a in enumerate(tqdm(args, desc=desc, disable=not progress)):
        yield i, fn(*a)


def fit_stream(source, format: str | None = None, *, resolution: float | None = None, radius: float | None = None,
               key: jax.Array | None = None, priors=None, config=None, chunk_rows: int = CHUNK_ROWS,
               block_obs: int = BLOCK_OBS, scratch: str | os.PathLike | None = None, progress: bool = True,
               mapper: Mapper | None = None) -> OnlineMap:
    """Fit a CLiFF map (EM) to files or in-memory observations with memory bounded by ``block_obs``.

    :param source: a path or quoted glob (read file by file with ``format``), a list of paths, or a
        Trajectories / dict of flat observations (gathered ``chunk_rows`` rows at a time).
    :param chunk_rows: rows gathered at once (bounds the gathering memory).
    :param block_obs: most cell memberships per fitted block (bounds the EM memory; a larger cell is one block).
    :param scratch: folder for the memberships (16 bytes each; deleted afterwards); default a temporary folder.
        A Dask cluster needs one that every worker sees.
    :param mapper: how tasks run (default one after another here; :mod:`.distributed` gives Dask's).
    :returns: an :class:`~bayes_cliff.maps.mapstats.OnlineMap` (``.map`` is the CliffMap).
    """
    from bayes_cliff.maps.fit import resolve

    if key is None:
        raise SettingsError("fit needs a jax.random key (key=jax.random.key(seed))")
    grid, priors, fset, _ = resolve(config, resolution, radius, priors, "em")
    if block_obs < 1:
        raise SettingsError(f"block_obs must be >= 1 (got {block_obs})")
    mapper = mapper or partial(serial_map, progress=progress)
    em_key, _ = jax.random.split(key)
    key_data = np.asarray(jax.random.key_data(em_key))
    tasks = chunk_tasks(source, format, chunk_rows)
    with tempfile.TemporaryDirectory(prefix="bayes-cliff-stream-", dir=scratch) as tmp:
        pieces, counts = [None] * len(tasks), _empty_counts()
        for i, (folder, cnt) in mapper(spill, [(t, grid, tmp, i) for i, t in enumerate(tasks)], "gather"):
            pieces[i] = folder
            counts = merge_counts(counts, cnt)
        plan = make_plan(counts, grid.min_count, block_obs)
        if len(plan.keys) == 0:
            cells = cells_mod.empty_cells(grid.resolution, _radius(grid))
            cmap = empty_fit(cells, priors, fset.max_iter, False, "EM")
            return OnlineMap(cmap, empty_stats(cmap.n_components, grid))
        ratio = plan.moving / plan.moving.max()
        args = [(pieces, (plan.keys[b], plan.moving[b], plan.samples[b], ratio[b]), grid, priors, fset, key_data, i)
                for i, b in enumerate(plan.blocks)]
        parts = [None] * len(args)
        for i, part in mapper(fit_block, args, "EM blocks"):
            parts[i] = part
    return concat_online(parts)


def empty_stats(k: int, grid) -> MapStats:
    return MapStats(np.zeros((0, k)), np.zeros((0, k, 2)), np.zeros((0, k, 2, 2)), np.zeros(0), np.zeros(0),
                    origin=(float(grid.origin_x), float(grid.origin_y)))
