"""Online updates of a map from its per-cell sufficient statistics (stepwise EM with a forgetting factor).

Given an :class:`~bayes_cliff.maps.mapstats.OnlineMap` (a map and the E-step statistics of all the data it has
seen, centred on its means) and a new batch of trajectories:

* every statistic and effective count of the map is multiplied by ``decay`` (the forgetting factor, in (0, 1]:
  after ``a`` more updates a batch weighs ``decay**a``; 1 keeps everything, like a refit on the whole history);
* **visited cells** (cells of the map that gather moving samples of the batch) run EM on the new samples with the
  old statistics as a fixed part of the objective: each iteration takes the E-step of the new samples under the
  current mixture, re-centres the old statistics on the current means (their responsibilities and windings stay
  those of the mixture that made them), adds the two and runs the ECM M-step of :func:`~.em.m_step` (same
  priors). The objective, old part Σ_k n_k (log w_k − log 2π − ½ log|Σ_k|) − ½ tr(Σ_k⁻¹ S_k) + new
  log-likelihood + log prior, never decreases; cells stop as in :func:`~.em.fit_em` (relative change ``tol``),
  each on its own: after every round of iterations only the cells still changing go on, as a smaller group
  (:func:`update_visited`);
* **new cells** (at least ``min_count`` moving samples in the batch, not in the map) are born whole: the births
  fit below gives them their components and stepwise EM (with no old statistics) refines them, in the same
  buckets as the visited cells (``births=False``: fitted from scratch by the ``[fit]`` EM, k-means++ seeded by
  ``key``);
* **untouched cells** keep their mixtures (their statistics decay with the rest);
* **kept samples** (``[fit] keep_samples``, 512 by default; 0: off): a cell with at most that many moving samples
  keeps them (:class:`~bayes_cliff.maps.mapstats.MapStats` ``kept``; ``kept_decay``, 1 by default, would thin
  them: :func:`thin`). When the batch visits such a cell, its kept and new samples run the stepwise EM and the
  births together with no old statistics (``explicit`` in :func:`update_with_births`), so all its data choose its
  components again; a cell that grows past ``keep_samples`` drops them and goes on from its statistics.

**Births** (``births=True``, the default): the BIC choice of :mod:`~.select` leaves cells seen little with one
component, and stepwise EM alone never adds one. So the visited cells are also fitted on the new samples alone
(:func:`fit_births`: a short fit with the ``[fit]`` selection), their heaviest components fill the cell's dead
slots (up to K_max), stepwise EM runs from that start too — only in the cells where that fit beats the current
mixture on the new samples by more than the born components' BIC price (:func:`birth_screen`) — and per cell
the result with the smaller BIC (−2·log-likelihood + (6K − 1) log N, old data by their decayed statistics) is
kept (:func:`update_with_births`). Stepwise EM runs in the fit's fixed-size row buckets (one compiled shape).
Cells with fewer than ``min_count`` moving samples in one batch that are not in the map are left
out (as in a fit of that batch alone).
"""

from __future__ import annotations

import dataclasses
import warnings
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from bayes_cliff.angles import wrap_pi
from bayes_cliff.arrays import f32, to_device
from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.maps.cells import RaggedCells, _ranges, pack_rows, row_buckets
from bayes_cliff.maps.cliffmap import CliffMap
from bayes_cliff.maps.em import EMParams, PriorArrays, SuffStats, log_prior, m_step, sufficient_stats
from bayes_cliff.maps.mapstats import MapStats, OnlineMap
from bayes_cliff.maps.stream import (
    _next_pow2,
    cell_stats,
    centres_of,
    concat_online,
    encode,
    fit_cells,
    gather_members,
    match_locations,
)

#: default forgetting factor per update (chosen on the ATC hours, ``benchmarks/bench_scale.py --update``)
DEFAULT_DECAY = 0.8
#: visited cells whose new moving samples are fewer than this share of their effective (decayed) count run no EM
#: (off by default; defaults chosen on the ATC hours 9-11 -> 13 only, scored on hour 14 ``_test``)
SKIP_SHARE: float | None = None
#: forgetting factor of kept samples (``[fit] keep_samples``): 1 keeps them all (a small cell needs all its data
#: to choose its components; the ATC hours' validation score, docs/scaling.md)
KEPT_DECAY = 1.0
#: births screen (:func:`birth_screen`, nats; None: every visited cell with a free slot gets a birth run)
BIRTH_GAIN: float | None = 0.0
#: births fit only where the new samples fit the cell worse than its old data by this much (:func:`surprise`)
BIRTH_SURPRISE: float | None = None
#: the births fit (a rough start, refined by stepwise EM): its k-means++ subsample per cell and Lloyd iterations
#: (None: the ``[fit]`` settings), its first pass's cap on observations per cell (0: all) and windings (None: the
#: ``[fit]`` windings, so the births fit and the new cells' fit reuse the compiled programs of the refit pass);
#: chosen on the ATC hours 9-11 + 13..16 (``benchmarks/bench_scale.py update``, docs/scaling.md)
BIRTH_INIT_SIZE: int | None = 128
BIRTH_LLOYD: int | None = 3
BIRTH_FIRST_CAP: int = 0
#: the births fit's EM iterations after its BIC choice (None: ``birth_iter``; 0: none, the stepwise EM that follows
#: refines the born components: a quarter of the first update's time on ATC, docs/scaling.md)
BIRTH_REFIT_ITER: int | None = 0
BIRTH_FIRST_WINDINGS: int | None = None
#: with ``births=False``, the from-scratch fit of cells new to the map: its BIC first pass's windings (None: the
#: ``[fit]`` windings, as above) and its smallest row bucket (None: the fit's full bucket, whose programs a fit
#: has compiled)
FRESH_FIRST_WINDINGS: int | None = None
FRESH_BUCKET_ROWS: int | None = None
_LOG_2PI = float(np.log(2 * np.pi))


# ------------------------------------------------------------------------------------------------ stepwise EM
def recentre(n, s1, s2, old_means, new_means):
    """Statistics centred on ``old_means`` re-centred on ``new_means`` (θ differences wrapped; any array lib)."""
    xp = jnp if isinstance(n, jax.Array) else np
    d = xp.stack([wrap_pi(new_means[..., 0] - old_means[..., 0]), new_means[..., 1] - old_means[..., 1]], -1)
    s1n = s1 - n[..., None] * d
    outer = s1[..., :, None] * d[..., None, :]
    s2n = s2 - outer - xp.swapaxes(outer, -1, -2) + n[..., None, None] * d[..., :, None] * d[..., None, :]
    return s1n, s2n


def old_part(n, s2c, params: EMParams):
    """Σ_k n_k (log w_k − log 2π − ½ log|Σ_k|) − ½ tr(Σ_k⁻¹ S_k) over live components (C,): the expected
    complete-data log-likelihood of the old data with their responsibilities fixed (``s2c`` centred on μ)."""
    alive = params.alive
    tt, tr, rr = params.covs[..., 0, 0], params.covs[..., 0, 1], params.covs[..., 1, 1]
    det = jnp.where(alive, tt * rr - tr * tr, 1.0)
    trace = (rr * s2c[..., 0, 0] - 2 * tr * s2c[..., 0, 1] + tt * s2c[..., 1, 1]) / det
    logw = jnp.log(jnp.where(alive, params.weights, 1.0))
    q = n * (logw - _LOG_2PI - 0.5 * jnp.log(det)) - 0.5 * trace
    return jnp.where(alive, q, 0.0).sum(-1)


@partial(jax.jit, static_argnames=("windings",))
def _stepwise(values, mask, row_cell, params0: EMParams, ref_means, n0, s1_0, s2_0, count, prior: PriorArrays, obj0,
              iter0, tol, max_iter, *, windings: int):
    """EM on the new rows with the old statistics (centred on ``ref_means``) fixed, from ``params0`` (previous
    objective ``obj0``, −inf at the start; ``iter0`` iterations done so far, per cell). Returns (params,
    iterations per cell, converged, objective per cell, the final log-likelihood part of the objective per cell:
    new log-likelihood + old part, no prior; the new rows' log-likelihood alone; and their E-step (n, s1, s2)
    under the final params). ``max_iter`` = 0: only that E-step, under ``params0``.

    One E-step per pass of the loop, the M-step after it; a last pass once ``max_iter`` is reached only takes the
    E-step under the final params (no step, nothing counted), so the program holds one E-step, not two."""
    c = params0.weights.shape[0]
    n_eff = jnp.maximum(count, 1.0)

    def cond(s):
        return (s[0] <= max_iter) & ~jnp.all(s[3])

    def body(s):
        it, params, obj, conv, n_iter, _ = s
        st = sufficient_stats(values, mask, row_cell, params, c, windings)
        s1o, s2o = recentre(n0, s1_0, s2_0, ref_means, params.means)
        old = old_part(n0, s2o, params)
        new_obj = st.loglik + old + log_prior(params, prior)
        total = SuffStats(n=n0 + st.n, s1=s1o + st.s1, s2=s2o + st.s2, loglik=st.loglik, count=count)
        last = it >= max_iter  # the E-step of the final params only
        done = (n_iter > 0) & (jnp.abs(new_obj - obj) <= tol * jnp.maximum(jnp.abs(new_obj), n_eff))
        conv = conv | (done & ~last)
        stepped = m_step(total, params, prior)
        keep = (conv | last)[:, None]
        params = EMParams(
            weights=jnp.where(keep, params.weights, stepped.weights),
            means=jnp.where(keep[..., None], params.means, stepped.means),
            covs=jnp.where(keep[..., None, None], params.covs, stepped.covs),
            alive=jnp.where(keep, params.alive, stepped.alive),
        )
        out = (st.loglik + old, st.loglik, st.n, st.s1, st.s2)
        return (it + 1, params, jnp.where(keep[:, 0], obj, new_obj), conv, n_iter + (~keep[:, 0]).astype(jnp.int32),
                out)

    k = params0.weights.shape[1]
    z = jnp.zeros(c, jnp.float32)
    none = (z, z, jnp.zeros((c, k), jnp.float32), jnp.zeros((c, k, 2), jnp.float32),
            jnp.zeros((c, k, 2, 2), jnp.float32))  # cells without new rows: nothing to add
    init = (jnp.max(iter0), params0, obj0, count <= 0, iter0, none)  # iterations so far (the same for every cell)
    out = lax.while_loop(cond, body, init)
    ll, ll_new, n, s1, s2 = out[5]
    return out[1], out[4], out[3], out[2], ll, ll_new, (n, s1, s2)


def _pad(a, n, fill=0):
    a = np.asarray(a)
    return np.concatenate([a, np.full((n - len(a),) + a.shape[1:], fill, a.dtype)])


class _Run(NamedTuple):
    """Stepwise-EM state of a group of cells (numpy, (C, ...)): mixtures, objective, iterations, converged, the
    log-likelihood part (new samples + old part), the new samples' log-likelihood alone and their E-step
    (n, s1, s2) under the mixtures."""

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    alive: np.ndarray
    obj: np.ndarray
    n_iter: np.ndarray
    conv: np.ndarray
    loglik: np.ndarray
    ll_new: np.ndarray
    n: np.ndarray
    s1: np.ndarray
    s2: np.ndarray


def _stepwise_bucket(values, mask, row_cell, run: _Run, ref_means, stats: MapStats, prior, size: int, *, upto: int,
                     tol: float, windings: int) -> _Run:
    """:func:`_stepwise` on one bucket (rows and cells padded to ``size``)."""
    c = len(run.obj)
    covs = _pad(np.asarray(run.covs, np.float32), size)
    covs[c:] = np.eye(2, dtype=np.float32)
    p0 = EMParams(f32(_pad(run.weights, size)), f32(_pad(run.means, size)), f32(covs),
                  to_device(_pad(run.alive, size, False)))
    out = _stepwise(
        _pad(values, size), _pad(mask, size, False), _pad(row_cell, size), p0,
        f32(_pad(ref_means, size)), f32(_pad(stats.n, size)), f32(_pad(stats.s1, size)), f32(_pad(stats.s2, size)),
        f32(_pad(stats.count, size)), prior, f32(_pad(run.obj, size, -np.inf)),
        _pad(run.n_iter, size).astype(np.int32), np.float32(tol), np.int32(upto), windings=windings)
    params, n_iter, conv, obj, ll, ll_new, (n, s1, s2) = jax.device_get(out)
    cut = lambda a, t=None: np.asarray(a)[:c].astype(t) if t else np.asarray(a)[:c]  # noqa: E731
    return _Run(cut(params.weights), cut(params.means), cut(params.covs), cut(params.alive), cut(obj), cut(n_iter),
                cut(conv), cut(ll, np.float64), cut(ll_new, np.float64), cut(n, np.float64), cut(s1, np.float64),
                cut(s2, np.float64))


def _stepwise_group(cells: RaggedCells, run: _Run, ref_means, stats: MapStats, priors, fit_settings, *, upto: int,
                    tol: float) -> _Run:
    """:func:`_stepwise` on ``cells`` until ``upto`` iterations per cell, in the fit's fixed-size row buckets
    (``bucket_slots`` observations, cells and rows padded to ``bucket_slots / row_length``: one compiled shape
    for every group, hour and process; a cell larger than a bucket gets a power-of-two bucket of its own);
    ``stats`` (count = old + new) centred on ``ref_means``."""
    f = fit_settings
    packed = pack_rows(cells, f.row_length)
    rpb = max(1, int(f.bucket_slots) // int(f.row_length))
    prior, out = PriorArrays.of(priors), None
    for idx in row_buckets(packed.n_rows, rpb):
        rows = _ranges(packed.first_row[idx], packed.n_rows[idx])
        row_cell = np.repeat(np.arange(len(idx), dtype=np.int32), packed.n_rows[idx])
        part = _stepwise_bucket(packed.values[rows], packed.mask[rows], row_cell, _Run(*(a[idx] for a in run)),
                                ref_means[idx], stats.take(idx), prior, max(rpb, _next_pow2(len(rows))), upto=upto,
                                tol=tol, windings=int(f.windings))
        out = _Run(*(np.zeros((len(run.obj),) + a.shape[1:], a.dtype) for a in part)) if out is None else out
        for a, b in zip(out, part, strict=True):
            a[idx] = b
    return out


def _put_rows(run: _Run, idx, part: _Run) -> _Run:
    out = [np.array(a) for a in run]
    for a, b in zip(out, part, strict=True):
        a[idx] = b
    return _Run(*out)


def update_visited(cells: RaggedCells, cmap: CliffMap, stats: MapStats, priors, fit_settings, *, max_iter: int,
                   tol: float, round_iter: int = 10, frozen=None):
    """Stepwise EM of the map's cells (``cmap``/``stats``, already decayed) on their new samples ``cells`` (same
    order); returns the updated map, its statistics, the EM iterations per cell, the final log-likelihood
    (new samples + old part, nats, (C,)) and the new samples' log-likelihood alone (nats, (C,)).

    Per-group stopping: all cells run ``round_iter`` iterations, then only the cells still changing go on, in
    rounds of ``round_iter`` on ever smaller groups, up to ``max_iter`` (each cell's iterations are what one long
    run would give: a cell's EM depends only on its own rows). Cells in ``frozen`` (bool (C,)) run no EM: one
    E-step of their new samples under their mixture, added to their statistics (mixture unchanged)."""
    c, k = cells.n_cells, cmap.n_components
    stats = stats._replace(count=stats.count + cells.counts)
    ref = np.asarray(cmap.means, np.float32)
    run = _Run(np.asarray(cmap.weights), ref, np.asarray(cmap.covs), np.asarray(cmap.mask), np.full(c, -np.inf),
               np.zeros(c, np.int32), np.zeros(c, bool), np.zeros(c), np.zeros(c), np.zeros((c, k)),
               np.zeros((c, k, 2)), np.zeros((c, k, 2, 2)))
    frozen = np.ones(c, bool) if max_iter <= 0 else np.zeros(c, bool) if frozen is None else np.asarray(frozen, bool)
    if frozen.any():
        idx = np.flatnonzero(frozen)
        part = _stepwise_group(cells.take(idx), _Run(*(a[idx] for a in run)), ref[idx], stats.take(idx), priors,
                               fit_settings, upto=0, tol=tol)
        run = _put_rows(run, idx, part._replace(conv=np.ones(len(idx), bool)))
    todo, upto = np.flatnonzero(~frozen), 0
    while len(todo) and upto < max_iter:
        upto = min(max_iter, upto + round_iter)
        sub = run if len(todo) == c else _Run(*(a[todo] for a in run))
        sub = _stepwise_group(cells if len(todo) == c else cells.take(todo), sub, ref[todo], stats.take(todo), priors,
                              fit_settings, upto=upto, tol=tol)
        run = sub if len(todo) == c else _put_rows(run, todo, sub)
        todo = todo[~sub.conv]
    new = dataclasses.replace(cmap, weights=f32(run.weights), means=f32(run.means), covs=f32(run.covs),
                              mask=to_device(run.alive))
    new, perm = sort_components(new)
    # statistics under the final mixtures: old (re-centred, pruned slots dropped) + E-step of the new samples
    take = partial(_slots, order=perm)
    s1o, s2o = recentre(take(stats.n), take(stats.s1), take(stats.s2), take(np.asarray(cmap.means, np.float64)),
                        np.asarray(new.means, np.float64))
    n, s1, s2 = take(run.n), take(run.s1), take(run.s2)
    live = np.asarray(new.mask)
    st = stats._replace(n=np.where(live, take(stats.n) + n, 0.0), s1=np.where(live[..., None], s1o + s1, 0.0),
                        s2=np.where(live[..., None, None], s2o + s2, 0.0), count=stats.count - cells.counts)
    return new, st, run.n_iter, run.loglik, run.ll_new


def _slots(a, order) -> np.ndarray:
    """``a`` (C, K, ...) with each cell's component slots in ``order`` (C, K')."""
    a = np.asarray(a)
    return np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), 1)


def sort_components(cmap: CliffMap, key=None) -> tuple[CliffMap, np.ndarray]:
    """Components by decreasing ``key`` (C, K) ≥ 0 (default: the weight), dead slots last (weight 0, mean 0,
    identity covariance); also returns the order (new slot i was slot ``order[c, i]``)."""
    w, mask = np.asarray(cmap.weights, np.float64), np.asarray(cmap.mask, bool)
    order = np.argsort(-np.where(mask, w if key is None else key, -1.0), axis=1, kind="stable")
    take = partial(_slots, order=order)
    w, means, covs, mask = take(w), take(cmap.means), take(cmap.covs), take(mask)
    w = np.where(mask, w, 0.0)
    w = w / np.maximum(w.sum(1, keepdims=True), 1e-30)
    means = np.where(mask[..., None], means, 0.0)
    covs = np.where(mask[..., None, None], covs, np.eye(2))
    return dataclasses.replace(cmap, weights=f32(w), means=f32(means), covs=f32(covs), mask=to_device(mask)), order


# ------------------------------------------------------------------------------------------------ births
def birth_start(cmap: CliffMap, stats: MapStats, fresh: CliffMap, n_new) -> tuple[CliffMap, MapStats]:
    """A start with components born in visited cells: each cell's live components (sorted by weight, their
    statistics with them) followed, in its dead slots, by the components of ``fresh`` (the same cells fitted on
    the new samples alone) that are farthest from the old ones (:func:`novelty`; the heaviest first was 0.002
    nats/obs worse on the next hours' tracks: docs/scaling.md); weights by effective counts, old N·w_k and new
    n_new·w_j. Slots as ``cmap``."""
    old, perm = sort_components(cmap)
    new = sort_components(fresh, key=novelty(old, fresh))[0]
    k, k2 = old.n_components, new.n_components
    live = np.asarray(old.mask).sum(1)
    slot = np.arange(k)[None, :] - live[:, None]  # the fresh component that fills slot s of a cell
    idx = np.clip(slot, 0, k2 - 1)
    born = (slot >= 0) & (slot < k2)
    born &= _slots(new.mask, idx)

    def pick(a_old, a_new):
        a_old, got = np.asarray(a_old), _slots(a_new, idx)
        return np.where(born.reshape(born.shape + (1,) * (got.ndim - 2)), got, a_old)

    n_old = np.asarray(stats.count, np.float64)[:, None]
    w = np.where(np.asarray(old.mask), np.asarray(old.weights) * n_old, 0.0)
    w = pick(w, np.asarray(new.weights) * np.asarray(n_new, np.float64)[:, None])
    mask = np.asarray(old.mask) | born
    w = np.where(mask, w, 0.0)
    w = w / np.maximum(w.sum(1, keepdims=True), 1e-30)
    start = dataclasses.replace(old, weights=f32(w), means=f32(pick(old.means, new.means)),
                                covs=f32(pick(old.covs, new.covs)), mask=to_device(mask))
    take = partial(_slots, order=perm)
    return start, stats._replace(n=take(stats.n), s1=take(stats.s1), s2=take(stats.s2))


def novelty(old: CliffMap, new: CliffMap) -> np.ndarray:
    """How far each of ``new``'s components is from the same cell's live ``old`` ones (C, K): w_j · min_k d²_jk,
    d² the Mahalanobis distance of the means (θ wrapped) under Σ_j + Σ_k; in a cell without old components
    the weight w_j (births order the fitted components by it, :func:`birth_start`)."""
    mo, mn = np.asarray(old.means, np.float64), np.asarray(new.means, np.float64)
    d = mn[:, :, None, :] - mo[:, None, :, :]
    d[..., 0] = wrap_pi(d[..., 0])
    cov = np.asarray(new.covs, np.float64)[:, :, None] + np.asarray(old.covs, np.float64)[:, None, :]
    d2 = np.einsum("cjki,cjkil,cjkl->cjk", d, np.linalg.inv(cov), d)
    has_old = np.asarray(old.mask).any(1)[:, None]
    d2 = np.where(np.asarray(old.mask)[:, None, :], d2, np.inf).min(2)
    w = np.asarray(new.weights, np.float64)
    return w * np.where(has_old, d2, 1.0)


def bic(loglik, cmap: CliffMap, count) -> np.ndarray:
    """−2 log-likelihood + (6K − 1) log N per cell (K live components, N effective moving samples)."""
    k = np.asarray(cmap.mask).sum(1)
    return -2.0 * np.asarray(loglik, np.float64) + (6 * k - 1) * np.log(np.maximum(np.asarray(count, np.float64), 2))


def fit_births(cells: RaggedCells, priors, fit_settings, key, *, iters: int) -> CliffMap:
    """The cells fitted on their new samples alone, as a start for births: the ``[fit]`` EM (with ``select =
    "bic"`` the per-cell choice, K_max slots) but at most ``iters`` iterations before and after the choice (the born
    components are refined by stepwise EM afterwards) and no statistics."""
    f = fit_settings
    opts = dict(tol=f.tol, windings=f.windings, row_length=f.row_length, bucket_slots=f.bucket_slots,
                init_size=min(f.init_size, BIRTH_INIT_SIZE or f.init_size),
                lloyd_iters=f.lloyd_iters if BIRTH_LLOYD is None else BIRTH_LLOYD, round_steps=f.round_steps,
                progress=False)
    if getattr(f, "select", "fixed") == "bic":
        from bayes_cliff.maps.select import fit_selected

        priors = dataclasses.replace(priors, n_components=int(f.max_components))
        return fit_selected(cells, priors, key, max_iter=iters, first_iter=iters,
                            refit_iter=iters if BIRTH_REFIT_ITER is None else BIRTH_REFIT_ITER,
                            first_cap=BIRTH_FIRST_CAP, first_windings=BIRTH_FIRST_WINDINGS, **opts)
    from bayes_cliff.maps.em import fit_em

    return fit_em(cells, priors, key, max_iter=iters, **opts)


def new_loglik(cells: RaggedCells, cmap: CliffMap, priors, fit_settings) -> np.ndarray:
    """Log-likelihood of each cell's samples ``cells`` under ``cmap`` (same cells; nats, (C,)): one E-step in the
    stepwise buckets."""
    c, k = cmap.n_locations, cmap.n_components
    z = np.zeros(c)
    run = _Run(np.asarray(cmap.weights), np.asarray(cmap.means), np.asarray(cmap.covs), np.asarray(cmap.mask),
               np.full(c, -np.inf), np.zeros(c, np.int32), z > 0, z, z, np.zeros((c, k)), np.zeros((c, k, 2)),
               np.zeros((c, k, 2, 2)))
    stats = MapStats(n=np.zeros((c, k)), s1=np.zeros((c, k, 2)), s2=np.zeros((c, k, 2, 2)),
                     count=np.asarray(cells.counts, np.float64), samples=np.asarray(cells.counts, np.float64))
    return _stepwise_group(cells, run, run.means, stats, priors, fit_settings, upto=0, tol=0.0).ll_new


def birth_screen(ll_fresh, ll_kept, n_born, count, gain: float) -> np.ndarray:
    """Cells worth a birth run (bool): the new samples' own fit beats the kept mixture on them by more than the
    BIC price of the born components, ``ll_fresh − ll_kept − 3·n_born·log N > gain`` (nats; N the effective
    count; a cell with nothing to be born never passes)."""
    price = 3.0 * np.asarray(n_born, np.float64) * np.log(np.maximum(np.asarray(count, np.float64), 2))
    return (np.asarray(n_born) > 0) & (np.asarray(ll_fresh) - np.asarray(ll_kept) - price > gain)


def surprise(ll_total, ll_new, n_old, n_new) -> np.ndarray:
    """How much worse the new samples fit a cell's mixture than its old data (nats per sample, (C,)): the old
    part of the objective per old sample, (ll_total − ll_new) / N_old, minus ll_new / n_new (0: as well; the old
    part is the expected complete-data log-likelihood, so a mixture's own data score ≤ 0 here by their entropy)."""
    ll_total, ll_new = np.asarray(ll_total, np.float64), np.asarray(ll_new, np.float64)
    return (ll_total - ll_new) / np.maximum(np.asarray(n_old, np.float64), 1e-9) - ll_new / np.maximum(
        np.asarray(n_new, np.float64), 1.0)


def update_with_births(cells: RaggedCells, cmap: CliffMap, stats: MapStats, priors, fit_settings, key, *,
                       max_iter: int, tol: float, k_max: int, birth_iter: int = 10, birth_max_iter: int = 20,
                       frozen=None, birth_gain: float | None = None, birth_surprise: float | None = None,
                       fresh=None, explicit=None) -> tuple[CliffMap, MapStats]:
    """:func:`update_visited` from the map's mixtures and, in the cells with a free slot, again from the cell's
    mixture plus components born from a short fit of the new samples alone (:func:`fit_births`, the ``[fit]``
    selection, ``birth_iter`` iterations; :func:`birth_start`); per cell the result with the smaller BIC
    (:func:`bic`, old statistics counted at their decayed weight) is kept. The run from the birth start stops
    after ``birth_max_iter`` iterations (most of its cells are still moving there; the next update goes on).
    ``frozen`` cells (bool (C,)) run no EM and no births (:func:`update_visited`). ``birth_gain`` (nats, None:
    off): the birth run only in the cells that pass :func:`birth_screen`. ``birth_surprise`` (nats per sample,
    None: off): the births fit only in the cells whose :func:`surprise` (after the kept run) exceeds it.
    ``fresh`` (bool (C,)): cells new to the map (no live component, zero statistics): every component is born,
    they skip the kept run and the screens and always keep the born result, so they share the births' buckets.
    ``explicit`` (bool (C,)): cells whose samples ``cells`` are all their data (kept samples and new ones, no old
    statistics): the births fit of those samples is their whole birth start (no old slot, as a refit), without
    the screen, and per cell BIC keeps it or the kept run.
    A cell whose births fit is not finite keeps the kept result (a fresh one: no component; dropped by the caller).
    (Trying births only where the new samples' own fit has more components than the cell was faster but missed
    the 0.02 nats/obs target at two of four ATC hours.)"""
    if cmap.n_components < k_max:
        cmap, stats = _pad_components(cmap, stats, k_max)
    c = cells.n_cells
    frozen = np.zeros(c, bool) if frozen is None else np.asarray(frozen, bool)
    fresh = np.zeros(c, bool) if fresh is None else np.asarray(fresh, bool)
    explicit = np.zeros(c, bool) if explicit is None else np.asarray(explicit, bool) & ~frozen
    seen = np.flatnonzero(~fresh)
    kept, kept_st, ll_kept, lln_kept = cmap, stats, np.zeros(c), np.zeros(c)
    if len(seen):
        run = update_visited(cells.take(seen), cmap.take(seen), stats.take(seen), priors, fit_settings,
                             max_iter=max_iter, tol=tol, frozen=frozen[seen])
        kept, kept_st = _put(cmap, seen, run[0]), _put_stats(stats, seen, run[1])
        ll_kept[seen], lln_kept[seen] = run[3], run[4]
    live = np.asarray(cmap.mask).sum(1)
    free = (live < cmap.n_components) & ~frozen  # (a full cell's birth start is its own mixture)
    if birth_surprise is not None:
        free &= surprise(ll_kept, lln_kept, stats.count, cells.counts) > birth_surprise
    cand = np.flatnonzero(free | fresh | explicit)
    if len(cand) == 0:
        return kept, kept_st
    sub = cells.take(cand)
    born_fit = fit_births(sub, priors, fit_settings, key, iters=birth_iter)
    ok = np.zeros(len(cand), bool)
    ok[match_locations(born_fit, sub.centres)] = True  # cells whose births fit is finite
    cand, sub = cand[ok], sub.take(np.flatnonzero(ok))
    if birth_gain is not None and len(cand):
        n_born = np.minimum(cmap.n_components - live[cand], np.asarray(born_fit.mask).sum(1))
        ok = fresh[cand] | explicit[cand] | birth_screen(new_loglik(sub, born_fit, priors, fit_settings),
                                                         lln_kept[cand], n_born, stats.count[cand] + sub.counts,
                                                         birth_gain)
        cand, sub, born_fit = cand[ok], sub.take(np.flatnonzero(ok)), born_fit.take(np.flatnonzero(ok))
    if len(cand) == 0:
        return kept, kept_st
    old = cmap.take(cand)
    if explicit[cand].any():  # the births fit of all a cell's data is the whole start (like a refit), no old slot
        old = dataclasses.replace(old, mask=to_device(np.asarray(old.mask) & ~explicit[cand][:, None]))
    start, start_st = birth_start(old, stats.take(cand), born_fit, sub.counts)
    born, born_st, _, ll_born, _ = update_visited(sub, start, start_st, priors, fit_settings,
                                                  max_iter=min(max_iter, birth_max_iter), tol=tol)
    count = stats.count[cand] + sub.counts
    won = fresh[cand] | (bic(ll_born, born, count) < bic(ll_kept[cand], kept.take(cand), count))
    return _put(kept, cand[won], born.take(np.flatnonzero(won))), _put_stats(kept_st, cand[won],
                                                                              born_st.take(np.flatnonzero(won)))


# ------------------------------------------------------------------------------------------------ the update
def _grid_of(online: OnlineMap, config, resolution, radius, origin):
    """The map's grid (GridSettings; ``min_count``, ``min_speed`` from ``config``). Grid values given explicitly,
    or set in the configuration's ``[grid]`` table, must be the map's: SettingsError naming both grids."""
    from bayes_cliff import config as config_mod
    from bayes_cliff.maps.fit import settings

    cmap, st = online.map, online.stats
    base = settings(config).grid
    have = {"resolution": float(cmap.resolution), "radius": float(cmap.radius),
            "origin_x": float(st.origin[0]), "origin_y": float(st.origin[1])}
    raw = (config_mod.load(config) if isinstance(config, str) else (config or {})).get("grid", {})
    asked = {name: raw[name] for name in have if name in raw}
    given = {"resolution": resolution, "radius": radius,
             "origin_x": None if origin is None else origin[0], "origin_y": None if origin is None else origin[1]}
    asked.update({name: v for name, v in given.items() if v is not None})
    if any(abs(float(v) - have[name]) > 1e-9 for name, v in asked.items()):
        new = {**have, **{n: float(v) for n, v in asked.items()}}

        def fmt(g):
            return (f"resolution {g['resolution']:g} m, radius {g['radius']:g} m, origin ({g['origin_x']:g}, "
                    f"{g['origin_y']:g}) m")

        raise SettingsError(f"the new data's grid ({fmt(new)}) is not the map's ({fmt(have)}): an update must use "
                            "the map's grid (refit on one grid to combine them)")
    return dataclasses.replace(base, **have)


def map_keys(cmap: CliffMap, grid) -> np.ndarray:
    """Cell keys of the map's locations on ``grid``; SettingsError if a location is off the grid."""
    c = np.asarray(cmap.centres, np.float64)
    i = np.round((c[:, 0] - grid.origin_x) / grid.resolution)
    j = np.round((c[:, 1] - grid.origin_y) / grid.resolution)
    off = np.abs(np.stack([i, j], -1) * grid.resolution + [grid.origin_x, grid.origin_y] - c).max(initial=0)
    if off > 1e-3 * grid.resolution:
        raise SettingsError(f"the map's locations are not on its grid (resolution {grid.resolution:g} m, origin "
                            f"({grid.origin_x:g}, {grid.origin_y:g}) m; off by up to {off:.3g} m)")
    return encode(i.astype(np.int64), j.astype(np.int64))


def _batch_cells(members, keys, grid) -> RaggedCells:
    """The moving samples of the batch in the cells ``keys`` (sorted), canonical order within a cell."""
    pos = np.searchsorted(keys, members.keys)
    hit = np.zeros(len(members.keys), bool)
    if len(keys):
        hit = (pos < len(keys)) & (keys[np.minimum(pos, len(keys) - 1)] == members.keys)
    values, cell = members.values[hit], pos[hit]
    order = np.lexsort((values[:, 1], values[:, 0], cell))
    counts = np.bincount(cell, minlength=len(keys)).astype(np.int64)
    return RaggedCells(centres_of(keys, grid), values[order], np.r_[0, np.cumsum(counts)].astype(np.int64), counts,
                       np.ones(len(keys), np.float32), np.ones(len(keys), np.float32), float(grid.resolution),
                       float(grid.radius if grid.radius is not None else grid.resolution))


def update(online: OnlineMap, trajectories, *, decay: float = DEFAULT_DECAY, key: jax.Array | None = None,
           config=None, priors=None, resolution: float | None = None, radius: float | None = None, origin=None,
           max_iter: int = 10, tol: float | None = None, births: bool = True, birth_iter: int = 4,
           birth_max_iter: int = 10, skip_share: float | None = SKIP_SHARE, birth_gain: float | None = BIRTH_GAIN,
           birth_surprise: float | None = BIRTH_SURPRISE, kept_decay: float = KEPT_DECAY,
           progress: bool = False) -> OnlineMap:
    """Update a map with a new batch of trajectories from its sufficient statistics (module docstring).

    :param online: an :class:`~bayes_cliff.maps.mapstats.OnlineMap` (``bc.fit(..., return_stats=True)``,
        :func:`bayes_cliff.maps.io.read_online`, or an earlier update).
    :param trajectories: the new batch (Trajectories or a dict of flat ``x``, ``y``, ``heading``, ``speed``).
    :param decay: forgetting factor in (0, 1] applied to everything the map has seen before this batch.
    :param key: ``jax.random`` key for the k-means++ start of new cells (required).
    :param config: model configuration ([grid] min_count/min_speed, [priors], [fit]); ``resolution``,
        ``radius``, ``origin``: only to check that the batch is meant for the map's grid.
    :param max_iter: most stepwise-EM iterations (10: an update need not converge, the next one goes on from
        it; 20 scored as 50 on the ATC hours 9-11 -> 13, 15 with ``birth_iter`` 3 as 20 with 5 on 9-11 + 13..16,
        and 10 / ``birth_max_iter`` 10 as 15 / 15 there, each in less time: docs/scaling.md); ``tol``: relative
        change of the objective
        to stop (default the ``[fit] tol``).
    :param births: let visited cells gain components (:func:`update_with_births`: the cells are also fitted on
        the new samples alone, and per cell BIC keeps the stepwise result with or without the born components).
        ``birth_iter``: most EM iterations of that fit before its BIC choice (4; after it :data:`BIRTH_REFIT_ITER`,
        none by default: the born components are refined by the stepwise EM that follows); in the cells that keep
        their samples (``[fit] keep_samples``) that fit is on all their samples; ``birth_max_iter``: most stepwise
        iterations from the
        birth start; ``birth_gain`` (nats, default 0; None: off): the birth run only in cells that pass
        :func:`birth_screen`; ``birth_surprise`` (None: off) a cheaper screen before the births fit
        (:func:`surprise`; it cost 0.002-0.004 nats/obs on hours 9-11 -> 13, so it is off by default).
    :param kept_decay: forgetting factor of the kept samples (``[fit] keep_samples``; each survives an update with
        this probability): 1, the default, keeps them all until the cell has ``keep_samples`` (chosen on the next
        hours' ``_train`` tracks: docs/scaling.md).
    :param skip_share: visited cells whose new moving samples are fewer than this share of their effective count
        get one E-step and no EM (None, the default: off; 0.2 cost 0.001 nats/obs on 9-11 -> 13 and saved
        little).
    :returns: the updated :class:`OnlineMap` (the input is not changed).
    """
    from bayes_cliff.maps.fit import resolve

    if isinstance(online, CliffMap):
        raise SettingsError("this map carries no sufficient statistics: refit with bc.fit(..., return_stats=True) "
                            "or read a map written by `bayes-cliff fit --out MAP.nc` with bc.maps.io.read_online")
    if not isinstance(online, OnlineMap):
        raise SettingsError(f"update needs an OnlineMap (map + statistics), got {type(online).__name__}")
    online.check()
    if not 0 < decay <= 1:
        raise SettingsError(f"decay must be in (0, 1] (got {decay})")
    if not 0 < kept_decay <= 1:
        raise SettingsError(f"kept_decay must be in (0, 1] (got {kept_decay})")
    if key is None:
        raise SettingsError("update needs a jax.random key (key=jax.random.key(seed))")
    grid = _grid_of(online, config, resolution, radius, origin)
    _, priors, fset, _ = resolve(config, priors=priors, engine="em")
    tol = fset.tol if tol is None else float(tol)
    obs = trajectories.observations() if hasattr(trajectories, "observations") else trajectories
    members = gather_members(obs, grid) if len(obs["x"]) else None
    if members is None or len(members.cell_keys) == 0:
        warnings.warn("update: the new batch has no observation in any cell; the map is unchanged", DataWarning,
                      stacklevel=2)
        return online
    cmap, stats = online.map, _decayed(online.stats, decay, kept_decay, jax.random.fold_in(key, 3))
    keys = map_keys(cmap, grid)
    pos = np.searchsorted(keys, members.cell_keys)
    in_map = (pos < len(keys)) & (keys[np.minimum(pos, len(keys) - 1)] == members.cell_keys)
    stats = stats._replace(count=stats.count.copy(), samples=stats.samples.copy())
    np.add.at(stats.count, pos[in_map], members.moving[in_map])
    np.add.at(stats.samples, pos[in_map], members.samples[in_map])
    visit = np.unique(pos[in_map & (members.moving > 0)])
    fresh = ~in_map & (members.moving >= grid.min_count)
    # cells that keep their samples: the kept samples join the new ones, with no old statistics (all explicit)
    keeps = stats.keeps
    if kept_decay < 1:  # thinned: the statistics of the cells left alone are their kept samples' E-step again
        stats = _kept_stats(stats, np.flatnonzero(keeps & ~np.isin(np.arange(len(keys)), visit)), cmap, fset)
    vcells = _merge_cells(_kept_cells(stats, visit, cmap), _batch_cells(members, keys[visit], grid))
    stats = _explicit(stats, visit[keeps[visit]])
    parts = [(keys, cmap, stats)]
    if births and (len(visit) or fresh.any()):
        parts = _update_with_fresh(members, keys, visit, vcells, fresh, cmap, stats, priors, fset, grid, key,
                                   max_iter=max_iter, tol=tol, birth_iter=birth_iter, birth_max_iter=birth_max_iter,
                                   skip_share=skip_share, birth_gain=birth_gain, birth_surprise=birth_surprise,
                                   explicit=keeps[visit])
    elif len(visit) or fresh.any():
        parts = _update_plain(members, keys, visit, vcells, fresh, cmap, stats, priors, fset, grid, key,
                              max_iter=max_iter, tol=tol, skip_share=skip_share, progress=progress)
    k = max(p[1].n_components for p in parts)
    parts = [(keys_, *_pad_components(m, st, k)) for keys_, m, st in parts]
    out = _assemble(parts, online.stats.updates + 1)
    mine = np.flatnonzero(keeps[visit])
    return _keep(out, grid, int(fset.keep_samples), keys[visit[mine]], vcells.take(mine), members.cell_keys[fresh],
                 _fresh_cells(members, fresh, grid) if fresh.any() else None)


# ------------------------------------------------------------------------------------------------ kept samples
def thin(stats: MapStats, decay: float, key) -> MapStats:
    """The forgetting factor on the kept samples (:class:`~.mapstats.MapStats` ``kept``): each survives with
    probability ``decay`` (seeded by ``key``), and a cell that keeps samples counts exactly the ones it keeps (its
    effective count already is that number when nothing is thinned, so ``decay`` 1 returns ``stats``)."""
    keeps = stats.keeps
    if not keeps.any() or decay >= 1:
        return stats
    idx = np.flatnonzero(keeps)
    values, counts = stats.kept_values(idx)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    survive = rng.random(len(values)) < decay
    cell = np.repeat(np.arange(len(idx)), counts)
    values, counts = values[survive], np.bincount(cell[survive], minlength=len(idx))
    count = stats.count.copy()
    count[idx] = counts
    return stats.put_kept(idx, values, counts)._replace(count=count)


def _decayed(stats: MapStats, decay: float, kept_decay: float, key) -> MapStats:
    """The forgetting factors: the statistics of the cells that keep no samples times ``decay``, those of the cells
    that keep them times ``kept_decay``, and their kept samples thinned by it (:func:`thin`)."""
    out = stats.scaled(decay)
    keeps = stats.keeps
    if keeps.any() and kept_decay != decay:
        idx = np.flatnonzero(keeps)
        part = stats.take(idx).scaled(kept_decay)
        out = _put_stats(out, idx, part)
        count, samples = out.count.copy(), out.samples.copy()
        count[idx], samples[idx] = part.count, part.samples
        out = out._replace(count=count, samples=samples)
    return thin(out, kept_decay, key)


def _kept_cells(stats: MapStats, idx, cmap: CliffMap) -> RaggedCells:
    """The kept samples of cells ``idx`` as cells (centres from ``cmap``)."""
    values, counts = stats.kept_values(idx)
    ones = np.ones(len(idx), np.float32)
    return RaggedCells(np.asarray(cmap.centres)[idx], values, np.r_[0, np.cumsum(counts)].astype(np.int64),
                       counts.astype(np.int64), ones, ones, float(cmap.resolution), float(cmap.radius))


def _kept_stats(stats: MapStats, idx, cmap: CliffMap, fset) -> MapStats:
    """``stats`` with the E-step statistics of cells ``idx`` taken again from their (thinned) kept samples under
    their mixtures (the cells the batch does not visit)."""
    if len(idx) == 0:
        return stats
    n, s1, s2 = cell_stats(_kept_cells(stats, idx, cmap), cmap.take(idx), windings=int(fset.windings),
                           row_length=int(fset.row_length))
    return _put_stats(stats, idx, stats.take(idx)._replace(n=n, s1=s1, s2=s2))


def _explicit(stats: MapStats, idx) -> MapStats:
    """``stats`` with no old statistics in cells ``idx`` (their kept samples join the new ones, so all their data
    are explicit; their effective count is the kept plus new samples)."""
    if len(idx) == 0:
        return stats
    n, s1, s2 = stats.n.copy(), stats.s1.copy(), stats.s2.copy()
    n[idx], s1[idx], s2[idx] = 0.0, 0.0, 0.0
    return stats._replace(n=n, s1=s1, s2=s2)


def _keep(online: OnlineMap, grid, cap: int, keys_kept, cells_kept: RaggedCells, keys_fresh,
          cells_fresh) -> OnlineMap:
    """The updated map with the samples of the cells that keep them: the visited cells that kept theirs (their kept
    and new samples, ``cells_kept`` at ``keys_kept``) and the cells new to the map (``cells_fresh``), each while it
    has at most ``cap`` (a cell with more keeps none from now on)."""
    have = map_keys(online.map, grid)
    stats = online.stats.with_kept()
    for keys_, cells in ((keys_kept, cells_kept), (keys_fresh, cells_fresh)):
        if cells is None or len(keys_) == 0:
            continue
        pos = np.searchsorted(have, keys_)
        ok = (pos < len(have)) & (have[np.minimum(pos, len(have) - 1)] == keys_)  # (a new cell may be dropped)
        idx = np.flatnonzero(ok)
        sub = cells.take(idx)
        small = sub.counts <= cap
        values = sub.take(np.flatnonzero(small)).values
        stats = stats.put_kept(pos[idx], values, np.where(small, sub.counts, -1))
    return OnlineMap(online.map, stats)


def _merge_cells(a: RaggedCells, b: RaggedCells) -> RaggedCells:
    """Cell by cell, the samples of ``a`` followed by those of ``b`` (the same cells, in the same order)."""
    counts = a.counts + b.counts
    cell = np.r_[np.repeat(np.arange(a.n_cells), a.counts), np.repeat(np.arange(b.n_cells), b.counts)]
    order = np.argsort(cell, kind="stable")
    return b._replace(values=np.concatenate([a.values, b.values])[order],
                      offsets=np.r_[0, np.cumsum(counts)].astype(np.int64), counts=counts.astype(np.int64))


def _old_stats(stats: MapStats, visit, cells: RaggedCells) -> MapStats:
    """The visited cells' statistics before this batch (``stats`` counts already include it)."""
    return stats.take(visit)._replace(count=stats.count[visit] - cells.counts)


def _fresh_cells(members, fresh, grid) -> RaggedCells:
    """The batch's cells new to the map (``fresh``: bool over ``members.cell_keys``), their motion ratios."""
    cells = _batch_cells(members, members.cell_keys[fresh], grid)
    return cells._replace(motion_ratio=(members.moving[fresh] / members.samples[fresh]).astype(np.float32))


def _update_plain(members, keys, visit, vcells, fresh, cmap, stats, priors, fset, grid, key, *, max_iter, tol,
                  skip_share, progress):
    """Without births: stepwise EM of the visited cells (their samples ``vcells``); cells new to the map fitted
    from scratch (the ``[fit]`` EM, :func:`~.stream.fit_cells`)."""
    parts = [(keys, cmap, stats)]
    if len(visit):
        cells = vcells
        old = _old_stats(stats, visit, cells)
        frozen = None if skip_share is None else cells.counts < skip_share * old.count
        new_map, new_stats = update_visited(cells, cmap.take(visit), old, priors, fset, max_iter=max_iter, tol=tol,
                                            frozen=frozen)[:2]
        parts[0] = (keys, _put(cmap, visit, new_map), _put_stats(stats, visit, new_stats))
    if fresh.any():
        fitted = fit_cells(_fresh_cells(members, fresh, grid), members.samples[fresh], priors, fset, key,
                           progress=progress, origin=(grid.origin_x, grid.origin_y),
                           first_windings=FRESH_FIRST_WINDINGS,
                           min_bucket_rows=FRESH_BUCKET_ROWS or max(1, int(fset.bucket_slots) // int(fset.row_length)))
        parts.append((map_keys(fitted.map, grid), fitted.map, fitted.stats))
    return parts


def _empty_cells_map(cells: RaggedCells, k: int) -> CliffMap:
    """Cells with no live component (``k`` dead slots), their centres, ratios and counts from ``cells``."""
    c = cells.n_cells
    return CliffMap(centres=f32(cells.centres), weights=f32(np.zeros((c, k))), means=f32(np.zeros((c, k, 2))),
                    covs=f32(np.broadcast_to(np.eye(2), (c, k, 2, 2))), mask=to_device(np.zeros((c, k), bool)),
                    observation_ratio=f32(cells.observation_ratio), motion_ratio=f32(cells.motion_ratio),
                    counts=to_device(cells.counts, np.int32), resolution=float(cells.resolution),
                    radius=float(cells.radius))


def _update_with_fresh(members, keys, visit, vcells, fresh, cmap, stats, priors, fset, grid, key, *, max_iter, tol,
                       birth_iter, birth_max_iter, skip_share, birth_gain, birth_surprise, explicit):
    """:func:`update_with_births` on the visited cells (their samples ``vcells``) and the cells new to the map
    together (the new ones as cells whose every component is born: the same short fit and stepwise EM, in the
    same buckets); ``explicit`` (bool over ``visit``): cells whose ``vcells`` samples are all their data."""
    k_max = int(fset.max_components) if getattr(fset, "select", "fixed") == "bic" else priors.n_components
    k_max = max(k_max, cmap.n_components)
    fkeys = members.cell_keys[fresh]
    moving, samples = (np.asarray(a[fresh], np.float64) for a in (members.moving, members.samples))
    nv, blocks = len(visit), []
    if nv:
        blocks.append((vcells, OnlineMap(*_pad_components(cmap.take(visit), _old_stats(stats, visit, vcells), k_max))))
    if len(fkeys):
        fcells = _fresh_cells(members, fresh, grid)
        z = lambda *shape: np.zeros((len(fkeys), k_max, *shape))  # noqa: E731
        fstats = MapStats(n=z(), s1=z(2), s2=z(2, 2), count=np.zeros(len(fkeys)), samples=samples,
                          origin=stats.origin)
        blocks.append((fcells, OnlineMap(_empty_cells_map(fcells, k_max), fstats)))
    cells = blocks[0][0] if len(blocks) == 1 else _concat_cells(blocks[0][0], blocks[1][0])
    both = concat_online([b[1] for b in blocks])
    frozen = None if skip_share is None or not nv else np.r_[
        blocks[0][0].counts < skip_share * blocks[0][1].stats.count, np.zeros(len(fkeys), bool)]
    new_map, new_stats = update_with_births(cells, both.map, both.stats, priors, fset, jax.random.fold_in(key, 1),
                                            max_iter=max_iter, tol=tol, k_max=k_max, birth_iter=birth_iter,
                                            birth_max_iter=birth_max_iter, frozen=frozen, birth_gain=birth_gain,
                                            birth_surprise=birth_surprise, fresh=np.arange(cells.n_cells) >= nv,
                                            explicit=np.r_[explicit, np.zeros(len(fkeys), bool)])
    if new_map.n_components > cmap.n_components:
        cmap, stats = _pad_components(cmap, stats, new_map.n_components)
    rows = np.arange(nv)
    parts = [(keys, _put(cmap, visit, new_map.take(rows)), _put_stats(stats, visit, new_stats.take(rows)))]
    got = nv + np.flatnonzero(np.asarray(new_map.mask)[nv:].any(1))  # fresh cells with a finite fit
    if len(got):
        fmap, fst = new_map.take(got), new_stats.take(got)
        fst = fst._replace(count=moving[got - nv], samples=samples[got - nv])
        parts.append((fkeys[got - nv], fmap, fst))
    return parts


def _concat_cells(a: RaggedCells, b: RaggedCells) -> RaggedCells:
    """The cells of ``a`` followed by those of ``b`` (same grid)."""
    return a._replace(centres=np.concatenate([a.centres, b.centres]), values=np.concatenate([a.values, b.values]),
                      offsets=np.r_[a.offsets[:-1], a.offsets[-1] + b.offsets].astype(np.int64),
                      counts=np.concatenate([a.counts, b.counts]),
                      observation_ratio=np.concatenate([a.observation_ratio, b.observation_ratio]),
                      motion_ratio=np.concatenate([a.motion_ratio, b.motion_ratio]))


def _pad_components(cmap: CliffMap, stats: MapStats, k: int) -> tuple[CliffMap, MapStats]:
    """Both with ``k`` component slots (extra slots dead)."""
    extra = k - cmap.n_components
    if extra <= 0:
        return cmap, stats
    c = cmap.n_locations
    z = lambda a, *tail: np.concatenate([np.asarray(a), np.zeros((c, extra, *tail), np.asarray(a).dtype)], 1)  # noqa: E731
    eye = np.broadcast_to(np.eye(2, dtype=np.float32), (c, extra, 2, 2))
    cmap = dataclasses.replace(cmap, weights=to_device(z(cmap.weights)), means=to_device(z(cmap.means, 2)),
                               covs=to_device(np.concatenate([np.asarray(cmap.covs), eye], 1)),
                               mask=to_device(z(cmap.mask)))
    return cmap, stats._replace(n=z(stats.n), s1=z(stats.s1, 2), s2=z(stats.s2, 2, 2))


def _put(cmap: CliffMap, idx, part: CliffMap) -> CliffMap:
    f = {}
    for name in ("weights", "means", "covs", "mask"):
        a = np.array(getattr(cmap, name))
        a[idx] = np.asarray(getattr(part, name))
        f[name] = to_device(a)
    return dataclasses.replace(cmap, **f)


def _put_stats(stats: MapStats, idx, part: MapStats) -> MapStats:
    n, s1, s2 = stats.n.copy(), stats.s1.copy(), stats.s2.copy()
    n[idx], s1[idx], s2[idx] = part.n, part.s1, part.s2
    return stats._replace(n=n, s1=s1, s2=s2)


def _assemble(parts, updates: int) -> OnlineMap:
    """One map (cells in key order) from (keys, map, stats) parts; ratios and counts from the effective counts."""
    keys = np.concatenate([p[0] for p in parts])
    joined = concat_online([OnlineMap(p[1], p[2]) for p in parts])
    order = np.argsort(keys, kind="stable")
    cmap, stats = joined.map.take(order), joined.stats.take(order)
    count = stats.count
    cmap = dataclasses.replace(
        cmap, observation_ratio=f32(count / max(count.max(initial=0), 1e-30)),
        motion_ratio=f32(count / np.maximum(stats.samples, 1e-30)), counts=to_device(np.round(count), np.int32))
    return OnlineMap(cmap, stats._replace(updates=updates))
