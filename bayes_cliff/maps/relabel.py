"""Identifiable mixture components: relabel posterior draws by matching them to reference (MAP) components.

A mixture's likelihood is invariant under permutations of its components, so draws of an SVI guide, of NUTS
or of any other sampler may carry the components in different slots (label switching, within or between
chains). Per draw and per cell, :func:`relabel_permutation` finds the permutation of the draw's active slots that
is closest to the reference components (the map the fit started from) and minimises the summed cost exactly: by
enumerating every permutation, vectorised over draws and cells, when K ≤ :data:`MAX_ENUMERATED` (the optimum of
the assignment problem, identical to the Hungarian algorithm), else by ``scipy.optimize.linear_sum_assignment``
per (draw, cell). Inactive slots are matched only to inactive slots. Two costs (:func:`assignment_cost`):

* ``"kl"`` (the default whenever the draws' covariances are given): whole components. Reference component k
  (weight w*_k, Gaussian N*_k) put on draw slot j costs

      cost(j → k) = w*_k [log(w*_k / w_j) + KL(N*_k ‖ N_j)]      (θ difference wrapped to [−π, π))

  whose sum over a permutation is the matched upper bound on KL(reference mixture ‖ draw mixture) (the
  log-sum inequality; Hershey & Olsen 2007's matched bound with a one-to-one matching): the permutation that
  makes the draw's mixture closest to the reference's. It sees the components' shapes, so two overlapping
  components with close means that swap which of them is broad are permuted back (the pivotal relabelling of
  whole components of Stephens 2000 and Marin, Mengersen & Robert 2005). Without weights: Σ KL(N*_k ‖ N_j).
* ``"means"``: the means only, each reference component's own spread the unit (the earlier cost, kept for
  callers with no draw covariances):

      cost(j → k) = wrap(θ_j − θ*_k)² / Σ*_θθ,k + (ρ_j − ρ*_k)² / Σ*_ρρ,k.

:func:`relabel_map` applies it to a posterior :class:`~bayes_cliff.maps.cliffmap.CliffMap`; NUTS applies it to its
chains (:func:`bayes_cliff.maps.nuts.fit_nuts`), both with the ``"kl"`` cost. A draw with a non-finite value
keeps its order (cost 0 for every permutation: counted in ``RelabelInfo.n_nonfinite``).
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import NamedTuple

import numpy as np

from bayes_cliff.angles import wrap_pi

#: largest K for which every permutation is enumerated (K! = 720); above, linear_sum_assignment per problem
MAX_ENUMERATED = 6
#: cost of matching an active slot to an inactive one (or back): never chosen while a valid matching exists
_FORBIDDEN = 1e12


class RelabelInfo(NamedTuple):
    """What :func:`relabel_permutation` did: ``n_changed`` (draw, cell) problems whose order changed, out of
    ``n_problems``; ``n_nonfinite`` problems left as they were because a value was not finite."""

    n_changed: int
    n_problems: int
    n_nonfinite: int


def _means_cost(theta, rho, ref_theta, ref_rho, ref_var) -> np.ndarray:
    var = np.maximum(np.asarray(ref_var, np.float64), 1e-12)
    dt = wrap_pi(theta[..., :, None] - np.asarray(ref_theta, np.float64)[..., None, :])
    dr = rho[..., :, None] - np.asarray(ref_rho, np.float64)[..., None, :]
    return dt * dt / var[..., None, :, 0] + dr * dr / var[..., None, :, 1]


def gaussian_kl(ref_mean, ref_cov, mean, cov) -> np.ndarray:
    """KL(N(ref_mean, ref_cov) ‖ N(mean, cov)) [nats] of 2-d Gaussians on (θ, ρ), the θ difference wrapped to
    [−π, π); broadcasting (..., 2) means and (..., 2, 2) covariances (closed-form 2 × 2 inverse)."""
    ref_mean, mean = np.asarray(ref_mean, np.float64), np.asarray(mean, np.float64)
    s0, s1 = np.asarray(ref_cov, np.float64), np.asarray(cov, np.float64)
    det0 = s0[..., 0, 0] * s0[..., 1, 1] - s0[..., 0, 1] * s0[..., 1, 0]
    det1 = s1[..., 0, 0] * s1[..., 1, 1] - s1[..., 0, 1] * s1[..., 1, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b, c = s1[..., 1, 1] / det1, -s1[..., 0, 1] / det1, s1[..., 0, 0] / det1  # cov⁻¹ = [[a, b], [b, c]]
        trace = a * s0[..., 0, 0] + 2 * b * s0[..., 0, 1] + c * s0[..., 1, 1]
        dt = wrap_pi(mean[..., 0] - ref_mean[..., 0])
        dr = mean[..., 1] - ref_mean[..., 1]
        maha = a * dt * dt + 2 * b * dt * dr + c * dr * dr
        return 0.5 * (trace + maha - 2.0 + np.log(det1 / det0))


def _kl_cost(means, covs, weights, ref_means, ref_covs, ref_weights) -> np.ndarray:
    kl = gaussian_kl(np.asarray(ref_means)[..., None, :, :], np.asarray(ref_covs)[..., None, :, :, :],
                     np.asarray(means)[..., :, None, :], np.asarray(covs)[..., :, None, :, :])
    if weights is None or ref_weights is None:
        return kl
    w_ref = np.maximum(np.asarray(ref_weights, np.float64), 1e-300)[..., None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        return w_ref * (np.log(w_ref) - np.log(np.asarray(weights, np.float64)[..., :, None]) + kl)


def assignment_cost(theta, rho, ref_theta, ref_rho, ref_var, active=None, *, covs=None, ref_covs=None,
                    weights=None, ref_weights=None, cost: str | None = None) -> np.ndarray:
    """(..., L, K, K) cost of putting draw slot j (axis −2) on reference component k (axis −1).

    ``theta``, ``rho``: (..., L, K) a draw's component headings [rad] and speeds [m/s]; ``ref_theta``, ``ref_rho``
    (L, K) the reference components, ``ref_var`` (L, K, 2) their (Σθθ, Σρρ); ``active`` (L, K) bool (None: all).
    ``cost="kl"`` (default when ``covs`` (..., L, K, 2, 2) and ``ref_covs`` (L, K, 2, 2) are given): the
    whole-component cost of the module docstring, with ``weights`` (..., L, K) and ``ref_weights`` (L, K) when
    given; ``"means"`` (default otherwise): the means-only cost.
    """
    theta, rho = np.asarray(theta, np.float64), np.asarray(rho, np.float64)
    cost = cost or ("kl" if covs is not None and ref_covs is not None else "means")
    if cost == "kl":
        if covs is None or ref_covs is None:
            raise ValueError("cost='kl' needs covs and ref_covs")
        ref_means = np.stack([np.asarray(ref_theta, np.float64), np.asarray(ref_rho, np.float64)], -1)
        out = _kl_cost(np.stack([theta, rho], -1), covs, weights, ref_means, ref_covs, ref_weights)
    elif cost == "means":
        out = _means_cost(theta, rho, ref_theta, ref_rho, ref_var)
    else:
        raise ValueError(f"cost must be 'kl' or 'means', got {cost!r}")
    if active is not None:
        a = np.asarray(active, bool)
        same = a[..., :, None] == a[..., None, :]
        both_off = ~a[..., :, None] & ~a[..., None, :]
        out = np.where(same, np.where(both_off, 0.0, out), _FORBIDDEN)
    return out


def _enumerated(cost: np.ndarray) -> np.ndarray:
    """Optimal permutations (P, K) of P cost matrices (P, K, K) by enumerating all K! of them."""
    k = cost.shape[-1]
    perms = np.asarray(list(itertools.permutations(range(k))), np.int64)  # (K!, K): perm[k] = draw slot for ref k
    total = np.zeros((cost.shape[0], len(perms)))
    for ref in range(k):
        total += cost[:, perms[:, ref], ref]
    return perms[np.argmin(total, axis=1)]


def _hungarian(cost: np.ndarray) -> np.ndarray:
    from scipy.optimize import linear_sum_assignment

    out = np.empty(cost.shape[:2], np.int64)
    for p in range(cost.shape[0]):
        rows, cols = linear_sum_assignment(cost[p])
        out[p, cols] = rows
    return out


def relabel_permutation(theta, rho, ref_theta, ref_rho, ref_var, active=None, *, method: str = "auto",
                        **cost_kw) -> tuple[np.ndarray, RelabelInfo]:
    """Per draw and cell, the permutation ``perm`` (..., L, K) with ``relabelled[..., k] = draw[..., perm[..., k]]``
    that matches the draw's components to the reference ones at the least total cost (:func:`assignment_cost`;
    ``cost_kw``: its ``covs``, ``ref_covs``, ``weights``, ``ref_weights``, ``cost``).

    ``method``: ``"auto"`` (enumeration for K ≤ :data:`MAX_ENUMERATED`, else Hungarian), ``"enumerate"`` or
    ``"hungarian"`` (``scipy.optimize.linear_sum_assignment``); all give the optimum.
    """
    cost = assignment_cost(theta, rho, ref_theta, ref_rho, ref_var, active, **cost_kw)
    shape, k = cost.shape[:-2], cost.shape[-1]
    flat = cost.reshape(-1, k, k)
    bad = ~np.isfinite(flat).all((1, 2))
    flat = np.where(bad[:, None, None], 0.0, flat)
    if method == "auto":
        method = "enumerate" if k <= MAX_ENUMERATED else "hungarian"
    if method not in ("enumerate", "hungarian"):
        raise ValueError(f"method must be 'auto', 'enumerate' or 'hungarian', got {method!r}")
    perm = _enumerated(flat) if method == "enumerate" else _hungarian(flat)
    identity = np.arange(k)
    perm[bad] = identity
    changed = int((perm != identity).any(1).sum())
    return perm.reshape(*shape, k), RelabelInfo(changed, int(len(flat)), int(bad.sum()))


def apply_permutation(values, perm, axis: int) -> np.ndarray:
    """``values`` with its component axis ``axis`` reordered by ``perm`` (the leading dims of ``values`` up to
    ``axis`` must equal ``perm``'s leading dims, e.g. (D, L, K, ...) with perm (D, L, K) and axis 2)."""
    values = np.asarray(values)
    axis = axis % values.ndim
    idx = perm.reshape(perm.shape + (1,) * (values.ndim - axis - 1))
    return np.take_along_axis(values, idx, axis=axis)


def relabel_map(post, reference=None, *, method: str = "auto", cost: str = "kl"):
    """A posterior CliffMap with every draw's components matched to ``reference`` (a point map with the same
    locations; default: ``post``'s posterior mean, which labels by the majority) by ``cost`` (``"kl"``: weights,
    means and covariances; ``"means"``). Returns (map, RelabelInfo)."""
    if not post.is_posterior:
        raise ValueError("relabel_map() needs a posterior map (with a draw axis)")
    ref = post.posterior_mean() if reference is None else reference
    active = np.asarray(ref.mask, bool)
    ref_means, ref_covs = np.asarray(ref.means, np.float64), np.asarray(ref.covs, np.float64)
    ref_var = np.stack([ref_covs[..., 0, 0], ref_covs[..., 1, 1]], -1)
    means = np.asarray(post.means)
    perm, info = relabel_permutation(means[..., 0], means[..., 1], ref_means[..., 0], ref_means[..., 1], ref_var,
                                     active, method=method, cost=cost, covs=np.asarray(post.covs), ref_covs=ref_covs,
                                     weights=np.asarray(post.weights), ref_weights=np.asarray(ref.weights))
    new = {name: apply_permutation(getattr(post, name), perm, 2) for name in ("weights", "means", "covs", "mask")}
    import jax.numpy as jnp

    return dataclasses.replace(post, **{n: jnp.asarray(v) for n, v in new.items()}), info
