"""The number of components per cell, chosen by the data: BIC over the nested mixtures of one EM fit, then a refit.

Per cell c with N_c observations, EM first fits K_max = ``priors.n_components`` slots (the MAP of the model of
:mod:`bayes_cliff.maps.priors`). Greedy moment-matched merges of its components (the pair that loses least by
Runnalls' bound, θ on the circle) give the nested mixtures M_K, M_{K−1}, ..., M_1; each is scored by

    BIC_j = −2 log p(x_c | M_j) + (6j − 1) log N_c       (5 parameters per component + j − 1 free weights)

the Laplace (Schwarz) approximation of −2 log p(x_c | K = j), the marginal likelihood of j components. The cell
keeps the j with the smallest BIC; EM then continues from that merged mixture until it converges again
(:func:`fit_selected`). A merge without a refit under-estimates the smaller model's likelihood, so the choice leans
to more components, never fewer; the refit only raises the chosen model's posterior. (Dropping the lightest
components instead was tried first: a flow that EM had split four ways then kept three or four components.)

A cell's cost is one EM fit with K_max slots, K_max cheap likelihood passes and a short refit. Cells that EM cannot
tell apart (identical observations, a single flow) get K = 1: equal likelihoods and the penalty decide.
"""

from __future__ import annotations

from functools import partial

import jax
import numpy as np

from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.cells import RaggedCells, _ranges, as_ragged, numpy_rng, pack_rows, row_buckets
from bayes_cliff.maps.em import (
    EMParams,
    SuffStats,
    _next_pow2,
    _pad_to,
    _run_buckets,
    empty_fit,
    sufficient_stats,
    to_cliffmap,
)
from bayes_cliff.maps.priors import Priors

CRITERIA = ("bic", "fixed")


@partial(jax.jit, static_argnames=("n_cells", "windings"))
def _stats_bucket(values, mask, row_cell, params: EMParams, *, n_cells: int, windings: int) -> SuffStats:
    return sufficient_stats(values, mask, row_cell, params, n_cells, windings)


def cell_stats(cells: RaggedCells, params: EMParams, *, windings: int = 2, row_length: int = 64,
               bucket_slots: int = 2**15, min_bucket_rows: int = 128) -> SuffStats:
    """One E-step over every cell (the EM layout: rows in fixed-shape buckets): numpy :class:`SuffStats` (C, K, ...)."""
    packed = pack_rows(cells, row_length)
    rows_per_bucket = max(1, bucket_slots // row_length)
    if len(packed.row_cell) <= rows_per_bucket:
        rows_per_bucket = min(rows_per_bucket, max(min_bucket_rows, _next_pow2(len(packed.row_cell))))
    c, k = np.asarray(params.weights).shape
    out = SuffStats(n=np.zeros((c, k), np.float32), s1=np.zeros((c, k, 2), np.float32),
                    s2=np.zeros((c, k, 2, 2), np.float32), loglik=np.zeros(c, np.float64),
                    count=np.zeros(c, np.float32))
    par = [np.asarray(a) for a in params]
    for idx in row_buckets(packed.n_rows, rows_per_bucket):
        n = len(idx)
        rows = _ranges(packed.first_row[idx], packed.n_rows[idx])
        size = max(rows_per_bucket, _next_pow2(len(rows)))
        pad = partial(_pad_to, n=size)
        extra = size - n
        dummy = EMParams(np.full((extra, k), 1.0 / k, np.float32), np.zeros((extra, k, 2), np.float32),
                         np.broadcast_to(np.eye(2, dtype=np.float32), (extra, k, 2, 2)), np.ones((extra, k), bool))
        bucket = EMParams(*(np.concatenate([a[idx], d]) for a, d in zip(par, dummy, strict=True)))
        st = _stats_bucket(pad(packed.values[rows]), pad(packed.mask[rows]),
                           pad(np.repeat(np.arange(n, dtype=np.int32), packed.n_rows[idx])), bucket,
                           n_cells=size, windings=int(windings))
        for name, arr in zip(SuffStats._fields, st, strict=True):
            getattr(out, name)[idx] = np.asarray(arr)[:n]
    return out


def subsample_cells(cells: RaggedCells, cap: int, rng: np.random.Generator) -> RaggedCells:
    """Each cell with more than ``cap`` observations cut to ``cap`` of them drawn without replacement (order kept;
    vectorised); smaller cells and ``cap`` <= 0 unchanged."""
    counts = np.asarray(cells.counts, np.int64)
    if cap <= 0 or counts.max(initial=0) <= cap:
        return cells
    cell = np.repeat(np.arange(len(counts)), counts)
    order = np.lexsort((rng.random(len(cell)), cell))  # a random order within each cell, cells contiguous
    pos = np.arange(len(cell)) - np.repeat(cells.offsets[:-1], counts)
    keep = np.sort(order[pos < cap])
    new = np.minimum(counts, cap)
    return cells._replace(values=cells.values[keep], offsets=np.r_[0, np.cumsum(new)].astype(np.int64), counts=new)


def _merge_once(params: EMParams) -> EMParams:
    """Merge, in every cell with two or more live components, the pair whose moment-matched merge loses least
    (Runnalls' bound ½[w log|Σ| − w_i log|Σ_i| − w_j log|Σ_j|]; θ differences on the circle). numpy, (C, K, ...)."""
    w, mu, cov = (np.array(a, np.float64) for a in params[:3])
    alive = np.array(params.alive, bool)
    k = w.shape[1]
    ii, jj = np.triu_indices(k, 1)
    wi, wj = w[:, ii], w[:, jj]
    tot = np.maximum(wi + wj, 1e-30)
    d = mu[:, jj] - mu[:, ii]
    d[..., 0] = (d[..., 0] + np.pi) % (2 * np.pi) - np.pi
    f = (wj / tot)[..., None]
    new_mu = mu[:, ii] + f * d
    di, dj = -f * d, (1 - f) * d
    outer = lambda v: v[..., :, None] * v[..., None, :]  # noqa: E731
    new_cov = ((wi[..., None, None] * (cov[:, ii] + outer(di)) + wj[..., None, None] * (cov[:, jj] + outer(dj)))
               / tot[..., None, None])
    logdet = lambda c: np.log(np.maximum(np.linalg.det(c), 1e-300))  # noqa: E731
    cost = 0.5 * (tot * logdet(new_cov) - wi * logdet(cov[:, ii]) - wj * logdet(cov[:, jj]))
    cost = np.where(alive[:, ii] & alive[:, jj], cost, np.inf)
    best = np.argmin(cost, axis=1)
    do = np.isfinite(cost[np.arange(len(w)), best])
    rows = np.flatnonzero(do)
    bi, bj, pb = ii[best[rows]], jj[best[rows]], best[rows]
    w[rows, bi] = tot[rows, pb]
    w[rows, bj] = 0.0
    mu[rows, bi] = new_mu[rows, pb]
    mu[rows, bi, 0] %= 2 * np.pi
    cov[rows, bi] = new_cov[rows, pb]
    alive[rows, bj] = False
    return EMParams(w.astype(np.float32), mu.astype(np.float32), cov.astype(np.float32), alive)


def merge_path(params: EMParams) -> list[EMParams]:
    """The nested mixtures of a fit: ``path[m]`` after m greedy merges (:func:`_merge_once`) in every cell that
    still has two or more live components; ``path[0]`` is ``params`` (numpy)."""
    path = [EMParams(*(np.asarray(a) for a in params))]
    for _ in range(np.asarray(params.alive).shape[1] - 1):
        path.append(_merge_once(path[-1]))
    return path


def nested_logliks(cells: RaggedCells, path: list[EMParams], **kwargs) -> np.ndarray:
    """log p(x_c | M_j) (C, K) of the nested mixtures with j = 1..K components along ``path`` (:func:`merge_path`;
    −inf where a cell never had j live components); ``kwargs`` go to :func:`cell_stats`."""
    n_live = np.asarray(path[0].alive).sum(1)
    c, k = np.asarray(path[0].alive).shape
    out = np.full((c, k), -np.inf)
    rows = np.arange(c)
    for m, params in enumerate(path):  # K likelihood passes (K is small); the cells are vectorised inside
        j = n_live - m
        ok = j >= 1
        st = cell_stats(cells, params, **kwargs)
        out[rows[ok], j[ok] - 1] = st.loglik[ok]
    return out


def _at_level(path: list[EMParams], k: np.ndarray) -> EMParams:
    """Each cell's mixture from ``path`` with ``k`` components."""
    m = np.asarray(path[0].alive).sum(1) - np.asarray(k)
    rows = np.arange(len(m))
    return EMParams(*(np.stack([np.asarray(getattr(p, f)) for p in path])[m, rows] for f in EMParams._fields))


def choose_components(loglik: np.ndarray, counts, criterion: str = "bic") -> np.ndarray:
    """Per cell, the number of components (C,) with the smallest BIC = −2 log p + (6j − 1) log N_c (ties: fewer);
    a cell whose likelihoods are not finite keeps 1."""
    if criterion not in CRITERIA:
        raise SettingsError(f"component selection must be one of {', '.join(CRITERIA)} (got {criterion!r})")
    j = np.arange(1, loglik.shape[1] + 1)
    if criterion == "fixed":
        return np.isfinite(loglik).sum(1).clip(1)
    n = np.maximum(np.asarray(counts, np.float64), 2.0)[:, None]
    bic = -2.0 * loglik + (6 * j - 1) * np.log(n)
    bic = np.where(np.isfinite(bic), bic, np.inf)
    return np.where(np.isfinite(bic).any(1), np.argmin(bic, axis=1) + 1, 1)


def fit_selected(cells, priors: Priors | None = None, key: jax.Array | None = None, *, criterion: str = "bic",
                 refit_iter: int = 100, first_iter: int = 40, max_iter: int = 200, tol: float = 1e-5,
                 windings: int = 2, row_length: int = 64, bucket_slots: int = 2**15, init_size: int = 256,
                 lloyd_iters: int = 10, round_steps: int = 20, min_bucket_rows: int = 128, progress: bool = True,
                 return_info: bool = False, first_cap: int = 0, first_windings: int | None = 1):
    """EM with ``priors.n_components`` slots, then per cell the number of components by BIC (module docstring),
    then EM from the kept components (at most ``refit_iter`` more iterations). The first fit stops after
    ``first_iter`` iterations (at most ``max_iter``) with ``first_windings`` windings (default 1; None: ``windings``;
    W = 1 has relative error < 2e-5 for σθ|ρ <= 2 rad) on at most ``first_cap`` observations per cell (0: all):
    the choice needs only rough fits; its nested likelihoods use all data and ``windings``, and the refit converges
    the kept components (held-out ATC validation, docs/bayesian-maps.md: 40 iterations lose 0.0003 nats/obs
    against 60, the same map at W = 1 or 2; W = 1 saves ~2 s CPU per full ATC fit and costs one more compiled
    loop, 2.6 s once per compilation cache; a cap of 2048 loses 0.0005 more, so it is off). Same
    options as :func:`bayes_cliff.maps.em.fit_em`; returns a :class:`~bayes_cliff.maps.cliffmap.CliffMap` (and, with
    ``return_info``, a dict: ``k`` (C,) chosen components, ``loglik`` (C, K) nested log-likelihoods, ``info`` the
    refit's :class:`~bayes_cliff.maps.em.EMInfo`)."""
    if key is None:
        raise SettingsError("fit_selected needs a jax.random key (key=jax.random.key(seed))")
    priors = Priors() if priors is None else priors
    cells = as_ragged(cells, "fit_selected")
    if cells.n_cells == 0:
        return empty_fit(cells, priors, max_iter, return_info, "EM")
    opts = dict(tol=tol, windings=windings, row_length=row_length, bucket_slots=bucket_slots, init_size=init_size,
                lloyd_iters=lloyd_iters, round_steps=round_steps, progress=progress, min_bucket_rows=min_bucket_rows)
    first = subsample_cells(cells, first_cap, numpy_rng(jax.random.fold_in(key, 1)))
    first_opts = dict(opts, windings=windings if first_windings is None else first_windings)
    params, _ = _run_buckets(first, priors, key, max_iter=min(max_iter, first_iter), **first_opts)
    stat_opts = dict(windings=windings, row_length=row_length, bucket_slots=bucket_slots,
                     min_bucket_rows=min_bucket_rows)
    path = merge_path(params)
    ll = nested_logliks(cells, path, **stat_opts)
    k = choose_components(ll, cells.counts, criterion)
    pruned = _at_level(path, k)
    if refit_iter > 0:
        st = cell_stats(cells, pruned, **stat_opts)
        pruned, info = _run_buckets(cells, priors, key, max_iter=refit_iter, start=(st, pruned), **opts)
    else:
        info = None
    cmap = to_cliffmap(cells, pruned, source="EM (selected)")
    return (cmap, {"k": k, "loglik": ll, "info": info}) if return_info else cmap
