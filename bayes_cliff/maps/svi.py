"""Posterior CLiFF maps: NumPyro SVI over every cell at once (initialised from EM), NUTS for a few cells.

* :func:`fit_svi` -> a posterior :class:`~bayes_cliff.maps.cliffmap.CliffMap` (draws on a leading axis).
* :func:`fit_nuts` -> an ArviZ ``xarray.DataTree`` (chain, draw) for R-hat / ESS on a handful of cells.
* :func:`posterior_datatree` -> a posterior map as an ArviZ ``DataTree`` (``az.summary`` works on it).

Headings are circular. ArviZ's summaries are linear, so every heading variable that leaves this module
(``theta`` in :func:`posterior_datatree`, ``mu_theta`` in :func:`fit_nuts`) is *centred*: unwrapped to lie
within ±π of its own circular mean, per (cell, component). Means, sd, intervals, ESS and R-hat of a centred
angle are then the circular ones whenever the posterior is narrower than the circle (always, for a component
that has data); ``numpy.mod(value, 2π)`` brings a statistic back to [0, 2π).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import optax
from jax import lax
from numpyro.distributions import LowRankMultivariateNormal, TransformedDistribution, constraints
from numpyro.distributions.transforms import PermuteTransform, ReshapeTransform
from numpyro.infer import MCMC, NUTS, SVI, Trace_ELBO, init_to_value
from numpyro.infer.autoguide import AutoContinuous, AutoNormal
from numpyro.infer.initialization import init_to_uniform
from numpyro.infer.util import constrain_fn, log_density, potential_energy, unconstrain_fn
from tqdm.auto import tqdm

from bayes_cliff.angles import TWO_PI, wrap_pi, wrap_positive
from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.maps.cells import pack_rows
from bayes_cliff.maps.cliffmap import COV_FLOOR, CliffMap, repair_covariances
from bayes_cliff.maps.model import (
    LATENT_SITES,
    Bucket,
    bucket_model,
    cell_model,
    cov_to_precision_tril,
    sample_parameters,
    site_values_to_params,
)
from bayes_cliff.maps.priors import Priors

GUIDES = ("normal", "lowrank")
#: up to this many padded observations, :func:`fit_svi` compiles without LLVM optimisation (about half the
#: compile time; the run time of small problems hardly changes)
FAST_COMPILE_MAX_OBS = 100_000


# ----------------------------------------------------------------------------- data layout
def _ragged(cells):
    """``RaggedCells`` view of ``CellObservations`` / ``RaggedCells`` (anything with ``.ragged()``)."""
    if not hasattr(cells, "ragged"):
        raise SettingsError(f"expected CellObservations or RaggedCells, got {type(cells).__name__}")
    return cells.ragged()


def make_buckets(cells, *, row_length: int = 64) -> tuple[Bucket, ...]:
    """Cut every cell's observations into rows of ``row_length`` (the last row of a cell padded): one bucket.

    ``cells``: ``CellObservations`` or ``RaggedCells``. The bucket's ``index`` gives each row's cell, so a cell may
    own several rows; padding stays under one row per cell, and one row shape means one compiled likelihood.
    """
    packed = pack_rows(_ragged(cells), int(row_length))
    return (Bucket(jnp.asarray(packed.row_cell, jnp.int32), jnp.asarray(packed.values, jnp.float32),
                   jnp.asarray(packed.mask, bool)),)


def _pad_components(a: np.ndarray, k: int, fill) -> np.ndarray:
    """Pad axis 1 (components) of a (C, K0, ...) array to k slots with ``fill``."""
    if a.shape[1] >= k:
        return a[:, :k]
    pad = np.broadcast_to(np.asarray(fill, a.dtype), (a.shape[0], k - a.shape[1]) + a.shape[2:])
    return np.concatenate([a, pad], axis=1)


def init_values(init: CliffMap, counts, priors: Priors) -> tuple[dict, jnp.ndarray, np.ndarray]:
    """Model site values, heading references ``theta_ref`` (C, K) [rad] and used slots (C, K) from a point map.

    Active slots start at the map's parameters with ``theta_ref`` = its heading (so ``mu_theta_offset`` = 0).
    Pruned or missing slots start as empty components: weight α / (N_c + K α) (their posterior mean weight),
    speed ``speed_mean``, covariance diag(theta_sd², rho_sd²), heading spread around the circle.
    """
    k = priors.n_components
    point = init.posterior_mean()
    w = _pad_components(np.asarray(point.weights, np.float64), k, 0.0)
    m = _pad_components(np.asarray(point.means, np.float64), k, 0.0)
    c = _pad_components(np.asarray(point.covs, np.float64), k, np.eye(2))
    active = _pad_components(np.asarray(point.mask, bool), k, False) & (w > 0)
    n_c = np.asarray(counts, np.float64)[:, None]
    empty_w = priors.dirichlet_alpha / (n_c + k * priors.dirichlet_alpha)
    w = np.where(active, w, empty_w)
    w = w / w.sum(1, keepdims=True)
    best = np.argmax(np.where(active, w, -1.0), axis=1)
    theta_best = m[np.arange(len(m)), best, 0]
    spread = theta_best[:, None] + TWO_PI * np.arange(k)[None, :] / k
    theta_ref = np.where(active, m[..., 0], spread)
    rho = np.where(active, np.maximum(m[..., 1], 1e-2), priors.speed_mean)
    prior_cov = np.diag([priors.theta_sd**2, priors.rho_sd**2])
    c, _ = repair_covariances(np.where(active[..., None, None], c, prior_cov), floor=COV_FLOOR)
    sites = {
        "weights": jnp.asarray(w, jnp.float32),
        "mu_theta_offset": jnp.zeros((k, len(w)), jnp.float32),
        "mu_rho": jnp.asarray(rho.T, jnp.float32),
        "precision_tril": jnp.swapaxes(cov_to_precision_tril(jnp.asarray(c, jnp.float32)), 0, 1),
    }
    return sites, jnp.asarray(wrap_positive(theta_ref), jnp.float32), active


def initial_scales(sites: dict, counts, priors: Priors) -> dict:
    """Rough posterior sd of every latent site in the unconstrained space, from the initial values (Laplace-like).

    With n_k = w_k·N_c observations per component: heading offset 1/(√P_θθ·√(n_k+1)) (logit scale), speed
    1/(μρ·√P_ρρ·√(n_k+1)) (log scale), precision factor from the Bartlett decomposition of Wishart(ν + n_k),
    weights from the binomial information of each stick-breaking fraction. A start within a small factor of
    the answer saves most of the SVI steps spent growing or shrinking the scales from one common value.
    """
    w = np.asarray(sites["weights"], np.float64)  # (C, K)
    n_c = np.asarray(counts, np.float64)[:, None]
    n_k = (w * n_c).T  # (K, C)
    rem = 1.0 - np.concatenate([np.zeros_like(w[:, :1]), np.cumsum(w, 1)[:, :-2]], 1)
    frac = np.clip(w[:, :-1] / np.maximum(rem, 1e-12), 1e-6, 1 - 1e-6)
    sd_w = 1.0 / np.sqrt(n_c * rem * frac * (1 - frac) + 0.25)
    tril = np.asarray(sites["precision_tril"], np.float64)  # (K, C, 2, 2)
    a, b, c = tril[..., 0, 0], tril[..., 1, 0], tril[..., 1, 1]
    rho = np.asarray(sites["mu_rho"], np.float64)
    sd_phi = np.minimum(1.0 / (a * np.sqrt(n_k + 1.0)) / (np.pi / 2), 1.8)
    sd_rho = np.minimum(1.0 / (rho * np.sqrt((b * b + c * c) * (n_k + 1.0))), 1.0)
    dof = priors.cov_df + n_k
    sd_tril = np.stack([c / np.sqrt(dof), 1.0 / np.sqrt(2 * dof), 1.0 / np.sqrt(2 * dof)], -1)
    f32 = partial(jnp.asarray, dtype=jnp.float32)
    return {"weights": f32(sd_w), "mu_theta_offset": f32(sd_phi), "mu_rho": f32(sd_rho), "precision_tril": f32(sd_tril)}


def _scale_params(auto, scales: dict) -> dict:
    """Initial values of the guide's scale parameters from per-site unconstrained sds."""
    if isinstance(auto, AutoNormal):
        return {f"{name}_{auto.prefix}_scale": v for name, v in scales.items()}
    flat = jnp.concatenate([jnp.reshape(scales[name], -1) for name in auto._init_locs])
    grouped = jnp.zeros(auto.latent_dim, jnp.float32).at[auto._perm].set(flat).reshape(auto._batch_event)
    return {f"{auto.prefix}_scale": grouped}


# ----------------------------------------------------------------------------- per-cell low-rank guide
class AutoCellLowRankNormal(AutoContinuous):
    """Low-rank multivariate normal per cell over that cell's unconstrained latent values.

    The posterior of the CLiFF model factorises over cells, so a global low-rank guide
    (``AutoLowRankMultivariateNormal``) would spend its rank on nothing; this guide gives every cell its own
    ``rank``-factor covariance over all of its sites (weights, headings, speeds, precisions together), which
    captures within-cell correlations (e.g. μθ–μρ through Σ). ``rank`` defaults to √(latents per cell).
    """

    scale_constraint = constraints.softplus_positive

    def __init__(self, model, *, prefix="auto", init_loc_fn=init_to_uniform, init_scale=0.1, rank=None,
                 plate="cell"):
        if init_scale <= 0:
            raise ValueError(f"init_scale must be > 0, got {init_scale}")
        self._init_scale, self.rank, self._plate = init_scale, rank, plate
        super().__init__(model, prefix=prefix, init_loc_fn=init_loc_fn)

    def _setup_prototype(self, *args, **kwargs):
        super()._setup_prototype(*args, **kwargs)
        n_cells = self._prototype_frame_full_sizes[self._plate]
        per_cell, axes = {}, {}
        for name, value in self._init_locs.items():
            site = self.prototype_trace[name]
            frames = [f for f in site["cond_indep_stack"] if f.name == self._plate]
            if not frames:
                raise ValueError(f"site {name!r} is not inside plate {self._plate!r}")
            axes[name] = len(site["fn"].batch_shape) + frames[0].dim
            per_cell[name] = int(np.prod(jnp.shape(value))) // n_cells
        e = sum(per_cell.values())
        perm, offset = [], 0
        for name, value in self._init_locs.items():
            shape = list(jnp.shape(value))
            moved = [shape[axes[name]]] + shape[: axes[name]] + shape[axes[name] + 1:]
            pos = np.arange(n_cells)[:, None] * e + offset + np.arange(per_cell[name])[None, :]
            perm.append(np.moveaxis(pos.reshape(moved), 0, axes[name]).reshape(-1))
            offset += per_cell[name]
        self._perm = np.concatenate(perm)
        self._batch_event = (n_cells, e)

    def _reshape(self):
        return [ReshapeTransform((self.latent_dim,), self._batch_event), PermuteTransform(self._perm)]

    def _get_posterior(self):
        n_cells, e = self._batch_event
        rank = int(round(math.sqrt(e))) if self.rank is None else int(self.rank)
        grouped = jnp.zeros(self.latent_dim).at[self._perm].set(self._init_latent).reshape(n_cells, e)
        loc = numpyro.param(f"{self.prefix}_loc", grouped)
        cov_factor = numpyro.param(f"{self.prefix}_cov_factor", jnp.zeros((n_cells, e, rank)))
        scale = numpyro.param(f"{self.prefix}_scale", jnp.full((n_cells, e), self._init_scale),
                              constraint=self.scale_constraint)
        base = LowRankMultivariateNormal(loc, cov_factor * scale[..., None], scale * scale)
        return TransformedDistribution(base, self._reshape())

    def get_base_dist(self):
        raise NotImplementedError("AutoCellLowRankNormal has a batched base distribution")

    def median(self, params):
        flat = params[f"{self.prefix}_loc"].reshape(-1)[self._perm]
        return self._unpack_and_constrain(flat, params)


# ----------------------------------------------------------------------------- SVI
class SVIInfo(NamedTuple):
    """What :func:`fit_svi` did: ELBO loss per step [nats], guide parameters, timings [s], buckets."""

    losses: np.ndarray
    params: dict
    theta_ref: jax.Array
    buckets: tuple
    compile_s: float
    run_s: float


class _OrderedELBO(Trace_ELBO):
    """``Trace_ELBO`` (one particle) that adds the sites' log densities in trace order.

    numpyro 0.22's ``Trace_ELBO`` sums over ``set(site names)``, whose order follows Python's per-process string
    hash: the compiled program then differs from run to run and never hits JAX's persistent compilation cache.
    """

    def loss_with_mutable_state(self, rng_key, param_map, model, guide, *args, **kwargs):
        k_model, k_guide = jax.random.split(rng_key)
        guide_lp, guide_trace = log_density(numpyro.handlers.seed(guide, k_guide), args, kwargs, param_map)
        model = numpyro.handlers.replay(numpyro.handlers.seed(model, k_model), guide_trace)
        model_lp, _ = log_density(model, args, kwargs, param_map)
        return {"loss": guide_lp - model_lp, "mutable_state": None}


def _latent_model(buckets, theta_ref, slots=None, *, n_cells: int, priors: Priors):
    """:func:`bucket_model` without its likelihood: the latent sites the guide covers."""
    sample_parameters(n_cells, priors, theta_ref)


def _fast_key(key: jax.Array) -> jax.Array:
    """A key of the ``unsafe_rbg`` PRNG derived from ``key`` (same key, same stream).

    Threefry is unrolled into the compiled program at every draw; the guide draws at every step, and on CPU
    that was a large share of the SVI compile time. ``unsafe_rbg`` is XLA's RngBitGenerator: cheap to compile.
    """
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        if str(jax.random.key_impl(key)) == "unsafe_rbg":
            return key
        data = jax.random.bits(key, (4,), jnp.uint32)
    else:  # raw uint32[2] key
        data = jax.random.bits(jax.random.wrap_key_data(key), (4,), jnp.uint32)
    return jax.random.wrap_key_data(data, impl="unsafe_rbg")


def guide_draws(auto, params: dict, key: jax.Array, num_draws: int, *args) -> dict:
    """``num_draws`` draws of the latent sites (constrained values) from a fitted guide, vectorised with vmap."""

    def one(k):
        tr = numpyro.handlers.trace(numpyro.handlers.seed(numpyro.handlers.substitute(auto, params), k))
        t = tr.get_trace(*args)
        return {name: t[name]["value"] for name in LATENT_SITES}

    return jax.vmap(one)(jax.random.split(key, num_draws))


def _make_guide(model, kind: str, sites: dict, init_scale: float, rank: int | None):
    loc_fn = init_to_value(values=sites)
    if kind == "normal":
        return AutoNormal(model, init_loc_fn=loc_fn, init_scale=init_scale)
    if kind == "lowrank":
        return AutoCellLowRankNormal(model, init_loc_fn=loc_fn, init_scale=init_scale, rank=rank)
    raise SettingsError(f"unknown SVI guide {kind!r}; choose one of {', '.join(GUIDES)}")


def fit_svi(
    cells,
    init: CliffMap,
    priors: Priors | None = None,
    key: jax.Array | None = None,
    *,
    steps: int = 1000,
    num_draws: int = 100,
    guide: str = "normal",
    lr: float = 0.02,
    rank: int | None = None,
    slots: str = "all",
    min_weight: float = 0.0,
    min_count: float = 1.0,
    chunk: int = 100,
    row_length: int = 64,
    fast_compile: bool | None = None,
    progress: bool = True,
    return_info: bool = False,
):
    """Posterior CLiFF map by stochastic variational inference, initialised from a point map (EM).

    :param cells: ``CellObservations`` or ``RaggedCells`` (:mod:`bayes_cliff.maps.cells`): θ [rad], ρ [m/s] per cell.
    :param init: point map with one location per cell, in the same order (EM's MAP): the guide starts at its
        parameters (:func:`init_values`) with Laplace-like scales (:func:`initial_scales`).
    :param priors: :class:`~bayes_cliff.maps.priors.Priors` (default ``Priors()``); ``key``: ``jax.random`` key
        (required).
    :param steps: optimisation steps (Adam, learning rate decaying from ``lr`` to ``lr``/10), all inside one
        compiled ``lax.scan`` together with the initialisation and the draws.
    :param num_draws: posterior draws in the returned map.
    :param guide: ``"normal"`` (``AutoNormal``, mean field) or ``"lowrank"`` (:class:`AutoCellLowRankNormal`).
    :param slots: ``"all"``: the model of :mod:`bayes_cliff.maps.model` over all K slots (the sparse Dirichlet decides
        which are used); ``"active"``: the model restricted to the slots ``init`` uses (see ``slots`` in
        :func:`~bayes_cliff.maps.model.cell_model`), which are then the map's components.
    :param min_count: slots with fewer than this many observations' worth of posterior mean weight
        (E[w_k]·N_c) are masked out, like EM's pruning (an empty slot holds about α of them); ``min_weight``: and
        those whose posterior mean weight is below this. The remaining weights are renormalised per draw;
        ``min_count=0`` keeps every slot (the full posterior of all K slots).
    :param chunk: the progress bar (stderr) moves every ``chunk`` steps.
    :param row_length: observations per row of the likelihood layout (:func:`make_buckets`).
    :param fast_compile: compile without LLVM optimisation (default: for up to :data:`FAST_COMPILE_MAX_OBS`
        padded observations).
    :returns: a :class:`CliffMap` with a leading draw axis (θ in [0, 2π), covariances positive definite), or
        ``(map, SVIInfo)`` with ``return_info``.
    """
    if key is None:
        raise SettingsError("fit_svi needs a jax.random key (key=jax.random.key(seed))")
    priors = priors or Priors()
    ragged = _ragged(cells)
    n_cells = ragged.n_cells
    if init.n_locations != n_cells:
        raise SettingsError(f"init map has {init.n_locations} locations but there are {n_cells} cells")
    buckets = make_buckets(ragged, row_length=row_length)
    counts = ragged.counts
    if slots not in ("all", "active"):
        raise SettingsError(f"slots must be 'all' or 'active', got {slots!r}")
    sites, theta_ref, active = init_values(init, counts, priors)
    used = jnp.asarray(active) if slots == "active" else None
    scales = initial_scales(sites, counts, priors)

    model = partial(bucket_model, n_cells=n_cells, priors=priors)
    # the guide covers the latent part of the model (same sites, no likelihood: a cheap prototype trace)
    auto = _make_guide(partial(_latent_model, n_cells=n_cells, priors=priors), guide, sites, 0.1, rank)
    schedule = optax.exponential_decay(lr, transition_steps=max(steps, 1), decay_rate=0.1)
    svi = SVI(model, auto, numpyro.optim.optax_to_numpyro(optax.adam(schedule)), _OrderedELBO())
    every = max(1, min(chunk, steps))
    bar = None

    def tick(i, loss):
        bar.update(int(i) + 1 - bar.n)
        bar.set_postfix(loss=f"{float(loss):.5g}")

    def run(key, buckets, theta_ref, used):
        # init, every step and the draws in one program: one compile, and the guide's prototype (traced in
        # here) never meets another trace
        k_init, k_draw = jax.random.split(key)
        with numpyro.handlers.seed(rng_seed=k_init):
            auto._setup_prototype(buckets, theta_ref, used)
        state = svi.init(k_init, buckets, theta_ref, used, init_params=_scale_params(auto, scales))

        def body(s, i):
            s, loss = svi.update(s, buckets, theta_ref, used)
            if progress:
                lax.cond(((i + 1) % every == 0) | (i + 1 == steps), lambda: jax.debug.callback(tick, i, loss),
                         lambda: None)
            return s, loss

        state, losses = lax.scan(body, state, jnp.arange(steps))
        params = svi.get_params(state)
        return guide_draws(auto, params, k_draw, num_draws, buckets, theta_ref, used), losses, params

    t0 = time.perf_counter()
    key = _fast_key(key)
    if fast_compile is None:
        fast_compile = sum(int(b.mask.size) for b in buckets) <= FAST_COMPILE_MAX_OBS
    options = {"xla_backend_optimization_level": 0} if fast_compile else None
    compiled = jax.jit(run).lower(key, buckets, theta_ref, used).compile(compiler_options=options)
    compile_s = time.perf_counter() - t0
    bar = tqdm(total=steps, desc="SVI", unit="step", disable=not progress, leave=False)
    with bar:
        latents, losses, params = compiled(key, buckets, theta_ref, used)
        losses = np.asarray(losses)
    run_s = time.perf_counter() - t0 - compile_s
    if losses.size and not np.isfinite(losses[-1]):
        warnings.warn("SVI ended with a non-finite ELBO; the posterior draws may be unusable", DataWarning,
                      stacklevel=2)
    post = posterior_map_from_sites(latents, theta_ref, ragged, init, min_weight=min_weight, min_count=min_count,
                                    slots=None if used is None else active)
    if return_info:
        return post, SVIInfo(losses, params, theta_ref, buckets, compile_s, run_s)
    return post


def posterior_map_from_sites(latents: dict, theta_ref, cells, init: CliffMap, *, min_weight: float = 0.0,
                             min_count: float = 1.0, slots=None):
    """Assemble a posterior :class:`CliffMap` from latent site draws (leading draw axis).

    ``slots`` (C, K): the used slots of a restricted fit (they are the mask); otherwise slots are kept by
    ``min_count`` / ``min_weight`` on the posterior mean weights (see :func:`fit_svi`).
    """
    p = site_values_to_params({k: jnp.asarray(latents[k]) for k in LATENT_SITES}, theta_ref)
    w = np.asarray(p["weights"], np.float64)
    n_draws = w.shape[0]
    mean_w = w.mean(0)
    n_obs = np.asarray(cells.counts, np.float64)[:, None]
    active = (mean_w >= min_weight) & (mean_w * n_obs >= min_count) if slots is None else np.asarray(slots, bool)
    active[np.arange(len(active)), np.argmax(mean_w, 1)] = True
    w = np.where(active, w, 0.0)
    w = w / w.sum(-1, keepdims=True)
    covs, n_bad = repair_covariances(np.asarray(p["covs"]), np.broadcast_to(active, w.shape))
    if n_bad:
        warnings.warn(f"{n_bad} posterior covariance draw(s) were not positive definite after float32 rounding; "
                      f"repaired (eigenvalues floored at {COV_FLOOR:g})", DataWarning,
                      stacklevel=3)
    means = np.asarray(p["means"], np.float64)
    means[..., 0] = np.where(means[..., 0] >= TWO_PI, 0.0, means[..., 0])
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return CliffMap(
        centres=f32(cells.centres),
        weights=f32(w),
        means=f32(means),
        covs=f32(covs),
        mask=jnp.asarray(np.broadcast_to(active, (n_draws, *active.shape))),
        observation_ratio=f32(cells.observation_ratio),
        motion_ratio=f32(cells.motion_ratio),
        counts=jnp.asarray(np.asarray(cells.counts), jnp.int32),
        resolution=init.resolution,
        radius=init.radius,
    )


# ----------------------------------------------------------------------------- NUTS
def centre_angles(theta, sample_axes=(0, 1)):
    """Unwrap angles [rad] to within ±π of their circular mean over ``sample_axes`` (numpy, same shape)."""
    theta = np.asarray(theta, np.float64)
    mean = np.arctan2(np.sin(theta).mean(sample_axes, keepdims=True), np.cos(theta).mean(sample_axes, keepdims=True))
    return mean + wrap_pi(theta - mean)


def fit_nuts(
    cells,
    cell_indices,
    priors: Priors | None = None,
    key: jax.Array | None = None,
    num_warmup: int = 500,
    num_samples: int = 500,
    num_chains: int = 2,
    *,
    init: CliffMap | None = None,
    slots: str = "active",
    jitter: float = 0.1,
    chain_method: str | None = None,
    progress_bar: bool = False,
):
    """NUTS on a handful of cells -> ArviZ ``xarray.DataTree`` with dims (chain, draw, cell, component, ...).

    :param cells: ``CellObservations`` / ``RaggedCells``; ``cell_indices``: which cells (a few).
    :param init: a point map with one location per cell (EM's MAP); None: EM is run on these cells.
        Each chain starts at its parameters plus N(0, ``jitter``²) noise in the unconstrained space, and the
        heading references θref are its headings, so every chain explores the same labelling of the components.
    :param slots: ``"active"`` (default): the model restricted to the slots EM kept (``slots`` of
        :func:`~bayes_cliff.maps.model.cell_model`); ``"all"``: all K slots. With all slots the posterior is
        multimodal (an empty slot can split a busy component: seen with α = 0.5), so chains may sit in different
        modes and R-hat then compares modes; the restricted posterior is the one EM's map and the SVI map describe.
    :param chain_method: default ``"parallel"`` when there are enough devices
        (``numpyro.set_host_device_count`` before JAX starts), else ``"sequential"``.

    Posterior variables: the model's sites (``weights``, ``mu_theta_offset``, ``mu_rho``, ``precision_tril``) and
    the deterministic ``mu_theta`` (centred, see the module docstring) and ``cov``; with ``slots="active"``
    ``weights`` are renormalised over the used slots (unused slots: NaN) and group ``constant_data`` holds
    ``active``. R-hat / ESS: ``arviz.rhat(dt)``, ``arviz.ess(dt)``, ``arviz.summary(dt)`` (unused slots are NaN).
    """
    import arviz as az
    import xarray as xr

    if key is None:
        raise SettingsError("fit_nuts needs a jax.random key (key=jax.random.key(seed))")
    priors = priors or Priors()
    if slots not in ("all", "active"):
        raise SettingsError(f"slots must be 'all' or 'active', got {slots!r}")
    idx = np.atleast_1d(np.asarray(cell_indices, np.int64))
    sub_cells = _ragged(cells).take(idx)
    padded = sub_cells.padded()
    values, mask = jnp.asarray(padded.values, jnp.float32), jnp.asarray(padded.mask, bool)
    k = priors.n_components
    model = partial(cell_model, priors=priors, likelihood="fast")
    if chain_method is None:
        chain_method = "parallel" if jax.local_device_count() >= num_chains else "sequential"

    k_init, k_jitter, k_run = jax.random.split(key, 3)
    if init is None:
        from bayes_cliff.maps.em import fit_em

        sub = fit_em(sub_cells, priors, k_init, progress=False)
        if sub.n_locations != len(idx):
            raise SettingsError("EM dropped one of the chosen cells (non-finite fit); pass init=")
    else:
        point = init.posterior_mean()
        sub = dataclasses.replace(point, centres=point.centres[idx], weights=point.weights[idx],
                                  means=point.means[idx], covs=point.covs[idx], mask=point.mask[idx],
                                  observation_ratio=point.observation_ratio[idx], motion_ratio=point.motion_ratio[idx],
                                  counts=point.counts[idx])
    sites, theta_ref, active = init_values(sub, np.asarray(mask.sum(1)), priors)
    used = jnp.asarray(active) if slots == "active" else None
    args, kwargs = (values, mask), {"theta_ref": theta_ref, "slots": used}

    # NUTS on a jitted potential (HMC's initialisation runs eagerly; op by op it cost more than the sampling)
    @jax.jit
    def potential(u):
        return potential_energy(model, args, kwargs, u)

    @jax.jit
    def start(key):
        u = unconstrain_fn(model, args, kwargs, sites)
        keys = jax.random.split(key, len(u))
        return {name: v[None] + jitter * jax.random.normal(kk, (num_chains, *v.shape))
                for (name, v), kk in zip(u.items(), keys, strict=True)}

    init_params = start(k_jitter)
    if num_chains == 1:
        init_params = {n: v[0] for n, v in init_params.items()}
    mcmc = MCMC(NUTS(potential_fn=potential), num_warmup=num_warmup, num_samples=num_samples,
                num_chains=num_chains, chain_method=chain_method, progress_bar=progress_bar)
    mcmc.run(k_run, init_params=init_params, extra_fields=("diverging", "num_steps", "energy"))
    unconstrained = mcmc.get_samples(group_by_chain=True)
    to_model = jax.jit(jax.vmap(jax.vmap(lambda u: constrain_fn(model, args, kwargs, u, return_deterministic=True))))
    samples = {n: np.asarray(v) for n, v in to_model(unconstrained).items() if n in (*LATENT_SITES, "mu_theta", "cov")}
    extra = mcmc.get_extra_fields(group_by_chain=True)

    coords = {"cell": idx, "component": np.arange(k), "var": ["theta", "rho"], "var2": ["theta", "rho"]}
    dims = {
        "weights": ["cell", "component"],
        "mu_theta_offset": ["component", "cell"],
        "mu_rho": ["component", "cell"],
        "precision_tril": ["component", "cell", "var", "var2"],
        "mu_theta": ["cell", "component"],
        "cov": ["cell", "component", "var", "var2"],
    }
    stats = {"diverging": np.asarray(extra["diverging"]), "n_steps": np.asarray(extra["num_steps"]),
             "energy": np.asarray(extra["energy"])}
    dt = az.from_dict({"posterior": samples, "sample_stats": stats}, coords=coords, dims=dims,
                      attrs={"posterior": {"inference_library": "numpyro",
                                           "inference_library_version": numpyro.__version__}})
    post = dt["posterior"].to_dataset().transpose("chain", "draw", "cell", "component", ...)
    post["mu_theta"] = post["mu_theta"].copy(data=centre_angles(post["mu_theta"].values))
    post["mu_theta"].attrs.update(units="rad", circular="centred on its circular mean; mod 2pi for [0, 2pi)")
    act = xr.DataArray(np.asarray(active, bool), dims=("cell", "component"), coords={"cell": idx})
    if slots == "active":
        w = post["weights"].where(act)
        post["weights"] = w / w.sum("component")
        for name in ("mu_theta", "cov"):
            post[name] = post[name].where(act)
        post["mu_rho"] = post["mu_rho"].where(act.transpose())
    dt["posterior"] = post
    dt["constant_data"] = xr.Dataset({"active": act, "count": ("cell", np.asarray(sub_cells.counts))},
                                     coords={"cell": idx})
    return dt


# ----------------------------------------------------------------------------- ArviZ view of a posterior map
def posterior_datatree(posterior_map: CliffMap):
    """A posterior map as an ArviZ ``xarray.DataTree``.

    Group ``posterior``: ``weight``, ``theta`` (centred, see the module docstring) [rad], ``rho`` [m/s],
    ``cov`` (var, var2 over (θ, ρ)), dims (chain = 1, draw, cell, component[, var, var2]) with coords x, y [m]
    per cell. Group ``constant_data``: ``active`` (cell, component), ``observation_ratio``, ``motion_ratio``,
    ``count``. ``arviz.summary(dt)`` gives circular-correct statistics of the headings.
    """
    import xarray as xr

    from bayes_cliff.maps.cliffmap import to_dataset

    if posterior_map.n_draws is None:
        raise ValueError("posterior_datatree() needs a posterior map (with a draw axis)")
    ds = to_dataset(posterior_map)
    ds = ds.assign_coords(cell=np.arange(posterior_map.n_locations), component=np.arange(posterior_map.n_components))
    ds["theta"] = ds["theta"].copy(data=centre_angles(ds["theta"].values))
    ds["theta"].attrs.update(units="rad", circular="centred on its circular mean; mod 2pi for [0, 2pi)")
    ds["rho"].attrs.update(units="m/s")
    post = ds[["weight", "theta", "rho", "cov"]]
    const = xr.Dataset(
        {"active": ds["active"].isel(chain=0, draw=0, drop=True), "observation_ratio": ds["observation_ratio"],
         "motion_ratio": ds["motion_ratio"], "count": ds["count"]},
    )
    return xr.DataTree.from_dict({"posterior": post, "constant_data": const}, name="posterior_map")
