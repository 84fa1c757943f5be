"""MAP-EM for the per-cell semi-wrapped Gaussian mixtures, vectorised over cells.

Objective per cell (the model of :mod:`bayes_cliff.maps.priors`; the same priors as the NumPyro model):

    log p(x | w, μ, Σ) + Σ_{k active} [(α−1) log w_k + log N(μρ_k; m₀, s₀²) − log 2π + log IW(Σ_k; ν, Ψ)]
    + log Γ(Kα) − K log Γ(α)

Semi-wrapped EM (Kucner et al.): the component k *and* the winding j ∈ {−W..W} of each observation are latent.
The E-step gives responsibilities r_ikj over (component, winding) for the shifted heading
θ̃_ij = μθ_k + wrap(θ_i − μθ_k) + 2πj and reduces them to per-cell sufficient statistics
(:func:`sufficient_stats`). The M-step (:func:`m_step`) is an ECM, each part an exact maximiser, so the log
posterior never decreases:

* weights: w_k ∝ (N_k + α − 1)₊; a component whose weight reaches 0 is pruned for good (the largest is kept);
* means given Σ: (N_k Σ⁻¹ + e₂e₂ᵀ/s₀²) μ = Σ⁻¹ Σ_i r x̃ + e₂ m₀/s₀² (μθ flat on the circle, μρ Gaussian);
* covariance given μ: the inverse-Wishart posterior mode (Ψ + S_k)/(ν + 3 + N_k), then shifted by a multiple of
  the identity so its smallest eigenvalue is at least :data:`~bayes_cliff.maps.cliffmap.COV_FLOOR`.

Pruning changes the model's dimension: at that iteration the objective loses the pruned component's terms.

Initialisation: k-means++ (Gumbel-max draws ∝ D²) then Lloyd steps on the cylinder embedding
(cos θ, sin θ, ρ·θsd/ρsd) of a random subsample (``init_size``) of each cell, vectorised over cells and seeded by
``key``; the hard clusters' statistics go through one M-step (step 0).
Convergence per cell: |Δ log posterior| <= ``tol``·max(|log posterior|, n_obs) (relative change; n_obs guards a log
posterior near 0, as densities over (rad, m/s) often exceed 1), or ``max_iter`` iterations.

Layout: cells are cut into rows of ``row_length`` observations (:func:`bayes_cliff.maps.cells.pack_rows`) and rows into
buckets of one fixed shape, so one compiled loop serves every bucket, padding stays under one row per cell, and
peak memory is bounded by the bucket size, not by cells × largest cell. EM runs in rounds of ``round_steps``
steps; between rounds the unfinished cells are repacked into fewer buckets (same shape, no recompilation), so
a slow cell does not hold up a full bucket. Inside, arrays are (row, obs) per component and winding
(observation axis last; components and windings unrolled, no vmap); float32.

The plain per-cell NumPy reference of the same EM is :func:`bayes_cliff.loops.em.fit_em_loop` (tests, benchmarks).
"""

from __future__ import annotations

import math
import warnings
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from bayes_cliff.angles import TWO_PI, wrap_pi, wrap_positive
from bayes_cliff.arrays import f32, to_device
from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.maps.cells import CellObservations, RaggedCells, _ranges, as_ragged, numpy_rng, pack_rows, row_buckets
from bayes_cliff.maps.cliffmap import COV_FLOOR, CliffMap
from bayes_cliff.maps.priors import Priors

_LOG_2PI = float(np.log(TWO_PI))
_DEAD_LOGW = -1e30


class EMParams(NamedTuple):
    """Mixture parameters of C cells with K slots.

    weights (C, K); means (C, K, 2) (θ [rad], ρ [m/s]); covs (C, K, 2, 2) over (θ, ρ); alive (C, K) bool.
    """

    weights: jax.Array
    means: jax.Array
    covs: jax.Array
    alive: jax.Array


class SuffStats(NamedTuple):
    """E-step sufficient statistics per cell and component, centred on the E-step's means μ.

    With d_ij = (θ̃_ij − μθ, ρ_i − μρ) (winding-shifted): n = Σ r (C, K); s1 = Σ r d (C, K, 2);
    s2 = Σ r d dᵀ (C, K, 2, 2); loglik = Σ_i log p(x_i) (C,); count = observations (C,).
    Statistics of disjoint parts of a cell's data, taken under the same parameters, add up (:func:`add_stats`).
    """

    n: jax.Array
    s1: jax.Array
    s2: jax.Array
    loglik: jax.Array
    count: jax.Array


class PriorArrays(NamedTuple):
    """:class:`~bayes_cliff.maps.priors.Priors` as traced float32 scalars (changing priors does not recompile).

    ``log_const`` = log Γ(Kα) − K log Γ(α) (Dirichlet); ``iw_const`` = (ν/2) log|Ψ| − ν log 2 − log Γ₂(ν/2)
    (inverse-Wishart normaliser, d = 2); computed on the host.
    """

    alpha: jax.Array
    speed_mean: jax.Array
    speed_sd: jax.Array
    nu: jax.Array
    psi: jax.Array  # (2, 2)
    log_const: jax.Array
    iw_const: jax.Array

    @classmethod
    def of(cls, priors: Priors) -> PriorArrays:
        f = f32
        k, a, nu = priors.n_components, priors.dirichlet_alpha, priors.cov_df
        psi = np.asarray(priors.psi(), np.float64)
        log_const = math.lgamma(k * a) - k * math.lgamma(a)
        iw_const = 0.5 * nu * np.log(np.linalg.det(psi)) - nu * np.log(2.0) - (
            0.5 * np.log(np.pi) + math.lgamma(0.5 * nu) + math.lgamma(0.5 * nu - 0.5)
        )
        return cls(f(a), f(priors.speed_mean), f(priors.speed_sd), f(nu), f(psi), f(log_const), f(iw_const))


class EMInfo(NamedTuple):
    """Per cell: EM iterations after the initialisation ``n_iter`` (C,); ``converged`` (C,) bool (False: stopped
    at ``max_iter``); the returned parameters' ``log_posterior`` (C,); ``trace`` (max_iter + 1, C): the log
    posterior after the initialisation (row 0) and after each iteration (NaN once a cell has stopped)."""

    n_iter: np.ndarray
    converged: np.ndarray
    log_posterior: np.ndarray
    trace: np.ndarray


# ------------------------------------------------------------------------------------------------ E-step
def _cell_table(params: EMParams):
    """Per (cell, component) constants of the E-step, stacked on a last axis of 9 (one gather per row)."""
    alive = params.alive
    tt, tr, rr = params.covs[..., 0, 0], params.covs[..., 0, 1], params.covs[..., 1, 1]
    tt, tr, rr = jnp.where(alive, tt, 1.0), jnp.where(alive, tr, 0.0), jnp.where(alive, rr, 1.0)
    a = jnp.sqrt(tt)  # Cholesky [[a, 0], [b, c]]
    b = tr / a
    c = jnp.sqrt(jnp.maximum(rr - b * b, 1e-30))
    logw = jnp.where(alive, jnp.log(jnp.where(alive, params.weights, 1.0)), _DEAD_LOGW)
    base = logw - jnp.log(a) - jnp.log(c) - _LOG_2PI
    ia, ic, bc = 1.0 / a, 1.0 / c, b / c
    v = TWO_PI * ia
    h = 0.5 * v * v * (1.0 + bc * bc)
    beta = tr / rr  # Σθρ / Σρρ: the windings are counted from the conditional mean of θ given ρ
    return jnp.stack([base, params.means[..., 0], params.means[..., 1], ia, ic, bc, v, h, beta], -1)


def sufficient_stats(values, mask, row_cell, params: EMParams, n_cells: int, windings: int = 2) -> SuffStats:
    """E-step: responsibilities over (component, winding) and their per-cell sufficient statistics.

    :param values: (R, L, 2) observations (θ [rad], ρ [m/s]) in rows; ``mask`` (R, L) bool.
    :param row_cell: (R,) int, the cell of each row (several rows may share a cell).
    :param params: the current :class:`EMParams` of the ``n_cells`` cells.
    :param windings: W; the 2W + 1 windings enter as lp_j = lp_0 − j·g − j²·h (exact quadratic expansion).
        They are counted from the conditional mean of θ given ρ (θ̃ = μθ + s + wrap(θ − μθ − s) + 2πj,
        s = Σθρ/Σρρ·(ρ − μρ), :func:`~bayes_cliff.maps.distributions.conditional_shift`), so only σθ|ρ decides
        how many are needed: W = 2 loses < 2·exp(−12π²/σ²θ|ρ) of the density (3e-13 at σ = 2 rad, 4e-6 at 3 rad).

    Components are unrolled (arrays (R, L), observation axis last), so the max / sum over components and
    windings are elementwise; the per-row moments are one batched contraction over the observation axis.
    """
    k = params.weights.shape[-1]
    tab = _cell_table(params)[row_cell]  # (R, K, 8)
    theta, rho = values[..., 0], values[..., 1]  # (R, L)
    shifts = [j for j in range(-windings, windings + 1) if j]
    lps, devs = [], []
    for c in range(k):
        base, mu_t, mu_r, ia, ic, bc, v, h, beta = (tab[:, c, i : i + 1] for i in range(9))
        d_r = rho - mu_r
        s = beta * d_r
        d_t = s + wrap_pi(theta - mu_t - s)
        z1 = d_t * ia
        z2 = d_r * ic - z1 * bc
        lp0 = base - 0.5 * (z1 * z1 + z2 * z2)
        g = v * (z1 - z2 * bc)
        lps.append([lp0] + [lp0 - j * g - (j * j) * h for j in shifts])
        devs.append((d_t, d_r))
    nw = 2 * windings + 1
    stacked = jnp.stack([lp for comp in lps for lp in comp])  # (K(2W+1), R, L) in one array: the same numbers,
    top = stacked.max(0)  # 10-15 % faster on CPU than a chain of K(2W+1) maxima (K = 5, W = 2)
    ex = jnp.exp(stacked - top)
    es = [[ex[c * nw + i] for i in range(nw)] for c in range(k)]
    sums = [sum(comp) for comp in es]
    z = sum(sums)
    inv = mask / z
    weights, feats = [], []
    for c in range(k):
        wind = es[c][1:]
        q1 = sum(j * e for j, e in zip(shifts, wind, strict=True)) if shifts else jnp.zeros_like(z)
        q2 = sum((j * j) * e for j, e in zip(shifts, wind, strict=True)) if shifts else jnp.zeros_like(z)
        weights.append(jnp.stack([sums[c] * inv, q1 * inv, q2 * inv], 1))  # (R, 3, L)
        d_t, d_r = devs[c]
        feats.append(jnp.stack([jnp.ones_like(d_t), d_t, d_r, d_t * d_t, d_t * d_r, d_r * d_r], 1))  # (R, 6, L)
    mom = jnp.einsum("rkal,rkbl->rkab", jnp.stack(weights, 1), jnp.stack(feats, 1),
                     precision=lax.Precision.HIGHEST)  # (R, K, 3, 6): Σ_L weight_a · feature_b
    n = mom[..., 0, 0]
    s_t = mom[..., 0, 1] + TWO_PI * mom[..., 1, 0]  # Σ_j r_j (d_t + 2πj)
    s_r = mom[..., 0, 2]
    s_tt = mom[..., 0, 3] + 2 * TWO_PI * mom[..., 1, 1] + TWO_PI**2 * mom[..., 2, 0]
    s_tr = mom[..., 0, 4] + TWO_PI * mom[..., 1, 2]
    s_rr = mom[..., 0, 5]
    per_row = jnp.stack([n, s_t, s_r, s_tt, s_tr, s_rr], -1)  # (R, K, 6)
    loglik = jnp.where(mask, top + jnp.log(z), 0.0).sum(-1)
    seg = partial(jax.ops.segment_sum, segment_ids=row_cell, num_segments=n_cells)
    st = seg(per_row)
    n, s_t, s_r, s_tt, s_tr, s_rr = (st[..., i] for i in range(6))
    s1 = jnp.stack([s_t, s_r], -1)
    s2 = jnp.stack([jnp.stack([s_tt, s_tr], -1), jnp.stack([s_tr, s_rr], -1)], -2)
    count = seg(mask.sum(-1).astype(values.dtype))
    return SuffStats(n=n, s1=s1, s2=s2, loglik=seg(loglik), count=count)


def add_stats(a: SuffStats, b: SuffStats) -> SuffStats:
    """Statistics of the union of two disjoint parts of the cells' data (taken under the same parameters)."""
    return jax.tree_util.tree_map(jnp.add, a, b)


# ------------------------------------------------------------------------------------------------ M-step, prior
def m_step(stats: SuffStats, params: EMParams, prior: PriorArrays) -> EMParams:
    """ECM M-step: weights, then means given the current Σ, then Σ given the new means; prunes dead components."""
    k = params.weights.shape[-1]
    n = stats.n
    wnum = jnp.where(params.alive, jnp.maximum(n + prior.alpha - 1.0, 0.0), 0.0)
    best = jnp.argmax(jnp.where(params.alive, n, -1.0), axis=-1)
    none_left = (wnum.sum(-1) <= 0) & (stats.count > 0)
    wnum = jnp.where(none_left[:, None] & (jnp.arange(k) == best[:, None]), 1.0, wnum)
    alive = wnum > 0
    weights = wnum / jnp.maximum(wnum.sum(-1, keepdims=True), 1e-30)

    tt, tr, rr = params.covs[..., 0, 0], params.covs[..., 0, 1], params.covs[..., 1, 1]
    det = jnp.where(params.alive, tt * rr - tr * tr, 1.0)
    lam = 1.0 / prior.speed_sd**2
    s1t, s1r = stats.s1[..., 0], stats.s1[..., 1]
    # A = n Σ⁻¹ + diag(0, λ);  b = Σ⁻¹ s1 + (0, λ (m₀ − μρ));  δ = A⁻¹ b
    a_tt, a_tr, a_rr = n * rr / det, -n * tr / det, n * tt / det + lam
    b_t = (rr * s1t - tr * s1r) / det
    b_r = (tt * s1r - tr * s1t) / det + lam * (prior.speed_mean - params.means[..., 1])
    a_det = a_tt * a_rr - a_tr * a_tr
    has = n > 1e-6
    a_det = jnp.where(has, a_det, 1.0)
    d_t = jnp.where(has, (a_rr * b_t - a_tr * b_r) / a_det, 0.0)
    d_r = jnp.where(has, (a_tt * b_r - a_tr * b_t) / a_det, 0.0)
    mu_t = wrap_positive(params.means[..., 0] + d_t)
    mu_r = params.means[..., 1] + d_r
    # scatter about the new mean: S = s2 − s1 δᵀ − δ s1ᵀ + n δ δᵀ
    denom = prior.nu + 3.0 + n
    c_tt = (prior.psi[0, 0] + stats.s2[..., 0, 0] - 2 * s1t * d_t + n * d_t * d_t) / denom
    c_tr = (prior.psi[0, 1] + stats.s2[..., 0, 1] - s1t * d_r - s1r * d_t + n * d_t * d_r) / denom
    c_rr = (prior.psi[1, 1] + stats.s2[..., 1, 1] - 2 * s1r * d_r + n * d_r * d_r) / denom
    lam_min = 0.5 * (c_tt + c_rr) - jnp.sqrt(0.25 * (c_tt - c_rr) ** 2 + c_tr * c_tr)
    shift = jnp.maximum(COV_FLOOR - lam_min, 0.0)
    c_tt, c_rr = c_tt + shift, c_rr + shift
    covs = jnp.stack([jnp.stack([c_tt, c_tr], -1), jnp.stack([c_tr, c_rr], -1)], -2)
    means = jnp.stack([mu_t, mu_r], -1)
    return EMParams(
        weights=weights,
        means=jnp.where(alive[..., None], means, params.means),
        covs=jnp.where(alive[..., None, None], covs, params.covs),
        alive=alive,
    )


def log_prior(params: EMParams, prior: PriorArrays) -> jax.Array:
    """log prior density (C,) of the active components (Dirichlet over K slots, flat μθ, Gaussian μρ, IW Σ)."""
    alive = params.alive
    logw = jnp.log(jnp.where(alive, params.weights, 1.0))
    dirichlet = (prior.alpha - 1.0) * logw.sum(-1) + prior.log_const
    z = (params.means[..., 1] - prior.speed_mean) / prior.speed_sd
    mu = -0.5 * z * z - jnp.log(prior.speed_sd) - 0.5 * _LOG_2PI - _LOG_2PI
    tt, tr, rr = params.covs[..., 0, 0], params.covs[..., 0, 1], params.covs[..., 1, 1]
    tt, tr, rr = jnp.where(alive, tt, 1.0), jnp.where(alive, tr, 0.0), jnp.where(alive, rr, 1.0)
    det = tt * rr - tr * tr
    psi = prior.psi
    trace = (psi[0, 0] * rr - 2 * psi[0, 1] * tr + psi[1, 1] * tt) / det  # tr(Ψ Σ⁻¹)
    iw = prior.iw_const - 0.5 * (prior.nu + 3.0) * jnp.log(det) - 0.5 * trace
    return dirichlet + jnp.where(alive, mu + iw, 0.0).sum(-1)


def log_posterior(values, mask, row_cell, params: EMParams, prior: PriorArrays, n_cells: int, windings: int = 2):
    """Unnormalised log posterior (C,) of each cell: log likelihood + :func:`log_prior`."""
    stats = sufficient_stats(values, mask, row_cell, params, n_cells, windings)
    return stats.loglik + log_prior(params, prior)


# ------------------------------------------------------------------------------------------------ initialisation
def kmeans_init(sub, sub_mask, rng: np.random.Generator, priors: Priors, lloyd_iters: int = 10):
    """k-means++ + Lloyd on the cylinder, vectorised over cells (NumPy): (hard-cluster stats, start params).

    :param sub: (C, S, 2) subsample of each cell (θ [rad], ρ [m/s]); ``sub_mask`` (C, S) bool, >= 1 per cell.
    :returns: ``(SuffStats, EMParams)`` in float32; one :func:`m_step` on them gives the initial mixture.
    """
    k = int(priors.n_components)
    scale = priors.rho_sd / priors.theta_sd
    theta, rho = sub[..., 0].astype(np.float64), sub[..., 1].astype(np.float64)
    emb = np.stack([np.cos(theta), np.sin(theta), rho / scale], -1).astype(np.float32)  # (C, S, 3)
    c = emb.shape[0]
    gumbel = rng.gumbel(size=(k,) + theta.shape).astype(np.float32)
    rows = np.arange(c)
    sq = (emb * emb).sum(-1)  # (C, S)

    def pick(score):
        return emb[rows, np.argmax(np.where(sub_mask, score, -np.inf), axis=-1)]  # (C, 3)

    centres = [pick(gumbel[0])]
    d2 = np.full(theta.shape, np.inf, np.float32)
    for i in range(1, k):
        d2 = np.minimum(d2, ((emb - centres[-1][:, None]) ** 2).sum(-1))
        centres.append(pick(np.log(np.maximum(d2, 0) + 1e-12) + gumbel[i]))
    cent = np.stack(centres, 1)  # (C, K, 3)
    m = sub_mask.astype(np.float32)

    def assign(cent):
        dist = (cent * cent).sum(-1)[..., None] - 2 * np.einsum("ckd,csd->cks", cent, emb) + sq[:, None]  # (C, K, S)
        return (np.argmin(dist, axis=1)[:, None] == np.arange(k)[None, :, None]) * m[:, None]  # (C, K, S)

    for _ in range(lloyd_iters):
        hard = assign(cent)
        cnt = hard.sum(-1, keepdims=True)
        new = np.einsum("cks,csd->ckd", hard, emb) / np.maximum(cnt, 1.0)
        cent = np.where(cnt > 0, new, cent)
    hard = assign(cent)
    mu = np.stack([wrap_positive(np.arctan2(cent[..., 1], cent[..., 0])), cent[..., 2] * scale], -1)
    d = np.stack([wrap_pi(theta[:, None] - mu[..., 0:1]), rho[:, None] - mu[..., 1:2]], -1)  # (C, K, S, 2)
    n = hard.sum(-1)
    s1 = np.einsum("cks,cksd->ckd", hard, d)
    s2 = np.einsum("cksd,ckse->ckde", hard[..., None] * d, d, optimize=True)
    h32 = partial(np.asarray, dtype=np.float32)
    stats = SuffStats(n=h32(n), s1=h32(s1), s2=h32(s2), loglik=np.zeros(c, np.float32), count=h32(m.sum(-1)))
    prior_cov = np.asarray(priors.psi()) / (priors.cov_df - 3.0)
    params = EMParams(
        weights=np.full((c, k), 1.0 / k, np.float32),
        means=h32(mu),
        covs=np.broadcast_to(prior_cov, (c, k, 2, 2)).astype(np.float32),
        alive=np.ones((c, k), bool),
    )
    return stats, params


def init_subsample(cells: RaggedCells, size: int, rng: np.random.Generator):
    """A random subsample of each cell for k-means++ (C, S, 2) and its mask: all of a cell with <= S
    observations, else S draws with replacement (vectorised over cells)."""
    s = int(max(1, min(size, cells.counts.max(initial=1))))
    counts = cells.counts
    small = counts <= s
    pick = np.floor(rng.random((cells.n_cells, s)) * counts[:, None]).astype(np.int64)
    pick = np.where(small[:, None], np.arange(s)[None, :], np.minimum(pick, counts[:, None] - 1))
    mask = pick < counts[:, None]
    idx = cells.offsets[:-1, None] + np.minimum(pick, counts[:, None] - 1)
    sub = np.where(mask[..., None], cells.values[idx], 0.0).astype(np.float32)
    return sub, mask


# ------------------------------------------------------------------------------------------------ the EM loop
class _State(NamedTuple):
    it: jax.Array  # the step about to run (step 0: the M-step from the k-means clusters)
    params: EMParams
    stats: SuffStats
    lp: jax.Array
    converged: jax.Array
    trace: jax.Array


@partial(jax.jit, static_argnames=("windings", "steps"))
def _iterate_bucket(values, mask, row_cell, params: EMParams, stats: SuffStats, lp, converged, it0, max_iter,
                    prior: PriorArrays, tol, *, windings: int, steps: int):
    """Run steps ``it0 .. min(it0 + steps, max_iter + 1) − 1`` of EM on one bucket (all its cells at step it0).

    A step is an M-step (from ``stats``) then an E-step scoring the new parameters, so the log posterior ``lp``
    always belongs to ``params``. Cells already ``converged`` (or padding) stay frozen.
    """
    n_cells = params.weights.shape[0]
    n_obs = jnp.maximum(jax.ops.segment_sum(mask.sum(-1), row_cell, num_segments=n_cells), 1).astype(jnp.float32)
    stop = jnp.minimum(it0 + steps, max_iter + 1)

    def cond(s: _State):
        return (s.it < stop) & ~jnp.all(s.converged)

    def body(s: _State):
        new = m_step(s.stats, s.params, prior)
        frozen = s.converged[:, None]
        params = EMParams(
            weights=jnp.where(frozen, s.params.weights, new.weights),
            means=jnp.where(frozen[..., None], s.params.means, new.means),
            covs=jnp.where(frozen[..., None, None], s.params.covs, new.covs),
            alive=jnp.where(frozen, s.params.alive, new.alive),
        )
        stats = sufficient_stats(values, mask, row_cell, params, n_cells, windings)
        lp = jnp.where(s.converged, s.lp, stats.loglik + log_prior(params, prior))
        done = (s.it > 0) & (jnp.abs(lp - s.lp) <= tol * jnp.maximum(jnp.abs(lp), n_obs))
        trace = s.trace.at[s.it - it0].set(jnp.where(s.converged, jnp.nan, lp))
        return _State(s.it + 1, params, stats, lp, s.converged | done, trace)

    init = _State(it0, params, stats, lp, converged, jnp.full((steps, n_cells), jnp.nan, jnp.float32))
    out = lax.while_loop(cond, body, init)
    return out.params, out.stats, out.lp, out.converged, out.trace


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


def _pad_to(a, n: int, fill=0):
    a = np.asarray(a)
    out = np.full((n,) + a.shape[1:], fill, a.dtype)
    out[: len(a)] = a
    return out


def _run_buckets(cells: RaggedCells, priors: Priors, key, *, max_iter, tol, windings, row_length, bucket_slots,
                 init_size, lloyd_iters, round_steps, progress, min_bucket_rows: int = 128, start=None):
    """Shuffle, initialise, pack, bucket and run EM in rounds; returns (EMParams numpy (C, K, ...), EMInfo).

    ``start``: ``(SuffStats, EMParams)`` (numpy, (C, K, ...)) to continue from instead of k-means++ (step 0 is then
    the M-step from these statistics; :func:`bayes_cliff.maps.select.fit_selected` refits a pruned mixture so).
    """
    from tqdm.auto import tqdm

    priors.check()
    if windings < 0 or max_iter < 0 or round_steps < 1 or row_length < 1:
        raise SettingsError("windings and max_iter must be >= 0, round_steps and row_length >= 1")
    rng = numpy_rng(key)
    if start is None:
        st, par = kmeans_init(*init_subsample(cells, init_size, rng), rng, priors, lloyd_iters)
    else:
        st, par = start
    packed = pack_rows(cells, row_length)
    rows_per_bucket = max(1, bucket_slots // row_length)
    if len(packed.row_cell) <= rows_per_bucket:  # small data: a smaller bucket, from few shapes (128, 256, ...)
        rows_per_bucket = min(rows_per_bucket, max(min_bucket_rows, _next_pow2(len(packed.row_cell))))
    prior = PriorArrays.of(priors)
    c = cells.n_cells
    w, mu, cov, alive = (np.array(a) for a in par)
    st_n, st_s1, st_s2 = (np.array(a, np.float32) for a in (st.n, st.s1, st.s2))
    lp = np.full(c, -np.inf, np.float32)
    conv = np.zeros(c, bool)
    n_iter = np.zeros(c, np.int64)
    trace = np.full((max_iter + 1, c), np.nan, np.float32)

    pool = np.arange(c)
    it0 = 0
    n_rounds = -(-(max_iter + 1) // round_steps)
    bar = tqdm(total=0, desc="EM", unit="bucket", disable=not progress)
    while len(pool) and it0 <= max_iter:
        groups = row_buckets(packed.n_rows[pool], rows_per_bucket)
        bar.total += len(groups)
        bar.set_postfix_str(f"round {it0 // round_steps + 1}/{n_rounds}, {len(pool)} cells")
        for local in groups:
            idx = pool[local]  # the cells of this bucket
            n = len(idx)
            rows = _ranges(packed.first_row[idx], packed.n_rows[idx])
            size = max(rows_per_bucket, _next_pow2(len(rows)))
            pad = partial(_pad_to, n=size)
            args = (  # NumPy arguments: jnp.asarray would compile a staging program per shape (bayes_cliff.arrays)
                pad(packed.values[rows]),
                pad(packed.mask[rows]),
                pad(np.repeat(np.arange(n, dtype=np.int32), packed.n_rows[idx])),
                EMParams(*(pad(a[idx]) for a in (w, mu, cov, alive))),
                SuffStats(
                    n=pad(st_n[idx]), s1=pad(st_s1[idx]), s2=pad(st_s2[idx]),
                    loglik=np.zeros(size, np.float32), count=pad(np.ones(n, np.float32)),
                ),
                pad(lp[idx], fill=-np.inf),
                np.arange(size) >= n,
                np.int32(it0),
                np.int32(max_iter),
                prior,
                np.float32(tol),
            )
            params, stats, lpb, cv, tr = _iterate_bucket(*args, windings=int(windings), steps=int(round_steps))
            w[idx], mu[idx] = np.asarray(params.weights)[:n], np.asarray(params.means)[:n]
            cov[idx], alive[idx] = np.asarray(params.covs)[:n], np.asarray(params.alive)[:n]
            st_n[idx], st_s1[idx], st_s2[idx] = (np.asarray(a)[:n] for a in (stats.n, stats.s1, stats.s2))
            lp[idx], conv[idx] = np.asarray(lpb)[:n], np.asarray(cv)[:n]
            tr = np.asarray(tr)[:, :n]
            hi = min(it0 + round_steps, max_iter + 1)
            trace[it0:hi, idx] = tr[: hi - it0]
            n_iter[idx] = np.maximum(it0 + np.isfinite(tr).sum(0) - 1, 0)
            bar.update(1)
        it0 += round_steps
        pool = pool[~conv[pool]]
    bar.close()
    return EMParams(w, mu, cov, alive), EMInfo(n_iter=n_iter, converged=conv, log_posterior=lp, trace=trace)


def to_cliffmap(cells: RaggedCells | CellObservations, params: EMParams, *, source: str = "EM") -> CliffMap:
    """A :class:`CliffMap` from per-cell parameters: components sorted by weight, dead slots masked
    (weight 0, mean 0, identity covariance), θ wrapped to [0, 2π); cells with non-finite parameters dropped."""
    w = np.asarray(params.weights, np.float64)
    means = np.asarray(params.means, np.float64)
    covs = np.asarray(params.covs, np.float64)
    alive = np.asarray(params.alive, bool) & (w > 0)
    finite = np.isfinite(w).all(1) & np.isfinite(means).all((1, 2)) & np.isfinite(covs).all((1, 2, 3))
    keep = finite & alive.any(1)
    if (~finite).any():
        msg = f"{source}: dropped {int((~finite).sum())} cell(s) whose fit was not finite"
        warnings.warn(msg, DataWarning, stacklevel=3)
    order = np.argsort(-np.where(alive, w, -1.0), axis=1, kind="stable")

    def take(a):
        return np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)

    w, means, covs, alive = take(w), take(means), take(covs), take(alive)
    w = np.where(alive, w, 0.0)
    w = w / np.maximum(w.sum(1, keepdims=True), 1e-30)
    means = np.where(alive[..., None], means, 0.0)
    means[..., 0] = wrap_positive(means[..., 0])  # [0, 2π) also after the float32 cast below
    covs = np.where(alive[..., None, None], covs, np.eye(2))
    return CliffMap(
        centres=f32(cells.centres[keep]),
        weights=f32(w[keep]),
        means=f32(means[keep]),
        covs=f32(covs[keep]),
        mask=to_device(alive[keep]),
        observation_ratio=f32(cells.observation_ratio[keep]),
        motion_ratio=f32(cells.motion_ratio[keep]),
        counts=to_device(cells.counts[keep], np.int32),
        resolution=float(cells.resolution),
        radius=float(cells.radius),
    )


def empty_fit(cells: RaggedCells, priors: Priors, max_iter: int, return_info: bool, source: str):
    """The empty map (and an empty :class:`EMInfo` with ``return_info``) of a fit to zero cells, warned."""
    warnings.warn(f"{source}: no cell has enough moving observations; the map is empty", DataWarning, stacklevel=3)
    cmap = CliffMap.empty(cells.resolution, cells.radius, max(int(priors.n_components), 1))
    info = EMInfo(np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0), np.zeros((max_iter + 1, 0)))
    return (cmap, info) if return_info else cmap


def fit_em(
    cells: CellObservations | RaggedCells,
    priors: Priors | None = None,
    key: jax.Array | None = None,
    *,
    max_iter: int = 200,
    tol: float = 1e-5,
    windings: int = 2,
    row_length: int = 64,
    bucket_slots: int = 2**15,
    init_size: int = 256,
    lloyd_iters: int = 10,
    round_steps: int = 20,
    min_bucket_rows: int = 128,
    progress: bool = True,
    return_info: bool = False,
):
    """Fit every cell's SWGMM by MAP-EM under ``priors``; returns a :class:`~bayes_cliff.maps.cliffmap.CliffMap`.

    :param cells: gathered observations (:func:`bayes_cliff.maps.cells.gather_cells` or ``grid_observations``).
    :param priors: :class:`~bayes_cliff.maps.priors.Priors` (default ``Priors()``); K = ``priors.n_components``.
    :param key: ``jax.random`` key for the within-cell shuffle and k-means++ (required; same key, same map).
    :param max_iter: most EM iterations per cell; ``tol``: relative change of the log posterior to stop.
    :param windings: W, 2π shifts on each side of the conditional mean summed in the semi-wrapped normal
        (:func:`sufficient_stats`; 2 is exact to float32 for σθ|ρ up to 2.5 rad).
    :param row_length: observations per row; ``bucket_slots``: observations per bucket (bounds peak memory;
        a cell larger than a bucket gets a bucket of its own, a new shape to compile).
    :param init_size: subsample per cell for k-means++; ``lloyd_iters``: Lloyd steps after it.
    :param round_steps: EM steps per round; unfinished cells are repacked between rounds.
    :param min_bucket_rows: the smallest bucket (rows) when all rows fit in one, so that small fits share a few
        compiled shapes (128, 256, ...).
    :param progress: tqdm bar over buckets (stderr).
    :param return_info: also return an :class:`EMInfo` (iterations, convergence, log posterior trace).
    """
    if key is None:
        raise SettingsError("fit_em needs a jax.random key (key=jax.random.key(seed))")
    priors = Priors() if priors is None else priors
    cells = as_ragged(cells, "fit_em")
    if cells.n_cells == 0:
        return empty_fit(cells, priors, max_iter, return_info, "EM")
    params, info = _run_buckets(
        cells, priors, key, max_iter=max_iter, tol=tol, windings=windings, row_length=row_length,
        bucket_slots=bucket_slots, init_size=init_size, lloyd_iters=lloyd_iters, round_steps=round_steps,
        progress=progress, min_bucket_rows=min_bucket_rows,
    )
    cmap = to_cliffmap(cells, params)
    return (cmap, info) if return_info else cmap


def initial_params(cells, priors: Priors | None = None, key: jax.Array | None = None, **kwargs) -> EMParams:
    """The mixture :func:`fit_em` starts from (k-means++ clusters after step 0's M-step), per cell (NumPy)."""
    if key is None:
        raise SettingsError("initial_params needs a jax.random key")
    priors = Priors() if priors is None else priors
    opts = {"windings": 2, "row_length": 64, "bucket_slots": 2**15, "init_size": 256, "lloyd_iters": 10, "tol": 1e-5,
            "round_steps": 20}
    opts.update(kwargs, max_iter=0, progress=False)
    params, _ = _run_buckets(as_ragged(cells, "initial_params"), priors, key, **opts)
    return params
