"""EM speed and memory: the vectorised :func:`bayes_cliff.maps.em.fit_em` against the per-cell NumPy reference loop
:func:`bayes_cliff.loops.em.fit_em_loop` (same math, same initialisation), on the full ATC training map.

    python benchmarks/bench_em.py                 # ATC train files, 1 m grid, the whole loop (a few minutes)
    python benchmarks/bench_em.py --loop-cells 200  # the loop on 200 random cells only, EM on the same cells too

Targets: EM on the full map under 30 s wall including compilation (2-core machine), >= 20x faster than the loop.
The persistent compilation cache is switched off so that the first call pays the full compilation. Not a test.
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
