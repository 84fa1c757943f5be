"""KL divergence between CLiFF maps built from nested training sets (the paper's Fig. 5).

For the pairs (1000, 100), (200, 100), (600, 500), (1000, 900) and every repetition, the smaller training set is
a prefix of the larger one (nested draws), and KL(p || q) per cell is estimated by Monte Carlo with exact
semi-wrapped densities (:func:`bayes_cliff.maps.kl.kl_divergence`; p = the map from more data). Heatmaps (first draw,
one colour scale for all panels) over the ATC background, and the mean KL over shared cells per pair with its
spread over draws.

    python -m analysis.map_kl [--quick] [--out paper/build]
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd

from analysis import common
from analysis.runner import Context, StageResult

TITLE = "How much a map changes with more data: KL divergence between maps"


def kl_pair(ctx: Context, n_p: int, n_q: int, repetition: int):
    """Per-cell KL dataset of map(n_p) vs map(n_q) of one repetition (nested draws), cached."""
    from bayes_cliff.maps.kl import kl_divergence

    s = ctx.settings
    settings = {"what": "kl", "p": common.map_settings(ctx, n_p, repetition),
                "q": common.map_settings(ctx, n_q, repetition), "n_samples": s.kl_samples}

    def compute():
        p, q = common.fit_map(ctx, n_p, repetition), common.fit_map(ctx, n_q, repetition)
        return kl_divergence(p, q, key=common.key(s.seed, "kl", repetition, n_p, n_q), n_samples=s.kl_samples)

    return ctx.cache.get(f"kl-{n_p}-vs-{n_q}-r{repetition}", settings, compute, kind="dataset")


def per_draw(ds, n_p: int, n_q: int, repetition: int) -> dict:
    both = ds["coverage"].values == "both"
    return {
        "pair": f"{n_p} vs {n_q}", "n_p": n_p, "n_q": n_q, "repetition": repetition,
        "kl_pq": float(np.nanmean(ds["kl_pq"].values[both])) if both.any() else np.nan,
        "kl_qp": float(np.nanmean(ds["kl_qp"].values[both])) if both.any() else np.nan,
        "kl_sym": float(np.nanmean(ds["kl_sym"].values[both])) if both.any() else np.nan,
        "kl_pq_median": float(np.nanmedian(ds["kl_pq"].values[both])) if both.any() else np.nan,
        "cells_both": int(both.sum()),
        "cells_p_only": int((ds["coverage"].values == "p_only").sum()),
        "cells_q_only": int((ds["coverage"].values == "q_only").sum()),
    }


def summarise(draws: pd.DataFrame) -> pd.DataFrame:
    cols = ["kl_pq", "kl_qp", "kl_sym", "kl_pq_median", "cells_both", "cells_p_only", "cells_q_only"]
    out = common.mean_std(draws, ["n_p", "n_q"], cols)
    out.insert(0, "pair", [f"{p} vs {q}" for p, q in zip(out["n_p"], out["n_q"], strict=True)])
    order = {pair: i for i, pair in enumerate(dict.fromkeys(draws["pair"]))}
    return out.sort_values("pair", key=lambda c: c.map(order)).reset_index(drop=True)


def pretty(summary: pd.DataFrame) -> pd.DataFrame:
    return pd.DataFrame({
        "pair (N_p vs N_q)": summary["pair"],
        "mean KL(p||q) [nats]": [common.pm(m, s, 3) for m, s in zip(summary["kl_pq"], summary["kl_pq_std"],
                                                                     strict=True)],
        "mean KL(q||p) [nats]": [common.pm(m, s, 3) for m, s in zip(summary["kl_qp"], summary["kl_qp_std"],
                                                                     strict=True)],
        "median KL(p||q)": summary["kl_pq_median"].round(3),
        "shared cells": summary["cells_both"].round(0).astype(int),
        "cells only in p": summary["cells_p_only"].round(0).astype(int),
        "cells only in q": summary["cells_q_only"].round(0).astype(int),
        "draws": summary["repetitions"],
    })


def figure(datasets: list[tuple[int, int, object]], ctx: Context) -> str:
    from bayes_cliff.plot.kl import heatmap

    plt = common.style()
    background = ctx.data.background
    vals = np.concatenate([ds["kl_pq"].values[ds["coverage"].values == "both"] for _, _, ds in datasets])
    vmax = float(np.nanpercentile(vals, 90)) if vals.size else 1.0  # KL is heavy-tailed: clip the top decile
    n = len(datasets)
    cols = 2 if n > 1 else 1
    rows = int(np.ceil(n / cols))
    ex = background.extent if background is not None else ctx.data.train.extent()
    aspect = (ex[3] - ex[2]) / (ex[1] - ex[0])
    fig, axes = plt.subplots(rows, cols, figsize=(8.8 * cols, (7.5 * aspect + 0.9) * rows + 0.4), squeeze=False)
    for ax, (n_p, n_q, ds) in zip(axes.ravel(), datasets, strict=False):
        both = ds["coverage"].values == "both"
        mean = float(np.nanmean(ds["kl_pq"].values[both])) if both.any() else np.nan
        heatmap(ds, "kl_pq", background=background, ax=ax, vmax=vmax,
                title=f"{n_p} vs {n_q} tracks: mean {mean:.3f} nats")
        ax.grid(False)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    fig.suptitle("KL(map from more data || map from fewer) per cell (colour clipped at the 90th percentile); "
                 "hatched: cells only one map covers", fontsize=11)
    fig.tight_layout()
    return common.save_figure(fig, ctx, "map_kl")


def bar_figure(draws: pd.DataFrame, ctx: Context) -> str:
    plt = common.style()
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    pairs = list(dict.fromkeys(draws["pair"]))
    for i, pair in enumerate(pairs):
        v = draws.loc[draws["pair"] == pair, "kl_pq"].to_numpy()
        ax.bar(i, v.mean(), color=common.COLORS["cliff"], alpha=0.75, width=0.6)
        ax.scatter(np.full(v.size, i) + np.linspace(-0.12, 0.12, v.size), v, color="k", s=12, zorder=3)
    ax.set_xticks(range(len(pairs)), pairs)
    ax.set_ylabel("mean KL(p||q) over shared cells [nats]")
    ax.set_title("KL between maps, per draw (dots) and mean (bars)")
    ax.grid(axis="x", visible=False)
    fig.tight_layout()
    return common.save_figure(fig, ctx, "map_kl_means")


def claims(summary: pd.DataFrame) -> list[dict]:
    out = []
    by = {(int(p), int(q)): v for p, q, v in zip(summary["n_p"], summary["n_q"], summary["kl_pq"], strict=True)}
    steps = sorted(((p, q), v) for (p, q), v in by.items() if p - q == min(pp - qq for pp, qq in by))
    if len(steps) >= 2:
        vals = [v for _, v in steps]
        shrinks = all(a > b for a, b in zip(vals, vals[1:], strict=False))
        out.append({"claim": "KL between maps from N and N + ΔN tracks shrinks as N grows",
                    "paper": "yes (200 vs 100 > 1000 vs 900, heatmaps)",
                    "this_run": ", ".join(f"{p} vs {q}: {v:.3f}" for (p, q), v in steps) + " nats",
                    "holds": bool(shrinks)})
    wide = [((p, q), v) for (p, q), v in by.items() if q == min(qq for _, qq in by) and p == max(pp for pp, _ in by)]
    if wide and len(by) > 1:
        (p, q), v = wide[0]
        others = [vv for k, vv in by.items() if k != (p, q)]
        out.append({"claim": f"the {p} vs {q} pair differs most",
                    "paper": "largest changes (boundary regions)",
                    "this_run": f"{v:.3f} nats vs at most {max(others):.3f} for the other pairs",
                    "holds": bool(v >= max(others))})
    return out


def run(ctx: Context) -> StageResult:
    s = ctx.settings
    jobs = [(p, q, r) for r in range(s.repetitions) for p, q in s.kl_pairs]
    rows, first = [], []
    for p, q, r in common.progress(jobs, ctx, desc="map KL (pair, draw)"):
        ds = kl_pair(ctx, p, q, r)
        rows.append(per_draw(ds, p, q, r))
        if r == 0:
            first.append((p, q, ds))
    draws = pd.DataFrame(rows)
    summary = summarise(draws)
    figs = [(figure(first, ctx), "Per-cell KL divergence between maps built from nested training sets (first "
                                 "draw; one colour scale for all panels)"),
            (bar_figure(draws, ctx), "Mean KL over the cells both maps cover, per draw and pair")]
    text = (f"Maps: EM, {s.resolution:g} m grid, from nested draws (the smaller training set is a prefix of the "
            f"larger one's permutation), {s.repetitions} draws per pair; KL by Monte Carlo with {s.kl_samples} "
            "draws per cell and exact semi-wrapped densities, p = the map from more data. Cells that only one map "
            "covers have no KL (hatched in the heatmaps, counted in the table).")
    return StageResult(name="map_kl", title=TITLE, text=text,
                       tables={"map_kl": pretty(summary), "map_kl_summary": summary, "map_kl_draws": draws},
                       figures=figs, claims=claims(summary), numbers={"summary": summary.to_dict(orient="records")},
                       inline=("map_kl",))


def main(argv: list[str] | None = None) -> int:
    common.script_main(run, __doc__.splitlines()[0], argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
