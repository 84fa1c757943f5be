"""NUTS on a handful of cells of the NumPyro cell model -> an ArviZ ``xarray.DataTree`` for R-hat / ESS.

:func:`fit_nuts` checks a posterior map (:mod:`bayes_cliff.maps.laplace`, :mod:`bayes_cliff.maps.svi`) on a few
cells. Each (cell, chain) is one NUTS chain of its own (own step size, own dense mass matrix), all of them vmapped
in one jitted program built from :func:`numpyro.infer.hmc.hmc`; cells are run in buckets of similar size
(:func:`size_buckets`). Every chain starts at the map (posterior mean, prior-only slots left out) plus a small
jitter, so all chains share the map's labelling; draws are then relabelled to the map's components by whole
components (:mod:`bayes_cliff.maps.relabel`, ``cost="kl"``), as the map's own draws are in :func:`compare_sd`.
``temperatures`` runs replica exchange (parallel tempering over likelihood powers, :func:`_swap`);
:func:`fit_nuts_rerun` reruns the cells whose plain chains did not mix, longer (thinned) and optionally tempered.
The target is the model of
:func:`~bayes_cliff.maps.model.cell_model` restricted to the map's slots, with each cell's likelihood raised to a
power s (:func:`tempered_model`): s = n_eff / n reproduces the posterior the Laplace map describes when it counts
evidence by people (:func:`bayes_cliff.maps.laplace.effective_counts`), s = 1 the posterior with independent
rows. Headings leave centred (:func:`~bayes_cliff.maps.posterior.centre_angles`), so ArviZ's linear summaries are
the circular ones.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import pandas as pd
from numpyro.infer.util import constrain_fn, potential_energy, unconstrain_fn

from bayes_cliff.angles import wrap_pi
from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.cells import RaggedCells, as_ragged
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.em import fit_em
from bayes_cliff.maps.model import LATENT_SITES, sample_parameters, swgmm_loglik
from bayes_cliff.maps.posterior import centre_angles, init_values
from bayes_cliff.maps.priors import Priors
from bayes_cliff.maps.relabel import RelabelInfo, apply_permutation, relabel_permutation


def _start_map(sub_cells: RaggedCells, idx: np.ndarray, init: CliffMap | None, priors: Priors, key) -> CliffMap:
    """The point map the chains start from: ``init`` at the chosen cells, or EM on them (``init=None``)."""
    if init is not None:
        return init.posterior_mean().take(idx)
    sub = fit_em(sub_cells, priors, key, progress=False)
    if sub.n_locations != len(idx):
        raise SettingsError("EM dropped one of the chosen cells (non-finite fit); pass init=")
    return sub


def tempered_model(values, mask, priors: Priors, theta_ref=None, slots=None, scale=None):
    """:func:`~bayes_cliff.maps.model.cell_model` (``likelihood="fast"``) with each cell's likelihood raised to the
    power ``scale`` (C,) (None: 1): the posterior p(θ) p(x | θ)^s that the Laplace map describes when it counts
    evidence by people (:func:`bayes_cliff.maps.laplace.effective_counts`, s = n_eff / n)."""
    values = jnp.asarray(values, jnp.float32)
    mask = jnp.asarray(mask, bool)
    sites = sample_parameters(mask.shape[0], priors, theta_ref)
    theta = jnp.swapaxes(sites["mu_theta_offset"], 0, 1)
    theta = theta if theta_ref is None else theta + theta_ref
    ll = swgmm_loglik(sites["weights"], theta, jnp.swapaxes(sites["mu_rho"], 0, 1),
                      jnp.swapaxes(sites["precision_tril"], 0, 1), values[..., 0], values[..., 1], mask, slots)
    with numpyro.plate("cell", mask.shape[0], dim=-1):
        numpyro.factor("obs_loglik", ll if scale is None else scale * ll)


def _one_cell(priors: Priors):
    """``potential_fn_gen`` of one cell (its arrays without the cell axis) for :func:`numpyro.infer.hmc.hmc`."""

    def args(values, mask, theta_ref, slots, scale):
        return (values[None], mask[None], priors), {"theta_ref": theta_ref[None], "slots": slots[None],
                                                    "scale": scale[None]}

    def gen(values, mask, theta_ref, slots, scale):
        a, kw = args(values, mask, theta_ref, slots, scale)
        return lambda u: potential_energy(tempered_model, a, kw, u)

    return gen, args


class _Lanes(NamedTuple):
    """One NUTS chain per lane (cell × chain), the lanes vmapped: per-lane data and start (no cell axis)."""

    values: jax.Array  # (L, N, 2)
    mask: jax.Array  # (L, N)
    theta_ref: jax.Array  # (L, K)
    slots: jax.Array  # (L, K)
    scale: jax.Array  # (L,)


def _swap(state, lanes: _Lanes, gen, n_temps: int, parity, key):
    """One replica-exchange sweep: lanes are (group, temperature) with the temperature fastest; the pairs
    (t, t + 1) with t ≡ ``parity`` (mod 2) propose to swap positions, accepted with probability
    min(1, exp(U_t(z_t) + U_t+1(z_t+1) − U_t(z_t+1) − U_t+1(z_t))) (U: each lane's tempered potential).
    Each lane keeps its own step size and mass matrix. Returns (state, (L,) bool: the pair (t, t + 1) that lane t
    leads swapped)."""
    n = lanes.mask.shape[0]
    lane = jnp.arange(n)
    t = lane % n_temps
    up = (t % 2 == parity) & (t + 1 < n_temps)
    down = ((t + 1) % 2 == parity) & (t >= 1)
    partner = jnp.where(up, lane + 1, jnp.where(down, lane - 1, lane))
    z_p = jax.tree.map(lambda v: v[partner], state.z)
    u_p, g_p = jax.vmap(lambda ln, z: jax.value_and_grad(gen(*ln))(z))(tuple(lanes), z_p)
    d = state.potential_energy - u_p  # U_lane(z_lane) − U_lane(z_partner)
    lower = jnp.where(down, partner, lane)
    log_u = jnp.log(jax.random.uniform(key, (n,)))[lower]  # one uniform per pair
    accept = (partner != lane) & (log_u < d + d[partner])

    def pick(old, new):
        return jnp.where(accept.reshape((n,) + (1,) * (old.ndim - 1)), new, old)

    state = state._replace(z=jax.tree.map(pick, state.z, z_p), z_grad=jax.tree.map(pick, state.z_grad, g_p),
                           potential_energy=pick(state.potential_energy, u_p))
    return state, accept & up


def _sampler(priors: Priors, num_warmup: int, target_accept: float, dense_mass: bool, max_tree_depth: int,
             n_temps: int = 1):
    """(init(keys, u0, lanes), advance(state, lanes, key, n)) of per-lane NUTS, jitted and vmapped over lanes;
    with ``n_temps`` > 1 a replica-exchange sweep (:func:`_swap`) follows every NUTS step (parities alternate)."""
    from numpyro.infer.hmc import hmc

    gen, _ = _one_cell(priors)
    init_kernel, sample_kernel = hmc(potential_fn_gen=gen, algo="NUTS")

    def init_one(key, u0, lane):
        return init_kernel(u0, num_warmup, target_accept_prob=target_accept, dense_mass=dense_mass,
                           max_tree_depth=max_tree_depth, model_args=tuple(lane), rng_key=key)

    def advance_one(state, lane, n: int):
        def step(s, _):
            s = sample_kernel(s, model_args=tuple(lane))
            return s, (s.z, s.diverging, s.num_steps, s.energy, jnp.zeros((), bool))

        return jax.lax.scan(step, state, None, length=n)

    def advance_tempered(state, lanes, key, n: int):
        kernel = jax.vmap(lambda st, ln: sample_kernel(st, model_args=tuple(ln)))

        def step(s, i):
            s, acc = _swap(kernel(s, lanes), lanes, gen, n_temps, i % 2, jax.random.fold_in(key, i))
            return s, (s.z, s.diverging, s.num_steps, s.energy, acc)

        state, out = jax.lax.scan(step, state, jnp.arange(n))
        return state, jax.tree.map(lambda v: jnp.swapaxes(v, 0, 1), out)  # (n, L, ...) -> (L, n, ...)

    init = jax.jit(jax.vmap(init_one))
    if n_temps > 1:
        return init, jax.jit(advance_tempered, static_argnums=3)
    plain = jax.jit(jax.vmap(advance_one, in_axes=(0, 0, None)), static_argnums=2)
    return init, lambda state, lanes, key, n: plain(state, lanes, n)


def _run_lanes(priors, lanes: _Lanes, u0: dict, key, *, num_warmup, num_samples, target_accept, dense_mass,
               max_tree_depth, progress_bar, n_temps: int = 1, chunk: int = 100):
    """Warm-up then sampling of every lane, ``chunk`` iterations per jitted call (tqdm over them):
    (unconstrained draws {site: (L, D, ...)}, extra fields {name: (L, D)}; ``swapped``: replica exchanges)."""
    from tqdm.auto import tqdm

    init, advance = _sampler(priors, num_warmup, target_accept, dense_mass, max_tree_depth, n_temps)
    n_lanes = lanes.mask.shape[0]
    k_swap = jax.random.fold_in(key, 7919)
    state = init(jax.random.split(key, n_lanes), u0, lanes)
    total = num_warmup + num_samples
    draws, extra = [], []
    with tqdm(total=total, disable=not progress_bar, desc="NUTS", unit="it") as bar:
        done = 0
        while done < total:  # warm-up chunks end at num_warmup exactly, so no draw mixes the two phases
            n = min(chunk, num_warmup - done) if done < num_warmup else min(chunk, total - done)
            state, (z, div, steps, energy, swapped) = advance(state, lanes, jax.random.fold_in(k_swap, done), n)
            if done >= num_warmup:
                draws.append(jax.device_get(z))
                extra.append((np.asarray(div), np.asarray(steps), np.asarray(energy), np.asarray(swapped)))
            done += n
            bar.update(n)
    z = {name: np.concatenate([d[name] for d in draws], 1) for name in draws[0]}
    fields = {name: np.concatenate([e[i] for e in extra], 1)
              for i, name in enumerate(("diverging", "num_steps", "energy", "swapped"))}
    return z, fields


def _constrain(priors, lanes: _Lanes, z: dict) -> dict:
    """Unconstrained lane draws (L, D, ...) -> the model's sites and ``mu_theta``, ``cov`` (L, D, <one cell>).
    The deterministic sites do not read the data, so the model runs here on one masked-out observation."""
    _, args = _one_cell(priors)
    n = lanes.mask.shape[0]
    light = lanes._replace(values=jnp.zeros((n, 1, 2), jnp.float32), mask=jnp.zeros((n, 1), bool))

    def one(lane_args, u):
        a, kw = args(*lane_args)
        return constrain_fn(tempered_model, a, kw, u, return_deterministic=True)

    fn = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, 0)))
    out = fn(tuple(light), z)
    return {n: np.asarray(v) for n, v in out.items() if n in (*LATENT_SITES, "mu_theta", "cov")}


def size_buckets(counts, base: int = 2, smallest: int = 16) -> np.ndarray:
    """Padded width of each cell's bucket: the smallest ``smallest``·``base``^j ≥ its count (cells of one bucket
    run vmapped together, so a sparse cell is not padded to the busiest cell's size)."""
    counts = np.maximum(np.asarray(counts, np.int64), 1)
    j = np.ceil(np.log(np.maximum(counts / smallest, 1.0)) / np.log(base) - 1e-9).astype(np.int64)
    return (smallest * base ** np.maximum(j, 0)).astype(np.int64)


def _run_buckets(priors, lanes: _Lanes, u0: dict, counts_per_lane: np.ndarray, key, **kw):
    """:func:`_run_lanes` once per size bucket (:func:`size_buckets`), lanes trimmed to the bucket's width;
    results back in lane order."""
    width = size_buckets(counts_per_lane)
    z_all, extra_all = {}, {}
    for b, w in enumerate(np.unique(width)):
        sel = np.flatnonzero(width == w)
        sub = _Lanes(lanes.values[sel, :w], lanes.mask[sel, :w], *(a[sel] for a in lanes[2:]))
        z, extra = _run_lanes(priors, sub, {n: v[sel] for n, v in u0.items()}, jax.random.fold_in(key, b), **kw)
        for store, part in ((z_all, z), (extra_all, extra)):
            for name, v in part.items():
                if name not in store:
                    store[name] = np.zeros((len(width), *v.shape[1:]), v.dtype)
                store[name][sel] = v
    return z_all, extra_all


def _to_chains(samples: dict, n_cells: int, n_chains: int) -> dict:
    """Lane-major draws (C·chains, D, <one cell>) -> (chain, draw, C, K, ...) for cell-major sites and
    (chain, draw, K, C, ...) for component-major ones (the layout of :func:`~bayes_cliff.maps.model.cell_model`)."""
    out = {}
    for name, v in samples.items():
        v = v.reshape(n_cells, n_chains, *v.shape[1:])  # (C, chain, D, ...one-cell site...)
        if name in ("weights", "mu_theta", "cov"):  # one-cell shape (1, K, ...)
            out[name] = np.moveaxis(v[:, :, :, 0], 0, 2)
        else:  # (K, 1, ...)
            out[name] = np.moveaxis(v[:, :, :, :, 0], 0, 3)
    return out


def relabel_samples(samples: dict, reference: CliffMap, active: np.ndarray, theta_ref, *,
                    cost: str = "kl") -> tuple[dict, RelabelInfo]:
    """NUTS samples (chain, draw, ...) with every draw's components matched to ``reference`` (the start map)
    by :func:`bayes_cliff.maps.relabel.relabel_permutation` (``cost="kl"``: whole components, weights, means and
    covariances; ``"means"``: means only); ``mu_theta_offset`` is recomputed against the relabelled slot's
    reference heading. Component-first sites (K, C, ...) are permuted on their component axis."""
    ref_m, ref_c = np.asarray(reference.means, np.float64), np.asarray(reference.covs, np.float64)
    ref_var = np.stack([ref_c[..., 0, 0], ref_c[..., 1, 1]], -1)
    rho_cm = np.swapaxes(samples["mu_rho"], -1, -2)  # (chain, draw, C, K)
    ref_w = np.asarray(reference.weights, np.float64)
    perm, info = relabel_permutation(samples["mu_theta"], rho_cm, ref_m[..., 0], ref_m[..., 1], ref_var, active,
                                     cost=cost, covs=samples["cov"], ref_covs=ref_c, weights=samples["weights"],
                                     ref_weights=ref_w)
    out = dict(samples)
    for name in ("weights", "mu_theta", "cov"):  # cell-major (chain, draw, C, K, ...)
        out[name] = apply_permutation(samples[name], perm, 3)
    for name in ("mu_rho", "precision_tril"):  # component-major (chain, draw, K, C, ...)
        moved = np.swapaxes(samples[name], 2, 3)
        out[name] = np.swapaxes(apply_permutation(moved, perm, 3), 2, 3)
    offset = wrap_pi(out["mu_theta"] - np.asarray(theta_ref, np.float64))  # (chain, draw, C, K)
    out["mu_theta_offset"] = np.swapaxes(offset, -1, -2).astype(np.float32)
    return out, info


def _datatree(samples: dict, extra: dict, idx: np.ndarray, k: int, active: np.ndarray, restricted: bool, counts):
    """The ArviZ DataTree of :func:`fit_nuts` (headings centred; unused slots NaN when ``restricted``)."""
    import arviz as az
    import xarray as xr

    coords = {"cell": idx, "component": np.arange(k), "var": ["theta", "rho"], "var2": ["theta", "rho"]}
    dims = {  # after (chain, draw)
        "weights": ["cell", "component"],
        "mu_theta_offset": ["component", "cell"],
        "mu_rho": ["component", "cell"],
        "precision_tril": ["component", "cell", "var", "var2"],
        "mu_theta": ["cell", "component"],
        "cov": ["cell", "component", "var", "var2"],
        "diverging": ["cell"], "n_steps": ["cell"], "energy": ["cell"],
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
    if restricted:
        w = post["weights"].where(act)
        post["weights"] = w / w.sum("component")
        for name in ("mu_theta", "cov"):
            post[name] = post[name].where(act)
        post["mu_rho"] = post["mu_rho"].where(act.transpose())
    dt["posterior"] = post
    dt["constant_data"] = xr.Dataset({"active": act, "count": ("cell", np.asarray(counts))}, coords={"cell": idx})
    return dt


def _lane_starts(model, args, kwargs, sites, lane_cell: np.ndarray, key, jitter: float) -> dict:
    """Unconstrained start of every lane: its cell's start ``sites`` + N(0, jitter²) noise, shapes of one cell."""
    u = unconstrain_fn(model, args, kwargs, sites)
    out = {}
    for kk, (name, v) in zip(jax.random.split(key, len(u)), sorted(u.items()), strict=True):
        v = np.asarray(v)
        one = v[lane_cell][:, None] if name == "weights" else np.moveaxis(v[:, lane_cell], 1, 0)[:, :, None]
        out[name] = jnp.asarray(one) + jitter * jax.random.normal(kk, one.shape)
    return out


def check_temperatures(temperatures) -> np.ndarray:
    beta = np.atleast_1d(np.asarray(temperatures, np.float64))
    if not (beta[0] == 1.0 and np.isfinite(beta).all() and (beta > 0).all() and (np.diff(beta) < 0).all()):
        raise SettingsError(f"temperatures must start at 1 and decrease, all > 0, got {beta.tolist()}")
    return beta


def fit_nuts(
    cells,
    cell_indices,
    priors: Priors | None = None,
    key: jax.Array | None = None,
    num_warmup: int = 1000,
    num_samples: int = 1000,
    num_chains: int = 4,
    *,
    init: CliffMap | None = None,
    slots: str = "active",
    jitter: float = 0.05,
    scale=None,
    progress_bar: bool = False,
    relabel: bool = True,
    target_accept: float = 0.9,
    dense_mass: bool = True,
    max_tree_depth: int = 8,
    chain_method: str | None = None,
    temperatures=(1.0,),
    thin: int = 1,
):
    """NUTS on a handful of cells -> ArviZ ``xarray.DataTree`` with dims (chain, draw, cell, component, ...).

    Every (cell, chain) is its own NUTS chain with its own step size and (dense) mass matrix, all of them vmapped
    in one program (:func:`numpyro.infer.hmc.hmc`), so a sparse cell does not take the busy cells' step size.

    :param cells: ``CellObservations`` / ``RaggedCells``; ``cell_indices``: which cells (a few).
    :param init: a point map with one location per cell (EM's MAP), or a posterior map (its posterior mean,
        which leaves out prior-only slots, ``CliffMap.prior_only``); None: EM is run on these cells. Each chain
        starts at its parameters plus N(0, ``jitter``²) noise in the unconstrained space, and the heading
        references θref are its headings, so every chain starts in the same mode and labelling of the components.
    :param slots: ``"active"`` (default): the model restricted to the map's slots (``slots`` of
        :func:`~bayes_cliff.maps.model.cell_model`); ``"all"``: all K slots (multimodal: an empty slot can split
        a busy component).
    :param scale: (C,) power of each cell's likelihood (:func:`tempered_model`; the Laplace map's
        s = n_eff / n from :func:`bayes_cliff.maps.laplace.effective_counts`); None: 1 (rows independent).
    :param temperatures: inverse temperatures β of replica exchange (parallel tempering), 1 first, then
        decreasing (e.g. ``(1, 0.6, 0.36, 0.22)``): every chain runs one replica per β on the likelihood raised to
        β·s, neighbouring replicas propose to swap positions after every NUTS step, and only the β = 1 replica is
        kept (T times the cost; ``posterior.attrs["swap_accept"]``: acceptance per neighbouring pair). Default
        ``(1.0,)``: plain NUTS.
    :param thin: keep every ``thin``-th of the ``num_samples`` draws of each chain.
    :param chain_method: ignored (kept for callers of the earlier version: the chains are always vmapped).

    Posterior variables: the model's sites (``weights``, ``mu_theta_offset``, ``mu_rho``, ``precision_tril``) and
    the deterministic ``mu_theta`` (centred, see :mod:`bayes_cliff.maps.posterior`) and ``cov``; with
    ``slots="active"`` ``weights`` are renormalised over the used slots (unused slots: NaN) and group
    ``constant_data`` holds ``active`` and ``scale``. R-hat / ESS: :func:`mixing`, ``arviz.rhat(dt)``.
    """
    del chain_method
    if key is None:
        raise SettingsError("fit_nuts needs a jax.random key (key=jax.random.key(seed))")
    priors = priors or Priors()
    if slots not in ("all", "active"):
        raise SettingsError(f"slots must be 'all' or 'active', got {slots!r}")
    idx = np.atleast_1d(np.asarray(cell_indices, np.int64))
    sub_cells = as_ragged(cells, "fit_nuts").take(idx)
    padded = sub_cells.padded()
    values, mask = jnp.asarray(padded.values, jnp.float32), jnp.asarray(padded.mask, bool)
    k_init, k_jitter, k_run = jax.random.split(key, 3)
    sub = _start_map(sub_cells, idx, init, priors, k_init)
    sites, theta_ref, active = init_values(sub, np.asarray(mask.sum(1)), priors)
    used = np.asarray(active) if slots == "active" else np.ones(active.shape, bool)
    s = np.ones(len(idx)) if scale is None else np.asarray(scale, np.float64).reshape(len(idx))
    if not (np.isfinite(s) & (s > 0)).all():
        raise SettingsError(f"scale (the likelihood powers) must be finite and > 0, got {s.tolist()}")
    beta = check_temperatures(temperatures)
    n_t = len(beta)
    lane_cell = np.repeat(np.arange(len(idx)), num_chains * n_t)  # lanes (cell, chain, temperature)
    lane_beta = np.tile(beta, len(idx) * num_chains)
    lanes = _Lanes(values[lane_cell], mask[lane_cell], jnp.asarray(theta_ref)[lane_cell],
                   jnp.asarray(used)[lane_cell], jnp.asarray(s[lane_cell] * lane_beta, jnp.float32))
    model = partial(tempered_model, priors=priors)
    u0 = _lane_starts(model, (values, mask), {"theta_ref": theta_ref, "slots": jnp.asarray(used)}, sites, lane_cell,
                      k_jitter, jitter)
    z, extra = _run_buckets(priors, lanes, u0, np.asarray(sub_cells.counts)[lane_cell], k_run,
                            num_warmup=num_warmup, num_samples=num_samples, target_accept=target_accept,
                            dense_mass=dense_mass, max_tree_depth=max_tree_depth, progress_bar=progress_bar,
                            n_temps=n_t)
    if thin < 1:
        raise SettingsError(f"thin must be >= 1, got {thin}")
    z, extra = {n: v[:, ::thin] for n, v in z.items()}, {n: v[:, ::thin] for n, v in extra.items()}
    swapped = extra.pop("swapped").reshape(len(idx), num_chains, n_t, -1)
    keep = np.flatnonzero(lane_beta == 1.0)  # the β = 1 replica of every (cell, chain)
    z, extra = {n: v[keep] for n, v in z.items()}, {n: v[keep] for n, v in extra.items()}
    samples = _to_chains(_constrain(priors, _Lanes(*(a[keep] for a in lanes)), z), len(idx), num_chains)
    extra = {n: np.moveaxis(v.reshape(len(idx), num_chains, -1), 0, 2) for n, v in extra.items()}  # (chain, draw, C)
    n_changed = 0
    if relabel:
        samples, info = relabel_samples(samples, sub.posterior_mean(), active, theta_ref)
        n_changed = info.n_changed
    dt = _datatree(samples, extra, idx, priors.n_components, active, slots == "active", sub_cells.counts)
    dt["posterior"].attrs["relabelled_draws"] = int(n_changed)
    if n_t > 1:  # a pair (t, t+1) proposes every second step: acceptance = swaps / proposals
        rate = swapped[:, :, :-1].sum((0, 1, 3)) / max(1, len(idx) * num_chains * swapped.shape[-1] // 2)
        dt["posterior"].attrs["temperatures"] = [float(b) for b in beta]
        dt["posterior"].attrs["swap_accept"] = [round(float(r), 4) for r in rate]
    dt["constant_data"] = dt["constant_data"].to_dataset().assign(scale=("cell", s))
    return dt


# ----------------------------------------------------------------------------- checks of a posterior map
#: the NUTS variables whose R-hat / ESS :func:`mixing` reports (active slots only)
MIXING_VARS = ("weights", "mu_theta", "mu_rho", "cov")


def _param_diagnostics(dt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R-hat, bulk ESS, cell position) of every finite scalar of :data:`MIXING_VARS` in the active slots."""
    import arviz as az

    post = dt["posterior"].to_dataset()[list(MIXING_VARS)]
    act = dt["constant_data"]["active"].to_numpy()
    n_act = act.sum(1)
    rh, ess = az.rhat(post), az.ess(post, method="bulk")
    r_all, e_all, c_all = [], [], []
    for name in MIXING_VARS:
        r, e = np.asarray(rh[name].transpose("cell", "component", ...)), np.asarray(
            ess[name].transpose("cell", "component", ...))
        keep = act if name != "weights" else act & (n_act[:, None] > 1)
        pos = np.broadcast_to(np.arange(len(act)).reshape((-1,) + (1,) * (r.ndim - 1)), r.shape)
        r_all.append(r[keep].reshape(-1))
        e_all.append(e[keep].reshape(-1))
        c_all.append(pos[keep].reshape(-1))
    r, e, c = np.concatenate(r_all), np.concatenate(e_all), np.concatenate(c_all)
    ok = np.isfinite(r) & np.isfinite(e)
    return r[ok], e[ok], c[ok]


def _summary(r, e, r_hat_max: float) -> dict:
    if not len(r):
        return {"n_params": 0, "share_r_hat_ok": float("nan"), "r_hat_max": float("nan"),
                "ess_bulk_min": float("nan"), "share_ess_ok": float("nan")}
    return {"n_params": int(len(r)), "share_r_hat_ok": float(np.mean(r <= r_hat_max)), "r_hat_max": float(r.max()),
            "ess_bulk_min": float(e.min()), "share_ess_ok": float(np.mean(e >= 400))}


def mixing(dt, r_hat_max: float = 1.01) -> dict:
    """R-hat and bulk ESS of every scalar of :data:`MIXING_VARS` in the active slots of a :func:`fit_nuts`
    DataTree: ``n_params``, ``share_r_hat_ok`` (share with R-hat ≤ ``r_hat_max``), ``r_hat_max``, ``ess_bulk_min``,
    ``share_ess_ok`` (bulk ESS ≥ 400). A weight of a one-component cell is constant (1) and left out."""
    r, e, _ = _param_diagnostics(dt)
    return _summary(r, e, r_hat_max)


def mixing_by_cell(dt, r_hat_max: float = 1.01) -> pd.DataFrame:
    """:func:`mixing` per cell of a :func:`fit_nuts` DataTree (one row per cell, column ``cell`` its index)."""
    r, e, c = _param_diagnostics(dt)
    cells = dt["posterior"]["cell"].to_numpy()
    return pd.DataFrame([{"cell": int(cell), **_summary(r[c == i], e[c == i], r_hat_max)}
                         for i, cell in enumerate(cells)])


#: a replica-exchange ladder (inverse temperatures) for ``fit_nuts(temperatures=...)`` / :func:`fit_nuts_rerun`:
#: swap acceptance 0.14-0.49 between its rungs on the ATC diagnose cells (docs/bayesian-maps.md)
LADDER = (1.0, 0.6, 0.36, 0.22)


def _merge_cells(plain, tempered, idx: np.ndarray):
    """``plain`` with the cells of ``tempered`` replaced by its (same chains, draws, components)."""
    import xarray as xr

    out = plain.copy()
    redo = tempered["posterior"]["cell"].to_numpy()
    for group in ("posterior", "sample_stats", "constant_data"):
        a, b = plain[group].to_dataset(), tempered[group].to_dataset()
        merged = xr.concat([a.drop_sel(cell=redo), b], "cell", data_vars="all").reindex(cell=idx)
        out[group] = merged.assign_attrs(a.attrs)
    return out


def fit_nuts_rerun(cells, cell_indices, priors: Priors | None = None, key: jax.Array | None = None, *,
                   temperatures=LADDER, longer: int = 1, r_hat_max: float = 1.01, **kw):
    """:func:`fit_nuts`, then the cells where it did not mix (an R-hat above ``r_hat_max``) once more, their draws
    replacing the plain ones: with replica exchange over ``temperatures`` (T times the cost) and, with ``longer``
    L > 1, twice the warm-up and L times the draws thinned by L (the same number of draws, about L times the
    effective ones when the chains are slow). ``posterior.attrs``: ``rerun_cells``, ``rerun_length`` and, with
    tempering, ``temperatures``, ``swap_accept``."""
    if key is None:
        raise SettingsError("fit_nuts needs a jax.random key (key=jax.random.key(seed))")
    if int(longer) != longer or longer < 1:
        raise SettingsError(f"longer must be an integer >= 1, got {longer}")
    longer = int(longer)
    idx = np.atleast_1d(np.asarray(cell_indices, np.int64))
    dt = fit_nuts(cells, idx, priors, key, **kw)
    per_cell = mixing_by_cell(dt, r_hat_max)
    redo = per_cell["cell"].to_numpy()[per_cell["r_hat_max"].to_numpy() > r_hat_max]
    tempered = len(check_temperatures(temperatures)) > 1
    if not (tempered or longer > 1):
        redo = redo[:0]
    dt["posterior"].attrs.update(rerun_cells=[int(c) for c in redo], rerun_length=longer)
    if not len(redo):
        return dt
    pos = np.flatnonzero(np.isin(idx, redo))
    sub_kw = dict(kw)
    if kw.get("scale") is not None:
        sub_kw["scale"] = np.asarray(kw["scale"], np.float64).reshape(len(idx))[pos]
    if longer > 1:
        sub_kw.update(num_warmup=2 * kw.get("num_warmup", 1000), num_samples=longer * kw.get("num_samples", 1000),
                      thin=longer)
    hot = fit_nuts(cells, redo, priors, jax.random.fold_in(key, 1), temperatures=temperatures, **sub_kw)
    out = _merge_cells(dt, hot, idx)
    out["posterior"].attrs["relabelled_draws"] = (int(dt["posterior"].attrs["relabelled_draws"])
                                                  + int(hot["posterior"].attrs["relabelled_draws"]))
    for name in ("temperatures", "swap_accept"):
        if name in hot["posterior"].attrs:
            out["posterior"].attrs[name] = hot["posterior"].attrs[name]
    return out


def compare_sd(dt, posterior: CliffMap | None, cell_indices) -> pd.DataFrame:
    """Per active (cell, component) of a :func:`fit_nuts` DataTree: NUTS posterior mean and sd of μθ (circular:
    sd of the centred draws) [rad] and μρ [m/s], and, with a posterior map (``posterior``, relabelled to its own
    posterior mean by :func:`bayes_cliff.maps.relabel.relabel_map`), its sd and the ratios map sd / NUTS sd."""
    post = dt["posterior"].to_dataset()
    act = dt["constant_data"]["active"].to_numpy()
    th = post["mu_theta"].transpose("chain", "draw", "cell", "component").to_numpy()
    rho = post["mu_rho"].transpose("chain", "draw", "cell", "component").to_numpy()
    th = th.reshape(-1, *th.shape[2:])
    rho = rho.reshape(-1, *rho.shape[2:])
    cell, comp = np.nonzero(act)
    idx = np.asarray(cell_indices)
    out = pd.DataFrame({"cell": idx[cell], "component": comp, "count": dt["constant_data"]["count"].to_numpy()[cell],
                        "nuts_theta_sd": centre_angles(th, (0,)).std(0, ddof=1)[cell, comp],
                        "nuts_rho_sd": rho.std(0, ddof=1)[cell, comp], "nuts_rho_mean": rho.mean(0)[cell, comp]})
    if posterior is None or not posterior.is_posterior:
        return out
    from bayes_cliff.maps.relabel import relabel_map

    sub = posterior.take(idx)
    sub, _ = relabel_map(sub.fitted() if hasattr(sub, "fitted") else sub)
    mt, mr = np.asarray(sub.means[..., 0], np.float64), np.asarray(sub.means[..., 1], np.float64)
    out["map_theta_sd"] = centre_angles(mt, (0,)).std(0, ddof=1)[cell, comp]
    out["map_rho_sd"] = mr.std(0, ddof=1)[cell, comp]
    out["theta_sd_ratio"] = out["map_theta_sd"] / out["nuts_theta_sd"]
    out["rho_sd_ratio"] = out["map_rho_sd"] / out["nuts_rho_sd"]
    return out


def sd_agreement(table: pd.DataFrame, factor: float = 1.5) -> dict:
    """``sd_ratio_median`` (map sd / NUTS sd over μθ and μρ of every component) and ``sd_ratio_within_1_5``
    (share of those ratios within ``factor`` of 1) of a :func:`compare_sd` table (NaN without a posterior map)."""
    if "theta_sd_ratio" not in table or not len(table):
        return {"sd_ratio_median": float("nan"), "sd_ratio_within_1_5": float("nan")}
    r = np.r_[table["theta_sd_ratio"].to_numpy(), table["rho_sd_ratio"].to_numpy()]
    r = r[np.isfinite(r) & (r > 0)]
    if not len(r):
        return {"sd_ratio_median": float("nan"), "sd_ratio_within_1_5": float("nan")}
    return {"sd_ratio_median": float(np.median(r)),
            "sd_ratio_within_1_5": float(np.mean((r <= factor) & (r >= 1.0 / factor)))}


def pick_cells(counts, n: int, key: jax.Array, *, max_quantile: float = 0.9) -> np.ndarray:
    """``n`` cell indices that span sparse and dense cells: the log counts between the smallest and the
    ``max_quantile`` quantile (NUTS on the very busiest cells is slow) cut into ``n`` equal bins, one cell drawn
    at random (``key``) from each non-empty bin, the rest filled at random; sorted."""
    counts = np.asarray(counts, np.float64)
    n = int(min(n, len(counts)))
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    lc = np.log(np.maximum(counts, 1.0))
    hi = np.quantile(lc, max_quantile)
    edges = np.linspace(lc.min(), hi, n + 1)
    chosen: list[int] = []
    for lo_e, hi_e in zip(edges[:-1], edges[1:], strict=True):
        pool = np.flatnonzero((lc >= lo_e) & (lc <= hi_e))
        pool = pool[~np.isin(pool, chosen)]
        if len(pool):
            chosen.append(int(rng.choice(pool)))
    rest = np.setdiff1d(np.flatnonzero(lc <= hi), chosen)
    if len(chosen) < n and len(rest):
        chosen += rng.choice(rest, min(n - len(chosen), len(rest)), replace=False).tolist()
    if len(chosen) < n:
        chosen += rng.choice(np.setdiff1d(np.arange(len(counts)), chosen), n - len(chosen), replace=False).tolist()
    return np.sort(np.asarray(chosen, np.int64))
