"""EM speed and memory: the vectorised :func:`bayes_cliff.maps.em.fit_em` against the per-cell NumPy reference loop
:func:`bayes_cliff.loops.em.fit_em_loop` (same math, same initialisation), on the full ATC training map; then the
default fit (``bayes_cliff.fit`` as ``bayes-cliff fit`` runs it: K_max = 5 slots, BIC per cell, refit,
:func:`bayes_cliff.maps.select.fit_selected`) against :func:`selected_loop`, the same steps as plain per-cell loops.

    python benchmarks/bench_em.py                 # ATC train files, 1 m grid, the whole loop (a few minutes)
    python benchmarks/bench_em.py --loop-cells 200  # the loops on 200 random cells only, EM on the same cells too

Targets: the default fit of the full map under 30 s wall including compilation (2-core machine); EM >= 20x faster
than the loop. The persistent compilation cache is switched off so that the first call pays the full compilation.
Not a test.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time


def _rss_mb() -> float:
    """Peak resident memory of this process so far [MB] (ru_maxrss is in KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class _Timer:
    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.wall
        self.cpu = time.process_time() - self.cpu


def selected_loop(cells, priors, key, *, first_iter: int = 40, first_windings: int = 1, refit_iter: int = 100,
                  windings: int = 2, tol: float = 1e-5):
    """:func:`~bayes_cliff.maps.select.fit_selected` as plain per-cell NumPy loops (float64): the first EM, the
    nested likelihoods of the merge path and the refit run cell by cell (the k-means++ start and the merges are
    the shared vectorised code). Returns the per-cell chosen K (C,)."""
    import numpy as np

    from bayes_cliff.loops.em import _np_e_step, _np_em_cell
    from bayes_cliff.maps.cells import numpy_rng
    from bayes_cliff.maps.em import EMParams, init_subsample, kmeans_init
    from bayes_cliff.maps.select import _at_level, choose_components, merge_path

    rng = numpy_rng(key)
    st, par = kmeans_init(*init_subsample(cells, 256, rng), rng, priors, 10)
    f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
    c, k = np.asarray(par.weights).shape
    first = EMParams(np.zeros((c, k)), np.zeros((c, k, 2)), np.zeros((c, k, 2, 2)), np.zeros((c, k), bool))
    for i in range(c):
        (w, mu, cov, alive), *_ = _np_em_cell(f64(cells.cell(i)), (f64(st.n[i]), f64(st.s1[i]), f64(st.s2[i])),
                                              (f64(par.weights[i]), f64(par.means[i]), f64(par.covs[i]),
                                               np.asarray(par.alive[i])), priors, first_iter, tol, first_windings)
        first.weights[i], first.means[i], first.covs[i], first.alive[i] = w, mu, cov, alive
    path = merge_path(first)
    n_live = first.alive.sum(1)
    ll = np.full((c, k), -np.inf)
    for m, p in enumerate(path):
        for i in np.flatnonzero(n_live - m >= 1):
            ll[i, n_live[i] - m - 1] = _np_e_step(f64(cells.cell(i)), *(f64(a[i]) for a in p[:3]),
                                                  np.asarray(p.alive[i]), windings)[3]
    kk = choose_components(ll, cells.counts)
    start = _at_level(path, kk)
    for i in range(c):
        x, p0 = f64(cells.cell(i)), (f64(start.weights[i]), f64(start.means[i]), f64(start.covs[i]),
                                     np.asarray(start.alive[i]))
        n, s1, s2, _ = _np_e_step(x, *p0, windings)
        _np_em_cell(x, (n, s1, s2), p0, priors, refit_iter, tol, windings)
    return kk


def _bench_default(tr, cells, key, sub):
    """Time the default fit (``bayes_cliff.fit``) on the full map and ``fit_selected`` against its loop on ``sub``."""
    import dataclasses

    import numpy as np

    import bayes_cliff as bc
    from bayes_cliff.maps.fit import settings
    from bayes_cliff.maps.select import fit_selected

    with _Timer() as d_first:
        dmap = bc.fit(tr, key=key, progress=False)
    with _Timer() as d_warm:
        bc.fit(tr, key=key, progress=False)
    load = os.getloadavg()[0]
    print(f"default fit (bayes_cliff.fit: BIC, K_max 5; {cells.n_cells:,} cells, {cells.counts.sum():,} "
          f"memberships): {dmap.n_active_components():,} components; first call {d_first.wall:.2f} s wall "
          f"({d_first.cpu:.2f} s CPU), second {d_warm.wall:.2f} s wall ({d_warm.cpu:.2f} s CPU); load {load:.1f}")
    pri = dataclasses.replace(settings(None).priors, n_components=5)
    em_key = jax_split(key)
    with _Timer() as s_warm:
        _, inf = fit_selected(sub, pri, em_key, progress=False, return_info=True)
    with _Timer() as s_loop:
        k_loop = selected_loop(sub, pri, em_key)
    print(f"selected fit on {sub.n_cells:,} cells ({sub.counts.sum():,} memberships): vectorised {s_warm.wall:.2f} s "
          f"wall (compiled), plain loop {s_loop.wall:.2f} s wall: {s_loop.wall / s_warm.wall:.1f}x; same K in "
          f"{np.mean(k_loop == inf['k']):.0%} of cells; load {os.getloadavg()[0]:.1f}")
    print(f"targets: default fit < 30 s incl. compilation: {'yes' if d_first.wall < 30 else 'NO'} "
          f"({d_first.wall:.1f} s at load {load:.1f})")


def jax_split(key):
    import jax

    return jax.random.split(key)[0]  # bayes_cliff.fit's EM key


def main(argv: list[str] | None = None) -> int:
    from bayes_cliff.data.paths import shared_data_dir

    default = str(shared_data_dir() / "atc" / "atc-1024-*_train.csv")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=default, help=f"tracks (default {default})")
    ap.add_argument("--format", default="atc-1hz")
    ap.add_argument("--resolution", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--loop-cells", type=int, default=0, help="run the loop (and a second EM) on this many random "
                    "cells only (0: all cells)")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_compilation_cache", False)  # pay the compilation in the first call
    import numpy as np

    from bayes_cliff.data.readers import read
    from bayes_cliff.errors import BayesCliffError
    from bayes_cliff.loops.em import fit_em_loop
    from bayes_cliff.maps.em import fit_em
    from bayes_cliff.maps.fit import GridSettings, cells_of
    from bayes_cliff.maps.priors import Priors

    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} "
          f"(1/5/15 min){' -- timings under load' if load[0] > 1.5 else ''}")
    print(f"jax {jax.__version__}, backend {jax.default_backend()}")
    try:
        with _Timer() as t_read:
            tr = read(args.data, args.format)
    except BayesCliffError as err:
        print(f"bench_em: {err}", file=sys.stderr)
        return 2
    grid = GridSettings(resolution=args.resolution)
    with _Timer() as t_grid:
        cells = cells_of(tr, grid)
    counts = cells.counts
    print(f"data: {args.data}")
    print(f"  {tr.n_rows:,} observations of {tr.n_people:,} people; read {t_read.wall:.2f} s")
    print(f"  grid {grid.resolution:g} m, radius {cells.radius:g} m: {cells.n_cells:,} cells, {counts.sum():,} "
          f"cell memberships (each observation in ~{counts.sum() / max(tr.n_rows, 1):.1f} cells), largest cell "
          f"{counts.max():,}, median {int(np.median(counts))}; gathered in {t_grid.wall:.2f} s")
    priors = Priors()
    key = jax.random.key(args.seed)
    rss_before = _rss_mb()

    with _Timer() as t_first:
        cmap, info = fit_em(cells, priors, key, return_info=True, progress=False)
    rss_em = _rss_mb()
    with _Timer() as t_warm:
        fit_em(cells, priors, key, progress=False)
    print(f"EM (vectorised, K={priors.n_components}): {cmap.n_locations:,} locations, "
          f"{cmap.n_active_components():,} components; iterations median {int(np.median(info.n_iter))}, max "
          f"{info.n_iter.max()}, converged {info.converged.mean():.1%}")
    print(f"  first call (with compilation): {t_first.wall:6.2f} s wall, {t_first.cpu:6.2f} s CPU")
    print(f"  second call (compiled):        {t_warm.wall:6.2f} s wall, {t_warm.cpu:6.2f} s CPU")
    print(f"  peak RSS: {rss_before:.0f} MB before EM, {rss_em:.0f} MB after (EM added {rss_em - rss_before:.0f} MB)")

    sub = cells
    em_ref = (t_first, t_warm)
    if args.loop_cells and args.loop_cells < cells.n_cells:
        pick = np.sort(np.random.default_rng(args.seed).choice(cells.n_cells, args.loop_cells, replace=False))
        sub = cells.take(pick)
        with _Timer() as s_first:
            cmap, info = fit_em(sub, priors, key, return_info=True, progress=False)
        with _Timer() as s_warm:
            fit_em(sub, priors, key, progress=False)
        em_ref = (s_first, s_warm)
        print(f"EM on the {sub.n_cells} loop cells ({sub.counts.sum():,} memberships): {s_first.wall:.2f} s first, "
              f"{s_warm.wall:.2f} s compiled (wall)")
    with _Timer() as t_loop:
        ref, ref_info = fit_em_loop(sub, priors, key, return_info=True)
    print(f"NumPy loop (float64, per cell) on {sub.n_cells:,} cells: {t_loop.wall:.2f} s wall, {t_loop.cpu:.2f} s CPU; "
          f"peak RSS now {_rss_mb():.0f} MB")
    first, warm = em_ref
    print(f"speed-up (loop / EM), wall: {t_loop.wall / first.wall:5.1f}x with compilation, "
          f"{t_loop.wall / warm.wall:5.1f}x compiled;  CPU: {t_loop.cpu / first.cpu:5.1f}x, "
          f"{t_loop.cpu / warm.cpu:5.1f}x")

    # same math: the two agree
    lp_rel = np.abs(info.log_posterior - ref_info.log_posterior) / np.maximum(sub.counts, 1)
    if ref.n_locations == cmap.n_locations:
        dw = np.abs(np.asarray(ref.weights) - np.asarray(cmap.weights)).max(1)
        print(f"agreement: |Δ log posterior| per observation median {np.median(lp_rel):.1e}, "
              f"99% {np.quantile(lp_rel, .99):.1e}; "
              f"max |Δ weight| per cell median {np.median(dw):.1e}; same iteration count in "
              f"{np.mean(ref_info.n_iter == info.n_iter):.0%} of cells")
    ok_time = t_first.wall < 30.0
    ok_ratio = t_loop.wall / first.wall >= 20.0
    print(f"targets: full-map EM < 30 s incl. compilation: {'yes' if ok_time else 'NO'} ({t_first.wall:.1f} s); "
          f">= 20x the loop: {'yes' if ok_ratio else 'NO'} ({t_loop.wall / first.wall:.1f}x incl. compilation, "
          f"{t_loop.wall / warm.wall:.1f}x compiled)")
    _bench_default(tr, cells, key, sub)
    return 0


if __name__ == "__main__":
    sys.exit(main())
