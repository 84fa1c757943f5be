"""CLiFF map files: CSV (two layouts) and NetCDF (xarray), chosen by suffix in :func:`read` / :func:`write`.

The reference CSV (the published CLiFF-map toolchain's format) has 11 columns per component, no header:
``x, y, θ, ρ, Σ_θθ, Σ_θρ, Σ_ρθ, Σ_ρρ, weight, motion_ratio, observation_ratio`` (:data:`TABLE_COLUMNS`); it holds
point maps (a posterior map is written as its posterior mean). The online CLiFF-map code writes 10 columns
(:data:`ONLINE_COLUMNS`: ρ before θ, Σ over (ρ, θ), an observation count last); ``map_format="auto"`` tells the
two apart by the column count. NetCDF holds both kinds of map: a posterior map's variables have the leading dims
``chain``, ``draw``.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pandas as pd

from bayes_cliff.angles import TWO_PI
from bayes_cliff.arrays import to_device
from bayes_cliff.atomic import atomic_path
from bayes_cliff.errors import DataWarning, InputError, SettingsError
from bayes_cliff.maps.cliffmap import TABLE_COLUMNS, CliffMap

# -------------------------------------------------------------------- CSV layouts
#: the CSV layouts :func:`read_table` reads (``"auto"``: by the column count of the first row)
MAP_FORMATS = ("auto", "reference", "online")

#: columns of the online CLiFF-map code's 10-column CSV, in file order: Σ is row-major over **(ρ, θ)**, and the
#: last column is the location's observation count (that code calls it the motion ratio)
ONLINE_COLUMNS = ("x", "y", "rho", "theta", "c_rr", "c_rt", "c_tr", "c_tt", "weight", "count")

_LAYOUTS = {
    "reference": (TABLE_COLUMNS, "x, y, θ, ρ, Σ×4, weight, motion ratio, observation ratio"),
    "online": (ONLINE_COLUMNS, "x, y, ρ, θ, Σ over (ρ, θ) ×4, weight, count"),
}
_BY_WIDTH = {len(cols): name for name, (cols, _) in _LAYOUTS.items()}


def _read_fields(path: Path) -> tuple[list[int], list[list[str]]]:
    """The non-blank lines of a map CSV (1-based line numbers) split into fields (comma or whitespace)."""
    if not path.is_file():
        raise InputError(str(path), "map file not found")
    if path.stat().st_size == 0:
        raise InputError(str(path), "map file is empty")
    with path.open() as fh:
        lines = fh.read().splitlines()
    rows = [(i + 1, line) for i, line in enumerate(lines) if line.strip()]
    if not rows:
        raise InputError(str(path), "map file has no rows")
    sep = "," if "," in rows[0][1] else None
    return [n for n, _ in rows], [line.split(sep) for _, line in rows]


def _layout(path: Path, fields: list[list[str]], map_format: str) -> str:
    if map_format not in MAP_FORMATS:
        raise SettingsError(f"unknown map format {map_format!r}: one of {', '.join(MAP_FORMATS)}")
    if map_format != "auto":
        return map_format
    width = len(fields[0])
    if width not in _BY_WIDTH:
        raise InputError(str(path), f"expected 11 columns (reference layout: {_LAYOUTS['reference'][1]}) or 10 "
                         f"(online CLiFF-map layout: {_LAYOUTS['online'][1]}), found {width}", row=1)
    return _BY_WIDTH[width]


def _numbers(path: Path, linenos: list[int], fields: list[list[str]], layout: str) -> pd.DataFrame:
    """The cells as float64 in the layout's columns; wrong counts, text, NaN/inf raise naming row and column."""
    columns, described = _LAYOUTS[layout]
    for lineno, f in zip(linenos, fields, strict=True):
        if len(f) != len(columns):
            raise InputError(str(path), f"expected {len(columns)} columns ({layout} layout: {described}), "
                             f"found {len(f)}", row=lineno)
    values = pd.DataFrame(fields, columns=list(columns)).apply(lambda c: pd.to_numeric(c.str.strip(), errors="coerce"))
    bad = ~np.isfinite(values.to_numpy(np.float64))
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raw = fields[r][c].strip()
        what = "is not a finite number" if raw.lower() in {"nan", "inf", "-inf", "+inf"} else "is not a number"
        raise InputError(str(path), f"value {raw!r} {what}", row=linenos[r], column=f"{columns[c]} ({c + 1})")
    theta = values["theta"].to_numpy(np.float64)
    bad = np.abs(theta) > TWO_PI + 1e-6
    if bad.any():
        r = int(np.argmax(bad))
        raise InputError(str(path), f"heading {theta[r]:.6g} is outside [-2pi, 2pi] rad: is this map's θ in degrees? "
                         "CLiFF CSVs store radians", row=linenos[r], column=f"theta ({columns.index('theta') + 1})")
    return values.astype(np.float64)


def _from_online(path: Path, linenos: list[int], values: pd.DataFrame) -> pd.DataFrame:
    """The online layout as the reference table: (θ, ρ) order, Σ reordered to (θ, ρ), ratios from the counts.

    The count column (observations the location gathered) goes to column ``count``; ``observation_ratio`` is
    count / the largest count (the reference maps' definition); ``motion_ratio`` is 1 (that code keeps no
    standing samples apart, as the published day map, whose motion ratio is 1 everywhere).
    """
    count = values["count"].to_numpy()
    bad = (count < 0) | (count != np.round(count))
    if bad.any():
        r = int(np.argmax(bad))
        raise InputError(str(path), f"count {count[r]:.6g} is not a whole number >= 0 (online layout: column 10 is "
                         "the location's observation count)", row=linenos[r], column="count (10)")
    table = pd.DataFrame({c: values[c] for c in ("x", "y", "theta", "rho", "c_tt", "c_tr", "c_rt", "c_rr", "weight")})
    table["motion_ratio"] = 1.0
    table["observation_ratio"] = count / count.max() if count.max() > 0 else 1.0
    table["count"] = count
    return table[[*TABLE_COLUMNS, "count"]]


def read_table(path: str | Path, *, map_format: str = "auto") -> pd.DataFrame:
    """Read a CLiFF map CSV (no header) into a table with :data:`TABLE_COLUMNS` (one row per component).

    ``map_format``: ``"reference"`` (the 11 columns of :data:`TABLE_COLUMNS`), ``"online"`` (the online
    CLiFF-map code's 10 columns, :data:`ONLINE_COLUMNS`: converted, with an extra ``count`` column) or
    ``"auto"`` (by the first row's column count; reading the online layout says so in a
    :class:`~bayes_cliff.errors.DataWarning`). Bad cells (wrong column count, text, NaN/inf) raise
    :class:`InputError` naming row and column.
    """
    path = Path(path)
    linenos, fields = _read_fields(path)
    layout = _layout(path, fields, map_format)
    values = _numbers(path, linenos, fields, layout)
    if layout == "reference":
        return values
    if map_format == "auto":
        warnings.warn(f"{path}: read as the online CLiFF-map layout (10 columns: {_LAYOUTS['online'][1]}); "
                      "--map-format / map_format= overrides", DataWarning, stacklevel=3)
    return _from_online(path, linenos, values)


def _location_counts(table: pd.DataFrame) -> np.ndarray | None:
    """Per location (in :meth:`CliffMap.from_table`'s order: sorted unique (x, y)) the ``count`` column, if any."""
    if "count" not in table.columns:
        return None
    _, first = np.unique(table[["x", "y"]].to_numpy(), axis=0, return_index=True)
    return table["count"].to_numpy()[first]


def read_csv(path: str | Path, *, resolution: float | None = None, radius: float | None = None,
             map_format: str = "auto") -> CliffMap:
    """Load a CLiFF map CSV (reference or online layout, see :func:`read_table`) as a :class:`CliffMap`.

    Covariances are repaired by :meth:`CliffMap.from_table` (not positive definite: the nearest such matrix),
    then near-singular ones widened by :func:`repair_spread`; each repair is counted in a warning.
    """
    table = read_table(path, map_format=map_format)
    cmap = CliffMap.from_table(table, resolution=resolution, radius=radius, counts=_location_counts(table),
                               source=str(path))
    return repair_spread(cmap, source=str(path))


#: a CSV map's covariance eigenvalues are raised to at least SPREAD_FLOOR [rad², (m/s)², or mixed along a rotated
#: axis]: an axis narrower than 0.01 rad or 0.01 m/s is below what a tracker resolves, a degenerate fit of a few
#: samples, not a flow (the maps fitted here stay above 1e-3)
SPREAD_FLOOR = 1e-4


def repair_spread(cmap: CliffMap, *, floor: float = SPREAD_FLOOR, rel: float = 0.0,
                  source: str = "<map>") -> CliffMap:
    """Widen near-singular covariances of a point map: eigenvalues raised to ≥ max(``floor``, ``rel`` × largest).

    Eigenvectors are kept (the component's orientation and its wide axis do not change); each widened
    component is counted in one :class:`~bayes_cliff.errors.DataWarning`. ``rel`` (a floor relative to the
    component's spread) is off by default: measured, it removes no extreme score the absolute floor leaves, and
    it would widen real components of our own maps (a heading spread of 6 rad² beside a speed spread of 0.004
    (m/s)² is not degenerate); see ``docs/data-repair.md``.
    """
    covs = np.asarray(cmap.covs, np.float64)
    vals, vecs = np.linalg.eigh(covs)
    low = np.maximum(floor, rel * vals[..., -1:])
    # float32 round-off of a widened matrix written to CSV and read again is not counted twice
    widen = (vals[..., 0] < 0.99 * low[..., 0]) & np.asarray(cmap.mask, bool)
    if not widen.any():
        return cmap
    fixed = np.einsum("...ij,...j,...kj->...ik", vecs, np.maximum(vals, low), vecs)
    covs = np.where(widen[..., None, None], fixed, covs)
    least = f"{floor:g}" if rel == 0 else f"max({floor:g}, {rel:g} x the largest)"
    warnings.warn(f"{source}: {int(widen.sum())} near-singular covariance matrix(es) widened (eigenvalues raised to "
                  f"at least {least})", DataWarning, stacklevel=3)
    return dataclasses.replace(cmap, covs=jnp.asarray(covs, jnp.float32))


def write_csv(cmap: CliffMap, path: str | Path, *, map_format: str = "reference") -> None:
    """Write a map CSV (no header): ``"reference"`` (11 columns, readable by the published CLiFF-LHMP code) or
    ``"online"`` (the online CLiFF-map code's 10 columns, with the location counts in the last column)."""
    table = cmap.to_table()
    if map_format == "online":
        loc = np.nonzero(np.asarray(cmap.posterior_mean().mask))[0]
        table = table.assign(count=np.asarray(cmap.counts, np.int64)[loc])[list(ONLINE_COLUMNS)]
    elif map_format != "reference":
        raise SettingsError(f"map CSVs are written in the 'reference' or 'online' layout, not {map_format!r}")
    with atomic_path(path) as tmp:
        table.to_csv(tmp, header=False, index=False, float_format="%.9g")


# -------------------------------------------------------------------- xarray / NetCDF
def to_dataset(cmap: CliffMap):
    """The map as an ``xarray.Dataset`` with dims ``cell``, ``component`` (+ ``chain``, ``draw`` for posteriors).

    Variables: ``weight``, ``theta``, ``rho``, ``cov`` (dims ``..., var, var2`` over (θ, ρ)), ``active``
    (+ ``prior_only`` (cell, component) where the map has prior-only slots);
    per cell: ``x``, ``y`` (coordinates), ``observation_ratio``, ``motion_ratio``, ``count``.
    """
    import xarray as xr

    lead = ("chain", "draw") if cmap.is_posterior else ()

    def arr(a):
        a = np.asarray(a)
        return a[None] if cmap.is_posterior else a

    comp = (*lead, "cell", "component")
    ds = xr.Dataset(
        {
            "weight": (comp, arr(cmap.weights)),
            "theta": (comp, arr(cmap.means[..., 0])),
            "rho": (comp, arr(cmap.means[..., 1])),
            "cov": ((*comp, "var", "var2"), arr(cmap.covs)),
            "active": (comp, arr(cmap.mask)),
            "observation_ratio": (("cell",), np.asarray(cmap.observation_ratio)),
            "motion_ratio": (("cell",), np.asarray(cmap.motion_ratio)),
            "count": (("cell",), np.asarray(cmap.counts)),
        },
        coords={
            "x": (("cell",), np.asarray(cmap.centres[:, 0])),
            "y": (("cell",), np.asarray(cmap.centres[:, 1])),
            "var": ["theta", "rho"],
            "var2": ["theta", "rho"],
        },
        attrs={"resolution": cmap.resolution, "radius": cmap.radius, "units": "theta rad [0, 2pi), rho m/s, x/y m"},
    )
    if cmap.prior_only is not None:  # a posterior map's slots drawn from their prior (CliffMap.prior_only)
        ds["prior_only"] = (("cell", "component"), np.asarray(cmap.prior_only, bool))
        ds["prior_only"].attrs["description"] = "active slot no observation supports: prior draws, not a component"
    return ds


def from_dataset(ds) -> CliffMap:
    """Inverse of :func:`to_dataset` (chains are stacked into one ``draw`` axis)."""
    posterior = "draw" in ds.dims
    if posterior:
        ds = ds.stack(_d=("chain", "draw")).transpose("_d", ...) if "chain" in ds.dims else ds.transpose("draw", ...)
    n_draws = int(np.asarray(ds["weight"]).shape[0]) if posterior else None
    f32 = lambda v: to_device(np.asarray(v), np.float32)  # noqa: E731  (no staging compile: bayes_cliff.arrays)
    means = np.stack([np.asarray(ds["theta"]), np.asarray(ds["rho"])], axis=-1)
    return CliffMap(
        centres=f32(np.stack([ds["x"].values, ds["y"].values], -1)),
        weights=f32(ds["weight"]),
        means=f32(means),
        covs=f32(ds["cov"]),
        mask=to_device(np.asarray(ds["active"]).astype(bool)),
        observation_ratio=f32(ds["observation_ratio"]),
        motion_ratio=f32(ds["motion_ratio"]),
        counts=to_device(np.asarray(ds["count"]), np.int32),
        resolution=float(ds.attrs.get("resolution", 1.0)),
        radius=float(ds.attrs.get("radius", 1.0)),
        n_draws=n_draws,
        prior_only=to_device(np.asarray(ds["prior_only"]).astype(bool)) if "prior_only" in ds else None,
    )


def write(cmap: CliffMap, path: str | Path, *, map_format: str = "reference") -> None:
    """Save by suffix: ``.csv`` (reference 11 columns, or ``map_format="online"``; a posterior is saved as its
    mean) or ``.nc`` (NetCDF). An :class:`~bayes_cliff.maps.mapstats.OnlineMap` (map + sufficient statistics) keeps
    its statistics in NetCDF (:func:`read_online`); a CSV holds the map only."""
    path = Path(path)
    stats = None
    if hasattr(cmap, "stats") and hasattr(cmap, "map"):  # an OnlineMap: NetCDF keeps its statistics too
        cmap, stats = cmap.check().map, cmap.stats
    if path.suffix.lower() == ".csv":
        write_csv(cmap, path, map_format=map_format)
    elif path.suffix.lower() in (".nc", ".netcdf"):
        ds = to_dataset(cmap)
        ds["active"] = ds["active"].astype(np.int8)
        if "prior_only" in ds:
            ds["prior_only"] = ds["prior_only"].astype(np.int8)
        if stats is not None:
            from bayes_cliff.maps.mapstats import to_variables

            data, attrs = to_variables(stats)
            ds = ds.assign(data)
            ds.attrs.update(attrs)
        with atomic_path(path) as tmp:
            ds.to_netcdf(tmp, engine="h5netcdf")
    else:
        raise InputError(str(path), "map files end in .csv (reference format) or .nc (NetCDF)")


def read(path: str | Path, *, resolution: float | None = None, radius: float | None = None,
         map_format: str = "auto") -> CliffMap:
    """Load a map by suffix: ``.csv`` (``map_format``: ``"auto"``, ``"reference"`` or ``"online"``, see
    :func:`read_table`) or ``.nc`` (written by :func:`write`; ``map_format`` does not apply)."""
    path = Path(path)
    if path.suffix.lower() in (".nc", ".netcdf"):
        return _map_of(_load_nc(path), path)
    return read_csv(path, resolution=resolution, radius=radius, map_format=map_format)


def _load_nc(path: Path):
    """The NetCDF file's dataset, loaded into memory (InputError if it is missing or not readable)."""
    import xarray as xr

    if not path.is_file():
        raise InputError(str(path), "map file not found")
    try:
        with xr.open_dataset(path, engine="h5netcdf") as ds:
            return ds.load()
    except (OSError, ValueError) as err:
        raise InputError(str(path), f"not a bayes-cliff map NetCDF ({err})") from None


def _map_of(ds, path: Path) -> CliffMap:
    """The map in a loaded NetCDF dataset, covariances repaired (InputError if it is not a bayes-cliff map)."""
    try:
        cmap = from_dataset(ds)
    except (KeyError, ValueError) as err:
        raise InputError(str(path), f"not a bayes-cliff map NetCDF ({err})") from None
    return _repair_covariances_nc(cmap, str(path))


def _repair_covariances_nc(cmap: CliffMap, source: str) -> CliffMap:
    """A NetCDF map's covariances repaired like a CSV map's (symmetrised, eigenvalues floored at ``COV_FLOOR``, every
    draw), each repair counted in a :class:`~bayes_cliff.errors.DataWarning`: an indefinite Σ never scores NaN."""
    from bayes_cliff.maps.cliffmap import COV_FLOOR, repair_covariances

    covs = np.asarray(cmap.covs, np.float64)
    finite = np.isfinite(covs).all((-1, -2))
    covs = np.where(finite[..., None, None], covs, np.eye(2))
    fixed, n_bad = repair_covariances(covs, np.asarray(cmap.mask, bool))
    n_bad += int((~finite & np.asarray(cmap.mask, bool)).sum())
    if n_bad == 0:
        return cmap
    warnings.warn(f"{source}: {n_bad} covariance matrix(es) were not positive definite; replaced by the nearest "
                  f"positive-definite matrix (eigenvalues floored at {COV_FLOOR:g})", DataWarning, stacklevel=3)
    return dataclasses.replace(cmap, covs=jnp.asarray(fixed, jnp.float32))


def read_online(path: str | Path):
    """Load a NetCDF map with its per-cell sufficient statistics as an :class:`~bayes_cliff.maps.mapstats.OnlineMap`
    (what ``bayes-cliff update`` needs); a map file without them is an :class:`InputError` saying what to do."""
    from bayes_cliff.maps.mapstats import OnlineMap
    from bayes_cliff.maps.mapstats import from_dataset as stats_from_dataset

    path = Path(path)
    if path.suffix.lower() not in (".nc", ".netcdf"):
        raise InputError(str(path), "has no sufficient statistics (a CSV map holds only the mixtures): refit with "
                         "`bayes-cliff fit --out MAP.nc` to get a map that can be updated")
    ds = _load_nc(path)  # opened once for the map and its statistics
    cmap = _map_of(ds, path)
    try:
        stats = stats_from_dataset(ds)
    except SettingsError as err:
        raise InputError(str(path), str(err)) from None
    if stats is None:
        raise InputError(str(path), "has no sufficient statistics (written without them, e.g. by an SVI fit or an "
                         "older version): refit it with `bayes-cliff fit ... --out MAP.nc` (EM), which stores them")
    try:
        return OnlineMap(cmap, stats).check()
    except SettingsError as err:
        raise InputError(str(path), str(err)) from None
