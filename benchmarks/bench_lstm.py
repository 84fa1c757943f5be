"""LSTM baseline benchmark on ATC (1 Hz copy): training time, inference time, jit+scan vs a plain loop, ADE/FDE.

    python benchmarks/bench_lstm.py [--sizes 1000] [--seed 0] [--loop-steps 3]
    python benchmarks/bench_lstm.py --sizes 100 1000 --batch-draws 5 --batch-only [--max-steps 300]

Trains with ``lstm.train`` (the recipe of ``--model``, default ``models/lstm-atc-paper.toml``: until validation
stops improving; the target is under 5 minutes for 1,000 tracks on a 2-core machine) on N ``_train`` tracks long
enough for 3 observed points + 60 s (drawn with
``Trajectories.subset``), predicts the ``_test`` tracks >= 60 s, and prints: input sizes, steps, wall time,
steps/s; inference time after compilation; the time of one jitted ``lax.scan`` training step vs the same step as a
plain Python loop over time steps calling the cell (eager); ADE/FDE at 10..60 s with a constant-velocity baseline.

``--batch-draws D`` times D trainings per size one after another against the same D trained together
(``lstm.train_many``, one ``vmap``-ed step over the models) and prints the ratio.

ADE/FDE here (a small stand-in for the evaluation module): per person, errors at steps k = 1, 2, ... against the
ground truth interpolated at the predicted times, only while that time is within the track; at horizon h a person
counts if it has an error at step h/dt; ADE = mean of its first h/dt errors, FDE = the last; mean over people.
The constant-velocity model starts like the reference: Gaussian-weighted (sigma 1.5, newest point heaviest) speed
and circular-mean heading of the observed points' dataset columns, position and time of point ``observe``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from bayes_cliff.data.paths import shared_data_dir
from bayes_cliff.loops.lstm import make_train_step_loop
from bayes_cliff.prediction import lstm

HORIZONS = (10, 20, 30, 40, 50, 60)


def cvm(values, lengths, observe, n_steps, dt):
    """Constant velocity from the observed points' speed/heading columns: (t (P, n+1), xy (P, n+1, 2))."""
    j = np.arange(1, observe + 1)
    g = np.exp(-(j**2) / (2 * 1.5**2))
    g = (g / g.sum())[::-1]  # newest observed point (index observe-1) gets the largest weight
    speed = values[:, :observe, 3] @ g
    head = np.arctan2(np.sin(values[:, :observe, 4]) @ g, np.cos(values[:, :observe, 4]) @ g)
    k = np.arange(n_steps + 1)
    t = values[:, observe, 0][:, None] + dt * k
    v = np.stack([speed * np.cos(head), speed * np.sin(head)], axis=-1)
    xy = values[:, observe, 1:3][:, None, :] + dt * k[None, :, None] * v[:, None, :]
    return t, xy


def ade_fde(pred_t, pred_xy, values, lengths, dt):
    """{horizon_s: (n_people, ADE, FDE)} as described in the module docstring."""
    errs = []
    for p in range(pred_t.shape[0]):
        n = int(lengths[p])
        tt, gx, gy = values[p, :n, 0], values[p, :n, 1], values[p, :n, 2]
        ts = pred_t[p, 1:]
        ok = ts <= tt[-1] + 1e-9
        gt = np.stack([np.interp(ts, tt, gx), np.interp(ts, tt, gy)], axis=-1)
        e = np.linalg.norm(pred_xy[p, 1:] - gt, axis=-1)
        errs.append(e[: int(np.argmin(ok)) if not ok.all() else ok.size])
    out = {}
    for h in HORIZONS:
        k = int(round(h / dt))
        rows = [e for e in errs if e.size >= k]
        out[h] = (len(rows), float(np.mean([e[:k].mean() for e in rows])), float(np.mean([e[k - 1] for e in rows])))
    return out


def time_loop_vs_jit(settings, inputs, targets, norm, key, loop_steps):
    """Seconds per training step: jitted lax.scan step vs eager Python loop over time steps (same batch)."""
    model = lstm.LSTM(settings.hidden_size, key=key)
    opt = lstm.make_optimizer(settings)
    state = opt.init(eqx.filter(model, eqx.is_array))
    fast = lstm.make_train_step(opt, settings.batch_size)
    slow = make_train_step_loop(opt, settings.batch_size)
    ti, to, n = jnp.asarray(inputs), jnp.asarray(targets), jnp.int32(inputs.shape[0])
    m, s, loss = fast(model, state, norm, ti, to, n, key)
    loss.block_until_ready()
    n_fast = 20
    t0 = time.perf_counter()
    for i in range(n_fast):
        m, s, loss = fast(m, s, norm, ti, to, n, jax.random.fold_in(key, i))
    loss.block_until_ready()
    t_fast = (time.perf_counter() - t0) / n_fast
    m, s = model, state
    slow(m, s, norm, ti, to, n, key)[2].block_until_ready()  # first eager call compiles each primitive once
    t0 = time.perf_counter()
    for i in range(loop_steps):
        m, s, loss = slow(m, s, norm, ti, to, n, jax.random.fold_in(key, i))
    loss.block_until_ready()
    t_slow = (time.perf_counter() - t0) / loop_steps
    return t_fast, t_slow


def batched_vs_sequential(train_all, settings, sizes, draws, key):
    """Wall time of ``draws`` trainings per N one after another (``lstm.train``) vs together (``lstm.train_many``).

    Draw d uses ``fold_in(key, d)``; prints both wall times, the ratio and how far the two results are apart.
    """
    for n in sizes:
        keys = [jax.random.fold_in(key, d) for d in range(draws)]
        sets = [train_all] * draws
        t0 = time.perf_counter()
        alone = [lstm.train(t, settings, key=k, tracks=n, progress=False) for t, k in zip(sets, keys, strict=True)]
        t_seq = time.perf_counter() - t0
        load_seq = os.getloadavg()[0]
        t0 = time.perf_counter()
        together = lstm.train_many(sets, settings, keys=keys, tracks=n, progress=False)
        t_bat = time.perf_counter() - t0
        steps = [m.info["steps"] for m in alone]
        same = sum(a.info["best_step"] == b.info["best_step"] and a.info["steps"] == b.info["steps"]
                   for a, b in zip(alone, together, strict=True))
        diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
                   for a, b in zip(alone, together, strict=True)
                   for x, y in zip(jax.tree.leaves(eqx.filter(a.model, eqx.is_array)),
                                   jax.tree.leaves(eqx.filter(b.model, eqx.is_array)), strict=True))
        print(
            f"\n== {draws} draws of N = {n} ({[m.info['train_windows'] for m in alone]} training windows; steps run"
            f" {steps}, budget {settings.max_steps}): one at a time {t_seq:.1f} s (load {load_seq:.2f}),"
            f" together (vmap over {draws} models) {t_bat:.1f} s (load {os.getloadavg()[0]:.2f}):"
            f" ratio sequential / batched {t_seq / t_bat:.2f}x; same steps and best step in {same}/{draws},"
            f" largest weight difference {diff:.2g}"
        )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--loop-steps", type=int, default=3)
    ap.add_argument("--model", default="lstm-atc-paper",
                    help="model TOML with an [lstm] table (default lstm-atc-paper)")
    ap.add_argument("--max-steps", type=int, default=None, help="override the step budget")
    ap.add_argument("--window-stride", type=int, default=None, help="override the window stride")
    ap.add_argument("--save-dir", default=None, help="also save each trained model here")
    ap.add_argument("--batch-draws", type=int, default=0,
                    help="also time this many draws per size trained one at a time vs together (vmap), e.g. 5")
    ap.add_argument("--batch-only", action="store_true", help="only the --batch-draws comparison")
    args = ap.parse_args(argv)

    from bayes_cliff import config
    from bayes_cliff.data.readers import read

    data = shared_data_dir() / "atc"
    if not data.is_dir():
        print(f"real data not found at {data}", file=sys.stderr)
        return 1
    settings = config.table(config.load(args.model), "lstm", source=str(args.model))
    for name in ("max_steps", "window_stride"):
        if getattr(args, name) is not None:
            settings = dataclasses.replace(settings, **{name: getattr(args, name)})
    o, n_steps, dt = settings.observe, settings.horizon_steps, settings.dt
    print(f"cpu cores {os.cpu_count()}, load average {os.getloadavg()[0]:.2f} (machine shared: timings under load)")
    print(f"settings: {settings}")

    t0 = time.perf_counter()
    train_all = read(str(data / "atc-1024-*_train.csv"), "atc-1hz")
    test = read(str(data / "atc-1024-*_test.csv"), "atc-1hz").min_duration(60.0)
    cand = lstm.training_candidates(train_all, settings)
    print(
        f"read in {time.perf_counter() - t0:.1f} s: {len(train_all)} train tracks, {len(cand)} with {o} points +"
        f" {settings.horizon:g} s; {len(test)} test tracks >= 60 s"
    )
    values, lengths = test.padded(columns=("t", "x", "y", "speed", "heading"))
    test_tracks = lstm.tracks_of(test)

    t, xy = cvm(values, lengths, o, n_steps, dt)
    moving = np.isin(test.person_ids, test.moving().person_ids)  # the reference's standing-person filter
    rows, rows_moving = {}, {}

    def score(name, t, xy):
        rows[name] = ade_fde(t, xy, values, lengths, dt)
        rows_moving[name] = ade_fde(t[moving], xy[moving], values[moving], lengths[moving], dt)

    score("cvm", t, xy)
    key = jax.random.key(args.seed)
    if args.batch_draws > 0:
        batched_vs_sequential(train_all, settings, args.sizes, args.batch_draws, key)
        if args.batch_only:
            return 0
    for n in args.sizes:
        t0 = time.perf_counter()
        trained = lstm.train(train_all, settings, key=key, tracks=n, progress=False)
        wall = time.perf_counter() - t0
        info = trained.info
        print(
            f"\n== {n} tracks ({info['train_tracks']} train / {info['val_tracks']} validation):"
            f" {info['windows']} windows of {o} + {n_steps} steps ({info['train_windows']} train /"
            f" {info['val_windows']} validation)"
        )
        print(
            f"train: {info['steps']} of at most {settings.max_steps} steps of batch {settings.batch_size}, ended by the"
            f" {info['stop_reason']} (best at step {info['best_step']}, validation loss {info['best_val_loss']:.4g};"
            f" learning-rate cuts at {info['lr_cuts']}); {wall:.1f} s wall incl. windows and compilation:"
            f" {info['steps'] / wall:.1f} steps/s; load average now {os.getloadavg()[0]:.2f}"
            + ("  [OVER the 5-minute target]" if wall > 300 else "")
        )
        print(
            "validation history (step: mean train loss / val loss / lr):",
            " ".join(f"{h[0]}:{h[1]:.3g}/{h[2]:.3g}/{h[4]:.2g}" for h in info["history"]),
        )
        if args.save_dir:
            lstm.save(trained, Path(args.save_dir) / f"lstm-atc-{n}-seed{args.seed}.npz")
        lstm.predict_tracks(trained, test_tracks, n_steps=n_steps)  # compile
        t0 = time.perf_counter()
        pt, pxy = lstm.predict_tracks(trained, test_tracks, n_steps=n_steps)
        print(
            f"inference: {len(test_tracks)} test tracks x {n_steps} steps in"
            f" {1000 * (time.perf_counter() - t0):.1f} ms after compilation"
        )
        score(f"lstm-{n}", pt, pxy)

    if args.loop_steps > 0:
        inputs, targets, _ = lstm.windows(lstm.tracks_of(cand), observe=o, n_steps=n_steps, dt=dt)
        fast, slow = time_loop_vs_jit(settings, inputs, targets, trained.norm, key, args.loop_steps)
        print(
            f"\ntrain step (batch {settings.batch_size}, {o} + {n_steps} time steps, hidden {settings.hidden_size}):"
            f" jit + lax.scan {1000 * fast:.1f} ms, eager Python loop over time steps {1000 * slow:.0f} ms:"
            f" ratio {slow / fast:.0f}x"
        )

    for title, table in (("all", rows), (f"moving (the reference's filter, {int(moving.sum())} of them)", rows_moving)):
        print(f"\nADE / FDE [m] on ATC _test tracks >= 60 s, {title}; observe 3 points at 1 Hz, dt 1 s:")
        print("| method | " + " | ".join(f"{h} s" for h in HORIZONS) + " |")
        print("| --- |" + " --- |" * len(HORIZONS))
        for name, res in table.items():
            cells = [f"{res[h][1]:.2f} / {res[h][2]:.2f}" for h in HORIZONS]
            print(f"| {name} | " + " | ".join(cells) + " |")
        print("| people with a value | " + " | ".join(str(table["cvm"][h][0]) for h in HORIZONS) + " |")
    return 0 if all(math.isfinite(v[1]) for r in rows.values() for v in r.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
