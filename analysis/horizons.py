"""ADE/FDE of CLiFF-LHMP against the prediction horizon (10..60 s) for N = 200, 600, 1000 training tracks (Fig. 4).

Reuses the data-efficiency sweep's cached metrics (the same maps, draws and rollouts), so after that stage it
costs nothing; run alone it computes what it needs.

    python -m analysis.horizons [--quick] [--out paper/build]
"""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd

from analysis import common
from analysis.runner import Context, StageResult

TITLE = "Error against the prediction horizon"


def collect(ctx: Context) -> pd.DataFrame:
    """CLiFF-LHMP (and CVM) metrics at the report's horizons for every (N in horizon_sizes, draw)."""
    s = ctx.settings
    jobs = [(n, r) for r in range(s.repetitions) for n in s.horizon_sizes]
    parts = [common.cliff_metrics(ctx, n, r) for n, r in common.progress(jobs, ctx, desc="horizons (N, draw)")]
    parts += [common.cvm_metrics(ctx, r).assign(n_train=0) for r in range(s.repetitions)]
    long = pd.concat(parts, ignore_index=True)
    keep = np.zeros(len(long), bool)
    for h in s.horizons:
        keep |= np.abs(long["horizon_s"].astype(float).to_numpy() - h) < 1e-6
    return long[keep]


def summarise(long: pd.DataFrame) -> pd.DataFrame:
    cols = [c for c in ("ade_mean", "fde_mean", "ade_min5", "fde_min5", "n_people") if c in long.columns]
    return common.mean_std(long, ["method", "n_train", "horizon_s"], cols)


def pretty(summary: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for (m, n), g in summary.groupby(["method", "n_train"], sort=False):
        label = common.LABELS[m] + (f", N = {int(n)}" if m != "cvm" else "")
        for metric in ("ade_mean", "fde_mean"):
            row = {"method": label, "metric": metric.split("_")[0].upper() + " [m]"}
            for _, r in g.sort_values("horizon_s").iterrows():
                row[f"{r['horizon_s']:g} s"] = common.pm(r[metric], r[f"{metric}_std"])
            rows.append(row)
    return pd.DataFrame(rows)


def figure(summary: pd.DataFrame, ctx: Context) -> str:
    plt = common.style()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharex=True)
    cliff = summary[summary["method"] == "cliff"]
    sizes = sorted(cliff["n_train"].unique())
    shades = plt.get_cmap("Blues")(np.linspace(0.45, 0.95, max(len(sizes), 1)))
    for ax, metric, label in zip(axes, ("ade_mean", "fde_mean"), ("ADE", "FDE"), strict=True):
        cvm = summary[summary["method"] == "cvm"].sort_values("horizon_s")
        if len(cvm):
            ax.plot(cvm["horizon_s"], cvm[metric], "--", color=common.COLORS["cvm"], lw=1.2, label="CVM")
        for n, colour in zip(sizes, shades, strict=True):
            g = cliff[cliff["n_train"] == n].sort_values("horizon_s")
            x, y, sd = g["horizon_s"].to_numpy(), g[metric].to_numpy(), g[f"{metric}_std"].to_numpy()
            ax.plot(x, y, "o-", color=colour, lw=2, ms=4, label=f"CLiFF-LHMP, N = {int(n)}")
            ax.fill_between(x, y - sd, y + sd, color=colour, alpha=0.2, lw=0)
        ax.set_xlabel("prediction horizon [s]")
        ax.set_ylabel(f"{label} [m]")
        ax.set_title(f"{label} against the horizon")
        ax.set_xticks(sorted(summary["horizon_s"].unique()))
        ax.set_ylim(bottom=0)
    axes[0].legend(loc="upper left")
    fig.tight_layout()
    return common.save_figure(fig, ctx, "horizons")


def sensitivity(summary: pd.DataFrame) -> pd.DataFrame:
    """Per horizon: spread of CLiFF-LHMP's ADE over N, (max - min) / min [%]."""
    cliff = summary[summary["method"] == "cliff"]
    g = cliff.groupby("horizon_s")["ade_mean"]
    return (100 * (g.max() - g.min()) / g.min()).rename("ade_spread_over_N_pct").reset_index()


def compared(ctx: Context) -> pd.DataFrame:
    """Both CLiFF-LHMP modes, the LSTM and CVM on the same people under both protocols, N = the largest of
    ``horizon_sizes``, at the report's horizons: mean ± std over draws per (protocol, method, horizon)."""
    s = ctx.settings
    n = max(s.horizon_sizes)
    long = pd.concat([common.compared_metrics(ctx, n, r) for r in range(s.repetitions)], ignore_index=True)
    keep = np.zeros(len(long), bool)
    for h in s.horizons:
        keep |= np.abs(long["horizon_s"].astype(float).to_numpy() - h) < 1e-6
    cols = ["ade_mean", "fde_mean", "n_people", "alive_share", "n_common"]
    return common.mean_std(long[keep], ["protocol", "method", "horizon_s"], cols).assign(n_train=n)


def protocol_figure(summary: pd.DataFrame, ctx: Context) -> str:
    """ADE and FDE against the horizon, one row of panels per protocol, the four methods on the same people."""
    plt = common.style()
    fig, axes = plt.subplots(2, len(common.PROTOCOLS), figsize=(10, 7), sharex=True, sharey="col")
    for j, pr in enumerate(common.PROTOCOLS):
        for i, (metric, label) in enumerate((("ade_mean", "ADE"), ("fde_mean", "FDE"))):
            ax = axes[i, j]
            for m in common.COMPARED:
                g = summary[(summary["protocol"] == pr) & (summary["method"] == m)].sort_values("horizon_s")
                ax.plot(g["horizon_s"], g[metric], "--" if m == "cvm" else "o-", color=common.COMPARED_COLORS[m],
                        lw=2, ms=4, label=common.COMPARED_LABELS[m])
            ax.set_title(f"{label}, {pr} protocol")
            ax.set_ylabel(f"{label} [m]")
            ax.set_ylim(bottom=0)
            if i == 1:
                ax.set_xlabel("prediction horizon [s]")
    axes[0, 0].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return common.save_figure(fig, ctx, "horizons_protocols")


def run(ctx: Context) -> StageResult:
    s = ctx.settings
    long = collect(ctx)
    summary = summarise(long)
    fig = figure(summary, ctx)
    spread = sensitivity(summary)
    both = compared(ctx)
    last = max(s.horizons)
    both_claims = common.protocol_claims(common.at_horizon(both, last), last, f"with N = {max(s.horizon_sizes)}")
    fig_both = protocol_figure(both, ctx)
    claims = []
    if len(spread) >= 2 and len(s.horizon_sizes) >= 2:
        first, last = spread.iloc[0], spread.iloc[-1]
        claims.append({
            "claim": "CLiFF-LHMP gets more sensitive to N as the horizon grows",
            "paper": "slightly (N = 200, 600, 1000; 10..60 s)",
            "this_run": f"ADE spread over N {first['ade_spread_over_N_pct']:.1f}% at {first['horizon_s']:g} s, "
                        f"{last['ade_spread_over_N_pct']:.1f}% at {last['horizon_s']:g} s",
            "holds": bool(last["ade_spread_over_N_pct"] > first["ade_spread_over_N_pct"]),
        })
    text = (f"CLiFF-LHMP with maps from N = {', '.join(map(str, s.horizon_sizes))} training tracks, "
            f"{s.repetitions} draws each (the same maps and rollouts as the data-efficiency sweep); horizons "
            f"{', '.join(f'{h:g}' for h in s.horizons)} s. At each horizon only the people whose track reaches it "
            "count, so the set of people shrinks with the horizon (column n_people of the summary). "
            f"Same people, both protocols (table horizons_protocols, second figure; N = {max(s.horizon_sizes)}): the "
            "reference and default CLiFF-LHMP modes, the LSTM and CVM on the people all four predict; under the "
            "paper's protocol a stopped reference rollout drops out, under the complete one it is held where it "
            "stopped. " + common.only_under_paper(both_claims))
    claims += both_claims
    return StageResult(
        name="horizons", title=TITLE, text=text,
        tables={"horizons": pretty(summary), "horizons_summary": summary, "horizons_sensitivity": spread,
                "horizons_protocols": both},
        figures=[(fig, "ADE/FDE of CLiFF-LHMP against the prediction horizon for N = "
                       f"{', '.join(map(str, s.horizon_sizes))} training tracks; shading: one std over draws; "
                       "dashed: CVM"),
                 (fig_both, "ADE/FDE against the horizon on the same people: paper protocol (left), complete "
                            "protocol (right); reference and default CLiFF-LHMP, LSTM, CVM (dashed)")],
        claims=claims,
        numbers={"sensitivity": spread.to_dict(orient="records")},
        inline=("horizons", "horizons_sensitivity", "horizons_protocols"),
    )


def main(argv: list[str] | None = None) -> int:
    common.script_main(run, __doc__.splitlines()[0], argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
