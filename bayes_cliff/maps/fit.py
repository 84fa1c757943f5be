"""Fitting a CLiFF map to trajectories: gridding + per-cell SWGMM fits (EM = MAP, SVI = posterior).

Held-out scoring of a map is :func:`bayes_cliff.maps.score.score`.

The ``[grid]``, ``[priors]`` and ``[fit]`` tables of a ``models/*.toml`` configure it (defaults below and in
``models/default.toml``); explicit keyword arguments override the configuration.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from bayes_cliff import config as config_mod
from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.maps.cells import MIN_COUNT, MIN_SPEED, RaggedCells, gather_cells
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.em import fit_em
from bayes_cliff.maps.priors import Priors

ENGINES = ("em", "svi", "laplace")


@dataclass(frozen=True)
class GridSettings:
    """``[grid]``: how observations are gathered into cells."""

    resolution: float = 1.0  #: grid spacing [m]
    radius: float | None = None  #: gathering radius [m]; None: = resolution
    min_count: int = MIN_COUNT  #: fewest moving samples for a cell to be fitted
    min_speed: float = MIN_SPEED  #: samples slower than this [m/s] are "not moving" (motion ratio only)
    origin_x: float = 0.0  #: a grid point [m] (centres at origin + (i, j)·resolution)
    origin_y: float = 0.0


@dataclass(frozen=True)
class FitSettings:
    """``[fit]``: the per-cell fit."""

    engine: str = "em"  #: "em" (MAP point map), "laplace" (posterior map, Laplace at EM's MAP) or "svi"
    max_iter: int = 200  #: most EM iterations per cell
    tol: float = 1e-5  #: EM stops when the log posterior changes by less than tol·max(|lp|, n_obs)
    windings: int = 2  #: W, 2π shifts summed on each side of θ's conditional mean given ρ (EM's E-step)
    init_size: int = 256  #: per-cell subsample for the k-means++ initialisation
    lloyd_iters: int = 10  #: Lloyd steps after k-means++
    row_length: int = 64  #: observations per row of the EM layout
    bucket_slots: int = 32768  #: observations per EM bucket (bounds peak memory)
    round_steps: int = 20  #: EM steps per round (unfinished cells are repacked between rounds)
    svi_steps: int = 1000  #: SVI optimisation steps
    svi_draws: int = 100  #: posterior draws kept in an SVI map
    svi_guide: str = "normal"  #: "normal" (mean field) or "lowrank"
    select: str = "bic"  #: components per cell: "bic" (chosen by the data, maps/select.py) or "fixed" (K slots)
    max_components: int = 5  #: with select = "bic": K_max, the slots EM fits before BIC chooses 1..K_max per cell
    covariance: str = "gibbs"  #: engine laplace: "gibbs", "conjugate" or "laplace" draws (maps/laplace.py)
    keep_samples: int = 512  #: cells with at most this many moving samples keep them in the map's statistics, so
    #: that an online update fits them on all their data (maps/mapstats.py, maps/update.py); 0: none kept


@dataclass(frozen=True)
class Settings:
    grid: GridSettings
    priors: Priors
    fit: FitSettings


def settings(config: dict[str, Any] | str | None = None, source: str = "<model>") -> Settings:
    """The ``[grid]``, ``[priors]``, ``[fit]`` settings of a model configuration (dict or TOML path) over the
    defaults."""
    if config is None or isinstance(config, dict):
        cfg = config or {}
    else:
        source = str(config)
        cfg = config_mod.load(config)
    try:
        out = Settings(
            grid=config_mod.section(cfg, "grid", GridSettings(), source),
            priors=config_mod.section(cfg, "priors", Priors(), source),
            fit=config_mod.section(cfg, "fit", FitSettings(), source),
        )
    except TypeError as err:  # pragma: no cover - dataclasses.replace with bad types
        raise SettingsError(f"{source}: {err}") from None
    if out.fit.engine not in ENGINES:
        raise SettingsError(f"{source}: [fit] engine must be one of {', '.join(ENGINES)} (got {out.fit.engine!r})")
    _check_values(out, source)
    return out


def _check_values(s: Settings, source: str) -> None:
    """SettingsError naming the configuration for a value out of range (before any data are read)."""
    g, f = s.grid, s.fit
    problems = []
    if not (g.resolution > 0 and (g.radius is None or g.radius > 0)):
        problems.append(f"[grid] resolution and radius must be > 0 m (got {g.resolution}, {g.radius})")
    if g.min_count < 1:
        problems.append(f"[grid] min_count must be >= 1 (got {g.min_count})")
    if f.windings < 0 or f.max_iter < 0 or f.round_steps < 1 or f.row_length < 1 or f.init_size < 1:
        problems.append("[fit] windings and max_iter must be >= 0; round_steps, row_length and init_size >= 1")
    if f.keep_samples < 0:
        problems.append(f"[fit] keep_samples must be >= 0 (got {f.keep_samples})")
    if f.max_components < 1:
        problems.append(f"[fit] max_components must be >= 1 (got {f.max_components})")
    if f.select not in ("bic", "fixed"):
        problems.append(f"[fit] select must be 'bic' or 'fixed' (got {f.select!r})")
    if f.covariance not in ("conjugate", "laplace", "gibbs"):
        problems.append(f"[fit] covariance must be 'conjugate', 'laplace' or 'gibbs' (got {f.covariance!r})")
    try:
        s.priors.check()
    except SettingsError as err:
        problems.append(str(err))
    if problems:
        raise SettingsError(f"{source}: {problems[0]}")


def cells_of(trajectories, grid: GridSettings) -> RaggedCells:
    """Gather a :class:`~bayes_cliff.data.trajectories.Trajectories`' observations into cells."""
    obs = trajectories.observations() if hasattr(trajectories, "observations") else trajectories
    person = trajectories.frame["person_id"].to_numpy() if hasattr(trajectories, "frame") else obs.get("person_id")
    return gather_cells(  # person ids: the cells count their people (RaggedCells.people, for the Laplace posterior)
        obs["x"], obs["y"], obs["heading"], obs["speed"], resolution=grid.resolution, radius=grid.radius,
        min_count=grid.min_count, min_speed=grid.min_speed, origin=(grid.origin_x, grid.origin_y), person=person,
    )


def resolve(config, resolution=None, radius=None, priors=None, engine=None):
    """(grid, priors, fit settings, engine) of a configuration with explicit overrides (as :func:`fit` uses)."""
    s = settings(config)
    grid = s.grid
    if resolution is not None:
        grid = dataclasses.replace(grid, resolution=float(resolution), radius=grid.radius)
    if radius is not None:
        grid = dataclasses.replace(grid, radius=float(radius))
    engine = s.fit.engine if engine is None else engine
    if engine not in ENGINES:
        raise SettingsError(f"engine must be one of {', '.join(ENGINES)} (got {engine!r})")
    return grid, (s.priors if priors is None else priors), s.fit, engine


def fit(
    trajectories,
    *,
    resolution: float | None = None,
    radius: float | None = None,
    engine: str | None = None,
    key: jax.Array | None = None,
    priors: Priors | None = None,
    config: dict[str, Any] | str | None = None,
    progress: bool = True,
    format: str | None = None,
    chunk_rows: int | None = None,
    client=None,
    return_stats: bool = False,
) -> CliffMap:
    """Fit a CLiFF map to trajectories.

    :param trajectories: a :class:`~bayes_cliff.data.trajectories.Trajectories` (or a dict of flat ``x``, ``y`` [m],
        ``speed`` [m/s], ``heading`` [rad] arrays, as ``Trajectories.observations()`` gives).
    :param resolution: grid spacing [m] (default 1.0 or the configuration's ``[grid] resolution``).
    :param radius: gathering radius [m] (default: the resolution).
    :param engine: ``"em"`` (MAP point map) or ``"svi"`` (posterior map with a leading draw axis, from EM).
    :param key: ``jax.random`` key (required): same key, same map.
    :param priors: :class:`~bayes_cliff.maps.priors.Priors` (default: the configuration's ``[priors]``).
    :param config: a model configuration (dict from :func:`bayes_cliff.config.load` or a TOML path).
    :param format: with a path or glob as ``trajectories``: the files' format; they are streamed file by file
        (:func:`bayes_cliff.maps.stream.fit_stream`, memory bounded by the map, not the rows).
    :param chunk_rows: stream in-memory trajectories this many rows at a time (EM only).
    :param client: a ``dask.distributed.Client``: the same streamed fit, its blocks on the cluster's workers.
    :param return_stats: return an :class:`~bayes_cliff.maps.mapstats.OnlineMap` (map + the per-cell sufficient
        statistics :func:`bayes_cliff.update` needs) instead of the map (EM only).
    """
    if key is None:
        raise SettingsError("fit needs a jax.random key (key=jax.random.key(seed))")
    if format is not None or chunk_rows is not None or client is not None or isinstance(trajectories, (str, list)):
        from bayes_cliff.maps.distributed import fit_streamed

        return fit_streamed(trajectories, format, resolution=resolution, radius=radius, engine=engine, key=key,
                            priors=priors, config=config, progress=progress, chunk_rows=chunk_rows, client=client,
                            return_stats=return_stats)
    grid, priors, f, engine = resolve(config, resolution, radius, priors, engine)
    cells = cells_of(trajectories, grid)
    em_key, svi_key = jax.random.split(key)
    em_fit, em_priors = fit_em, priors
    if f.select == "bic":  # K_max = [fit] max_components slots, then per cell the BIC choice (maps/select.py)
        from bayes_cliff.maps.select import fit_selected as em_fit

        em_priors = dataclasses.replace(priors, n_components=int(f.max_components))
    cmap = em_fit(
        cells, em_priors, em_key, max_iter=f.max_iter, tol=f.tol, windings=f.windings, row_length=f.row_length,
        bucket_slots=f.bucket_slots, init_size=f.init_size, lloyd_iters=f.lloyd_iters, round_steps=f.round_steps,
        progress=progress,
    )
    if engine == "em" and return_stats:
        from bayes_cliff.maps.stream import with_stats

        return with_stats(cells, cmap, f, (grid.origin_x, grid.origin_y))
    if engine == "em":
        return cmap
    if return_stats:
        raise SettingsError("return_stats needs engine='em' (online updates work on point maps)")
    try:  # SVI needs optax; imported here so that the EM engine works without it
        from bayes_cliff.maps.svi import fit_svi
    except ImportError as err:
        raise SettingsError(f"the SVI engine is not installed (bayes_cliff.maps.svi: {err}); use engine='em'") from None
    if cmap.n_locations == 0:
        warnings.warn("SVI: the map is empty; nothing to sample", DataWarning, stacklevel=2)
        return cmap
    if cmap.n_locations != cells.n_cells:  # EM dropped a cell: keep the cells that have a location
        have = {tuple(c) for c in np.asarray(cmap.centres, np.float64).round(6).tolist()}
        keep = [i for i, c in enumerate(np.asarray(cells.centres, np.float32).astype(np.float64).round(6).tolist())
                if tuple(c) in have]
        cells = cells.take(np.asarray(keep))
    if engine == "laplace":  # per-cell full-rank Laplace posterior at the MAP (maps/laplace.py)
        from bayes_cliff.maps.laplace import fit_laplace

        return fit_laplace(cells, cmap, em_priors, svi_key, num_draws=f.svi_draws, covariance=f.covariance,
                           progress=progress)
    return fit_svi(cells, init=cmap, priors=em_priors, key=svi_key, steps=f.svi_steps, num_draws=f.svi_draws,
                   guide=f.svi_guide, progress=progress)
