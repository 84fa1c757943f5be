"""Posterior CLiFF maps by blocked Gibbs sampling with data augmentation, all cells at once.

The model is :mod:`bayes_cliff.maps.model` restricted to the components (active slots) of EM's MAP, as
:func:`bayes_cliff.maps.nuts.fit_nuts` samples it. Per observation i of cell c two latents are added: its
component z_i and its winding j_i, the unwrapped heading being θ_i + 2π j_i. The windings are those of the model's
fast likelihood (:func:`bayes_cliff.maps.model.swgmm_loglik`, EM's E-step): j − j₀ ∈ −W..W around the 2π copy
nearest the conditional mean of θ given ρ (:func:`bayes_cliff.maps.distributions.conditional_shift`); W = 1 by
default (relative error ≤ 2·exp(−4.5π²/σ²θ|ρ): 3e-5 at 2 rad; the model's W = 2: ``windings=2``, 1.4× slower). Summing
N((θ + 2πj, ρ) | μ_k, Σ_k) over j gives the semi-wrapped density, so with s = 1 the chain's stationary law, marginal
over (z, j), is the model's posterior (what NUTS ``--per-person 0`` samples). The plain blocked Gibbs sweep
(``power="composite"``, written here for s = 1), per cell:

1. (z_i, j_i) ~ p(z = k, j | ·) ∝ w_k N((θ_i + 2πj, ρ_i) | μ_k, Σ_k)   (one uniform per observation);
2. w ~ Dirichlet(α + n_k) over the active slots (NUTS's Dirichlet(α·1_K) renormalised on them is Dirichlet(α));
3. Σ_k | μ_k ~ IW(ν + n_k, Ψ + Σ_i (x_i − μ_k)(x_i − μ_k)ᵀ) (the model's IW(ν, Ψ) prior);
4. μ_k | Σ_k ~ N(·, (n_k Σ_k⁻¹ + diag(0, 1/speed_sd²))⁻¹) truncated to μρ > 0 (the model's flat μθ and
   TruncatedNormal(speed_mean, speed_sd) μρ), drawn as μρ from its truncated marginal, then μθ | μρ; μθ is wrapped
   to [0, 2π) after each draw (the joint law is invariant under (μθ + 2π, j − 1)).

A component with no observation in a sweep (s n_k < 1e-6) gets its prior draw in 3–4 (μθ uniform).

Likelihood power s = n_eff / n (:func:`bayes_cliff.maps.laplace.effective_counts`: evidence counted by people),
two targets (``power``):

* ``"exact"`` (default): the power posterior p(θ) Π_i p(x_i | θ)^s that NUTS samples (``nuts.tempered_model``).
  It is the marginal of p(θ) Π_i p(x_i | θ)^s · Π_i P(z_i, j_i | x_i, θ), so (z, j) are drawn from the untempered
  responsibilities, and (w, μ, Σ) from an independence proposal given (z, j): w ~ Dirichlet(α + s n_k),
  Σ ~ IW(ν + s n_k − 1, Ψ + s S_k), μ | Σ ~ N(x̄_k, Σ/(s n_k)) (S_k, x̄_k: the scatter and mean of the
  unwrapped observations assigned to k; an empty component from its prior), accepted per cell with probability
  min(1, R(θ')/R(θ)), R(θ) = p_speed(μρ) Π_i r_i(θ)^{1−s}, r_i the responsibility of observation i's drawn
  (z_i, j_i) (the target over the proposal; with s = 1 only the speed prior, so no second pass over the data).
* ``"composite"``: steps 1–4 above with every complete-data term tempered, (w_k N_k)^s in step 1 and the
  statistics scaled by s: exact Gibbs for p(θ) Π_i Σ_k (w_k N_k(x_i))^s, a different target where components
  overlap (it lets overlapping components merge; measured in docs/bayesian-maps.md).

Optional (``moves`` per sweep, default 0): a collapsed Metropolis–Hastings move per cell on the marginal power
posterior, z and j summed out (:func:`component_move`): one component's mean, sds, weight, μθ anywhere on the
circle or slope, with fixed symmetric proposals; it lets broad components (σθ ≳ 1 rad) cross their range, but only
over chains of thousands of sweeps (docs/bayesian-maps.md: the default 120 sweeps hold them 4–15× too narrow
against NUTS and an independent arbiter either way).

Layout: cells cut into rows of ``row_length`` observations (:func:`bayes_cliff.maps.cells.pack_rows`), one
compiled ``lax.scan`` over blocks of ``thin`` sweeps, vectorised over rows and cells; the chain starts at EM's MAP,
runs ``burn_in`` sweeps, keeps ``num_draws`` states ``thin`` sweeps apart; the kept draws are relabelled to EM's
components (:func:`bayes_cliff.maps.relabel.relabel_permutation`, whole-component cost: weights, means and
covariances). Gamma variates come from a vectorised
Marsaglia–Tsang sampler with a fixed number of proposals (:func:`gamma`), so every step is a pure function of the key.
"""

from __future__ import annotations

import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from bayes_cliff.angles import TWO_PI, wrap_pi, wrap_positive
from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.cells import as_ragged, pack_rows
from bayes_cliff.maps.cliffmap import COV_FLOOR, CliffMap, repair_covariances
from bayes_cliff.maps.priors import Priors
from bayes_cliff.maps.relabel import apply_permutation, relabel_permutation

#: Marsaglia–Tsang proposals per Gamma variate (each accepted with probability ≥ 0.95 for shape ≥ 1)
GAMMA_TRIES = 6
#: s·n_k below which a component counts as empty in a sweep (it then gets its prior draw)
EMPTY = 1e-6
#: rows of observations whose latents are sampled at once (memory ∝ chunk · row_length · K · (2W + 1))
CHUNK = 512
#: targets of the sampler with a likelihood power s < 1 (:func:`sweep`)
POWERS = ("exact", "composite")
#: smallest speed mean [m/s] a draw may have (the truncation at 0, kept off 0 for float32)
MIN_SPEED_DRAW = 1e-3
#: step multipliers of the collapsed component move (:func:`component_move`; each move draws one): small, medium
#: and large steps, so that a broad component's μθ can jump across the circle
MOVE_STEPS = (0.5, 2.0, 8.0)
#: collapsed component moves per sweep by default (:func:`gibbs_draws` ``moves``; 0: off, docs/bayesian-maps.md)
MOVES = 0


class GibbsInfo(NamedTuple):
    """What :func:`gibbs_draws` did: cells, sweeps run (burn-in included), burn-in, thinning, (draw, cell)
    problems relabelled, (draw, component) pairs with no observation (prior draws), Gamma variates whose
    proposals were all rejected (set to the shape's mean), share of (kept draw, cell) proposals accepted,
    seconds, share of (kept draw, cell) collapsed component moves accepted (NaN without moves)."""

    n_cells: int
    sweeps: int
    burn_in: int
    thin: int
    n_relabelled: int
    n_emptied: int
    n_gamma_fallback: int
    acceptance: float
    seconds: float
    move_acceptance: float = float("nan")


class State(NamedTuple):
    """One state of the chain per cell: weights (C, K), means (C, K, 2) (μθ in [0, 2π), μρ), covs (C, K, 2, 2),
    ``n`` (C, K) observations assigned in the last sweep (unscaled), ``fallback`` () Gamma fallbacks so far,
    ``accepted`` (C,) whether the last sweep's proposal was accepted, ``loglik`` (C,) Σ_i log p(x_i | θ) at this
    state (untempered; kept up to date with ``power="exact"`` only), ``moved`` (C,) whether the last collapsed
    move was accepted."""

    weights: jax.Array
    means: jax.Array
    covs: jax.Array
    n: jax.Array
    fallback: jax.Array
    accepted: jax.Array
    loglik: jax.Array | None = None
    moved: jax.Array | None = None


class Data(NamedTuple):
    """The observations in rows: values (R, L, 2), mask (R, L), row_cell (R,), scale (C,) the power s per cell,
    active (C, K) the components sampled, ``steps`` (C, K, 6) the collapsed move's proposal scales (μθ [rad],
    μρ [m/s], log sd, logit weight, slope) and odds of moving each component (:func:`move_steps`)."""

    values: jax.Array
    mask: jax.Array
    row_cell: jax.Array
    scale: jax.Array
    active: jax.Array
    steps: jax.Array | None = None


# ----------------------------------------------------------------------------- random variates
def gamma(key, a, tries: int = GAMMA_TRIES):
    """(Gamma(a, 1) variates with a's shape, number of fallbacks): Marsaglia–Tsang with ``tries`` proposals
    evaluated at once (shape < 1: Gamma(a + 1)·U^{1/a}); a variate whose proposals were all rejected (probability
    < 0.05^tries) is set to its mode-like d = a' − 1/3 and counted."""
    a = jnp.asarray(a, jnp.float32)
    boost = a < 1.0
    a1 = jnp.where(boost, a + 1.0, a)
    d = a1 - 1.0 / 3.0
    c = 1.0 / jnp.sqrt(9.0 * d)
    k_x, k_u, k_b = jax.random.split(key, 3)
    x = jax.random.normal(k_x, (tries, *a.shape))
    u = jax.random.uniform(k_u, (tries, *a.shape), minval=1e-12)
    v = (1.0 + c * x) ** 3
    ok = (v > 0) & (jnp.log(u) < 0.5 * x * x + d - d * v + d * jnp.log(jnp.maximum(v, 1e-30)))
    first = jnp.argmax(ok, axis=0)
    any_ok = ok.any(0)
    v_first = jnp.take_along_axis(v, first[None], 0)[0]
    g = d * jnp.where(any_ok, v_first, 1.0)
    ub = jax.random.uniform(k_b, a.shape, minval=1e-12)
    g = jnp.where(boost, g * ub ** (1.0 / jnp.maximum(a, 1e-12)), g)
    return g, jnp.sum(~any_ok)


def _inv2(m):
    """Closed-form inverse of (..., 2, 2) symmetric matrices."""
    tt, tr, rr = m[..., 0, 0], 0.5 * (m[..., 0, 1] + m[..., 1, 0]), m[..., 1, 1]
    det = tt * rr - tr * tr
    return jnp.stack([jnp.stack([rr, -tr], -1), jnp.stack([-tr, tt], -1)], -2) / det[..., None, None]


def _chol2(m):
    a = jnp.sqrt(jnp.maximum(m[..., 0, 0], 1e-30))
    b = m[..., 1, 0] / a
    c = jnp.sqrt(jnp.maximum(m[..., 1, 1] - b * b, 1e-30))
    z = jnp.zeros_like(a)
    return jnp.stack([jnp.stack([a, z], -1), jnp.stack([b, c], -1)], -2)


def inverse_wishart(key, df, scale):
    """(Σ ~ IW(df, scale) in 2-D, (..., 2, 2); Gamma fallbacks): Σ⁻¹ = A B Bᵀ Aᵀ ~ W(df, scale⁻¹) (Bartlett),
    A = chol(scale⁻¹); ``df`` (...) > 1."""
    k1, k2, k3 = jax.random.split(key, 3)
    g1, f1 = gamma(k1, 0.5 * df)
    g2, f2 = gamma(k2, 0.5 * (df - 1.0))
    z = jax.random.normal(k3, df.shape)
    zero = jnp.zeros_like(z)
    b = jnp.stack([jnp.stack([jnp.sqrt(2.0 * g1), zero], -1), jnp.stack([z, jnp.sqrt(2.0 * g2)], -1)], -2)
    ab = _chol2(_inv2(scale)) @ b
    return _inv2(ab @ jnp.swapaxes(ab, -1, -2)), f1 + f2


# ----------------------------------------------------------------------------- one sweep
def _log_normal(dt, dr, cov):
    """log N((dθ, dρ); 0, Σ) [1/(rad·m/s)] in the conditional form; ``cov`` broadcast against dt."""
    s_tt, s_tr, s_rr = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    beta = s_tr / s_rr
    var_c = jnp.maximum(s_tt - s_tr * beta, 1e-12)
    e = dt - beta * dr
    return -jnp.log(TWO_PI) - 0.5 * jnp.log(s_rr * var_c) - 0.5 * dr * dr / s_rr - 0.5 * e * e / var_c


def _terms(w, mu, cov, act, values, windings: int):
    """(θ residual d0 (R, L, K) around the conditional mean, ρ residual (R, L, K), log w_k N((θ + 2πj, ρ) | μ_k,
    Σ_k) (R, L, K, 2W + 1), −inf on inactive slots) of rows with parameters (R, K, ...)."""
    act = act | (~act.any(-1, keepdims=True) & (jnp.arange(act.shape[-1]) == 0))  # a cell with no component
    theta, rho = values[..., 0:1], values[..., 1:2]  # (R, L, 1)
    cv = cov[:, None]  # (R, 1, K, 2, 2)
    d_rho = rho - mu[:, None, :, 1]  # (R, L, K)
    shift = cv[..., 0, 1] / cv[..., 1, 1] * d_rho
    d0 = shift + wrap_pi(theta - mu[:, None, :, 0] - shift)
    js = TWO_PI * jnp.arange(-windings, windings + 1, dtype=jnp.float32)
    log_w = jnp.log(jnp.where(act, w, 1.0))[:, None, :, None]
    logp = log_w + _log_normal(d0[..., None] + js, d_rho[..., None], cv[..., None, :, :])
    return d0, d_rho, jnp.where(act[:, None, :, None], logp, -jnp.inf)


def _assign_rows(w, mu, cov, act, s, values, mask, key, windings: int, composite: bool):
    """Step 1 on rows (parameters (R, K, ...), power ``s`` (R,)): sample (z, j) of every observation, from
    (w N)^s (``composite``) or w N. Returns per-row moments (R, K, 6) (count, Σdθ, Σdρ, Σdθ², Σdθdρ, Σdρ²) of
    the unwrapped residuals x − μ_k of the observations assigned to k (unscaled), per-row Σ log r_i (the
    responsibility of each observation's draw, untempered), z (R, L), the unwrapped headings (R, L) and per-row
    Σ_i log p(x_i | θ) (untempered)."""
    d0, d_rho, logp = _terms(w, mu, cov, act, values, windings)
    r, n_l, k, n_j = logp.shape
    flat = logp.reshape(r, n_l, k * n_j)
    top = jnp.max(flat, -1, keepdims=True)
    p = jnp.exp(s[:, None, None] * (flat - top)) if composite else jnp.exp(flat - top)
    cum = jnp.cumsum(p, -1)
    u = jax.random.uniform(key, (r, n_l, 1)) * cum[..., -1:]
    idx = jnp.minimum(jnp.sum(cum < u, -1), k * n_j - 1)  # (R, L)
    z, j = idx // n_j, idx % n_j
    log_total = (top[..., 0] + jnp.log(cum[..., -1])) if not composite else jax.nn.logsumexp(flat, -1)
    log_r = jnp.take_along_axis(flat, idx[..., None], -1)[..., 0] - log_total
    oh = ((z[..., None] == jnp.arange(k)) & mask[..., None]).astype(jnp.float32)  # (R, L, K)
    dt = jnp.take_along_axis(d0, z[..., None], -1)[..., 0] + TWO_PI * (j - windings).astype(jnp.float32)
    dr = jnp.take_along_axis(d_rho, z[..., None], -1)[..., 0]
    moments = jnp.stack([jnp.ones_like(dt), dt, dr, dt * dt, dt * dr, dr * dr], -1)  # (R, L, 6)
    x_theta = jnp.take_along_axis(mu[..., 0], z, -1) + dt
    return (jnp.einsum("rlk,rlm->rkm", oh, moments), jnp.sum(jnp.where(mask, log_r, 0.0), -1), z, x_theta,
            jnp.sum(jnp.where(mask, log_total, 0.0), -1))


def _log_r_rows(w, mu, cov, act, values, mask, z, x_theta, windings: int):
    """(Per-row Σ_i log r_i, per-row Σ_i log p(x_i | θ)) at new parameters: r_i = w_z N((x_θ, ρ) | μ_z, Σ_z) /
    p(x_i), (z, unwrapped x_θ) kept from the draw of step 1."""
    _, _, logp = _terms(w, mu, cov, act, values, windings)
    log_total = jax.nn.logsumexp(logp.reshape(*logp.shape[:2], -1), -1)
    take = lambda a: jnp.take_along_axis(a, z, -1)  # noqa: E731 - (R, K) → (R, L) by each observation's z
    cz = jnp.stack([jnp.stack([take(cov[..., i, j]) for j in (0, 1)], -1) for i in (0, 1)], -2)
    log_z = jnp.log(jnp.maximum(take(w), 1e-30)) + _log_normal(x_theta - take(mu[..., 0]),
                                                                values[..., 1] - take(mu[..., 1]), cz)
    return jnp.sum(jnp.where(mask, log_z - log_total, 0.0), -1), jnp.sum(jnp.where(mask, log_total, 0.0), -1)


def _loglik_rows(w, mu, cov, act, values, mask, windings: int):
    """Per-row Σ_i log p(x_i | θ) (the semi-wrapped mixture with windings −W..W)."""
    _, _, logp = _terms(w, mu, cov, act, values, windings)
    return jnp.sum(jnp.where(mask, jax.nn.logsumexp(logp.reshape(*logp.shape[:2], -1), -1), 0.0), -1)


def _chunked(data: Data, chunk: int, fn, *extra):
    """``fn(rows of cell c, values, mask, *extra rows)`` over ``chunk`` rows at a time (``lax.map``: the
    (rows, L, K, J) terms stay in cache); ``extra`` are already chunked (n_chunks, chunk, ...)."""
    rc = data.row_cell
    chunk = min(chunk, rc.shape[0])  # static: a small map is not padded to a whole chunk
    n_chunks = -(-rc.shape[0] // chunk)
    pad = n_chunks * chunk - rc.shape[0]

    def padded(a):
        return jnp.concatenate([a, jnp.zeros((pad, *a.shape[1:]), a.dtype)]).reshape(n_chunks, chunk, *a.shape[1:])

    return jax.lax.map(lambda a: fn(*a), (padded(rc), padded(data.values), padded(data.mask), *extra)), padded(rc)


def _assign(state: State, data: Data, key, windings: int, chunk: int, composite: bool):
    """Step 1 for every observation; returns per-cell statistics n (C, K), s1 (C, K, 2), s2 (C, K, 3) (unscaled),
    per-cell Σ log r (C,) and the chunked (z, unwrapped headings) for :func:`_log_r`."""
    n_chunks = -(-data.row_cell.shape[0] // min(chunk, data.row_cell.shape[0]))
    keys = jax.random.split(key, n_chunks)

    def one(c, v, m, kk):
        return _assign_rows(state.weights[c], state.means[c], state.covs[c], data.active[c], data.scale[c], v, m, kk,
                            windings, composite)

    (mom, log_r, z, x_theta, ll), rcp = _chunked(data, chunk, one, keys)
    cells = data.active.shape[0]
    per_cell = jax.ops.segment_sum(mom.reshape(-1, *mom.shape[2:]), rcp.reshape(-1), num_segments=cells)
    log_r, ll = (jax.ops.segment_sum(a.reshape(-1), rcp.reshape(-1), num_segments=cells) for a in (log_r, ll))
    return per_cell[..., 0], per_cell[..., 1:3], per_cell[..., 3:6], log_r, (z, x_theta), ll


def _log_r(state: State, data: Data, latents, windings: int, chunk: int):
    """(Per-cell Σ log r (C,), per-cell Σ log p(x | θ) (C,)) at ``state`` for the latents of :func:`_assign`."""
    def one(c, v, m, z, x):
        return _log_r_rows(state.weights[c], state.means[c], state.covs[c], data.active[c], v, m, z, x, windings)

    (out, ll), rcp = _chunked(data, chunk, one, *latents)
    seg = partial(jax.ops.segment_sum, segment_ids=rcp.reshape(-1), num_segments=data.active.shape[0])
    return seg(out.reshape(-1)), seg(ll.reshape(-1))


def log_likelihood(state: State, data: Data, windings: int, chunk: int = CHUNK):
    """Per-cell Σ_i log p(x_i | θ) (C,) at ``state`` (untempered; the density the chain's latents sum out)."""
    def one(c, v, m):
        return _loglik_rows(state.weights[c], state.means[c], state.covs[c], data.active[c], v, m, windings)

    out, rcp = _chunked(data, chunk, one)
    return jax.ops.segment_sum(out.reshape(-1), rcp.reshape(-1), num_segments=data.active.shape[0])


def _update(state: State, n, s1, s2, data: Data, key, priors: Priors):
    """Steps 2–4 for every (cell, component) at once, the statistics scaled by s."""
    act = data.active
    s = data.scale[:, None]
    n_e, s1, s2 = s * n, s[..., None] * s1, s[..., None] * s2
    k_w, k_s, k_r, k_t, k_u = jax.random.split(key, 5)
    g, f_w = gamma(k_w, jnp.where(act, priors.dirichlet_alpha + n_e, 1.0))
    g = jnp.where(act, g, 0.0)
    weights = g / jnp.maximum(g.sum(-1, keepdims=True), 1e-30)
    psi = jnp.asarray(priors.psi(), jnp.float32)
    scatter = jnp.stack([jnp.stack([s2[..., 0], s2[..., 1]], -1), jnp.stack([s2[..., 1], s2[..., 2]], -1)], -2)
    cov, f_c = inverse_wishart(k_s, priors.cov_df + n_e, psi + scatter)  # Σ | μ: residuals about the current μ
    prec = _inv2(cov)
    lam = 1.0 / priors.speed_sd**2
    a_tt, a_tr, a_rr = n_e * prec[..., 0, 0], n_e * prec[..., 0, 1], n_e * prec[..., 1, 1] + lam
    b_t = prec[..., 0, 0] * s1[..., 0] + prec[..., 0, 1] * s1[..., 1]
    b_r = prec[..., 1, 0] * s1[..., 0] + prec[..., 1, 1] * s1[..., 1] + lam * (priors.speed_mean - state.means[..., 1])
    empty = n_e < EMPTY
    a_tt_safe = jnp.where(empty, 1.0, a_tt)
    coupling = jnp.where(empty, 0.0, a_tr / a_tt_safe)
    v_rr = 1.0 / (a_rr - coupling * a_tr)  # marginal variance of δρ
    m_r = v_rr * (b_r - coupling * jnp.where(empty, 0.0, b_t))
    sd_r = jnp.sqrt(v_rr)
    low = (MIN_SPEED_DRAW - state.means[..., 1] - m_r) / sd_r  # μρ > 0
    d_r = m_r + sd_r * jax.random.truncated_normal(k_r, jnp.minimum(low, 30.0), jnp.inf, low.shape)
    d_t = (b_t - a_tr * d_r) / a_tt_safe + jax.random.normal(k_t, low.shape) / jnp.sqrt(a_tt_safe)
    theta = jnp.where(empty, jax.random.uniform(k_u, low.shape, maxval=TWO_PI),
                      wrap_positive(state.means[..., 0] + d_t))
    theta = jnp.where(theta >= TWO_PI, 0.0, theta)
    means = jnp.stack([theta, jnp.maximum(state.means[..., 1] + d_r, MIN_SPEED_DRAW)], -1)
    keep = act[..., None]
    return State(weights, jnp.where(keep, means, state.means), jnp.where(keep[..., None], cov, state.covs), n,
                 state.fallback + f_w + f_c, state.accepted, state.loglik, state.moved)


def _propose(state: State, n, s1, s2, data: Data, key, priors: Priors):
    """The independence proposal of the exact power posterior given (z, j), per (cell, component): w ~
    Dirichlet(α + s n_k); a component with observations Σ ~ IW(ν + s n_k − 1, Ψ + s S_k) (S_k: scatter about
    its mean x̄_k) and μ | Σ ~ N(x̄_k, Σ/(s n_k)) (flat μ: the speed prior goes to the acceptance); an empty one
    from the prior. Returns (proposed state, μθ unwrapped; Σ log speed prior of the components with data (C,);
    whether no such μρ ≤ 0)."""
    act = data.active
    s = data.scale[:, None]
    has = (n > 0.5) & act
    n_safe = jnp.maximum(n, 1.0)
    n_e = jnp.where(has, s * n_safe, 1.0)
    k_w, k_s, k_m, k_t, k_r = jax.random.split(key, 5)
    g, f_w = gamma(k_w, jnp.where(act, priors.dirichlet_alpha + s * n, 1.0))
    g = jnp.where(act, g, 0.0)
    weights = g / jnp.maximum(g.sum(-1, keepdims=True), 1e-30)
    m = s1 / n_safe[..., None]  # mean residual about the current μ
    sc = jnp.stack([s2[..., 0] - n * m[..., 0] ** 2, s2[..., 1] - n * m[..., 0] * m[..., 1],
                    s2[..., 2] - n * m[..., 1] ** 2], -1) * jnp.where(has, s, 0.0)[..., None]
    scatter = jnp.stack([jnp.stack([sc[..., 0], sc[..., 1]], -1), jnp.stack([sc[..., 1], sc[..., 2]], -1)], -2)
    psi = jnp.asarray(priors.psi(), jnp.float32)
    cov, f_c = inverse_wishart(k_s, jnp.where(has, priors.cov_df + n_e - 1.0, priors.cov_df), psi + scatter)
    dev = jnp.einsum("ckij,ckj->cki", _chol2(cov), jax.random.normal(k_m, m.shape)) / jnp.sqrt(n_e)[..., None]
    low = -priors.speed_mean / priors.speed_sd
    rho_prior = priors.speed_mean + priors.speed_sd * jax.random.truncated_normal(k_r, low, jnp.inf, n.shape)
    mu_t = jnp.where(has, state.means[..., 0] + m[..., 0] + dev[..., 0],
                     jax.random.uniform(k_t, n.shape, maxval=TWO_PI))
    mu_r = jnp.where(has, state.means[..., 1] + m[..., 1] + dev[..., 1], jnp.maximum(rho_prior, MIN_SPEED_DRAW))
    log_speed = jnp.sum(jnp.where(has, -0.5 * ((mu_r - priors.speed_mean) / priors.speed_sd) ** 2, 0.0), -1)
    valid = ~(has & (mu_r < MIN_SPEED_DRAW)).any(-1)
    keep = act[..., None]
    means = jnp.where(keep, jnp.stack([mu_t, mu_r], -1), state.means)
    prop = State(weights, means, jnp.where(keep[..., None], cov, state.covs), n, state.fallback + f_w + f_c,
                 state.accepted, state.loglik, state.moved)
    old_speed = jnp.sum(jnp.where(has, -0.5 * ((state.means[..., 1] - priors.speed_mean) / priors.speed_sd) ** 2,
                                  0.0), -1)
    return prop, log_speed - old_speed, valid


# ----------------------------------------------------------------------------- the collapsed component move
def log_prior(state: State, data: Data, priors: Priors):
    """Per-cell log prior density (C,) of (w, μ, Σ) over the active slots, up to a constant: Dirichlet(α), flat μθ,
    TruncatedNormal(speed_mean, speed_sd) μρ > 0 (−inf below :data:`MIN_SPEED_DRAW`), Σ ~ IW(ν, Ψ); Lebesgue
    measure on (w_1..w_{K−1}, μθ, μρ, Σθθ, Σθρ, Σρρ)."""
    act = data.active
    psi = priors.psi()
    c = state.covs
    det = jnp.maximum(c[..., 0, 0] * c[..., 1, 1] - c[..., 0, 1] * c[..., 1, 0], 1e-30)
    tr = (psi[0][0] * c[..., 1, 1] + psi[1][1] * c[..., 0, 0] - 2.0 * psi[0][1] * c[..., 0, 1]) / det
    rho = state.means[..., 1]
    lp = ((priors.dirichlet_alpha - 1.0) * jnp.log(jnp.maximum(state.weights, 1e-30))
          - 0.5 * ((rho - priors.speed_mean) / priors.speed_sd) ** 2 - 0.5 * (priors.cov_df + 3.0) * jnp.log(det)
          - 0.5 * tr)
    lp = jnp.where(act & (rho < MIN_SPEED_DRAW), -jnp.inf, lp)
    return jnp.sum(jnp.where(act, lp, 0.0), -1)


def move_steps(point_weights, point_covs, counts, scale, active) -> np.ndarray:
    """Proposal scales (C, K, 6) of :func:`component_move`, fixed for the whole chain (so the proposal is symmetric):
    for a component with m = s·n·w_k + 1 effective observations at the start, sd(μθ) ≈ σθ/√m [rad], sd(μρ) ≈ σρ/√m
    [m/s], sd(log σ) ≈ 1/√(2m), sd(logit w_k) ≈ 1/√m, sd of the ρ-on-θ slope ≈ σρ/(σθ√m) [m/s/rad]; last, the
    odds of moving it (its σθ [rad], at least 0.05: broad components, the slow ones, are moved most)."""
    m = np.asarray(scale, np.float64)[:, None] * np.asarray(counts, np.float64)[:, None] * np.asarray(point_weights)
    m = np.where(active, m, 0.0) + 1.0
    cov = np.asarray(point_covs, np.float64)
    sd_t = np.sqrt(np.maximum(cov[..., 0, 0], 1e-6))
    sd_r = np.sqrt(np.maximum(cov[..., 1, 1], 1e-8))
    out = np.stack([sd_t / np.sqrt(m), sd_r / np.sqrt(m), 1.0 / np.sqrt(2.0 * m), 1.0 / np.sqrt(m),
                    sd_r / sd_t / np.sqrt(m), np.maximum(sd_t, 0.05)], -1)
    return np.where(active[..., None], out, 0.0).astype(np.float32)


def component_move(state: State, data: Data, key, priors: Priors, windings: int, chunk: int = CHUNK) -> State:
    """One Metropolis–Hastings move per cell on the marginal power posterior p(θ) Π_i p(x_i | θ)^s (the latents
    (z, j) summed out; exact, the next step 1 redraws them): one active component k drawn with fixed odds
    (``data.steps[..., 5]``), a step multiplier m drawn from :data:`MOVE_STEPS`, one of five blocks drawn uniformly
    and with ε ~ N(0, m²) per coordinate (scales ``data.steps``) either μ_k += ε, or Σ_k ← D Σ_k D with
    D = diag(e^ε₁, e^ε₂) (the correlation kept), or w_k ← w_k e^η / Z with the others divided by
    Z = 1 + w_k (e^η − 1), or μθ,k += U(0, 2π) (anywhere on the circle: a near-uniform component's μθ hardly
    changes its density), or the shear Σ_k ← A Σ_k Aᵀ, A = [[1, 0], [ε, 1]] (the ρ-on-θ slope += ε). The choices
    do not depend on the state, each proposal is symmetric (an involution in the sign of ε; a uniform shift on the
    circle), so the ratio is the target's times the Jacobian d₁³ d₂³ · e^η / Z^K_active (1 for the shear). Needs
    ``state.loglik`` at ``state``; one pass over the data at the proposal. Broad components (σθ ≳ 1 rad, whose μθ
    spreads over much of the circle) move only slowly under the data augmentation alone (their μθ follows the
    assigned observations); this move lets them cross their range.
    """
    act = data.active
    cells, k_max = act.shape
    k_c, k_m, k_e, k_u = jax.random.split(key, 4)
    k_c, k_b = jax.random.split(k_c)
    pick = jax.random.categorical(k_c, jnp.where(act, jnp.log(jnp.maximum(data.steps[..., 5], 1e-12)), -jnp.inf),
                                  axis=-1)
    one = (jnp.arange(k_max) == pick[:, None]) & act  # (C, K)
    mult = jnp.asarray(MOVE_STEPS, jnp.float32)[jax.random.randint(k_m, (cells,), 0, len(MOVE_STEPS))]
    h = jnp.take_along_axis(data.steps, pick[:, None, None], 1)[:, 0]  # (C, 6)
    block = jax.random.randint(k_b, (cells,), 0, 5)  # the mean, the sds, the weight, μθ anywhere, the shear
    on = jnp.stack([block == 0, block == 0, block == 1, block == 1, block == 2, block == 4], -1)
    k_e, k_t = jax.random.split(k_e)
    eps = jnp.where(on, jax.random.normal(k_e, (cells, 6)) * mult[:, None], 0.0)
    eps = eps.at[:, 0].set(jnp.where(block == 3, jax.random.uniform(k_t, (cells,), maxval=TWO_PI), eps[:, 0]))
    h = h.at[:, 0].set(jnp.where(block == 3, 1.0, h[:, 0]))
    n_act = act.sum(-1)
    d_mu = jnp.stack([eps[:, 0] * h[:, 0], eps[:, 1] * h[:, 1]], -1)  # (C, 2)
    log_d = jnp.stack([eps[:, 2], eps[:, 3]], -1) * h[:, 2:3]  # (C, 2)
    eta = jnp.where(n_act > 1, eps[:, 4] * h[:, 3], 0.0)
    sel = one[..., None]
    means = jnp.where(sel, state.means + d_mu[:, None], state.means)
    d = jnp.where(sel, jnp.exp(log_d)[:, None], 1.0)  # (C, K, 2)
    covs = state.covs * d[..., :, None] * d[..., None, :]
    g = jnp.where(one, (eps[:, 5] * h[:, 4])[:, None], 0.0)  # shear A = [[1, 0], [g, 1]]: Σ ← A Σ Aᵀ, Jacobian 1
    c00, c01, c11 = covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 1]
    c01, c11 = c01 + g * c00, c11 + 2.0 * g * c01 + g * g * c00
    covs = jnp.stack([jnp.stack([c00, c01], -1), jnp.stack([c01, c11], -1)], -2)
    w_k = jnp.sum(jnp.where(one, state.weights, 0.0), -1)
    z = 1.0 + w_k * jnp.expm1(eta)
    weights = jnp.where(one, state.weights * jnp.exp(eta)[:, None], state.weights) / z[:, None]
    weights = weights / jnp.maximum(weights.sum(-1, keepdims=True), 1e-30)  # exact map: only rounding removed
    prop = state._replace(weights=weights, means=means, covs=covs)
    ll = log_likelihood(prop, data, windings, chunk)
    log_acc = (log_prior(prop, data, priors) - log_prior(state, data, priors) + data.scale * (ll - state.loglik)
               + 3.0 * log_d.sum(-1) + eta - n_act * jnp.log(z))
    accept = jnp.isfinite(ll) & (jnp.log(jax.random.uniform(k_u, (cells,), minval=1e-30)) < log_acc)
    theta = wrap_positive(prop.means[..., 0])
    prop = prop._replace(means=prop.means.at[..., 0].set(jnp.where(theta >= TWO_PI, 0.0, theta)))
    keep = lambda a, b: jnp.where(accept.reshape(-1, *([1] * (a.ndim - 1))), a, b)  # noqa: E731
    return state._replace(weights=keep(prop.weights, state.weights), means=keep(prop.means, state.means),
                          covs=keep(prop.covs, state.covs), loglik=keep(ll, state.loglik), moved=accept)


def sweep(state: State, data: Data, key, priors: Priors, windings: int = 2, chunk: int = CHUNK,
          power: str = "exact", tempered: bool = True, moves: int = 0) -> State:
    """One sweep (module docstring) over every cell (``chunk`` rows of observations at a time). ``power``:
    ``"exact"`` (the power posterior NUTS samples: z from the untempered responsibilities, an independence
    proposal of (w, μ, Σ) and a Metropolis–Hastings step per cell; ``tempered=False`` when every s = 1 skips the
    responsibilities' pass at the proposal) or ``"composite"`` (plain Gibbs on Π_i Σ_k (w_k N_k)^s). With
    ``"exact"``, ``moves`` collapsed component moves (:func:`component_move`, needs ``data.steps`` and
    ``state.loglik``) come first."""
    k_a, k_u, k_acc, k_m = jax.random.split(key, 4)
    if power == "exact" and moves:
        if not tempered:  # no pass at the last proposal: Σ log p(x | θ) is not known
            state = state._replace(loglik=log_likelihood(state, data, windings, chunk))
        for i in range(moves):
            state = component_move(state, data, jax.random.fold_in(k_m, i), priors, windings, chunk)
    n, s1, s2, log_r, latents, ll_now = _assign(state, data, k_a, windings, chunk, power == "composite")
    if power == "composite":
        new = _update(state, n, s1, s2, data, k_u, priors)
        return new._replace(accepted=jnp.ones_like(state.accepted))
    prop, log_speed, valid = _propose(state, n, s1, s2, data, k_u, priors)
    log_acc = log_speed
    ll_prop = ll_now
    if tempered:
        log_r_prop, ll_prop = _log_r(prop, data, latents, windings, chunk)
        log_acc = log_acc + (1.0 - data.scale) * (log_r_prop - log_r)
    accept = valid & (jnp.log(jax.random.uniform(k_acc, log_acc.shape, minval=1e-30)) < log_acc)
    theta = wrap_positive(prop.means[..., 0])
    prop = prop._replace(means=prop.means.at[..., 0].set(jnp.where(theta >= TWO_PI, 0.0, theta)))
    pick = lambda a, b: jnp.where(accept.reshape(-1, *([1] * (a.ndim - 1))), a, b)  # noqa: E731
    return State(pick(prop.weights, state.weights), pick(prop.means, state.means), pick(prop.covs, state.covs), n,
                 prop.fallback, accept, pick(ll_prop, ll_now), state.moved)


@partial(jax.jit, static_argnames=("priors", "windings", "thin", "power", "tempered", "moves"))
def _blocks(state: State, data: Data, keys, *, priors: Priors, windings: int, thin: int, power: str,
            tempered: bool, moves: int):
    """``len(keys)`` blocks of ``thin`` sweeps; returns (last state, the state after each block)."""

    def block(st, key):
        st = jax.lax.fori_loop(0, thin, lambda i, x: sweep(x, data, jax.random.fold_in(key, i), priors, windings,
                                                           CHUNK, power, tempered, moves), st)
        return st, st

    return jax.lax.scan(block, state, keys)


# ----------------------------------------------------------------------------- the sampler
_jit_loglik = jax.jit(log_likelihood, static_argnames=("windings", "chunk"))


def _start(point: CliffMap, active):
    w = np.where(active, np.asarray(point.weights, np.float64), 0.0)
    w = w / np.maximum(w.sum(1, keepdims=True), 1e-30)
    cov = np.where(active[..., None, None], np.asarray(point.covs, np.float64), np.eye(2))
    cov, _ = repair_covariances(cov, floor=COV_FLOOR)
    means = np.asarray(point.means, np.float64)
    f32 = partial(jnp.asarray, dtype=jnp.float32)
    return State(f32(w), f32(means), f32(cov), jnp.zeros(w.shape, jnp.float32), jnp.zeros((), jnp.int32),
                 jnp.ones(w.shape[:1], bool), jnp.zeros(w.shape[:1], jnp.float32), jnp.zeros(w.shape[:1], bool))


def gibbs_draws(cells, point: CliffMap, priors: Priors, key, *, scale=None, num_draws: int = 100,
                burn_in: int = 20, thin: int = 1, windings: int = 1, power: str = "exact", row_length: int = 64,
                blocks_per_call: int = 10, relabel: bool = True, progress: bool = True, moves: int = MOVES):
    """(weights (D, C, K), means (D, C, K, 2), covs (D, C, K, 2, 2), active (C, K), GibbsInfo): ``num_draws``
    draws of the blocked Gibbs sampler (module docstring) started at the point map ``point`` (EM's MAP, one
    location per cell), over its active slots; ``scale`` (C,) the likelihood power s per cell (None: 1).
    ``burn_in`` sweeps [count] are rounded up so that the run is whole calls of ``blocks_per_call`` blocks of
    ``thin`` sweeps (the extra sweeps are burn-in). ``moves``: collapsed component moves per sweep
    (:func:`component_move`, ``power="exact"`` only; 0: the plain data augmentation)."""
    if key is None:
        raise SettingsError("gibbs_draws needs a jax.random key (key=jax.random.key(seed))")
    if num_draws < 1 or thin < 1 or burn_in < 0 or windings < 0 or moves < 0:
        raise SettingsError(f"need num_draws >= 1, thin >= 1, burn_in >= 0, windings >= 0, moves >= 0 (got "
                            f"{num_draws}, {thin}, {burn_in}, {windings}, {moves})")
    t0 = time.perf_counter()
    cells = as_ragged(cells, "gibbs_draws")
    if cells.n_cells == 0:
        raise SettingsError("gibbs_draws: there are no cells to sample")
    point = point.posterior_mean()
    active = np.asarray(point.mask, bool) & (np.asarray(point.weights) > 0)
    scale = np.ones(cells.n_cells) if scale is None else np.asarray(scale, np.float64)
    if power not in POWERS:
        raise SettingsError(f"power must be one of {', '.join(POWERS)} (got {power!r})")
    tempered = bool((scale < 1.0).any())
    packed = pack_rows(cells, int(row_length))
    moves = int(moves) if power == "exact" else 0
    steps = move_steps(point.weights, point.covs, cells.counts, scale, active)
    data = Data(jnp.asarray(packed.values), jnp.asarray(packed.mask), jnp.asarray(packed.row_cell),
                jnp.asarray(scale, jnp.float32), jnp.asarray(active), jnp.asarray(steps))
    first = state = _start(point, active)
    if moves:
        state = state._replace(loglik=_jit_loglik(state, data, windings=int(windings)))
    b = max(1, int(blocks_per_call))
    n_blocks = -(-(-(-int(burn_in) // thin) + num_draws) // b) * b
    keys = jax.random.split(key, n_blocks)
    kept = []
    with tqdm(total=n_blocks * thin, desc="Gibbs", unit="sweep", disable=not progress, leave=False) as bar:
        for start in range(0, n_blocks, b):
            state, out = _blocks(state, data, keys[start:start + b], priors=priors, windings=int(windings),
                                 thin=int(thin), power=power, tempered=tempered, moves=moves)
            if start + b > n_blocks - num_draws:
                kept.append(jax.tree.map(np.asarray, out))
            bar.update(b * thin)
    draws = jax.tree.map(lambda *a: np.concatenate(a)[-num_draws:], *kept)
    w, means, covs = (np.asarray(a, np.float64) for a in (draws.weights, draws.means, draws.covs))
    n_emptied = int((active[None] & (draws.n < 0.5)).sum())
    n_changed = 0
    if relabel:
        ref_cov = np.asarray(first.covs, np.float64)
        ref_var = np.stack([ref_cov[..., 0, 0], ref_cov[..., 1, 1]], -1)
        ref = np.asarray(point.means, np.float64)
        ref_w = np.asarray(first.weights, np.float64)
        perm, rinfo = relabel_permutation(means[..., 0], means[..., 1], ref[..., 0], ref[..., 1], ref_var, active,
                                          covs=covs, ref_covs=ref_cov, weights=w, ref_weights=ref_w)
        w, means, covs = (apply_permutation(a, perm, 2) for a in (w, means, covs))
        n_changed = rinfo.n_changed
    info = GibbsInfo(cells.n_cells, n_blocks * thin, n_blocks * thin - num_draws * thin, int(thin), n_changed,
                     n_emptied, int(state.fallback), float(np.mean(draws.accepted)), time.perf_counter() - t0,
                     float(np.mean(draws.moved)) if moves else float("nan"))
    return w, means, covs, active, info
