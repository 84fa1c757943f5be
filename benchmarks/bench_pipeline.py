"""Whole-pipeline benchmark on ATC (or the synthetic scene): wall time per stage, with input sizes.

    python benchmarks/bench_pipeline.py            # ATC from ../shared/data (falls back to the synthetic scene)
    python benchmarks/bench_pipeline.py --synthetic 2000

Stages: read train/test, grid + EM fit, score held-out observations, CLiFF-LHMP predict (reference and default
mode) and CVM, evaluate. Each stage is run twice in one process: the first run includes JAX compilation, the
second is the compiled cost. Per-stage comparisons against plain-loop versions of the same algorithms are in
bench_em.py (EM vs a per-cell NumPy loop), bench_rollout.py (rollout vs a Python loop) and bench_lstm.py.
"""

from __future__ import annotations

import argparse
import resource
import time


def _timed(label, fn, rows):
    out = None
    for run in ("first (with compile)", "second (compiled)"):
        t0 = time.perf_counter()
        out = fn()
        rows.append((label, run, time.perf_counter() - t0))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--synthetic", type=int, default=0, help="use the synthetic scene with this many people")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)  # DataWarnings (repairs of the input) are shown, once each

    import jax
    import numpy as np

    import bayes_cliff as bc
    from bayes_cliff.data.paths import shared_data_dir

    rows = []
    key = jax.random.key(args.seed)
    atc = shared_data_dir() / "atc"
    t0 = time.perf_counter()
    if not args.synthetic and atc.is_dir():
        source = f"ATC 1 Hz ({atc})"
        train = _timed("read train", lambda: bc.read(str(atc / "atc-1024-*_train.csv"), format="atc-1hz"), rows)
        test = _timed("read test", lambda: bc.read(str(atc / "atc-1024-*_test.csv"), format="atc-1hz"), rows)
        preset = "atc-paper"
    else:
        n = args.synthetic or 2000
        source = f"synthetic scene, {n} people"
        scene = _timed("simulate", lambda: bc.synthetic.simulate(n, key), rows)
        test = scene.trajectories.subset(max(10, n // 5), key)
        train = scene.trajectories.select(np.setdiff1d(scene.trajectories.person_ids, test.person_ids))
        preset = "thor"
    print(f"data: {source}; train {len(train)} people / {train.n_rows} rows; test {len(test)} people / "
          f"{test.n_rows} rows")

    cmap = _timed("fit EM (grid + EM)", lambda: bc.fit(train, resolution=1.0, engine="em", key=key, progress=False),
                  rows)
    print(f"map: {cmap.n_locations} locations, {cmap.n_active_components()} components")
    from bayes_cliff.maps.score import score

    s = _timed("score held-out obs", lambda: score(cmap, test), rows)
    print(f"score: loglik_mean {s['loglik_mean']:.3f} nats over {s['n_obs']} observations")
    pred = _timed("predict CLiFF reference", lambda: bc.predict(cmap, test, preset=preset, mode="reference", key=key),
                  rows)
    _timed("predict CLiFF default", lambda: bc.predict(cmap, test, preset=preset, mode="default", key=key), rows)
    _timed("predict CVM", lambda: bc.predict(None, test, preset=preset, method="cvm", key=key), rows)
    print(f"predict: {pred.n_people} people x {pred.n_samples} samples x {pred.n_steps} steps "
          f"= {pred.n_people * pred.n_samples * pred.n_steps:,} particle-steps")
    table = _timed("evaluate", lambda: bc.evaluate(pred, test), rows)
    total = time.perf_counter() - t0

    print(f"\n{'stage':28s} {'run':22s} {'wall s':>8s}")
    for label, run, sec in rows:
        print(f"{label:28s} {run:22s} {sec:8.2f}")
    first = sum(sec for _, run, sec in rows if run.startswith("first"))
    print(f"{'pipeline, first runs':51s} {first:8.2f}")
    print(f"{'process total (both runs)':51s} {total:8.2f}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory: {peak:.0f} MB")
    cols = ["horizon_s", "n_people", "ade_mean", "fde_mean", "ade_min20"]
    print(table[cols].to_string(index=False, float_format="%.2f"))


if __name__ == "__main__":
    main()
