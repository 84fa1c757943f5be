"""The CLiFF map: per location, a semi-wrapped Gaussian mixture over (heading θ, speed ρ).

A :class:`CliffMap` is a JAX pytree (registered dataclass) so it passes through ``jit``/``vmap``.
Point maps hold arrays shaped ``(L, K, ...)`` (L locations, K component slots, ``mask`` says which
slots are used). Posterior maps hold the same fields with a leading ``draw`` axis on the mixture
parameters (``weights``, ``means``, ``covs``, ``mask``): ``(D, L, K, ...)``.

Units: centres in m, θ in rad wrapped to [0, 2π), ρ in m/s, covariances over (θ, ρ).

The reference CSV (the published CLiFF-map toolchain's format) has 11 columns per component, no
header: ``x, y, θ, ρ, Σ_θθ, Σ_θρ, Σ_ρθ, Σ_ρρ, weight, motion_ratio, observation_ratio``.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from bayes_cliff.angles import TWO_PI, circular_mean, wrap_positive
from bayes_cliff.atomic import atomic_path
from bayes_cliff.errors import DataWarning, InputError

#: column names of the 11-column reference table, in file order
TABLE_COLUMNS = (
    "x", "y", "theta", "rho", "c_tt", "c_tr", "c_rt", "c_rr", "weight", "motion_ratio", "observation_ratio",
)

#: smallest eigenvalue a covariance may have after repair / fitting (rad², (m/s)²)
COV_FLOOR = 1e-6


@dataclasses.dataclass(frozen=True)
class CliffMap:
    """A CLiFF map (point estimate, or posterior draws along a leading ``draw`` axis).

    Attributes:
        centres: (L, 2) location coordinates [m].
        weights: ([D,] L, K) mixture weights, 0 on unused slots, rows sum to 1 over used slots.
        means: ([D,] L, K, 2) component means (θ [rad, 0..2π), ρ [m/s]).
        covs: ([D,] L, K, 2, 2) component covariances over (θ, ρ), symmetric positive definite.
        mask: ([D,] L, K) bool, which component slots are used.
        observation_ratio: (L,) observations at the location relative to the busiest location.
        motion_ratio: (L,) share of the location's samples that were moving.
        counts: (L,) int32, observations gathered by the location.
        resolution: grid spacing [m] (static).
        radius: gathering radius used when fitting [m] (static).
    """

    centres: jax.Array
    weights: jax.Array
    means: jax.Array
    covs: jax.Array
    mask: jax.Array
    observation_ratio: jax.Array
    motion_ratio: jax.Array
    counts: jax.Array
    resolution: float = 1.0
    radius: float = 1.0

    # ---------------------------------------------------------------- shape
    @property
    def n_locations(self) -> int:
        return int(self.centres.shape[0])

    @property
    def n_components(self) -> int:
        """K, the number of component slots per location."""
        return int(self.weights.shape[-1])

    @property
    def n_draws(self) -> int | None:
        """Number of posterior draws, or ``None`` for a point map."""
        return int(self.weights.shape[0]) if self.weights.ndim == 3 else None

    def n_active_components(self) -> int:
        """Number of used component slots (of the point map, or of the posterior mean)."""
        mask = self.mask if self.n_draws is None else self.mask[0]
        return int(np.asarray(mask).sum())

    def draw(self, i: int) -> CliffMap:
        """The ``i``-th posterior draw as a point map."""
        if self.n_draws is None:
            raise ValueError("draw() needs a posterior map; this is a point map")
        return dataclasses.replace(
            self, weights=self.weights[i], means=self.means[i], covs=self.covs[i], mask=self.mask[i]
        )

    def posterior_mean(self) -> CliffMap:
        """Point map from the draws: circular mean of θ, arithmetic mean of the rest."""
        if self.n_draws is None:
            return self
        theta = self.means[..., 0]
        mean_theta = wrap_positive(circular_mean(theta, axis=0))
        means = jnp.stack([mean_theta, self.means[..., 1].mean(0)], axis=-1)
        weights = self.weights.mean(0)
        weights = weights / jnp.maximum(weights.sum(-1, keepdims=True), 1e-30)
        return dataclasses.replace(self, weights=weights, means=means, covs=self.covs.mean(0), mask=self.mask[0])

    def to_datatree(self):
        """Posterior maps as an ArviZ ``xarray.DataTree`` (group ``posterior``, dims chain, draw, cell, component).

        Headings are unwrapped to within ±π of their circular mean so that ``az.summary``, ESS and R-hat are
        right; take ``mod 2π`` for values in [0, 2π). Point maps: use :func:`to_dataset`.
        """
        if self.n_draws is None:
            raise ValueError("to_datatree() needs a posterior map (engine='svi'); use cliffmap.to_dataset() here")
        from bayes_cliff.maps.svi import posterior_datatree

        return posterior_datatree(self)

    # ---------------------------------------------------------------- densities
    def mixture(self):
        """The SWGMM of every location as one batched NumPyro ``MixtureSameFamily`` (batch ``([D,] L)``)."""
        from bayes_cliff.maps.distributions import swgmm

        return swgmm(self.weights, self.means, self.covs, self.mask)

    def log_prob(self, theta, rho, location_index):
        """log p(θ, ρ | location) [log of 1/(rad·m/s)] for arrays of equal shape; point maps only."""
        if self.n_draws is not None:
            raise ValueError("log_prob() needs a point map; use posterior_mean() or draw(i)")
        return _log_prob_at(self.weights, self.means, self.covs, self.mask, jnp.asarray(theta, jnp.float32),
                            jnp.asarray(rho, jnp.float32), jnp.asarray(location_index))

    def sample(self, location_index, key: jax.Array, sample_shape: tuple[int, ...] = ()):
        """Draw (θ, ρ) at the given location(s); returns (..., 2) with θ wrapped to [0, 2π)."""
        idx = jnp.asarray(location_index)
        sub = dataclasses.replace(
            self, weights=self.weights[idx], means=self.means[idx], covs=self.covs[idx], mask=self.mask[idx]
        )
        return sub.mixture().sample(key, sample_shape)

    # ---------------------------------------------------------------- construction
    @classmethod
    def empty(cls, resolution: float = 1.0, radius: float = 1.0, n_components: int = 1) -> CliffMap:
        """A map with no locations (every rollout on it ends at once)."""
        k = n_components
        return cls(
            centres=jnp.zeros((0, 2), jnp.float32),
            weights=jnp.zeros((0, k), jnp.float32),
            means=jnp.zeros((0, k, 2), jnp.float32),
            covs=jnp.tile(jnp.eye(2, dtype=jnp.float32), (0, k, 1, 1)),
            mask=jnp.zeros((0, k), bool),
            observation_ratio=jnp.zeros((0,), jnp.float32),
            motion_ratio=jnp.zeros((0,), jnp.float32),
            counts=jnp.zeros((0,), jnp.int32),
            resolution=float(resolution),
            radius=float(radius),
        )

    @classmethod
    def from_table(
        cls,
        table: pd.DataFrame,
        *,
        resolution: float | None = None,
        radius: float | None = None,
        counts: np.ndarray | None = None,
        source: str = "<table>",
    ) -> CliffMap:
        """Build a map from the 11-column table (one row per component, columns :data:`TABLE_COLUMNS`).

        Rows are grouped by their exact (x, y). Weights are renormalised per location (a location whose
        weights sum to 0 gets equal weights), θ is wrapped to [0, 2π), and covariances are symmetrised and
        repaired to the nearest positive-definite matrix (eigenvalues floored at :data:`COV_FLOOR`); each
        repair is counted in a :class:`~bayes_cliff.errors.DataWarning`. ``resolution`` defaults to the
        smallest spacing between distinct x (or y) values.
        """
        missing = [c for c in TABLE_COLUMNS if c not in table.columns]
        if missing:
            raise InputError(source, f"map table lacks column(s) {', '.join(missing)}")
        t = table.loc[:, list(TABLE_COLUMNS)].astype(float).reset_index(drop=True)
        if len(t) == 0:
            return cls.empty(resolution or 1.0, radius or resolution or 1.0)
        xy = t[["x", "y"]].to_numpy()
        uniq, loc_of_row = np.unique(xy, axis=0, return_inverse=True)
        loc_of_row = loc_of_row.reshape(-1)
        order = np.argsort(loc_of_row, kind="stable")
        slot = np.empty(len(t), dtype=np.int64)
        sorted_loc = loc_of_row[order]
        starts = np.r_[0, np.flatnonzero(np.diff(sorted_loc)) + 1]
        run_start = np.repeat(starts, np.diff(np.r_[starts, len(t)]))
        slot[order] = np.arange(len(t)) - run_start
        n_loc, k = len(uniq), int(slot.max()) + 1

        weights = np.zeros((n_loc, k))
        means = np.zeros((n_loc, k, 2))
        covs = np.tile(np.eye(2), (n_loc, k, 1, 1))
        mask = np.zeros((n_loc, k), bool)
        raw_w = t["weight"].to_numpy()
        if (raw_w < 0).any():
            row = int(np.flatnonzero(raw_w < 0)[0])
            raise InputError(source, "negative mixture weight", row=row + 1, column="weight (9)")
        weights[loc_of_row, slot] = raw_w
        means[loc_of_row, slot, 0] = wrap_positive(t["theta"].to_numpy())
        means[loc_of_row, slot, 1] = t["rho"].to_numpy()
        covs[loc_of_row, slot] = t[["c_tt", "c_tr", "c_rt", "c_rr"]].to_numpy().reshape(-1, 2, 2)
        mask[loc_of_row, slot] = True

        total = weights.sum(1, keepdims=True)
        zero = total[:, 0] <= 0
        if zero.any():
            warnings.warn(
                f"{source}: {int(zero.sum())} location(s) with weights summing to 0 got equal weights", DataWarning,
                stacklevel=2,
            )
            weights[zero] = mask[zero] / mask[zero].sum(1, keepdims=True)
            total = weights.sum(1, keepdims=True)
        weights = weights / total

        covs, n_repaired = repair_covariances(covs, mask)
        if n_repaired:
            warnings.warn(
                f"{source}: {n_repaired} covariance matrix(es) were not positive definite; "
                f"replaced by the nearest positive-definite matrix (eigenvalues floored at {COV_FLOOR:g})",
                DataWarning,
                stacklevel=2,
            )

        first = np.zeros(n_loc, dtype=np.int64)
        first[loc_of_row[::-1]] = np.arange(len(t))[::-1]
        if resolution is None:
            resolution = _grid_spacing(uniq)
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        return cls(
            centres=f32(uniq),
            weights=f32(weights),
            means=f32(means),
            covs=f32(covs),
            mask=jnp.asarray(mask),
            observation_ratio=f32(t["observation_ratio"].to_numpy()[first]),
            motion_ratio=f32(t["motion_ratio"].to_numpy()[first]),
            counts=jnp.asarray(np.zeros(n_loc) if counts is None else counts, jnp.int32),
            resolution=float(resolution),
            radius=float(radius if radius is not None else resolution),
        )

    def to_table(self) -> pd.DataFrame:
        """The 11-column reference table, one row per used component (point maps only)."""
        cmap = self.posterior_mean()
        mask = np.asarray(cmap.mask)
        loc, slot = np.nonzero(mask)
        centres = np.asarray(cmap.centres, np.float64)
        means = np.asarray(cmap.means, np.float64)[loc, slot]
        covs = np.asarray(cmap.covs, np.float64)[loc, slot].reshape(-1, 4)
        data = {
            "x": centres[loc, 0],
            "y": centres[loc, 1],
            "theta": means[:, 0],
            "rho": means[:, 1],
            "c_tt": covs[:, 0],
            "c_tr": covs[:, 1],
            "c_rt": covs[:, 2],
            "c_rr": covs[:, 3],
            "weight": np.asarray(cmap.weights, np.float64)[loc, slot],
            "motion_ratio": np.asarray(cmap.motion_ratio, np.float64)[loc],
            "observation_ratio": np.asarray(cmap.observation_ratio, np.float64)[loc],
        }
        return pd.DataFrame(data, columns=list(TABLE_COLUMNS))


@jax.jit
def _log_prob_at(weights, means, covs, mask, theta, rho, idx):
    from bayes_cliff.maps.distributions import swgmm

    value = jnp.stack([wrap_positive(theta), rho], -1)
    return swgmm(weights[idx], means[idx], covs[idx], mask[idx]).log_prob(value)


jax.tree_util.register_dataclass(
    CliffMap,
    data_fields=["centres", "weights", "means", "covs", "mask", "observation_ratio", "motion_ratio", "counts"],
    meta_fields=["resolution", "radius"],
)


def _grid_spacing(centres: np.ndarray) -> float:
    """Smallest positive spacing between distinct x or y coordinates (1.0 for a single location)."""
    gaps = []
    for axis in range(2):
        u = np.unique(np.round(centres[:, axis], 6))
        d = np.diff(u)
        d = d[d > 1e-6]
        if d.size:
            gaps.append(d.min())
    return float(np.round(min(gaps), 6)) if gaps else 1.0


def repair_covariances(covs: np.ndarray, mask: np.ndarray | None = None, floor: float = COV_FLOOR):
    """Symmetrise and floor the eigenvalues of (..., 2, 2) covariances; return (repaired, n_changed).

    ``n_changed`` counts the matrices (among ``mask``) that were not symmetric positive definite with
    eigenvalues ≥ ``floor``; those are replaced by the nearest such matrix in the Frobenius norm.
    """
    covs = np.asarray(covs, np.float64)
    sym = 0.5 * (covs + np.swapaxes(covs, -1, -2))
    vals, vecs = np.linalg.eigh(sym)
    scale = np.abs(covs).max((-1, -2)).clip(1e-12)
    # counted as a repair: an eigenvalue clearly below the floor, or clear asymmetry (float32 round-off is not)
    bad = (vals.min(-1) < 0.5 * floor) | (np.abs(covs - sym).max((-1, -2)) > 1e-6 * scale)
    low = vals.min(-1) < floor
    fixed = np.einsum("...ij,...j,...kj->...ik", vecs, np.maximum(vals, floor), vecs)
    out = np.where(low[..., None, None], fixed, sym)
    used = bad if mask is None else bad & np.asarray(mask, bool)
    return out, int(used.sum())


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

    lead = () if cmap.n_draws is None else ("chain", "draw")

    def arr(a):
        a = np.asarray(a)
        return a if cmap.n_draws is None else a[None]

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
