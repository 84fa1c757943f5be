"""Rollout benchmark on ATC (1 Hz copy): both modes' throughput and compile time, the loop twins, the CLI process.

    python benchmarks/bench_rollout.py [--map MAP.csv] [--people 400] [--repeat 3] [--loop-people 2] [--no-cli]

``--map``: a CLiFF map (default: the published ATC map; the issue's figure uses our EM map of the ``_train``
files, ``bayes-cliff fit --data '.../atc-1024-*_train.csv' --format atc-1hz --model models/atc-paper.toml``).
People: the ``_test`` tracks of at least 15 s that the default mode's selection keeps (``--preset atc-paper
--min-duration 15``), the first ``--people`` of them. Prints the input sizes, then for ``reference`` and
``default`` (the lasting step, ``tries`` candidates per particle-step):

- compile time (trace + lower, XLA compile; wall and CPU) of the batched rollout;
- run time after compilation and particle-steps per second (particles = people × samples);
- the plain Python loop twin (:func:`bayes_cliff.loops.rollout.rollout_loop` and
  :func:`~bayes_cliff.loops.rollout.rollout_loop_lasting`, one particle, step and try at a time) on
  ``--loop-people`` people and the ratio jitted / loop per particle-step;
- the wall and CPU time of whole ``bayes-cliff predict`` processes (``--preset atc-paper --min-duration 15`` on
  the ``_test`` rows of the same ``--people`` people: reading, selection, compilation, rollouts, Parquet), both
  modes cold (no persistent cache: ``BAYES_CLIFF_JAX_CACHE=0``), and the default mode again with a warm
  persistent cache (``JAX_COMPILATION_CACHE_DIR``).

Every timing line carries the 1-minute load average (the machine is shared): not a timed test.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def _load() -> str:
    return f"[load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores]"


def _timed(f, repeat: int) -> tuple[float, float]:
    """Median wall time [s] and median process CPU time [s] of ``f()`` (results blocked on)."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(f())
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def _process(cmd: list[str], cache: str | None) -> tuple[float, float, str]:
    """Wall [s], CPU of the child [s] and first stdout line of a process (``cache``: JAX's persistent cache dir;
    None: no persistent cache at all, ``BAYES_CLIFF_JAX_CACHE=0``, a truly cold process)."""
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    if cache is not None:
        env["JAX_COMPILATION_CACHE_DIR"] = cache
    else:
        env["BAYES_CLIFF_JAX_CACHE"] = "0"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if res.returncode != 0:
        return wall, cpu, f"FAILED ({res.returncode}): {res.stderr.strip().splitlines()[-1:]}"
    return wall, cpu, res.stdout.strip().splitlines()[0]


def _subset_file(test_glob: str, person_ids, folder: Path) -> str:
    """The raw rows (atc-1hz: no header, person id in column 1) of ``person_ids`` in one temporary CSV."""
    import glob

    import pandas as pd

    keep = set(np.asarray(person_ids).tolist())
    parts = [pd.read_csv(f, header=None) for f in sorted(glob.glob(test_glob))]
    rows = pd.concat(parts, ignore_index=True)
    rows = rows[rows[1].isin(keep)]
    path = folder / "people.csv"
    rows.to_csv(path, header=False, index=False)
    return str(path)


def _cli(map_file: Path, test_glob: str, repeat: int, person_ids=None) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "pred.parquet"
        if person_ids is not None:
            test_glob = _subset_file(test_glob, person_ids, Path(tmp))
        base = [sys.executable, "-m", "bayes_cliff.cli.main", "predict", "--map", str(map_file), "--data", test_glob,
                "--format", "atc-1hz", "--out", str(out), "--preset", "atc-paper", "--min-duration", "15", "--quiet"]
        cache = str(Path(tmp) / "jax-cache")
        runs = [("reference", "cold cache", None), ("default", "cold cache", None),
                ("default", "warm cache", cache)]
        _process(base + ["--mode", "default"], cache)  # fills the persistent cache for the warm runs
        for mode, what, c in runs:
            for _ in range(repeat):
                wall, cpu, line = _process(base + ["--mode", mode], c)
                print(f"bayes-cliff predict --mode {mode} ({what}): {wall:.1f} s wall, {cpu:.1f} s CPU {_load()}; "
                      f"{line}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", type=Path, default=None, help="CLiFF map (.csv/.nc; default: the published ATC map)")
    parser.add_argument("--people", type=int, default=400, help="people for the in-process timings")
    parser.add_argument("--repeat", type=int, default=3, help="runs per timing (median)")
    parser.add_argument("--loop-people", type=int, default=2, help="people for the plain-loop comparison")
    parser.add_argument("--cli-repeat", type=int, default=1, help="processes per CLI timing")
    parser.add_argument("--no-cli", action="store_true", help="skip the bayes-cliff predict process timings")
    args = parser.parse_args(argv)

    from bayes_cliff.data.paths import shared_data_dir
    from bayes_cliff.data.readers import read
    from bayes_cliff.errors import DataWarning
    from bayes_cliff.loops.rollout import rollout_loop, rollout_loop_lasting
    from bayes_cliff.maps.io import read as read_map
    from bayes_cliff.prediction.cliff import cliff_attrs, lasting_of
    from bayes_cliff.prediction.rollout import prepare_map, rollout
    from bayes_cliff.prediction.selection import select_people, start_states
    from bayes_cliff.prediction.settings import MODES, resolve_settings

    data = shared_data_dir() / "atc"
    map_file = args.map or data / "atc-20121024-cliff.csv"
    test_glob = str(data / "atc-1024-*_test.csv")
    if not map_file.is_file() or not data.is_dir():
        print(f"ATC data or map not found ({data}, {map_file})", file=sys.stderr)
        return 1
    warnings.simplefilter("ignore", DataWarning)
    print(f"jax {jax.__version__}, devices {jax.devices()}, CPU cores {os.cpu_count()}; the machine may be shared: "
          f"every timing says the load average {_load()}")
    cmap = read_map(map_file)
    tracks = read(test_glob, "atc-1hz")
    s = resolve_settings("atc-paper", min_duration=15.0)
    tr, observe, counts = select_people(tracks, s, MODES["default"], warn=False)
    st = start_states(tr, observe, s, MODES["default"], counts)
    p = min(args.people, len(tr))
    n_steps, samples = st.t.shape[1], s.samples
    xy0, sp0, hd0 = (jnp.asarray(a[:p], jnp.float32) for a in (st.xy, st.speed, st.heading))
    print(f"map {map_file.name}: {cmap.n_locations} locations x {cmap.n_components} component slots")
    print(f"ATC test: {counts['n_input']} tracks, {len(tr)} kept (>= 15 s, not standing), first {p} used; "
          f"{samples} samples, {n_steps} steps, dt {s.dt:g} s -> {p * samples:,} particles, "
          f"{p * samples * n_steps:,} particle-steps per rollout")

    key = jax.random.key(0)
    rates = {}
    for mode in ("reference", "default"):
        rules = MODES[mode]
        attrs, radius_sq = cliff_attrs(cmap, s, rules)
        rmap = prepare_map(cmap, radius_sq, rules.select)
        las = lasting_of(s, rules)
        kw = dict(n_steps=n_steps, samples=samples, speed_rule=rules.speed_rule)
        dyn = dict(dt=s.dt, beta=s.beta, lasting=las)
        t0, c0 = time.perf_counter(), time.process_time()
        lowered = rollout.lower(key, xy0, sp0, hd0, rmap, **kw, **dyn)
        t1, c1 = time.perf_counter(), time.process_time()
        compiled = lowered.compile()
        t2, c2 = time.perf_counter(), time.process_time()
        tries = f", {las.tries} tries per particle-step" if las is not None else ""
        print(f"compile {mode}{tries}: trace+lower {t1 - t0:.2f} s wall ({c1 - c0:.2f} s CPU), XLA compile "
              f"{t2 - t1:.2f} s wall ({c2 - c1:.2f} s CPU) {_load()}")
        sec, cpu = _timed(lambda compiled=compiled, rmap=rmap, dyn=dyn: compiled(key, xy0, sp0, hd0, rmap, **dyn),
                          args.repeat)
        ps = p * samples * n_steps
        rates[mode] = ps / sec
        print(f"run {mode}: {ps:,} particle-steps in {sec * 1e3:.0f} ms wall ({cpu * 1e3:.0f} ms CPU) -> "
              f"{ps / sec / 1e6:.2f} M particle-steps/s ({ps / cpu / 1e6:.2f} M per CPU-second) {_load()}")

        n_loop = min(args.loop_people, p)
        rng = np.random.default_rng(0)
        loop_in = (np.asarray(st.xy[:n_loop]), np.asarray(st.speed[:n_loop]), np.asarray(st.heading[:n_loop]))
        t0 = time.perf_counter()
        if las is None:
            rollout_loop(rng, *loop_in, cmap, n_steps=n_steps, samples=samples, dt=s.dt, beta=s.beta,
                         radius_sq=radius_sq, select=rules.select)
            name = "rollout_loop"
        else:
            par = {f.name: getattr(las, f.name) for f in dataclasses.fields(las)}
            par = {k: (float(v) if k not in ("component", "tries", "resample") else v) for k, v in par.items()}
            rollout_loop_lasting(rng, *loop_in, cmap, n_steps=n_steps, samples=samples, dt=s.dt, beta=s.beta,
                                 radius_sq=radius_sq, par=par)
            name = "rollout_loop_lasting"
        sec = time.perf_counter() - t0
        ps = n_loop * samples * n_steps
        print(f"loop twin {name}: {n_loop} people x {samples} samples x {n_steps} steps = {ps:,} particle-steps in "
              f"{sec:.2f} s -> {ps / sec:,.0f} particle-steps/s; jitted / loop per particle-step: "
              f"{rates[mode] / (ps / sec):,.0f}x {_load()}")
    print(f"default / reference cost per particle-step: {rates['reference'] / rates['default']:.1f}x {_load()}")

    if not args.no_cli:
        print(f"bayes-cliff predict processes: the same first {p} people (their rows of the _test files)")
        _cli(map_file, test_glob, args.cli_repeat, np.asarray(tr.person_ids)[:p])
    return 0


if __name__ == "__main__":
    sys.exit(main())
