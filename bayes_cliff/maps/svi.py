"""Posterior CLiFF maps by NumPyro SVI over every cell at once, initialised from EM's point map.

:func:`fit_svi` -> a posterior :class:`~bayes_cliff.maps.cliffmap.CliffMap` (``n_draws`` draws on a leading axis).
The guide is mean field (``AutoNormal``) or low rank per cell (:class:`AutoCellLowRankNormal`); it starts at the
EM map (:func:`~bayes_cliff.maps.posterior.init_values`) with Laplace-like scales (:func:`initial_scales`), and
the initialisation, every optimisation step and the draws run as one compiled program. The draws become a map
in :func:`~bayes_cliff.maps.posterior.posterior_map_from_sites`; NUTS on a few cells, to check the posterior, is
:func:`bayes_cliff.maps.nuts.fit_nuts`.
"""

from __future__ import annotations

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
from numpyro.infer import SVI, Trace_ELBO, init_to_value
from numpyro.infer.autoguide import AutoContinuous, AutoNormal
from numpyro.infer.initialization import init_to_uniform
from numpyro.infer.util import log_density
from tqdm.auto import tqdm

from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.maps.cells import as_ragged, pack_rows
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.model import LATENT_SITES, Bucket, bucket_model, sample_parameters
from bayes_cliff.maps.posterior import init_values, posterior_map_from_sites
from bayes_cliff.maps.priors import Priors

GUIDES = ("normal", "lowrank")


# ----------------------------------------------------------------------------- data layout
def make_buckets(cells, *, row_length: int = 64) -> tuple[Bucket, ...]:
    """Cut every cell's observations into rows of ``row_length`` (the last row of a cell padded): one bucket.

    ``cells``: ``CellObservations`` or ``RaggedCells``. The bucket's ``index`` gives each row's cell, so a cell may
    own several rows; padding stays under one row per cell, and one row shape means one compiled likelihood.
    """
    packed = pack_rows(as_ragged(cells, "make_buckets"), int(row_length))
    return (Bucket(jnp.asarray(packed.row_cell, jnp.int32), jnp.asarray(packed.values, jnp.float32),
                   jnp.asarray(packed.mask, bool)),)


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


class _StepBar:
    """A tqdm bar over SVI steps, moved from inside the compiled program (``jax.debug.callback``), opened once
    compilation is done."""

    def __init__(self, steps: int, enabled: bool):
        self.steps, self.enabled, self.bar = steps, enabled, None

    def tick(self, i, loss):
        self.bar.update(int(i) + 1 - self.bar.n)
        self.bar.set_postfix(loss=f"{float(loss):.5g}")

    def open(self):
        self.bar = tqdm(total=self.steps, desc="SVI", unit="step", disable=not self.enabled, leave=False)
        return self.bar


def _svi_program(svi: SVI, auto, scales: dict, *, steps: int, num_draws: int, every: int, tick=None):
    """The whole fit as one function of (key, buckets, theta_ref, used): the guide's prototype, ``svi.init``,
    ``steps`` updates in a ``lax.scan`` (``tick(i, loss)`` every ``every`` steps) and ``num_draws`` guide draws.

    One program means one compile, and the guide's prototype (traced in here) never meets another trace.
    Returns (latent draws, losses (steps,), guide parameters).
    """

    def run(key, buckets, theta_ref, used):
        k_init, k_draw = jax.random.split(key)
        with numpyro.handlers.seed(rng_seed=k_init):
            auto._setup_prototype(buckets, theta_ref, used)
        state = svi.init(k_init, buckets, theta_ref, used, init_params=_scale_params(auto, scales))

        def body(s, i):
            s, loss = svi.update(s, buckets, theta_ref, used)
            if tick is not None:
                lax.cond(((i + 1) % every == 0) | (i + 1 == steps), lambda: jax.debug.callback(tick, i, loss),
                         lambda: None)
            return s, loss

        state, losses = lax.scan(body, state, jnp.arange(steps))
        params = svi.get_params(state)
        return guide_draws(auto, params, k_draw, num_draws, buckets, theta_ref, used), losses, params

    return run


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
    fast_compile_max_obs: int = 100_000,
    progress: bool = True,
    return_info: bool = False,
):
    """Posterior CLiFF map by stochastic variational inference, initialised from a point map (EM).

    :param cells: ``CellObservations`` or ``RaggedCells`` (:mod:`bayes_cliff.maps.cells`): θ [rad], ρ [m/s] per cell.
    :param init: point map with one location per cell, in the same order (EM's MAP): the guide starts at its
        parameters (:func:`~bayes_cliff.maps.posterior.init_values`) with Laplace-like scales
        (:func:`initial_scales`).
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
    :param fast_compile: compile without LLVM optimisation (about half the compile time; the run time of small
        problems hardly changes); default: when there are at most ``fast_compile_max_obs`` padded observations.
    :returns: a posterior :class:`CliffMap` (``n_draws = num_draws``; θ in [0, 2π), covariances positive
        definite), or ``(map, SVIInfo)`` with ``return_info``.
    """
    if key is None:
        raise SettingsError("fit_svi needs a jax.random key (key=jax.random.key(seed))")
    priors = priors or Priors()
    ragged = as_ragged(cells, "fit_svi")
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
    bar = _StepBar(steps, progress)
    run = _svi_program(svi, auto, scales, steps=steps, num_draws=num_draws, every=max(1, min(chunk, steps)),
                       tick=bar.tick if progress else None)

    t0 = time.perf_counter()
    key = _fast_key(key)
    if fast_compile is None:
        fast_compile = sum(int(b.mask.size) for b in buckets) <= fast_compile_max_obs
    options = {"xla_backend_optimization_level": 0} if fast_compile else None
    compiled = jax.jit(run).lower(key, buckets, theta_ref, used).compile(compiler_options=options)
    compile_s = time.perf_counter() - t0
    with bar.open():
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
