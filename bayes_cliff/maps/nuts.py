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
import pandas as pd
from numpyro.infer import MCMC, NUTS
from numpyro.infer.util import constrain_fn, potential_energy, unconstrain_fn

from bayes_cliff.angles import wrap_pi
from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.cells import RaggedCells, as_ragged
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.em import fit_em
from bayes_cliff.maps.model import LATENT_SITES, cell_model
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


def _run_chains(model, args, kwargs, sites, key_jitter, key_run, *, num_warmup, num_samples, num_chains, jitter,
                chain_method, progress_bar, target_accept=0.8):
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
    mcmc = MCMC(NUTS(potential_fn=potential, target_accept_prob=target_accept), num_warmup=num_warmup,
                num_samples=num_samples,
                num_chains=num_chains, chain_method=chain_method, progress_bar=progress_bar)
    mcmc.run(key_run, init_params=init_params, extra_fields=("diverging", "num_steps", "energy"))
    unconstrained = mcmc.get_samples(group_by_chain=True)
    to_model = jax.jit(jax.vmap(jax.vmap(lambda u: constrain_fn(model, args, kwargs, u, return_deterministic=True))))
    samples = {n: np.asarray(v) for n, v in to_model(unconstrained).items() if n in (*LATENT_SITES, "mu_theta", "cov")}
    return samples, mcmc.get_extra_fields(group_by_chain=True)


def relabel_samples(samples: dict, reference: CliffMap, active: np.ndarray, theta_ref) -> tuple[dict, RelabelInfo]:
    """NUTS samples (chain, draw, ...) with every draw's components matched to ``reference`` (the start map)
    by :func:`bayes_cliff.maps.relabel.relabel_permutation`; ``mu_theta_offset`` is recomputed against the
    relabelled slot's reference heading. Component-first sites (K, C, ...) are permuted on their component axis."""
    ref_m, ref_c = np.asarray(reference.means, np.float64), np.asarray(reference.covs, np.float64)
    ref_var = np.stack([ref_c[..., 0, 0], ref_c[..., 1, 1]], -1)
    rho_cm = np.swapaxes(samples["mu_rho"], -1, -2)  # (chain, draw, C, K)
    perm, info = relabel_permutation(samples["mu_theta"], rho_cm, ref_m[..., 0], ref_m[..., 1], ref_var, active)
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
    num_warmup: int = 1000,
    num_samples: int = 1000,
    num_chains: int = 2,
    *,
    init: CliffMap | None = None,
    slots: str = "active",
    jitter: float = 0.1,
    chain_method: str | None = None,
    progress_bar: bool = False,
    relabel: bool = True,
    target_accept: float = 0.9,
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
        chain_method=chain_method, progress_bar=progress_bar, target_accept=target_accept,
    )
    n_changed = 0
    if relabel:
        samples, info = relabel_samples(samples, sub.posterior_mean(), active, theta_ref)
        n_changed = info.n_changed
    dt = _datatree(samples, extra, idx, priors.n_components, active, slots == "active", sub_cells.counts)
    dt["posterior"].attrs["relabelled_draws"] = int(n_changed)
    return dt


# ----------------------------------------------------------------------------- checks of a posterior map
#: the NUTS variables whose R-hat / ESS :func:`mixing` reports (active slots only)
MIXING_VARS = ("weights", "mu_theta", "mu_rho", "cov")


def mixing(dt, r_hat_max: float = 1.01) -> dict:
    """R-hat and bulk ESS of every scalar of :data:`MIXING_VARS` in the active slots of a :func:`fit_nuts`
    DataTree: ``n_params``, ``share_r_hat_ok`` (share with R-hat ≤ ``r_hat_max``), ``r_hat_max``, ``ess_bulk_min``,
    ``share_ess_ok`` (bulk ESS ≥ 400). A weight of a one-component cell is constant (1) and left out."""
    import arviz as az

    post = dt["posterior"].to_dataset()[list(MIXING_VARS)]
    act = dt["constant_data"]["active"].to_numpy()
    n_act = act.sum(1)
    rh, ess = az.rhat(post), az.ess(post, method="bulk")
    r_all, e_all = [], []
    for name in MIXING_VARS:
        r, e = np.asarray(rh[name].transpose("cell", "component", ...)), np.asarray(
            ess[name].transpose("cell", "component", ...))
        keep = act if name != "weights" else act & (n_act[:, None] > 1)
        r_all.append(r[keep].reshape(-1))
        e_all.append(e[keep].reshape(-1))
    r, e = np.concatenate(r_all), np.concatenate(e_all)
    ok = np.isfinite(r) & np.isfinite(e)
    r, e = r[ok], e[ok]
    if not len(r):
        return {"n_params": 0, "share_r_hat_ok": float("nan"), "r_hat_max": float("nan"),
                "ess_bulk_min": float("nan"), "share_ess_ok": float("nan")}
    return {"n_params": int(len(r)), "share_r_hat_ok": float(np.mean(r <= r_hat_max)), "r_hat_max": float(r.max()),
            "ess_bulk_min": float(e.min()), "share_ess_ok": float(np.mean(e >= 400))}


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

    sub, _ = relabel_map(posterior.take(idx))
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
