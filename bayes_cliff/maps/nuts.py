"""NUTS on a handful of cells of the NumPyro cell model -> an ArviZ ``xarray.DataTree`` for R-hat / ESS.

:func:`fit_nuts` checks what SVI (:mod:`bayes_cliff.maps.svi`) gives for the whole map: the chains start at EM's
map (the same labelling of the components in every chain), NUTS runs on a jitted potential of
:func:`~bayes_cliff.maps.model.cell_model` (``likelihood="fast"``), and headings leave centred
(:func:`~bayes_cliff.maps.posterior.centre_angles`), so ArviZ's linear summaries are the circular ones.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
from numpyro.infer import MCMC, NUTS
from numpyro.infer.util import constrain_fn, potential_energy, unconstrain_fn

from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.cells import RaggedCells, as_ragged
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.em import fit_em
from bayes_cliff.maps.model import LATENT_SITES, cell_model
from bayes_cliff.maps.posterior import centre_angles, init_values
from bayes_cliff.maps.priors import Priors


def _start_map(sub_cells: RaggedCells, idx: np.ndarray, init: CliffMap | None, priors: Priors, key) -> CliffMap:
    """The point map the chains start from: ``init`` at the chosen cells, or EM on them (``init=None``)."""
    if init is not None:
        return init.posterior_mean().take(idx)
    sub = fit_em(sub_cells, priors, key, progress=False)
    if sub.n_locations != len(idx):
        raise SettingsError("EM dropped one of the chosen cells (non-finite fit); pass init=")
    return sub


def _run_chains(model, args, kwargs, sites, key_jitter, key_run, *, num_warmup, num_samples, num_chains, jitter,
                chain_method, progress_bar):
    """NUTS from ``sites`` + N(0, jitter²) in the unconstrained space; (constrained samples, extra fields)."""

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

    init_params = start(key_jitter)
    if num_chains == 1:
        init_params = {n: v[0] for n, v in init_params.items()}
    mcmc = MCMC(NUTS(potential_fn=potential), num_warmup=num_warmup, num_samples=num_samples,
                num_chains=num_chains, chain_method=chain_method, progress_bar=progress_bar)
    mcmc.run(key_run, init_params=init_params, extra_fields=("diverging", "num_steps", "energy"))
    unconstrained = mcmc.get_samples(group_by_chain=True)
    to_model = jax.jit(jax.vmap(jax.vmap(lambda u: constrain_fn(model, args, kwargs, u, return_deterministic=True))))
    samples = {n: np.asarray(v) for n, v in to_model(unconstrained).items() if n in (*LATENT_SITES, "mu_theta", "cov")}
    return samples, mcmc.get_extra_fields(group_by_chain=True)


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
    the deterministic ``mu_theta`` (centred, see :mod:`bayes_cliff.maps.posterior`) and ``cov``; with
    ``slots="active"`` ``weights`` are renormalised over the used slots (unused slots: NaN) and group
    ``constant_data`` holds ``active``. R-hat / ESS: ``arviz.rhat(dt)``, ``arviz.ess(dt)``, ``arviz.summary(dt)``
    (unused slots are NaN).
    """
    if key is None:
        raise SettingsError("fit_nuts needs a jax.random key (key=jax.random.key(seed))")
    priors = priors or Priors()
    if slots not in ("all", "active"):
        raise SettingsError(f"slots must be 'all' or 'active', got {slots!r}")
    idx = np.atleast_1d(np.asarray(cell_indices, np.int64))
    sub_cells = as_ragged(cells, "fit_nuts").take(idx)
    padded = sub_cells.padded()
    values, mask = jnp.asarray(padded.values, jnp.float32), jnp.asarray(padded.mask, bool)
    model = partial(cell_model, priors=priors, likelihood="fast")
    if chain_method is None:
        chain_method = "parallel" if jax.local_device_count() >= num_chains else "sequential"

    k_init, k_jitter, k_run = jax.random.split(key, 3)
    sub = _start_map(sub_cells, idx, init, priors, k_init)
    sites, theta_ref, active = init_values(sub, np.asarray(mask.sum(1)), priors)
    used = jnp.asarray(active) if slots == "active" else None
    samples, extra = _run_chains(
        model, (values, mask), {"theta_ref": theta_ref, "slots": used}, sites, k_jitter, k_run,
        num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains, jitter=jitter,
        chain_method=chain_method, progress_bar=progress_bar,
    )
    return _datatree(samples, extra, idx, priors.n_components, active, slots == "active", sub_cells.counts)
