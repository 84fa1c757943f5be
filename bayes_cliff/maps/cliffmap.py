"""The CLiFF map: per location, a semi-wrapped Gaussian mixture over (heading θ, speed ρ).

A :class:`CliffMap` is a JAX pytree (registered dataclass) so it passes through ``jit``/``vmap``.
Its static field ``n_draws`` says which kind it is, and nothing else does (never the arrays' rank):

* a *point map* (``n_draws is None``) holds the mixture parameters (``weights``, ``means``, ``covs``,
  ``mask``) shaped ``(L, K, ...)`` (L locations, K component slots, ``mask`` says which slots are used);
* a *posterior map* (``n_draws = D``) holds them with a leading draw axis, ``(D, L, K, ...)``.

The constructor checks that the arrays agree with ``n_draws``. Code that works on both kinds uses
:attr:`CliffMap.is_posterior` or :meth:`CliffMap.mixture_draws` (a leading draw axis always, one draw for a
point map). A posterior map's density is its posterior predictive (the mean of the draws' densities), and
:meth:`CliffMap.sample` draws from that same predictive.

Units: centres in m, θ in rad wrapped to [0, 2π), ρ in m/s, covariances over (θ, ρ).

The in-memory table (:meth:`CliffMap.from_table`, :meth:`CliffMap.to_table`) has the columns of the reference
CSV (:mod:`bayes_cliff.maps.io` reads and writes the files), one row per component:
``x, y, θ, ρ, Σ_θθ, Σ_θρ, Σ_ρθ, Σ_ρρ, weight, motion_ratio, observation_ratio``.
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from jax.scipy.special import logsumexp

from bayes_cliff.angles import circular_mean, wrap_positive
from bayes_cliff.arrays import to_device
from bayes_cliff.errors import DataWarning, InputError
from bayes_cliff.maps.distributions import swgmm

#: column names of the 11-column reference table, in file order
TABLE_COLUMNS = (
    "x", "y", "theta", "rho", "c_tt", "c_tr", "c_rt", "c_rr", "weight", "motion_ratio", "observation_ratio",
)

#: smallest eigenvalue a covariance may have after repair / fitting (rad², (m/s)²)
COV_FLOOR = 1e-6

@dataclasses.dataclass(frozen=True)
class CliffMap:
    """A CLiFF map: a point estimate (``n_draws is None``) or ``n_draws`` posterior draws (leading draw axis).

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
        n_draws: D, the number of posterior draws, or ``None`` for a point map (static).
        prior_only: (L, K) bool or ``None``: slots in ``mask`` that no observation supports, drawn from their
            prior (a posterior map's empty slots, :func:`bayes_cliff.maps.laplace.empty_slot_draws`). Their mass
            counts in the density (``log_prob``, ``sample``, ``mixture``); they are not fitted components:
            :meth:`fitted`, :meth:`posterior_mean` (so tables, arrows, KL, NUTS starts) and
            :meth:`n_active_components` leave them out.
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
    n_draws: int | None = None
    prior_only: jax.Array | None = None

    def __post_init__(self):
        """Check that the mixture arrays have the draw axis ``n_draws`` says (concrete arrays only: inside
        ``jit``/``vmap`` the leaves are tracers or axis specifications)."""
        lead = () if self.n_draws is None else (self.n_draws,)
        for name, event in (("weights", 1), ("means", 2), ("covs", 3), ("mask", 1)):
            a = getattr(self, name)
            if not isinstance(a, (np.ndarray, jax.Array)) or isinstance(a, jax.core.Tracer):
                continue
            if a.ndim != len(lead) + 1 + event or tuple(a.shape[: len(lead)]) != lead:
                kind = "a point map (n_draws=None)" if self.n_draws is None else f"{self.n_draws} draws"
                raise ValueError(f"CliffMap.{name} has shape {tuple(a.shape)}, which does not fit {kind}; a posterior "
                                 "map has a leading draw axis and says so with n_draws=D")
        po = self.prior_only
        if isinstance(po, (np.ndarray, jax.Array)) and not isinstance(po, jax.core.Tracer):
            if tuple(po.shape) != tuple(self.weights.shape[-2:]):
                raise ValueError(f"CliffMap.prior_only has shape {tuple(po.shape)}; it must be (locations, slots) = "
                                 f"{tuple(self.weights.shape[-2:])}, the same for every draw")

    # ---------------------------------------------------------------- shape
    @property
    def n_locations(self) -> int:
        return int(self.centres.shape[0])

    @property
    def n_components(self) -> int:
        """K, the number of component slots per location."""
        return int(self.weights.shape[-1])

    @property
    def is_posterior(self) -> bool:
        """True for a posterior map (leading draw axis of ``n_draws``), False for a point map."""
        return self.n_draws is not None

    def n_active_components(self) -> int:
        """Number of used component slots (of the point map, or of the posterior mean)."""
        return int(np.asarray(self.fitted().mixture_draws()[3][0]).sum())

    def mixture_draws(self) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """(weights, means, covs, mask) with a leading draw axis: (D, L, K, ...), or (1, L, K, ...) for a point map."""
        fields = (self.weights, self.means, self.covs, self.mask)
        return fields if self.is_posterior else tuple(a[None] for a in fields)

    def draw(self, i: int) -> CliffMap:
        """The ``i``-th posterior draw as a point map."""
        if not self.is_posterior:
            raise ValueError("draw() needs a posterior map; this is a point map")
        return dataclasses.replace(
            self, weights=self.weights[i], means=self.means[i], covs=self.covs[i], mask=self.mask[i], n_draws=None
        )

    def take(self, index) -> CliffMap:
        """The locations at ``index`` (in that order), of every draw; ratios and counts are kept as they are."""
        idx = np.asarray(index, np.int64).reshape(-1)
        # indexed on the host: a JAX gather would compile one program per index length (~50 ms each)
        on = lambda a: to_device(np.asarray(a)[idx])  # noqa: E731
        at = (lambda a: to_device(np.asarray(a)[:, idx])) if self.is_posterior else on
        return dataclasses.replace(
            self, centres=on(self.centres), weights=at(self.weights), means=at(self.means), covs=at(self.covs),
            mask=at(self.mask), observation_ratio=on(self.observation_ratio), motion_ratio=on(self.motion_ratio),
            counts=on(self.counts), prior_only=None if self.prior_only is None else on(self.prior_only),
        )

    def fitted(self) -> CliffMap:
        """The map without its prior-only slots (``prior_only``): out of the mask, weight 0, each draw's remaining
        weights renormalised; ``prior_only=None``. A location whose every slot is prior-only is left with no
        component (mask all False, weights 0), like a point map's empty location. Without such slots: itself."""
        if self.prior_only is None:
            return self
        mask = jnp.asarray(self.mask, bool) & ~jnp.asarray(self.prior_only, bool)
        w = jnp.where(mask, self.weights, 0.0)
        total = w.sum(-1, keepdims=True)
        w = w / jnp.where(total > 0, total, 1.0)
        return dataclasses.replace(self, weights=w, mask=mask, prior_only=None)

    def posterior_mean(self) -> CliffMap:
        """Point map from the draws: circular mean of θ, arithmetic mean of the rest (a point map: itself), of the
        fitted components only (:meth:`fitted`: prior-only slots have no meaningful mean and are left out)."""
        self = self.fitted()
        if not self.is_posterior:
            return self
        theta = self.means[..., 0]
        mean_theta = wrap_positive(circular_mean(theta, axis=0))
        means = jnp.stack([mean_theta, self.means[..., 1].mean(0)], axis=-1)
        weights = self.weights.mean(0)
        weights = weights / jnp.maximum(weights.sum(-1, keepdims=True), 1e-30)
        return dataclasses.replace(self, weights=weights, means=means, covs=self.covs.mean(0), mask=self.mask[0],
                                   n_draws=None)

    def to_datatree(self):
        """Posterior maps as an ArviZ ``xarray.DataTree`` (group ``posterior``, dims chain, draw, cell, component).

        Headings are unwrapped to within ±π of their circular mean so that ``az.summary``, ESS and R-hat are
        right; take ``mod 2π`` for values in [0, 2π). Point maps: use :func:`bayes_cliff.maps.io.to_dataset`.
        """
        if not self.is_posterior:
            raise ValueError("to_datatree() needs a posterior map (engine='svi'); use maps.io.to_dataset() here")
        # posterior.py builds on this module (it makes maps from draws), so the method imports it when called
        from bayes_cliff.maps.posterior import posterior_datatree

        return posterior_datatree(self)

    # ---------------------------------------------------------------- densities
    def mixture(self):
        """The SWGMM of every location as one batched NumPyro ``MixtureSameFamily`` (batch ``([D,] L)``)."""
        return swgmm(self.weights, self.means, self.covs, self.mask)

    def log_prob(self, theta, rho, location_index):
        """log p(θ, ρ | location) [log of 1/(rad·m/s)] for arrays of equal shape.

        A posterior map gives the posterior predictive density, log((1/D) Σ_d p_d(θ, ρ | location)).
        """
        theta, rho = jnp.asarray(theta, jnp.float32), jnp.asarray(rho, jnp.float32)
        idx = jnp.asarray(location_index)
        if not self.is_posterior:
            return _log_prob_at(self.weights, self.means, self.covs, self.mask, theta, rho, idx)
        lps = jnp.stack([_log_prob_at(self.weights[d], self.means[d], self.covs[d], self.mask[d], theta, rho, idx)
                         for d in range(self.n_draws)])
        return logsumexp(lps, axis=0) - np.log(self.n_draws)

    def sample(self, location_index, key: jax.Array, sample_shape: tuple[int, ...] = ()):
        """Draw (θ, ρ) at the given location(s); returns ``sample_shape + shape(location_index) + (2,)``, θ in [0, 2π).

        A point map draws a component k from the location's weights, then (θ, ρ) from component k. A posterior
        map draws from the posterior predictive: for every value, first a map draw d uniformly from the D
        draws, then k from draw d's weights at that location, then (θ, ρ) from draw d's component k (the draw,
        the location and the component are always taken together).
        """
        idx = jnp.asarray(location_index)
        if not self.is_posterior:
            return swgmm(self.weights[idx], self.means[idx], self.covs[idx], self.mask[idx]).sample(key, sample_shape)
        k_draw, k_value = jax.random.split(key)
        d = jax.random.randint(k_draw, tuple(sample_shape) + idx.shape, 0, self.n_draws)
        return swgmm(self.weights[d, idx], self.means[d, idx], self.covs[d, idx], self.mask[d, idx]).sample(k_value)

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
        """The 11-column reference table, one row per used component (a posterior map: of its posterior mean)."""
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
    value = jnp.stack([wrap_positive(theta), rho], -1)
    return swgmm(weights[idx], means[idx], covs[idx], mask[idx]).log_prob(value)


jax.tree_util.register_dataclass(
    CliffMap,
    data_fields=["centres", "weights", "means", "covs", "mask", "observation_ratio", "motion_ratio", "counts",
                 "prior_only"],
    meta_fields=["resolution", "radius", "n_draws"],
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
