"""CLiFF map files: the reference 11-column CSV and NetCDF (xarray), chosen by suffix in :func:`read` / :func:`write`.

The reference CSV (the published CLiFF-map toolchain's format) has 11 columns per component, no header:
``x, y, θ, ρ, Σ_θθ, Σ_θρ, Σ_ρθ, Σ_ρρ, weight, motion_ratio, observation_ratio`` (:data:`TABLE_COLUMNS`); it holds
point maps (a posterior map is written as its posterior mean). NetCDF holds both kinds: a posterior map's
variables have the leading dims ``chain``, ``draw``.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pandas as pd

from bayes_cliff.angles import TWO_PI
from bayes_cliff.atomic import atomic_path
from bayes_cliff.errors import InputError
from bayes_cliff.maps.cliffmap import TABLE_COLUMNS, CliffMap


# -------------------------------------------------------------------- reference CSV
def read_table(path: str | Path) -> pd.DataFrame:
    """Read a reference 11-column CLiFF CSV (no header) into a table with :data:`TABLE_COLUMNS`.

    Bad cells (wrong column count, text, NaN/inf) raise :class:`InputError` naming row and column.
    """
    path = Path(path)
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
    fields = [line.split(sep) for _, line in rows]
    for (lineno, _), f in zip(rows, fields, strict=True):
        if len(f) != 11:
            raise InputError(str(path), f"expected 11 columns (x, y, θ, ρ, Σ×4, weight, motion ratio, observation "
                             f"ratio), found {len(f)}", row=lineno)
    table = pd.DataFrame(fields, columns=list(TABLE_COLUMNS))
    values = table.apply(lambda col: pd.to_numeric(col.str.strip(), errors="coerce"))
    bad = ~np.isfinite(values.to_numpy(np.float64))
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raw = fields[r][c].strip()
        what = "is not a finite number" if raw.lower() in {"nan", "inf", "-inf", "+inf"} else "is not a number"
        raise InputError(str(path), f"value {raw!r} {what}", row=rows[r][0], column=f"{TABLE_COLUMNS[c]} ({c + 1})")
    theta = values["theta"].to_numpy(np.float64)
    bad = np.abs(theta) > TWO_PI + 1e-6
    if bad.any():
        r = int(np.argmax(bad))
        raise InputError(str(path), f"heading {theta[r]:.6g} is outside [-2pi, 2pi] rad: is this map's θ in degrees? "
                         "the reference CSV stores radians", row=rows[r][0], column="theta (3)")
    return values.astype(np.float64)


def read_csv(path: str | Path, *, resolution: float | None = None, radius: float | None = None) -> CliffMap:
    """Load a reference 11-column CLiFF CSV as a :class:`CliffMap` (repairs are warned and counted)."""
    return CliffMap.from_table(read_table(path), resolution=resolution, radius=radius, source=str(path))


def write_csv(cmap: CliffMap, path: str | Path) -> None:
    """Write the reference 11-column CSV (no header), readable by the published CLiFF-LHMP code."""
    table = cmap.to_table()
    with atomic_path(path) as tmp:
        table.to_csv(tmp, header=False, index=False, float_format="%.9g")


# -------------------------------------------------------------------- xarray / NetCDF
def to_dataset(cmap: CliffMap):
    """The map as an ``xarray.Dataset`` with dims ``cell``, ``component`` (+ ``chain``, ``draw`` for posteriors).

    Variables: ``weight``, ``theta``, ``rho``, ``cov`` (dims ``..., var, var2`` over (θ, ρ)), ``active``;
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
    return ds


def from_dataset(ds) -> CliffMap:
    """Inverse of :func:`to_dataset` (chains are stacked into one ``draw`` axis)."""
    posterior = "draw" in ds.dims
    if posterior:
        ds = ds.stack(_d=("chain", "draw")).transpose("_d", ...) if "chain" in ds.dims else ds.transpose("draw", ...)
    n_draws = int(np.asarray(ds["weight"]).shape[0]) if posterior else None
    f32 = lambda v: jnp.asarray(np.asarray(v), jnp.float32)  # noqa: E731
    means = np.stack([np.asarray(ds["theta"]), np.asarray(ds["rho"])], axis=-1)
    return CliffMap(
        centres=f32(np.stack([ds["x"].values, ds["y"].values], -1)),
        weights=f32(ds["weight"]),
        means=f32(means),
        covs=f32(ds["cov"]),
        mask=jnp.asarray(np.asarray(ds["active"]).astype(bool)),
        observation_ratio=f32(ds["observation_ratio"]),
        motion_ratio=f32(ds["motion_ratio"]),
        counts=jnp.asarray(np.asarray(ds["count"]), jnp.int32),
        resolution=float(ds.attrs.get("resolution", 1.0)),
        radius=float(ds.attrs.get("radius", 1.0)),
        n_draws=n_draws,
    )


def write(cmap: CliffMap, path: str | Path) -> None:
    """Save by suffix: ``.csv`` (reference 11 columns; a posterior is saved as its mean) or ``.nc`` (NetCDF)."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        write_csv(cmap, path)
    elif path.suffix.lower() in (".nc", ".netcdf"):
        ds = to_dataset(cmap)
        ds["active"] = ds["active"].astype(np.int8)
        with atomic_path(path) as tmp:
            ds.to_netcdf(tmp, engine="h5netcdf")
    else:
        raise InputError(str(path), "map files end in .csv (reference format) or .nc (NetCDF)")


def read(path: str | Path, *, resolution: float | None = None, radius: float | None = None) -> CliffMap:
    """Load a map by suffix: ``.csv`` (reference 11 columns) or ``.nc`` (written by :func:`write`)."""
    path = Path(path)
    if path.suffix.lower() in (".nc", ".netcdf"):
        import xarray as xr

        if not path.is_file():
            raise InputError(str(path), "map file not found")
        try:
            with xr.open_dataset(path, engine="h5netcdf") as ds:
                cmap = from_dataset(ds.load())
        except (OSError, KeyError, ValueError) as err:
            raise InputError(str(path), f"not a bayes-cliff map NetCDF ({err})") from None
        return cmap
    return read_csv(path, resolution=resolution, radius=radius)
