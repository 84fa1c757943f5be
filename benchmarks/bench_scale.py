"""Maps at scale: streamed, Dask and online-updated EM fits; wall time and peak memory against days of data.

    python benchmarks/bench_scale.py scale --days 1 3 10       # in-memory vs streamed fit (subprocess each)
    python benchmarks/bench_scale.py dask --days 10            # Dask, 1 vs 2 workers, and equality with serial
    python benchmarks/bench_scale.py update                    # ATC hours 9-11 + 13, 14, 15, 16: update vs refit
    python benchmarks/bench_scale.py update-cli                # the same +13 step as CLI processes, alternating
    python benchmarks/bench_scale.py plot                      # benchmarks/results/scale.png from the CSVs

Synthetic days (:func:`write_days`): the 15 files of 24 Oct (train + test, 426,134 rows at 1 Hz) as one file per
day, person ids shifted by day·10⁷, times by day·86,400 s, positions jittered by N(0, 5 cm) (seeded), in a
temporary folder (never the repository). Each fit runs in its own process (``run-one``), which reports its wall
time and peak RSS (``getrusage``; Dask: the client process and the largest worker). Numbers go to
``benchmarks/results/scale*.csv``. ``update`` times in-process calls in one process (reading excluded; the
refit's shapes are compiled by the start fit, an update's first call of an hour may compile; JAX's persistent
cache is used when ``JAX_COMPILATION_CACHE_DIR`` is set; each update is timed twice: its first call (the +13 one is the
process's first) and once more with every program traced, in wall and CPU seconds); ``--decays 0.8 --tag X`` for
one decay, ``--seed N`` for the key of every fit and update. Each map is also scored on the *next* hour's
``_train`` tracks before they are added (``loglik_next_train``, a validation score a robot could compute: the
decay is chosen on it, not on the ``_test`` files). Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _load() -> str:
    a = os.getloadavg()
    return f"{a[0]:.1f}/{a[1]:.1f}/{a[2]:.1f}"


# ------------------------------------------------------------------------------------------------ data
def write_days(n_days: int, folder: Path, seed: int = 0, jitter: float = 0.05) -> list[Path]:
    """``folder/day-XXX.csv`` in the atc-1hz layout (6 columns, no header); existing days are kept."""
    import numpy as np
    import pandas as pd

    from bayes_cliff.data.paths import shared_data_dir

    src = sorted((shared_data_dir() / "atc").glob("atc-1024-*.csv"))
    src = [p for p in src if p.name.endswith(("_train.csv", "_test.csv"))]
    base = pd.concat([pd.read_csv(p, header=None) for p in src], ignore_index=True)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for d in range(n_days):
        path = folder / f"day-{d:03d}.csv"
        paths.append(path)
        if path.exists():
            continue
        rng = np.random.default_rng([seed, d])
        day = base.copy()
        day[0] = day[0] + d * 86_400.0
        day[1] = day[1] + d * 10_000_000
        day[2] = day[2] + rng.normal(0, jitter, len(day))
        day[3] = day[3] + rng.normal(0, jitter, len(day))
        day.to_csv(path, header=False, index=False, float_format="%.6f")
    return paths


# ------------------------------------------------------------------------------------------------ one fit
def run_one(argv: list[str]) -> int:
    """One fit in this process; prints one JSON line (wall s, peak RSS MB, map size)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--mode", choices=("memory", "stream", "dask"), required=True)
    ap.add_argument("--files", nargs="+", required=True)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", help="write the map here (.nc)")
    a = ap.parse_args(argv)
    import jax

    import bayes_cliff as bc
    from bayes_cliff.maps.io import write

    t0 = time.perf_counter()
    worker_mb, worker_all = 0.0, ""
    key = jax.random.key(0)
    if a.mode == "memory":
        tr = bc.Trajectories.concat([bc.read(f, "atc-1hz") for f in a.files])
        cmap = bc.fit(tr, key=key, progress=False)
    elif a.mode == "stream":
        cmap = bc.fit(a.files, format="atc-1hz", key=key, progress=False)
    else:
        from bayes_cliff.maps.distributed import open_client

        with open_client(a.workers) as client:
            cmap = bc.fit(a.files, format="atc-1hz", key=key, progress=False, client=client)
            peaks = client.run(lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024).values()
            worker_mb = max(peaks)
            worker_all = "/".join(f"{p:.0f}" for p in sorted(peaks))
    wall = time.perf_counter() - t0
    if a.out:
        write(cmap, a.out)
    print(json.dumps({"wall_s": wall, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "worker_peak_mb": worker_mb, "worker_peaks_mb": worker_all, "cells": cmap.n_locations,
                      "components": cmap.n_active_components()}))
    return 0


def _child(mode: str, files, workers: int = 1, out: str | None = None) -> dict:
    cmd = [sys.executable, __file__, "run-one", "--mode", mode, "--workers", str(workers), "--files", *map(str, files)]
    if out:
        cmd += ["--out", out]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode:
        raise RuntimeError(res.stderr[-2000:])
    return json.loads(res.stdout.strip().splitlines()[-1])


def _rows_of(files) -> int:
    return sum(sum(1 for _ in open(f)) for f in files)


# ------------------------------------------------------------------------------------------------ commands
def cmd_scale(args) -> int:
    import pandas as pd

    folder = Path(args.folder)
    paths = write_days(max(args.days), folder)
    rows = []
    print(f"machine: {os.cpu_count()} cores, load {_load()}")
    for n in args.days:
        files = paths[:n]
        n_rows = _rows_of(files)
        for mode in args.modes:
            if mode == "memory" and n > args.memory_max_days:
                continue
            r = _child(mode, files)
            r.update(mode=mode, days=n, rows=n_rows, load=_load())
            rows.append(r)
            print(f"{mode:7s} {n:3d} days {n_rows:>11,} rows: {r['wall_s']:7.1f} s, peak {r['peak_mb']:7.0f} MB, "
                  f"{r['cells']} cells, {r['components']} components (load {r['load']})", flush=True)
    RESULTS.mkdir(exist_ok=True)
    pd.DataFrame(rows).to_csv(RESULTS / f"scale{args.tag}.csv", index=False)
    return 0


def cmd_dask(args) -> int:
    import numpy as np
    import pandas as pd

    import bayes_cliff as bc

    paths = write_days(args.days, Path(args.folder))
    n_rows = _rows_of(paths)
    rows = []
    print(f"machine: {os.cpu_count()} cores, load {_load()}; {args.days} days, {n_rows:,} rows")
    with tempfile.TemporaryDirectory() as tmp:
        maps = {}
        for rep in range(args.repeats):
            for mode, workers in (("stream", 1), ("dask", 1), ("dask", 2)):
                out = f"{tmp}/{mode}-{workers}.nc"
                r = _child(mode, paths, workers, out)
                maps[(mode, workers)] = out
                r.update(mode=mode, workers=workers, days=args.days, rows=n_rows, repeat=rep, load=_load())
                rows.append(r)
                print(f"{mode:6s} workers={workers}: {r['wall_s']:6.1f} s, client peak {r['peak_mb']:.0f} MB, worker "
                      f"peak {r['worker_peak_mb']:.0f} MB (load {r['load']})", flush=True)
        ref = bc.read_map(maps[("stream", 1)])
        for k, path in maps.items():
            m = bc.read_map(path)
            same = m.n_locations == ref.n_locations and np.array_equal(np.asarray(m.mask), np.asarray(ref.mask))
            diff = max(float(np.abs(np.asarray(getattr(m, f)) - np.asarray(getattr(ref, f))).max())
                       for f in ("weights", "means", "covs")) if same else float("nan")
            print(f"{k}: same cells and components {same}, largest parameter difference {diff:.3g}")
            for r in rows:  # the maps compared are those of the last repeat
                if (r["mode"], r["workers"]) == k and r["repeat"] == args.repeats - 1:
                    r.update(same_as_stream=same, max_param_diff=diff)
    RESULTS.mkdir(exist_ok=True)
    pd.DataFrame(rows).to_csv(RESULTS / f"scale_dask_{args.days}d.csv", index=False)
    return 0


def _online_reference(path):
    """The published online map (10-column layout) as a CliffMap, by the project's reader."""
    import bayes_cliff as bc

    return bc.read_map(path, map_format="online")


def cmd_update(args) -> int:
    import jax
    import pandas as pd

    import bayes_cliff as bc
    from bayes_cliff.data.paths import shared_data_dir
    from bayes_cliff.maps.score import score
    from bayes_cliff.maps.update import update

    atc = shared_data_dir() / "atc"
    train = {h: bc.read(atc / f"atc-1024-{h}_train.csv", "atc-1hz") for h in (9, 10, 11, 13, 14, 15, 16)}
    test = {h: bc.read(atc / f"atc-1024-{h}_test.csv", "atc-1hz") for h in (10, 12, 14, 15, 16)}
    rows = []
    key = jax.random.key(args.seed)
    hist = [9, 10, 11]
    tmp = tempfile.TemporaryDirectory()

    def history(hours):
        """The train files of ``hours`` read together (people crossing an hour are joined, as a refit would)."""
        folder = Path(tmp.name) / "-".join(map(str, hours))
        folder.mkdir()
        for h in hours:
            (folder / f"atc-1024-{h}_train.csv").symlink_to(atc / f"atc-1024-{h}_train.csv")
        return bc.read(str(folder / "*.csv"), "atc-1hz")

    t0 = time.perf_counter()
    cfg = {"fit": {"keep_samples": args.keep_samples}} if args.keep_samples is not None else None
    start = bc.fit(history(hist), key=key, return_stats=True, progress=False, config=cfg)
    print(f"start map (hours 9-11): {time.perf_counter() - t0:.1f} s, {start.map.n_locations} cells; load {_load()}")
    sc = score(start.map, test[12])
    rows.append({"after": "9-11", "test_hour": 12, "method": "fit", "decay": None, "loglik": sc["loglik_mean"],
                 "n_obs": sc["n_obs"], "wall_s": time.perf_counter() - t0, "load": _load()})
    online = {d: start for d in args.decays}
    opts = {k: v for k, v in (("birth_iter", args.birth_iter), ("birth_max_iter", args.birth_max_iter)) if v}
    opts["config"] = cfg
    for h in (13, 14, 15, 16):
        hist.append(h)
        th = h + 1 if h < 16 else 16
        data = history(hist)
        t0, c0 = time.perf_counter(), time.process_time()
        refit = bc.fit(data, key=key, progress=False)
        t_refit, c_refit = time.perf_counter() - t0, time.process_time() - c0
        s_refit = score(refit, test[th])
        val = score(refit, train[h + 1])["loglik_mean"] if h + 1 in train else None
        rows.append({"after": f"+{h}", "test_hour": th, "method": "refit", "decay": None,
                     "loglik": s_refit["loglik_mean"], "n_obs": s_refit["n_obs"], "loglik_next_train": val,
                     "wall_s": t_refit,
                     "cpu_s": c_refit, "load": _load()})
        for d in args.decays:
            t0, c0 = time.perf_counter(), time.process_time()
            before = online[d]
            online[d] = update(before, train[h], decay=d, key=jax.random.fold_in(key, h), **opts)
            t_up, c_up = time.perf_counter() - t0, time.process_time() - c0
            t0, c0 = time.perf_counter(), time.process_time()  # the same update again: every program traced
            update(before, train[h], decay=d, key=jax.random.fold_in(key, h), **opts)
            t_again, c_again = time.perf_counter() - t0, time.process_time() - c0
            s = score(online[d].map, test[th])
            # validation (a robot can compute it): the next hour's _train tracks, before they are added
            val = score(online[d].map, train[h + 1])["loglik_mean"] if h + 1 in train else None
            rows.append({"after": f"+{h}", "test_hour": th, "method": "update", "decay": d, "loglik": s["loglik_mean"],
                         "n_obs": s["n_obs"], "loglik_next_train": val, "wall_s": t_up, "cpu_s": c_up,
                         "wall_again_s": t_again, "cpu_again_s": c_again, "load": _load()})
            print(f"+{h} -> test {th}: decay {d:g}: {s['loglik_mean']:.4f} nats/obs ({s['n_obs']} obs) in {t_up:.1f} s "
                  f"({c_up:.1f} CPU s; again {t_again:.1f} / {c_again:.1f}); refit {s_refit['loglik_mean']:.4f} in "
                  f"{t_refit:.1f} s ({c_refit:.1f} CPU s); update / refit {t_up / t_refit:.2f} wall, "
                  f"{c_up / c_refit:.2f} CPU", flush=True)
    # hour 9 -> 10: our fit of hour 9 against the published online map of hour 9
    ours = bc.fit(train[9], key=key, progress=False)
    pub = _online_reference(atc / "online-cliff-1024-9_10.csv")
    for name, m in (("fit hour 9", ours), ("published online", pub)):
        s = score(m, test[10])
        rows.append({"after": "9", "test_hour": 10, "method": name, "decay": None, "loglik": s["loglik_mean"],
                     "n_obs": s["n_obs"], "wall_s": None})
        print(f"hour 9 -> test 10: {name}: {s['loglik_mean']:.4f} nats/obs over {s['n_obs']} obs "
              f"(covered {s['covered_share']:.3f})")
    RESULTS.mkdir(exist_ok=True)
    pd.DataFrame(rows).to_csv(RESULTS / f"scale_update{args.tag}.csv", index=False)
    return 0


def cmd_plot(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    t = pd.read_csv(RESULTS / "scale.csv")
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.6))
    for mode, g in t.groupby("mode"):
        g = g.sort_values("rows")
        a1.plot(g["rows"] / 1e6, g["wall_s"], "o-", label=mode)
        a2.plot(g["rows"] / 1e6, g["peak_mb"] / 1024, "o-", label=mode)
    extra = sorted(RESULTS.glob("scale_stream_*d.csv"))  # later streamed runs (bench_scale.py scale --tag _stream_Nd)
    if extra:
        g = pd.concat([pd.read_csv(f) for f in extra]).sort_values("rows")
        a1.plot(g["rows"] / 1e6, g["wall_s"], "^--", color="C5", label="stream (later code)")
        a2.plot(g["rows"] / 1e6, g["peak_mb"] / 1024, "^--", color="C5", label="stream (later code)")
    seen = set()
    for dask in sorted(RESULTS.glob("scale_dask_*d.csv")):
        d = pd.read_csv(dask)
        d = d[d["mode"] == "dask"].groupby("workers").agg(rows=("rows", "first"), wall_s=("wall_s", "median"))
        for w, r in d.iterrows():
            label = None if w in seen else f"dask, {w} worker(s)"
            seen.add(w)
            a1.plot(r["rows"] / 1e6, r["wall_s"], "s", color=f"C{2 + int(w)}", label=label)
    a1.set(xlabel="rows [millions]", ylabel="wall time [s]", title="time")
    a2.set(xlabel="rows [millions]", ylabel="peak RSS [GB]", title="memory", ylim=(0, None))
    a2.axhline(1.2, color="grey", ls=":", lw=1)
    a1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(RESULTS / "scale.png", dpi=120)
    print(f"wrote {RESULTS / 'scale.png'}")
    return 0


def _timed(cmd: list[str]) -> float:
    """Wall time [s] of one command line (its output discarded); a failure stops the benchmark."""
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def cmd_update_cli(args) -> int:
    """``bayes-cliff update`` (the 9-11 map + hour 13) against ``bayes-cliff fit`` (9-11 + 13) as separate
    processes, alternating, each wall time including start-up, reading and writing; the persistent compilation
    cache is warmed by one run of each first. Rows to ``results/scale_update_cli{tag}.csv``."""
    import pandas as pd

    from bayes_cliff.data.paths import shared_data_dir

    atc = shared_data_dir() / "atc"
    exe = str(Path(sys.executable).with_name("bayes-cliff"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, hours in (("h911", (9, 10, 11)), ("h91113", (9, 10, 11, 13))):
            (tmp / name).mkdir()
            for h in hours:
                (tmp / name / f"atc-1024-{h}_train.csv").symlink_to(atc / f"atc-1024-{h}_train.csv")
        common = ["--format", "atc-1hz", "--seed", "0", "--quiet"]
        fit = [exe, "fit", "--data", str(tmp / "h91113" / "*.csv"), *common, "--out", str(tmp / "refit.nc")]
        upd = [exe, "update", "--map", str(tmp / "m911.nc"), "--data", str(atc / "atc-1024-13_train.csv"), *common,
               "--out", str(tmp / "m13.nc")]
        _timed([exe, "fit", "--data", str(tmp / "h911" / "*.csv"), *common, "--out", str(tmp / "m911.nc")])
        _timed(upd), _timed(fit)  # warm the persistent compilation cache
        rows = []
        for rep in range(1, args.repeats + 1):
            for method, cmd in (("update", upd), ("refit", fit)):
                rows.append({"kind": "cli", "after": "+13", "rep": rep, "method": method,
                             "wall_s": round(_timed(cmd), 2), "load": _load()})
                print(rows[-1], flush=True)
    table = pd.DataFrame(rows)
    ratio = table.pivot(index="rep", columns="method", values="wall_s")
    print("update / refit per repeat:", (ratio["update"] / ratio["refit"]).round(2).tolist())
    table.to_csv(RESULTS / f"scale_update_cli{args.tag}.csv", index=False)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["run-one"]:
        return run_one(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    default_folder = str(Path(tempfile.gettempdir()) / "bayes-cliff-days")
    s = sub.add_parser("scale")
    s.add_argument("--days", type=int, nargs="+", default=[1, 3, 10])
    s.add_argument("--modes", nargs="+", default=["memory", "stream"])
    s.add_argument("--memory-max-days", type=int, default=10)
    s.add_argument("--folder", default=default_folder)
    s.add_argument("--tag", default="", help="suffix of the CSV name (scale{tag}.csv)")
    d = sub.add_parser("dask")
    d.add_argument("--days", type=int, default=10)
    d.add_argument("--repeats", type=int, default=2)
    d.add_argument("--folder", default=default_folder)
    u = sub.add_parser("update")
    u.add_argument("--decays", type=float, nargs="+", default=[1.0, 0.8, 0.5])
    u.add_argument("--birth-iter", type=int, help="update(..., birth_iter=) (default: update's)")
    u.add_argument("--birth-max-iter", type=int, help="update(..., birth_max_iter=) (default: update's)")
    u.add_argument("--tag", default="", help="suffix of the CSV name (scale_update{tag}.csv)")
    u.add_argument("--seed", type=int, default=0, help="key of the fits and updates (jax.random.key(seed))")
    u.add_argument("--keep-samples", type=int, help="[fit] keep_samples of the start map and the updates")
    c = sub.add_parser("update-cli")
    c.add_argument("--repeats", type=int, default=3)
    c.add_argument("--tag", default="", help="suffix of the CSV name (scale_update_cli{tag}.csv)")
    sub.add_parser("plot")
    args = ap.parse_args(argv)
    return {"scale": cmd_scale, "dask": cmd_dask, "update": cmd_update, "update-cli": cmd_update_cli,
            "plot": cmd_plot}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
