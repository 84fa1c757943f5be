"""Rollout benchmark on ATC (1 Hz copy) with the published CLiFF map: throughput, compile time, the CLI process.

    python benchmarks/bench_rollout.py [--repeat 5] [--loop-people 3] [--no-cli]

Prints the input sizes, then:
- compile time (trace + lower + XLA compile, wall and CPU) of the batched rollout (CLiFF and CVM);
- run time after compilation and particle-steps per second (particles = people × samples) for the ATC test set
  (212 tracks >= 60 s, 20 samples, 61 steps) and for a larger batch (the same people tiled to 4,096);
- the same rollout as a plain Python loop (:func:`bayes_cliff.loops.rollout.rollout_loop`, one particle and one
  step at a time) on a few people, and the ratio of the two per particle-step;
- the wall time of the whole ``bayes-cliff predict`` process on the ~900 ``_test`` tracks of at least 15 s
  (``--preset atc-paper --min-duration 15``: reading, selection, compilation, rollouts, Parquet).

Not a timed test: the numbers depend on the machine and its load (say so when you report them).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def _timed(f, repeat: int) -> tuple[float, float]:
    """Median wall time [s] and median process CPU time [s] of ``f()`` (results blocked on)."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(f())
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs per timing (median)")
    parser.add_argument("--loop-people", type=int, default=3, help="people for the plain-loop comparison")
    parser.add_argument("--no-cli", action="store_true", help="skip the bayes-cliff predict process timing")
    args = parser.parse_args(argv)

    from bayes_cliff.data.paths import shared_data_dir
    from bayes_cliff.data.readers import read
    from bayes_cliff.errors import DataWarning
    from bayes_cliff.loops.rollout import rollout_loop
    from bayes_cliff.maps.io import read_csv
    from bayes_cliff.prediction.rollout import prepare_map, rollout
    from bayes_cliff.prediction.selection import select_people, start_states
    from bayes_cliff.prediction.settings import MODES, resolve_settings

    data = shared_data_dir() / "atc"
    map_file, test_glob = data / "atc-20121024-cliff.csv", str(data / "atc-1024-*_test.csv")
    if not map_file.is_file():
        print(f"ATC data not found at {data}", file=sys.stderr)
        return 1
    warnings.simplefilter("ignore", DataWarning)
    print(f"jax {jax.__version__}, devices {jax.devices()}, CPU cores {os.cpu_count()}; the machine may be shared: "
          "timings are under whatever load it has")
    cmap = read_csv(map_file)
    tracks = read(test_glob, "atc-1hz")
    s = resolve_settings("atc-paper")
    rules = MODES["default"]
    # every track >= 60 s (212), standing or not: the standing filter is off here (no point is < 0 m away)
    tr, observe, counts = select_people(tracks, dataclasses.replace(s, standing_distance=0.0), rules, warn=False)
    st = start_states(tr, observe, s, rules, counts)
    n_steps, samples = st.t.shape[1], s.samples
    rmap = prepare_map(cmap, s.radius**2, rules.select)
    print(f"map: {cmap.n_locations} locations x {cmap.n_components} component slots; index "
          f"{rmap.index.neighbours.shape} bins x candidates, padded locations {rmap.centres.shape[0]}")
    print(f"ATC test: {counts['n_input']} tracks, {len(tr)} >= 60 s (all used, standing or not); {samples} samples, "
          f"{n_steps} steps, dt {s.dt:g} s; load average now {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")

    def inputs(p):
        reps = -(-p // len(tr))
        tile = lambda a: np.concatenate([a] * reps)[:p]  # noqa: E731
        return (jnp.asarray(tile(st.xy), jnp.float32), jnp.asarray(tile(st.speed), jnp.float32),
                jnp.asarray(tile(st.heading), jnp.float32))

    key = jax.random.key(0)
    for name, m in (("cliff", rmap), ("cvm", None)):
        xy0, sp0, hd0 = inputs(len(tr))
        t0, c0 = time.perf_counter(), time.process_time()
        lowered = rollout.lower(key, xy0, sp0, hd0, m, n_steps=n_steps, samples=samples, dt=s.dt, beta=s.beta)
        t1, c1 = time.perf_counter(), time.process_time()
        lowered.compile()
        t2, c2 = time.perf_counter(), time.process_time()
        print(f"compile {name}: trace+lower {t1 - t0:.2f} s wall ({c1 - c0:.2f} s CPU), XLA compile {t2 - t1:.2f} s "
              f"wall ({c2 - c1:.2f} s CPU), total {t2 - t0:.2f} s wall")

    rates = {}
    for p in (len(tr), 4096):
        xy0, sp0, hd0 = inputs(p)
        for name, m in (("cliff", rmap), ("cvm", None)):
            def f(m=m, xy0=xy0, sp0=sp0, hd0=hd0):
                return rollout(key, xy0, sp0, hd0, m, n_steps=n_steps, samples=samples, dt=s.dt, beta=s.beta)

            jax.block_until_ready(f())  # compile for this shape
            sec, cpu = _timed(f, args.repeat)
            ps = p * samples * n_steps
            rates[(name, p)] = ps / sec
            print(f"run {name}: {p} people x {samples} samples x {n_steps} steps = {ps:,} particle-steps in "
                  f"{sec * 1e3:.1f} ms wall ({cpu * 1e3:.1f} ms CPU) -> {ps / sec / 1e6:.2f} M particle-steps/s "
                  f"({ps / cpu / 1e6:.2f} M per CPU-second)")

    n_loop = min(args.loop_people, len(tr))
    t0 = time.perf_counter()
    rollout_loop(np.random.default_rng(0), st.xy[:n_loop], st.speed[:n_loop], st.heading[:n_loop], cmap,
                 n_steps=n_steps, samples=samples, dt=s.dt, beta=s.beta, radius_sq=s.radius**2)
    sec = time.perf_counter() - t0
    ps = n_loop * samples * n_steps
    loop_rate = ps / sec
    print(f"plain Python loop: {n_loop} people x {samples} samples x {n_steps} steps = {ps:,} particle-steps in "
          f"{sec:.2f} s -> {loop_rate:,.0f} particle-steps/s")
    print(f"ratio jitted/loop per particle-step: {rates[('cliff', len(tr))] / loop_rate:,.0f}x "
          f"(ATC test batch), {rates[('cliff', 4096)] / loop_rate:,.0f}x (4,096 people); load average now "
          f"{os.getloadavg()[0]:.1f}")

    if not args.no_cli:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "pred.parquet"
            cmd = [sys.executable, "-m", "bayes_cliff.cli.main", "predict", "--map", str(map_file), "--data", test_glob,
                   "--format", "atc-1hz", "--out", str(out), "--preset", "atc-paper", "--min-duration", "15"]
            env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": ""}  # a cold process: no persistent cache
            env.pop("JAX_COMPILATION_CACHE_DIR")
            t0 = time.perf_counter()
            res = subprocess.run(cmd, capture_output=True, text=True, env=env)
            sec = time.perf_counter() - t0
            if res.returncode != 0:
                print(f"bayes-cliff predict failed ({res.returncode}): {res.stderr.strip().splitlines()[-1:]}")
            else:
                print(f"bayes-cliff predict process (--preset atc-paper --min-duration 15): {sec:.1f} s wall; "
                      f"{res.stdout.strip().splitlines()[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
