"""Data efficiency: ADE/FDE at the longest horizon against the number of training tracks (the paper's Fig. 3).

For N = 100, 200, ..., 1000 training tracks (>= 60 s, ATC ``_train`` files) in R nested random draws, build the
CLiFF map (EM, 1 m grid) and train the LSTM on the same draw; evaluate CLiFF-LHMP, the LSTM and CVM on the same
test tracks (``_test`` files, >= 60 s), preset ``atc-paper``. Table: mean ± std over draws per (N, method);
figure: ADE and FDE against N, shaded one std.

    python -m analysis.data_efficiency [--quick] [--out paper/build] [--lstm-only]

``--lstm-only`` trains just the sweep's LSTMs into the cache (what ``bayes-cliff paper`` then reuses).
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd

from analysis import common
from analysis.runner import Context, StageResult

METRICS = ["ade_mean", "fde_mean", "ade_min5", "fde_min5", "n_people", "alive_share"]
TITLE = "Data efficiency: error at the longest horizon against the number of training tracks"


def lstm_batch() -> int:
    """How many LSTMs train at once: 1 on a CPU (the training step is compute-bound there, and ``vmap`` over
    models is ~20 % slower per model than one at a time: ``benchmarks/bench_lstm.py``), all the sizes of one draw
    on an accelerator (``BAYES_CLIFF_LSTM_BATCH`` overrides)."""
    import os

    import jax

    env = os.environ.get("BAYES_CLIFF_LSTM_BATCH", "").strip()
    return max(1, int(env)) if env.isdigit() else (1 if jax.default_backend() == "cpu" else 1_000)


def lstm_workers() -> int:
    """How many processes train LSTMs side by side: one per core on a CPU (a training runs its compute-bound step
    on one core: ``benchmarks/bench_lstm.py``), one on an accelerator (``BAYES_CLIFF_LSTM_WORKERS`` overrides;
    1: in this process)."""
    import os

    import jax

    env = os.environ.get("BAYES_CLIFF_LSTM_WORKERS", "").strip()
    if env.isdigit():
        return max(1, int(env))
    return (os.cpu_count() or 1) if jax.default_backend() == "cpu" else 1


def _train_in_worker(settings, out: str, data_dir: str | None, job: tuple[int, int]) -> tuple[int, int]:
    """One LSTM of the sweep trained into the cache under ``out`` by a worker process (its own context)."""
    from analysis.runner import make_context

    ctx = make_context(settings, out, data_dir=data_dir, use_cache=True, progress=False)
    common.train_lstm(ctx, *job)
    return job


def _train_in_processes(ctx: Context, todo: list[tuple[int, int]], workers: int) -> None:
    """``todo`` trained by ``workers`` spawned processes, each writing its models to the shared cache (what a
    later :func:`analysis.common.train_lstm` finds); a failed training fails the stage, as in-process."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    args = (ctx.settings, str(ctx.out), None if ctx.data_dir is None else str(ctx.data_dir))
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_train_in_worker, *args, job) for job in todo]
        for future in common.progress(as_completed(futures), ctx, desc=f"LSTMs, {workers} processes",
                                      total=len(futures)):
            future.result()
            ctx.cache._count(hit=False)


def train_lstms(ctx: Context, jobs: list[tuple[int, int]], batch: int | None = None,
                workers: int | None = None) -> None:
    """Train (into the cache) the LSTMs of ``jobs`` ((N, draw) pairs) that are not cached yet, ``batch`` at a time
    (:func:`bayes_cliff.prediction.lstm.train_many`; each model is what :func:`analysis.common.train_lstm` trains,
    under the same cache name and settings). With ``batch`` 1 this is ``common.train_lstm`` per job, spread over
    ``workers`` processes (:func:`lstm_workers`) when the run has an on-disk cache and the default data loader."""
    from bayes_cliff.prediction import lstm

    batch = batch or lstm_batch()
    s = ctx.settings
    names = {j: (f"lstm-N{j[0]}-r{j[1]}", common.lstm_settings_dict(ctx, *j)) for j in jobs}
    todo = [j for j in jobs if not ctx.cache.has(*names[j], kind="lstm")]
    workers = min(workers or lstm_workers(), len(todo))
    if batch == 1 and workers > 1 and isinstance(ctx, Context) and ctx.cache.root is not None and ctx.loader is None:
        return _train_in_processes(ctx, todo, workers)
    for i in common.progress(range(0, len(todo), batch), ctx, desc=f"LSTMs, {batch} at a time"):
        group = todo[i:i + batch]
        if len(group) == 1:
            common.train_lstm(ctx, *group[0])
            continue
        models = lstm.train_many([common.training_set(ctx, n, r) for n, r in group], s.lstm_settings(),
                                 keys=[common.key(s.seed, "lstm", r, n) for n, r in group], progress=ctx.progress)
        for job, model in zip(group, models, strict=True):
            ctx.cache.get(*names[job], lambda m=model: m, kind="lstm")


def sweep(ctx: Context) -> pd.DataFrame:
    """Long metrics table over every (N, repetition, method, horizon): columns of ``evaluate`` + n_train, repetition.

    Repetitions are the outer loop, so that an interrupted run already holds whole curves for the first draws; the
    LSTMs of one draw are trained first (:func:`train_lstms`, together on an accelerator).
    """
    s = ctx.settings
    jobs = [(n, r) for r in range(s.repetitions) for n in s.sizes]
    parts = []
    for n, r in common.progress(jobs, ctx, desc="data efficiency (N, draw)"):
        if n == s.sizes[0]:
            train_lstms(ctx, [(m, r) for m in s.sizes])
        parts.append(common.cliff_metrics(ctx, n, r))
        parts.append(common.lstm_metrics(ctx, n, r))
    for r in range(s.repetitions):
        cvm = common.cvm_metrics(ctx, r)
        parts += [cvm.assign(n_train=n) for n in s.sizes]
    return pd.concat(parts, ignore_index=True)


def summarise(long: pd.DataFrame, horizon: float) -> pd.DataFrame:
    """Mean ± std over draws per (n_train, method) at ``horizon``."""
    cols = [c for c in METRICS if c in long.columns]
    return common.mean_std(common.at_horizon(long, horizon), ["n_train", "method"], cols)


def pretty(summary: pd.DataFrame) -> pd.DataFrame:
    """One row per N: 'mean ± std' ADE and FDE per method (the table of the report)."""
    rows = []
    methods = [m for m in ("cliff", "lstm", "cvm") if m in set(summary["method"])]
    for n, g in summary.groupby("n_train", sort=True):
        row = {"N": int(n)}
        for metric in ("ade_mean", "fde_mean"):
            for m in methods:
                r = g[g["method"] == m]
                if len(r):
                    name = f"{common.LABELS[m]} {metric.split('_')[0].upper()} [m]"
                    row[name] = common.pm(float(r[metric].iloc[0]), float(r[f"{metric}_std"].iloc[0]))
        rows.append(row)
    return pd.DataFrame(rows)


def figure(summary: pd.DataFrame, ctx: Context, horizon: float) -> str:
    plt = common.style()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharex=True)
    for ax, metric, label in zip(axes, ("ade_mean", "fde_mean"), ("ADE", "FDE"), strict=True):
        for m in ("lstm", "cliff"):
            g = summary[summary["method"] == m].sort_values("n_train")
            if not len(g):
                continue
            x, y, sd = g["n_train"].to_numpy(), g[metric].to_numpy(), g[f"{metric}_std"].to_numpy()
            ax.plot(x, y, "o-", color=common.COLORS[m], label=common.LABELS[m], lw=2, ms=4)
            ax.fill_between(x, y - sd, y + sd, color=common.COLORS[m], alpha=0.22, lw=0)
        g = summary[summary["method"] == "cvm"]
        if len(g):
            ax.axhline(float(g[metric].mean()), color=common.COLORS["cvm"], ls="--", lw=1.2, label="CVM (no training)")
        ax.set_xlabel("training tracks N")
        ax.set_ylabel(f"{label} [m]")
        ax.set_title(f"{label} at {horizon:g} s")
        ax.set_xticks(sorted(summary["n_train"].unique()))
        ax.set_ylim(bottom=0)
    axes[0].legend(loc="upper right")
    fig.tight_layout()
    return common.save_figure(fig, ctx, "data_efficiency")


def growth(summary: pd.DataFrame, method: str, metric: str) -> float:
    """Relative change [%] of ``metric`` from the largest N to the smallest N."""
    g = summary[summary["method"] == method].set_index("n_train")[metric]
    if len(g) < 2:
        return float("nan")
    return 100.0 * (g.loc[g.index.min()] / g.loc[g.index.max()] - 1.0)


#: "approaches its best": the smallest N whose mean ADE is within this many per cent of the lowest over N
NEAR_BEST_PCT = 5.0


def near_best(summary: pd.DataFrame, method: str, metric: str = "ade_mean", pct: float = NEAR_BEST_PCT) -> float:
    """Smallest N whose ``metric`` is within ``pct`` % of ``method``'s lowest over N (NaN without data)."""
    g = summary[summary["method"] == method].set_index("n_train")[metric].sort_index()
    if not len(g) or not np.isfinite(g.min()):
        return float("nan")
    return float(g.index[g <= g.min() * (1 + pct / 100)][0])


def lstm_claims(summary: pd.DataFrame, horizon: float, where: str, growth_row: bool = True) -> list[dict]:
    """The paper's two LSTM rows (35 % / 27 % worse at 100 than at 1000 tracks; ~600 tracks to approach its best)
    on one summary (``where`` says which protocol and people; ``growth_row=False``: only the second)."""
    ns = sorted(summary["n_train"].unique())
    a, f = growth(summary, "lstm", "ade_mean"), growth(summary, "lstm", "fde_mean")
    n_best = near_best(summary, "lstm")
    best_at = summary[summary["method"] == "lstm"].set_index("n_train")["ade_mean"].idxmin()
    rows = [
        {"claim": f"LSTM degrades from {ns[-1]} to {ns[0]} training tracks at {horizon:g} s ({where}; "
                  "ADE growth > 10%)",
         "paper": "ADE +35%, FDE +27% (1000 -> 100)", "this_run": f"ADE {a:+.1f}%, FDE {f:+.1f}%",
         "holds": bool(a > 10)},
        {"claim": f"LSTM needs about 600 tracks to approach its best at {horizon:g} s ({where}; smallest N with ADE "
                  f"within {NEAR_BEST_PCT:g}% of its lowest, 400..800 counts as about 600)",
         "paper": "~600 tracks", "this_run": f"N = {n_best:.0f} (lowest ADE at N = {best_at})",
         "holds": bool(400 <= n_best <= 800)},
    ]
    return rows if growth_row else rows[1:]


def claims(summary: pd.DataFrame, horizon: float) -> list[dict]:
    ns = sorted(summary["n_train"].unique())
    lo, hi = ns[0], ns[-1]
    out = []
    cliff_a = growth(summary, "cliff", "ade_mean")
    for m, paper_ade, paper_fde, rule in (("cliff", 4, 1, "stable: ADE growth < 10%"),
                                          ("lstm", 35, 27, "degrades: ADE growth > 10% and > 2x CLiFF-LHMP's")):
        a, f = growth(summary, m, "ade_mean"), growth(summary, m, "fde_mean")
        holds = (a < 10) if m == "cliff" else (a > 10 and a > 2 * max(cliff_a, 0))
        out.append({"claim": f"{common.LABELS[m]}: error growth from {hi} to {lo} training tracks at {horizon:g} s "
                             f"({rule})",
                    "paper": f"ADE +{paper_ade}%, FDE +{paper_fde}% (1000 -> 100)",
                    "this_run": f"ADE {a:+.1f}%, FDE {f:+.1f}%", "holds": bool(holds)})
    piv = summary.pivot(index="n_train", columns="method", values=["ade_mean", "fde_mean"])
    if {"cliff", "lstm"} <= set(summary["method"]):
        better_ade = piv["ade_mean"]["cliff"] < piv["ade_mean"]["lstm"]
        better_fde = piv["fde_mean"]["cliff"] < piv["fde_mean"]["lstm"]
        out.append({"claim": f"CLiFF-LHMP beats the LSTM at {horizon:g} s for every N",
                    "paper": "yes, N = 100..1000",
                    "this_run": f"ADE lower at {int(better_ade.sum())}/{len(ns)} N, FDE lower at "
                                f"{int(better_fde.sum())}/{len(ns)} N",
                    "holds": bool(better_ade.all() and better_fde.all())})
        sd = summary.pivot(index="n_train", columns="method", values="ade_mean_std")
        big = sd.index > 200
        if big.any() and (summary["repetitions"] > 1).all():
            lower = sd.loc[big, "cliff"] < sd.loc[big, "lstm"]
            out.append({"claim": "std of CLiFF-LHMP's ADE below the LSTM's for N > 200",
                        "paper": "yes", "this_run": f"{int(lower.sum())}/{int(big.sum())} N",
                        "holds": bool(lower.all())})
    return out


def compared(ctx: Context, horizon: float) -> pd.DataFrame:
    """Both CLiFF-LHMP modes, the LSTM and CVM on the same people under both protocols (``common.compared_metrics``)
    at ``horizon``: mean ± std over draws per (protocol, method, N)."""
    s = ctx.settings
    jobs = [(n, r) for r in range(s.repetitions) for n in s.sizes]
    long = pd.concat([common.compared_metrics(ctx, n, r) for n, r in
                      common.progress(jobs, ctx, desc="same people, both protocols (N, draw)")], ignore_index=True)
    cols = ["ade_mean", "fde_mean", "n_people", "alive_share", "n_common"]
    return common.mean_std(common.at_horizon(long, horizon), ["protocol", "method", "n_train"], cols)


def protocol_figure(summary: pd.DataFrame, ctx: Context, horizon: float) -> str:
    """ADE at ``horizon`` against N: one panel per protocol, the four methods on the same people."""
    plt = common.style()
    fig, axes = plt.subplots(1, len(common.PROTOCOLS), figsize=(10, 3.8), sharey=True)
    for ax, pr in zip(axes, common.PROTOCOLS, strict=True):
        for m in common.COMPARED:
            g = summary[(summary["protocol"] == pr) & (summary["method"] == m)].sort_values("n_train")
            x, y, sd = g["n_train"].to_numpy(), g["ade_mean"].to_numpy(), g["ade_mean_std"].to_numpy()
            ax.plot(x, y, "--" if m == "cvm" else "o-", color=common.COMPARED_COLORS[m], lw=2, ms=4,
                    label=common.COMPARED_LABELS[m])
            ax.fill_between(x, y - sd, y + sd, color=common.COMPARED_COLORS[m], alpha=0.18, lw=0)
        ax.set_xlabel("training tracks N")
        ax.set_title(f"ADE at {horizon:g} s, {pr} protocol")
        ax.set_ylim(bottom=0)
    axes[0].set_ylabel("ADE [m]")
    axes[0].legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return common.save_figure(fig, ctx, "data_efficiency_protocols")


def run(ctx: Context) -> StageResult:
    s = ctx.settings
    long = sweep(ctx)
    summary = summarise(long, s.horizon)
    fig = figure(summary, ctx, s.horizon)
    table = pretty(summary)
    cl = claims(summary, s.horizon)
    both = compared(ctx, s.horizon)
    both_claims = common.protocol_claims(both, s.horizon, "for every N")
    cl += both_claims
    cl += lstm_claims(summary, s.horizon, "paper protocol, every method's own people", growth_row=False)
    for pr in common.PROTOCOLS:
        cl += lstm_claims(both[both["protocol"] == pr], s.horizon, f"{pr} protocol, the same people for every method")
    fig_both = protocol_figure(both, ctx, s.horizon)
    people = summary["n_people"].median() if "n_people" in summary else np.nan
    alive = summary[summary["method"] == "cliff"].set_index("n_train")["alive_share"]

    def people_of(method: str) -> float:
        return float(summary.loc[summary["method"] == method, "n_people"].mean())

    lstm_s = ctx.settings.lstm_settings()
    text = (
        f"{len(s.sizes)} training-set sizes x {s.repetitions} nested random draws; the map and the LSTM get the "
        f"same tracks. Test: {len(ctx.data.test)} tracks >= {s.min_duration:g} s, of which the protocol's filters "
        f"(standing people, too short after the observation) keep ~{people:.0f} with a value at {s.horizon:g} s; "
        f"{s.samples} CLiFF-LHMP samples per person, error = mean over a person's live samples, then over people; "
        "mean ± std over draws. CVM needs no training data: one dashed line. "
        f"A CLiFF-LHMP rollout ends where the map has no location within r_s and is scored only while alive: at "
        f"{s.horizon:g} s, {100 * alive.iloc[0]:.0f}% of the rollouts are alive with N = {alive.index[0]} and "
        f"{100 * alive.iloc[-1]:.0f}% with N = {alive.index[-1]} (the LSTM and CVM always run to the horizon), so "
        f"at {s.horizon:g} s CLiFF-LHMP's mean is over the ~{people_of('cliff'):.0f} people with a live rollout "
        f"there and the LSTM's over ~{people_of('lstm'):.0f} (the paper's protocol; compare the horizon figure). "
        f"LSTM: hidden {lstm_s.hidden_size}, Adam lr {lstm_s.learning_rate:g} ({lstm_s.lr_schedule} schedule), batch "
        f"{lstm_s.batch_size}, trained until the smoothed loss on {100 * lstm_s.val_fraction:g}% held-out training "
        f"tracks stops improving (patience {lstm_s.patience} x {lstm_s.eval_every} steps; {lstm_s.max_steps} steps is "
        "only a safety budget), the same rule for every N; how each training ended: the LSTM training section. "
        f"Same people, both protocols (table data_efficiency_protocols, second figure): the reference and default "
        f"CLiFF-LHMP modes, the LSTM and CVM restricted to the ~{both['n_common'].mean():.0f} people all four "
        f"predict, scored under the paper's protocol and the complete one (every sample counts at every step the "
        f"track reaches; a stopped rollout is held where it stopped). " + common.only_under_paper(both_claims)
    )
    return StageResult(
        name="data_efficiency", title=TITLE, text=text,
        tables={"data_efficiency": table, "data_efficiency_summary": summary, "data_efficiency_runs": long,
                "data_efficiency_protocols": both},
        figures=[(fig, f"ADE/FDE at {s.horizon:g} s of CLiFF-LHMP and the LSTM against the number of training "
                       "tracks; shading: one std over draws; dashed: CVM"),
                 (fig_both, f"ADE at {s.horizon:g} s against N, the same people for every method: paper protocol "
                            "(left) and complete protocol (right)")],
        claims=cl,
        numbers={"summary": summary.to_dict(orient="records")},
        inline=("data_efficiency", "data_efficiency_protocols"),
    )


def train_all(ctx: Context) -> StageResult:
    """Only the LSTMs of the sweep, into the cache (``--lstm-only``): what a later full run reuses."""
    import time

    s = ctx.settings
    t0 = time.perf_counter()
    jobs = [(n, r) for r in range(s.repetitions) for n in s.sizes]
    train_lstms(ctx, jobs)
    rows = []
    for n, r in jobs:
        info = common.train_lstm(ctx, n, r).info
        rows.append({"N": n, "draw": r, "steps": info["steps"], "best_step": info["best_step"],
                     "best_val_loss": round(float(info["best_val_loss"]), 4), "stop_reason": info["stop_reason"]})
    text = f"{len(jobs)} LSTMs in the cache; this call took {time.perf_counter() - t0:.0f} s"
    return StageResult(name="data_efficiency_lstms", title="LSTMs of the data-efficiency sweep", text=text,
                       tables={"data_efficiency_lstms": pd.DataFrame(rows)})


def main(argv: list[str] | None = None) -> int:
    """``--lstm-only``: train the sweep's LSTMs into the cache and print their records (no maps, no metrics)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    only = "--lstm-only" in argv
    common.script_main(train_all if only else run, __doc__.splitlines()[0],
                       [a for a in argv if a != "--lstm-only"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
