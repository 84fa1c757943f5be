"""``bayes-cliff demo``: the whole pipeline on the built-in synthetic mall scene (no download).

Simulates people walking in the mall, splits them into training and test people, fits a CLiFF map by
EM, compares it with the scene's true velocity field (held-out log-likelihood and KL per cell),
predicts the test people with CLiFF-LHMP and CVM (and a small LSTM unless ``--no-lstm``), evaluates
ADE/FDE, and writes every table and figure into ``--out``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

HELP = "run the whole pipeline on the built-in synthetic scene and write tables and figures to --out"


def add_arguments(p):
    p.add_argument("--out", default="demo", help="output folder (default: demo)")
    p.add_argument("--people", type=int, default=500, help="simulated people (default 500)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-lstm", action="store_true", help="skip training the LSTM baseline")


def _save(fig, path):
    import matplotlib.pyplot as plt

    from bayes_cliff.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=130, bbox_inches="tight", format="png")
    plt.close(fig)


def run(args) -> int:
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np

    from bayes_cliff.atomic import atomic_path
    from bayes_cliff.data import synthetic
    from bayes_cliff.errors import SettingsError
    from bayes_cliff.evaluate import metrics
    from bayes_cliff.maps import cliffmap, kl
    from bayes_cliff.maps import fit as fitting
    from bayes_cliff.plot import maps as plot
    from bayes_cliff.plot import predictions as plot_predictions
    from bayes_cliff.predict.methods import predict

    if args.people < 20:
        raise SettingsError("--people must be at least 20 (the demo splits them into training and test people)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    key = jax.random.key(args.seed)
    k_sim, k_split, k_fit, k_pred, k_cvm, k_kl, k_lstm = jax.random.split(key, 7)
    timings = {}

    def stage(name):
        timings[name] = time.perf_counter()
        print(f"[demo] {name} ...", flush=True)

    def done(name):
        timings[name] = time.perf_counter() - timings[name]

    stage("simulate")
    scene = synthetic.simulate(args.people, k_sim)
    tracks = scene.trajectories
    with atomic_path(out / "tracks.csv") as tmp:
        tracks.frame.to_csv(tmp, index=False)
    test_n = max(10, len(tracks) // 5)
    test = tracks.subset(test_n, k_split)
    train = tracks.select(np.setdiff1d(tracks.person_ids, test.person_ids))
    ax = plot.trajectories(train, background=scene.background)
    ax.set_title(f"synthetic mall: {len(train)} training tracks")
    _save(ax.figure, out / "tracks.png")
    done("simulate")

    stage("fit map (EM)")
    cmap = fitting.fit(train, resolution=1.0, engine="em", key=k_fit)
    cliffmap.write(cmap, out / "map.csv")
    cliffmap.write(cmap, out / "map.nc")
    ax = plot.map(cmap, background=scene.background)
    ax.set_title(f"CLiFF map: {cmap.n_locations} locations, {cmap.n_active_components()} components")
    _save(ax.figure, out / "map.png")
    done("fit map (EM)")

    stage("compare with the true flow field")
    truth = cliffmap.CliffMap.from_table(scene.truth, resolution=cmap.resolution, source="synthetic truth")
    div = kl.kl_divergence(truth, cmap, k_kl, n_samples=1000)
    with atomic_path(out / "kl_truth_vs_fit.nc") as tmp:
        div.to_netcdf(tmp, engine="h5netcdf")
    ax = kl.heatmap(div, "kl_pq", background=scene.background, resolution=cmap.resolution,
                    title="KL(truth ‖ fitted map) per cell [nats]")
    _save(ax.figure, out / "kl_truth_vs_fit.png")
    done("compare with the true flow field")

    stage("predict (CLiFF-LHMP, CVM)")
    settings = dict(observe=8, dt=0.4, horizon=20.0, radius=1.0, beta=1.0, samples=20)
    test = test.min_duration(10.0)
    pred = predict(cmap, test, method="cliff", key=k_pred, **settings)
    cvm = predict(None, test, method="cvm", key=k_cvm, **settings)
    pred.to_parquet(out / "pred_cliff.parquet")
    cvm.to_parquet(out / "pred_cvm.parquet")
    preds = {"cliff": pred, "cvm": cvm}
    if not args.no_lstm:
        from bayes_cliff.predict import lstm

        # a smaller LSTM than the paper's (hidden 128, 1,500 steps) so that the demo stays quick
        lstm_settings = lstm.LSTMSettings(observe=8, dt=0.4, horizon=20.0, hidden_size=64, max_steps=400)
        model = lstm.train(train, lstm_settings, key=k_lstm)
        preds["lstm"] = lstm.predict(model, test, observe=8, horizon=20.0, dt=0.4)
        preds["lstm"].to_parquet(out / "pred_lstm.parquet")
    done("predict (CLiFF-LHMP, CVM)")

    stage("evaluate")
    import pandas as pd

    horizons = [4.0, 8.0, 12.0, 16.0, 20.0]
    table = pd.concat([metrics.evaluate(p, test, horizons=horizons) for p in preds.values()], ignore_index=True)
    with atomic_path(out / "metrics.csv") as tmp:
        table.to_csv(tmp, index=False)
    fig = plot_predictions.plot_predictions(test, preds["cliff"], lstm=preds.get("lstm"), cvm=preds["cvm"],
                                            background=scene.background, n_people=4,
                                            title="synthetic mall: CLiFF-LHMP (blue)"
                                            + (", LSTM (orange)" if "lstm" in preds else "") + ", CVM (dashed)")
    _save(fig, out / "predictions.png")
    done("evaluate")

    summary = {
        "people": len(tracks),
        "train_people": len(train),
        "test_people": len(test),
        "map_locations": cmap.n_locations,
        "map_components": cmap.n_active_components(),
        "kl_truth_fit_mean": round(float(div.kl_pq.mean()), 6),
    }  # no wall-clock times in files: the same seed must give byte-identical outputs (they are printed below)
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    print("[demo] seconds per stage: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    cols = ["method", "horizon_s", "n_people", "ade_mean", "fde_mean", "ade_min5", "alive_share"]
    print(table[[c for c in cols if c in table.columns]].to_string(index=False, float_format="%.2f"))
    print(f"[demo] wrote {len(list(out.iterdir()))} files to {out}/ "
          f"(map: {cmap.n_locations} locations; mean KL(truth‖fit) {summary['kl_truth_fit_mean']:.3f} nats)")
    return 0
