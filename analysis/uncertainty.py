"""Uncertainty of the Bayesian map, and whether it makes predictions better calibrated when data are scarce.

For each N in ``uncertainty_sizes`` (default 100 = scarce and 1000 = plenty) and a few nested draws:

1. *Posterior map.* A per-cell Laplace approximation at the EM map (full-rank normal per cell in an
   unconstrained parametrisation, :func:`bayes_cliff.maps.laplace.fit_laplace`; mean-field SVI was 7-18x too
   narrow in heading against NUTS), ``svi_draws`` posterior draws. ArviZ summary (``az.summary`` on
   :func:`bayes_cliff.maps.posterior.posterior_datatree`, headings centred so that the summary is the circular one)
   of the busiest cells, plus circular mean / circular std of every cell's headings.
2. *NUTS* on a handful of cells (chains started at the EM map, draws relabelled to its components): R-hat,
   bulk and tail ESS, and the posterior sd NUTS gives next to the posterior map's.
3. *Posterior predictive check of velocities.* Held-out velocities (the test tracks) in the cells of the map:
   mean log predictive density, and the share inside the 50% / 90% highest-density region (HDR) of the cell's
   predictive distribution, for the point map (EM) and the posterior predictive (mixture over draws).
4. *Calibration of predictions.* Rollouts on the test tracks with the EM map, the posterior-mean map, and
   posterior-predictive rollouts (each sample with its own map draw): the probabilistic scores of
   ``bayes_cliff.evaluation`` (KDE NLL, energy score) and the coverage of the true position by the sample cloud
   (share of true positions inside the x% HDR of a leave-one-out KDE of the samples, and inside the radius
   around the sample mean that holds x% of the samples), x = 10..90%.

The numerics (levels, coverage, calibration error, predictive density of velocities) are
:mod:`bayes_cliff.evaluation.calibration`; this stage runs them and reports.

    python -m analysis.uncertainty [--quick] [--out paper/build]
"""

from __future__ import annotations

import dataclasses
import sys
import textwrap

import numpy as np
import pandas as pd

from analysis import common
from analysis.runner import Context, StageResult
from bayes_cliff.angles import wrap_positive
from bayes_cliff.evaluation import calibration

TITLE = "Uncertainty: the Bayesian map, its diagnostics, and calibrated predictions"
LEVELS = calibration.LEVELS
METHOD_LABELS = {"em": "EM point map", "svi_mean": "posterior mean (Laplace)",
                 "svi_pp": "posterior predictive (Laplace)"}
METHOD_COLORS = {"em": "#1f6fb4", "svi_mean": "#9ecae1", "svi_pp": "#6a3d9a"}


# ---------------------------------------------------------------------------------------------------------------
# cells and the posterior map


def cells_for(ctx: Context, n: int, repetition: int, cmap):
    """The gathered cells of the draw (``bayes_cliff.maps.fit.cells_of``), in the order of the map's locations (EM
    drops a cell now and then; SVI and NUTS need one cell per location)."""
    from bayes_cliff.maps.fit import cells_of

    s = ctx.settings
    cells = cells_of(common.training_set(ctx, n, repetition), s.grid_settings())
    step = max(s.resolution / 2, 1e-6)
    index = {tuple(k): i for i, k in enumerate(np.round(np.asarray(cells.centres) / step).astype(np.int64))}
    take = [index.get(tuple(k), -1) for k in np.round(np.asarray(cmap.centres, np.float64) / step).astype(np.int64)]
    take = np.asarray(take)
    if (take < 0).any():
        raise RuntimeError(f"{int((take < 0).sum())} map location(s) have no gathered cell (grid settings differ "
                           "between the cached map and bayes_cliff.maps.fit.cells_of)")
    return cells.take(take)


def laplace_settings(ctx: Context, n: int, repetition: int) -> dict:
    """The cache key of the Laplace posterior map of (n, r): the map's, the draws, and every default of
    :func:`~bayes_cliff.maps.laplace.fit_laplace` (so a changed default, e.g. ``empty_slots``, is a new map)."""
    import inspect

    from bayes_cliff.maps.laplace import fit_laplace

    defaults = {k: p.default for k, p in inspect.signature(fit_laplace).parameters.items()
                if p.default is not inspect.Parameter.empty and k not in ("priors", "key", "progress", "num_draws")}
    return common.map_settings(ctx, n, repetition, engine="laplace", draws=ctx.settings.svi_draws, laplace=defaults)


def posterior_map(ctx: Context, n: int, repetition: int):
    """Laplace posterior map (draw axis) of the nested draw (n, r), at its EM map; cached."""
    from bayes_cliff.maps.laplace import fit_laplace

    s = ctx.settings
    settings = laplace_settings(ctx, n, repetition)

    def compute():
        init = common.fit_map(ctx, n, repetition)
        cells = cells_for(ctx, n, repetition, init)
        return fit_laplace(cells, init, s.priors(), common.key(s.seed, "laplace", repetition, n),
                           num_draws=s.svi_draws, progress=ctx.progress)

    return ctx.cache.get(f"map-svi-N{n}-r{repetition}", settings, compute, kind="map")


def circular_summary(post) -> pd.DataFrame:
    """Per (cell, component): circular mean [rad, 0..2π) and circular std [rad] of θ over draws, ρ mean/sd, weight;
    fitted components only (prior-only slots are prior draws, not components: ``CliffMap.fitted``)."""
    post = post.fitted()
    theta = np.asarray(post.means[..., 0], np.float64)  # (D, L, K)
    c, s_ = np.cos(theta).mean(0), np.sin(theta).mean(0)
    r = np.clip(np.hypot(c, s_), 1e-12, 1.0)
    rho = np.asarray(post.means[..., 1], np.float64)
    w = np.asarray(post.weights, np.float64)
    active = np.asarray(post.mask[0])
    cell, comp = np.nonzero(active)
    centres = np.asarray(post.centres, np.float64)
    return pd.DataFrame({
        "cell": cell, "component": comp, "x": centres[cell, 0], "y": centres[cell, 1],
        "count": np.asarray(post.counts)[cell],
        "weight_mean": w.mean(0)[cell, comp], "weight_sd": w.std(0, ddof=1)[cell, comp],
        "theta_circ_mean": wrap_positive(np.arctan2(s_, c))[cell, comp],
        "theta_circ_sd": np.sqrt(-2 * np.log(r))[cell, comp],
        "rho_mean": rho.mean(0)[cell, comp], "rho_sd": rho.std(0, ddof=1)[cell, comp],
    })


def arviz_summary(post, cells: np.ndarray) -> pd.DataFrame:
    """``az.summary`` of the posterior map on the given cells (headings centred, i.e. circular)."""
    import arviz as az

    from bayes_cliff.maps.posterior import posterior_datatree

    dt = posterior_datatree(post.fitted())
    sub = dt["posterior"].to_dataset().isel(cell=np.asarray(cells))
    table = az.summary(sub, var_names=["weight", "theta", "rho"])
    table = pd.DataFrame(table)
    return table.reset_index().rename(columns={"index": "parameter"})


# ---------------------------------------------------------------------------------------------------------------
# NUTS


def pick_nuts_cells(cmap, k: int) -> np.ndarray:
    """``k`` cells spread over the count distribution (quantiles 0.25..0.6), each with >= 2 active components if
    possible: informative, and cheap enough for NUTS."""
    counts = np.asarray(cmap.counts)
    n_active = np.asarray(cmap.mask).sum(-1)
    order = np.argsort(counts, kind="stable")
    qs = np.linspace(0.25, 0.6, k)
    chosen: list[int] = []
    for q in qs:
        start = int(q * (len(order) - 1))
        for j in list(range(start, len(order))) + list(range(start - 1, -1, -1)):
            c = int(order[j])
            if c not in chosen and (n_active[c] >= 2 or j == len(order) - 1):
                chosen.append(c)
                break
    return np.asarray(sorted(chosen[:k]))


def numeric_frame(columns, text: tuple[str, ...] = ()) -> pd.DataFrame:
    """A frame from a JSON-cached table: every column but ``text`` numeric (the cache writes NaN as ``"nan"``, e.g.
    NUTS's R-hat of a slot the map leaves empty), so that a rerun from the cache aggregates like the first run."""
    frame = pd.DataFrame(columns)
    for c in frame.columns:
        if c not in text:
            frame[c] = pd.to_numeric(frame[c], errors="coerce")
    return frame


def nuts_diagnostics(ctx: Context, n: int, repetition: int, post) -> tuple[pd.DataFrame, pd.DataFrame]:
    """R-hat / ESS of NUTS on a handful of cells, and NUTS vs the posterior map's sd of the component means; cached.
    NUTS samples the posterior the (Laplace) map approximates: each cell's likelihood to the power s = n_eff / n,
    its evidence counted by people (``laplace.effective_counts`` with ``laplace.PER_PERSON``)."""
    from bayes_cliff.maps import nuts

    s = ctx.settings
    from bayes_cliff.maps.laplace import PER_PERSON, effective_counts

    settings = {**common.map_settings(ctx, n, repetition), "what": "nuts", "cells": s.nuts_cells,
                "warmup": s.nuts_warmup, "samples": s.nuts_samples, "chains": s.nuts_chains,
                "per_person": PER_PERSON}

    def compute():
        import arviz as az

        init = common.fit_map(ctx, n, repetition)
        cells = cells_for(ctx, n, repetition, init)
        idx = pick_nuts_cells(init, s.nuts_cells)
        priors = dataclasses.replace(s.priors(), n_components=int(init.n_components))  # the map's K slots
        dt = nuts.fit_nuts(cells, idx, priors, common.key(s.seed, "nuts", repetition, n),
                           num_warmup=s.nuts_warmup, num_samples=s.nuts_samples, num_chains=s.nuts_chains,
                           init=init, scale=effective_counts(cells, PER_PERSON)[1][idx])
        table = pd.DataFrame(az.summary(dt, var_names=["weights", "mu_theta", "mu_rho"]))
        table = table.reset_index().rename(columns={"index": "parameter"})
        post_ds = dt["posterior"].to_dataset()
        rows = []
        for ci, cell in enumerate(idx):
            for k in range(post_ds.sizes["component"]):
                if not bool(np.asarray(init.mask)[cell, k]):
                    continue
                th = post_ds["mu_theta"].transpose("chain", "draw", "cell", "component").values[:, :, ci, k].ravel()
                rho = post_ds["mu_rho"].transpose("chain", "draw", "cell", "component").values[:, :, ci, k].ravel()
                rows.append({"cell": int(cell), "component": k, "count": int(np.asarray(init.counts)[cell]),
                             "nuts_theta_sd": float(np.std(th, ddof=1)), "nuts_rho_sd": float(np.std(rho, ddof=1)),
                             "nuts_rho_mean": float(rho.mean())})
        return {"summary": table.to_dict(orient="list"), "compare": rows}

    res = ctx.cache.get(f"nuts-N{n}-r{repetition}", settings, compute, kind="json")
    summary = numeric_frame(res["summary"], text=("parameter",))
    compare = numeric_frame(res["compare"])
    if len(compare):
        circ = circular_summary(post).set_index(["cell", "component"])
        key = list(zip(compare["cell"], compare["component"], strict=True))
        compare["svi_theta_sd"] = [float(circ["theta_circ_sd"].get(k, np.nan)) for k in key]
        compare["svi_rho_sd"] = [float(circ["rho_sd"].get(k, np.nan)) for k in key]
    return summary.assign(n_train=n, repetition=repetition), compare.assign(n_train=n, repetition=repetition)


# ---------------------------------------------------------------------------------------------------------------
# posterior predictive check of velocities


def velocity_ppc(ctx: Context, cmap, label: str, key, n_ref: int = 256) -> tuple[dict, pd.DataFrame]:
    """Held-out velocities (test tracks) under the map's predictive: log density, HDR coverage at LEVELS."""
    s = ctx.settings
    o = ctx.data.test.observations()
    moving = o["speed"] >= 0.05
    x, y = o["x"][moving], o["y"][moving]
    values = np.c_[wrap_positive(o["heading"][moving]), o["speed"][moving]]
    cell = calibration.nearest_cell(cmap, x, y, s.radius)
    inside = cell >= 0
    cell, values = cell[inside], values[inside]
    logp, u = calibration.velocity_levels(cmap, cell, values, key, n_ref)
    cov = calibration.coverage(u, LEVELS)
    covers = {f"cover_{int(a * 100)}": float(c) for a, c in zip(LEVELS, cov, strict=True)}
    row = {"method": label, "heldout_loglik": float(np.mean(logp)), "n_obs": int(len(logp)),
           "covered_share": float(inside.mean()), **covers, "calibration_error": calibration.calibration_error(cov,
                                                                                                             LEVELS)}
    curve = pd.DataFrame({"level": LEVELS, "coverage": cov, "method": label})
    return row, curve


# ---------------------------------------------------------------------------------------------------------------
# calibration of predicted positions


def calibration_rows(levels: pd.DataFrame, label: str) -> tuple[dict, pd.DataFrame]:
    out = {"method": label, "pairs": int(len(levels))}
    curves = []
    for kind in ("hdr", "radius"):
        u = levels[f"{kind}_u"].to_numpy()
        cov = calibration.coverage(u, LEVELS)
        out[f"{kind}_cover_50"] = float(cov[LEVELS == 0.5][0])
        out[f"{kind}_cover_90"] = float(cov[LEVELS == 0.9][0])
        out[f"{kind}_calibration_error"] = calibration.calibration_error(cov, LEVELS)
        curves.append(pd.DataFrame({"level": LEVELS, "coverage": cov, "kind": kind, "method": label}))
    return out, pd.concat(curves, ignore_index=True)


def prediction_calibration(ctx: Context, n: int, repetition: int, em, post) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Scores and coverage of EM, SVI-mean and posterior-predictive rollouts on the test tracks; cached."""
    s = ctx.settings
    settings = {**common.eval_settings(ctx, what="calibration"), "em": common.map_settings(ctx, n, repetition),
                "svi": laplace_settings(ctx, n, repetition),
                "samples": s.calibration_samples}

    def compute():
        rows, curves = [], []
        maps = {"em": em, "svi_mean": post.posterior_mean(), "svi_pp": post}
        for label, cmap in maps.items():
            pred = common.predict_cliff(ctx, cmap, repetition, n, samples=s.calibration_samples)
            table = common.evaluate(pred, ctx)
            h = table[table["n_people"] > 0]
            score = {"nll_mean": float(h["nll"].mean()), "energy_mean": float(h["energy"].mean()),
                     "ade_at_h": float(common.at_horizon(table, s.horizon)["ade_mean"].mean()),
                     "nll_at_h": float(common.at_horizon(table, s.horizon)["nll"].mean())}
            row, curve = calibration_rows(calibration.coverage_levels(pred, ctx.data.test), label)
            rows.append({**row, **score})
            curves.append(curve)
        return {"rows": rows, "curves": pd.concat(curves).to_dict(orient="list")}

    res = ctx.cache.get(f"calibration-N{n}-r{repetition}", settings, compute, kind="json")
    return (pd.DataFrame(res["rows"]).assign(n_train=n, repetition=repetition),
            pd.DataFrame(res["curves"]).assign(n_train=n, repetition=repetition))


def velocity_check(ctx: Context, n: int, repetition: int, em, post) -> tuple[pd.DataFrame, pd.DataFrame]:
    s = ctx.settings
    settings = {**common.eval_settings(ctx, what="velocity-ppc"), "em": common.map_settings(ctx, n, repetition),
                "svi": laplace_settings(ctx, n, repetition)}

    def compute():
        rows, curves = [], []
        for label, cmap in (("em", em), ("svi_pp", post)):
            row, curve = velocity_ppc(ctx, cmap, label, common.key(s.seed, "ppc", repetition, n))
            rows.append(row)
            curves.append(curve)
        return {"rows": rows, "curves": pd.concat(curves).to_dict(orient="list")}

    res = ctx.cache.get(f"velocity-ppc-N{n}-r{repetition}", settings, compute, kind="json")
    return (pd.DataFrame(res["rows"]).assign(n_train=n, repetition=repetition),
            pd.DataFrame(res["curves"]).assign(n_train=n, repetition=repetition))


# ---------------------------------------------------------------------------------------------------------------
# figures


def reliability_figure(curves: pd.DataFrame, ctx: Context, name: str, title: str, methods) -> str:
    plt = common.style()
    sizes = sorted(curves["n_train"].unique())
    fig, axes = plt.subplots(1, len(sizes), figsize=(4.2 * len(sizes), 4.0), squeeze=False)
    for ax, n in zip(axes[0], sizes, strict=True):
        ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls=":", label="calibrated")
        g = curves[curves["n_train"] == n]
        for m in methods:
            gm = g[g["method"] == m].groupby("level")["coverage"].agg(["mean", "min", "max"]).reset_index()
            if not len(gm):
                continue
            ax.plot(gm["level"], gm["mean"], "o-", ms=3.5, lw=2, color=METHOD_COLORS[m], label=METHOD_LABELS[m])
            ax.fill_between(gm["level"], gm["min"], gm["max"], color=METHOD_COLORS[m], alpha=0.15, lw=0)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_aspect("equal")
        ax.set_xlabel("nominal level")
        ax.set_ylabel("empirical coverage")
        ax.set_title(f"N = {int(n)} training tracks")
    axes[0, 0].legend(loc="upper left", fontsize=8)
    fig.suptitle(textwrap.fill(title, 50 * len(sizes)), fontsize=10)
    fig.tight_layout()
    return common.save_figure(fig, ctx, name)


def uncertainty_map_figure(circs: dict[int, pd.DataFrame], ctx: Context) -> str:
    """Posterior circular sd of each cell's dominant heading, one panel per N, over the background."""
    from matplotlib.colors import LogNorm

    plt = common.style()
    bg = ctx.data.background
    sizes = sorted(circs)
    ex = bg.extent if bg is not None else ctx.data.train.extent()
    aspect = (ex[3] - ex[2]) / (ex[1] - ex[0])
    fig, axes = plt.subplots(len(sizes), 1, figsize=(8.5, 8.5 * aspect * len(sizes) + 0.8), squeeze=False)
    vals = np.concatenate([np.degrees(c["theta_circ_sd"].to_numpy()) for c in circs.values()])
    lo, hi = max(np.nanpercentile(vals, 2), 0.05), max(np.nanpercentile(vals, 98), 0.1)
    for ax, n in zip(axes[:, 0], sizes, strict=True):
        c = circs[n]
        dom = c.sort_values("weight_mean", ascending=False).drop_duplicates("cell")
        common.draw_background(ax, bg, alpha=0.5)
        sc = common.cell_squares(ax, dom["x"].to_numpy(), dom["y"].to_numpy(), np.degrees(dom["theta_circ_sd"]),
                                 ctx.settings.resolution, cmap="magma_r", norm=LogNorm(lo, hi))
        ax.set_title(f"N = {n}: posterior sd of the dominant heading (median "
                     f"{np.degrees(dom['theta_circ_sd'].median()):.1f}°)")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        fig.colorbar(sc, ax=ax, label="circular sd of μθ [deg]", shrink=0.85)
    fig.tight_layout()
    return common.save_figure(fig, ctx, "uncertainty_map")


# ---------------------------------------------------------------------------------------------------------------
# tables for the report


def pretty_calibration(cal_sum: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for _, r in cal_sum.iterrows():
        rows.append({
            "N": int(r["n_train"]), "rollouts from": METHOD_LABELS.get(r["method"], r["method"]),
            "KDE NLL [nats]": common.pm(r["nll_mean"], r["nll_mean_std"], 1),
            "energy score [m]": common.pm(r["energy_mean"], r["energy_mean_std"]),
            "ADE at H [m]": common.pm(r["ade_at_h"], r["ade_at_h_std"]),
            "50% HDR coverage": common.pm(r["hdr_cover_50"], r["hdr_cover_50_std"]),
            "90% HDR coverage": common.pm(r["hdr_cover_90"], r["hdr_cover_90_std"]),
            "HDR calibration error": common.pm(r["hdr_calibration_error"], r["hdr_calibration_error_std"], 3),
            "90% radius coverage": common.pm(r["radius_cover_90"], r["radius_cover_90_std"]),
        })
    return pd.DataFrame(rows)


def pretty_ppc(ppc_sum: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for _, r in ppc_sum.iterrows():
        rows.append({
            "N": int(r["n_train"]), "velocity distribution": METHOD_LABELS.get(r["method"], r["method"]),
            "held-out log density [nats/obs]": common.pm(r["heldout_loglik"], r["heldout_loglik_std"]),
            "50% HDR coverage": common.pm(r["cover_50"], r["cover_50_std"]),
            "90% HDR coverage": common.pm(r["cover_90"], r["cover_90_std"]),
            "calibration error": common.pm(r["calibration_error"], r["calibration_error_std"], 3),
            "covered share": f"{r['covered_share']:.2f}",
        })
    return pd.DataFrame(rows)


def verdict(cal_sum: pd.DataFrame, ppc_sum: pd.DataFrame, small: int, compare: pd.DataFrame | None = None,
            max_r_hat: float = float("nan")) -> str:
    """A few sentences that answer the question from the numbers."""
    c = cal_sum[cal_sum["n_train"] == small].set_index("method")
    v = ppc_sum[ppc_sum["n_train"] == small].set_index("method")
    if not {"em", "svi_pp"} <= set(c.index):
        return ""
    e, p = c.loc["em"], c.loc["svi_pp"]
    out = [f"**Answer (N = {small}).** Posterior-predictive rollouts cover the true position with their 90% HDR "
           f"{100 * p['hdr_cover_90']:.0f}% of the time against {100 * e['hdr_cover_90']:.0f}% for the point map "
           f"(calibration error {p['hdr_calibration_error']:.3f} vs {e['hdr_calibration_error']:.3f}; KDE NLL "
           f"{p['nll_mean']:.1f} vs {e['nll_mean']:.1f} nats; energy score {p['energy_mean']:.2f} vs "
           f"{e['energy_mean']:.2f} m; the KDE NLL is a mean over people and horizons and is dominated by the few "
           "true positions far outside the cloud, the energy score is the robust one)."]
    gain = e["hdr_calibration_error"] - p["hdr_calibration_error"]
    if p["hdr_cover_90"] < 0.75:
        out.append("Both sample clouds are far too narrow: most of the missing spread comes from the rollout "
                   "model (the observed speed is kept for the whole horizon and the heading only bends toward "
                   "the map), not from the map's parameters, so propagating the map's posterior "
                   + ("helps." if gain > 0.05 else "helps a little." if gain > 0.02 else "changes little."))
    if {"em", "svi_pp"} <= set(v.index):
        out.append(f"For the map's own velocity distributions the posterior predictive is clearly better on held-out "
                   f"velocities: log density {v.loc['svi_pp', 'heldout_loglik']:.2f} vs "
                   f"{v.loc['em', 'heldout_loglik']:.2f} nats per observation, 90% HDR coverage "
                   f"{v.loc['svi_pp', 'cover_90']:.2f} vs {v.loc['em', 'cover_90']:.2f}."
                   if v.loc["svi_pp", "heldout_loglik"] > v.loc["em", "heldout_loglik"] else
                   f"On held-out velocities the posterior predictive is not better than the point map (log density "
                   f"{v.loc['svi_pp', 'heldout_loglik']:.2f} vs {v.loc['em', 'heldout_loglik']:.2f}).")
    if compare is not None and len(compare) and "svi_theta_sd" in compare:
        ratio = float(np.nanmedian(compare["nuts_theta_sd"] / compare["svi_theta_sd"]))
        ratio = float(np.nanmedian(compare["svi_theta_sd"] / compare["nuts_theta_sd"]))
        out.append(f"In the NUTS cells the posterior map's sd of the mean headings is {ratio:.2f}x the NUTS one "
                   "(median over components; 1 = agreement)"
                   + (f" (NUTS itself has not mixed on every cell here, R-hat up to {max_r_hat:.2f}: indicative only)."
                      if max_r_hat > 1.01 else "."))
    return " ".join(out)


# ---------------------------------------------------------------------------------------------------------------
# stage


def run(ctx: Context) -> StageResult:
    s = ctx.settings
    jobs = [(n, r) for r in range(s.uncertainty_repetitions) for n in s.uncertainty_sizes]
    ppc_rows, ppc_curves, cal_rows, cal_curves, nuts_tabs, cmp_tabs, circs, az_tabs = [], [], [], [], [], [], {}, []
    for n, r in common.progress(jobs, ctx, desc="uncertainty (N, draw)"):
        em = common.fit_map(ctx, n, r)
        post = posterior_map(ctx, n, r)
        if r == 0:
            circs[n] = circular_summary(post)
            busiest = np.argsort(-np.asarray(post.counts))[:3]
            az_tabs.append(arviz_summary(post, busiest).assign(n_train=n))
            if n == min(s.uncertainty_sizes) and s.nuts_cells > 0:  # NUTS is slow: the scarce-data map only
                summ, cmp = nuts_diagnostics(ctx, n, r, post)
                nuts_tabs.append(summ)
                cmp_tabs.append(cmp)
        row, curve = velocity_check(ctx, n, r, em, post)
        ppc_rows.append(row)
        ppc_curves.append(curve)
        row, curve = prediction_calibration(ctx, n, r, em, post)
        cal_rows.append(row)
        cal_curves.append(curve)
    ppc = pd.concat(ppc_rows, ignore_index=True)
    cal = pd.concat(cal_rows, ignore_index=True)
    cal_curve = pd.concat(cal_curves, ignore_index=True)
    nuts = (pd.concat(nuts_tabs, ignore_index=True) if nuts_tabs
            else pd.DataFrame({c: pd.Series(dtype=float) for c in ("n_train", "r_hat", "ess_bulk", "ess_tail")}))
    compare = pd.concat(cmp_tabs, ignore_index=True) if cmp_tabs else pd.DataFrame()

    ppc_sum = common.mean_std(ppc, ["n_train", "method"], ["heldout_loglik", "cover_50", "cover_90",
                                                            "calibration_error", "covered_share"])
    cal_sum = common.mean_std(cal, ["n_train", "method"], ["nll_mean", "energy_mean", "ade_at_h", "hdr_cover_50",
                                                            "hdr_cover_90", "hdr_calibration_error",
                                                            "radius_cover_50", "radius_cover_90",
                                                            "radius_calibration_error"])
    figs = [
        (reliability_figure(cal_curve[cal_curve["kind"] == "hdr"], ctx, "calibration_positions",
                            "Coverage of the true position by the HDR of the samples' KDE (all steps up to "
                            f"{s.horizon:g} s; band: range over draws)", ("em", "svi_mean", "svi_pp")),
         "Calibration of predicted positions: share of true positions inside the x% highest-density region of "
         "the sample cloud, against x"),
        (reliability_figure(pd.concat(ppc_curves, ignore_index=True), ctx, "calibration_velocities",
                            "Held-out velocities inside the x% HDR of their cell's predictive distribution",
                            ("em", "svi_pp")),
         "Posterior predictive check of the map: coverage of held-out (test-track) velocities"),
        (uncertainty_map_figure(circs, ctx), "Posterior uncertainty of the map: circular sd of the dominant "
                                             "component's mean heading per cell"),
    ]
    nuts_cells = nuts.copy()
    worst = nuts_cells.groupby("n_train").agg(max_r_hat=("r_hat", "max"), min_ess_bulk=("ess_bulk", "min"),
                                              min_ess_tail=("ess_tail", "min")).reset_index()

    small = min(s.uncertainty_sizes)
    c_small = cal_sum[cal_sum["n_train"] == small].set_index("method")
    claims = []
    if {"em", "svi_pp"} <= set(c_small.index):
        e, p = c_small.loc["em"], c_small.loc["svi_pp"]
        # a real improvement: calibration error down by more than 0.02 (and more than its spread) and a lower NLL
        margin = max(0.02, float(p["hdr_calibration_error_std"] + e["hdr_calibration_error_std"]))
        better = (e["hdr_calibration_error"] - p["hdr_calibration_error"] > margin) and (p["nll_mean"] < e["nll_mean"])
        claims.append({
            "claim": f"(new) posterior-predictive rollouts are better calibrated than the point map at N = {small}",
            "paper": "not studied",
            "this_run": f"HDR calibration error {p['hdr_calibration_error']:.3f} vs {e['hdr_calibration_error']:.3f}"
                        f"; 90% coverage {p['hdr_cover_90']:.2f} vs {e['hdr_cover_90']:.2f}; KDE NLL "
                        f"{p['nll_mean']:.2f} vs {e['nll_mean']:.2f} nats",
            "holds": bool(better)})
    text = (
        f"Posterior maps by a per-cell Laplace approximation at the EM map ({s.svi_draws} draws) for N = "
        f"{', '.join(map(str, s.uncertainty_sizes))} ({s.uncertainty_repetitions} nested draw(s) each); NUTS on "
        f"{s.nuts_cells} cell(s) ({s.nuts_chains} chains x {s.nuts_samples} draws after {s.nuts_warmup} warm-up). "
        f"Calibration: {s.calibration_samples} rollouts per person; posterior-predictive sample j uses map draw "
        "j mod D. Coverage is pooled over every (person, step) with at least 5 live samples. Headings are "
        "summarised with circular statistics (ArviZ on centred angles; circular sd = sqrt(-2 ln R)). NUTS vs the "
        "posterior map: posterior sd of each component's mean heading [rad] and speed [m/s] in the NUTS cells, NUTS "
        "draws relabelled to the EM map's components; R-hat above 1.01 or a bulk ESS below ~400 means the chains "
        "have not mixed (with relabelling, the remaining cause is a multimodal posterior of a many-component cell)."
        "\n\n" + verdict(cal_sum, ppc_sum, small, compare, float(nuts["r_hat"].max()) if len(nuts) else np.nan)
    )
    return StageResult(
        name="uncertainty", title=TITLE, text=text,
        tables={"uncertainty_calibration": pretty_calibration(cal_sum), "uncertainty_ppc": pretty_ppc(ppc_sum),
                "uncertainty_prediction_calibration": cal_sum, "uncertainty_velocity_ppc": ppc_sum,
                "uncertainty_nuts_worst": worst, "uncertainty_nuts_vs_svi": compare,
                "uncertainty_nuts_summary": nuts, "uncertainty_arviz_summary": pd.concat(az_tabs, ignore_index=True),
                "uncertainty_cells": pd.concat([c.assign(n_train=n) for n, c in circs.items()], ignore_index=True)},
        figures=figs, claims=claims,
        numbers={"calibration": cal_sum.to_dict(orient="records"), "ppc": ppc_sum.to_dict(orient="records"),
                 "nuts": worst.to_dict(orient="records"), "settings": dataclasses.asdict(s)},
        inline=("uncertainty_calibration", "uncertainty_ppc", "uncertainty_nuts_worst", "uncertainty_nuts_vs_svi"),
    )


def main(argv: list[str] | None = None) -> int:
    common.script_main(run, __doc__.splitlines()[0], argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
