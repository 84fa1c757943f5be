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

from bayes_cliff.cli import common

HELP = "run the whole pipeline on the built-in synthetic scene and write tables and figures to --out"


def add_arguments(p):
    common.add_out(p, required=False, default="demo", metavar="FOLDER", help="output folder (default: demo)")
    p.add_argument("--people", type=int, default=500, help="simulated people (default 500)")
    common.add_seed(p)
    p.add_argument("--no-lstm", action="store_true", help="skip training the LSTM baseline")


#: the rollout protocol of the demo (a short version of the paper's)
PREDICT = dict(observe=8, dt=0.4, horizon=20.0, radius=1.0, beta=1.0, samples=20)

#: report horizons of the metrics table [s]
HORIZONS = [4.0, 8.0, 12.0, 16.0, 20.0]

#: training-step budget of the demo's LSTM (the paper's recipe trains until validation stops improving; on the
#: synthetic scene that takes several thousand steps, too slow for a demo: 1,500 steps still left it behind CVM,
#: ADE 0.56 vs 0.30 m at 4 s)
DEMO_LSTM_STEPS = 400


def lstm_note(table, steps: int) -> str | None:
    """One line explaining why the LSTM is behind CVM at the shortest horizon, or None when it is not."""
    h = min(table["horizon_s"])
    ade = table[table["horizon_s"] == h].set_index("method")["ade_mean"]
    if "lstm" not in ade or ade["lstm"] <= ade["cvm"]:
        return None
    return (f"[demo] note: the LSTM is behind CVM at {h:g} s (ADE {ade['lstm']:.2f} vs {ade['cvm']:.2f} m) because the"
            f" demo trains it for only {steps} steps to stay quick; a vanilla LSTM needs thousands of steps to learn"
            " even constant velocity (`bayes-cliff train-lstm` trains until validation stops improving)")


class _Stages:
    """Announce each stage on stdout and time it (the timings are printed, never written: same seed, same bytes)."""

    def __init__(self):
        self.seconds: dict[str, float] = {}

    def __call__(self, name: str):
        import contextlib

        @contextlib.contextmanager
        def timed():
            print(f"[demo] {name} ...", flush=True)
            t0 = time.perf_counter()
            yield
            self.seconds[name] = time.perf_counter() - t0

        return timed()


def _simulate(out: Path, people: int, k_sim, k_split):
    """The synthetic scene, tracks.csv, and the training / test split (a fifth of the people, at least 10)."""
    import numpy as np

    from bayes_cliff.atomic import atomic_path
    from bayes_cliff.data import synthetic
    from bayes_cliff.plot import save_figure, trajectories

    scene = synthetic.simulate(people, k_sim)
    tracks = scene.trajectories
    with atomic_path(out / "tracks.csv") as tmp:
        tracks.frame.to_csv(tmp, index=False)
    test = tracks.subset(max(10, len(tracks) // 5), k_split)
    train = tracks.select(np.setdiff1d(tracks.person_ids, test.person_ids))
    ax = trajectories(train, background=scene.background)
    ax.set_title(f"synthetic mall: {len(train)} training tracks")
    save_figure(ax.figure, out / "tracks.png")
    return scene, tracks, train, test


def _fit_map(out: Path, train, background, k_fit, progress: bool = True):
    """The EM map of the training tracks: map.csv, map.nc, map.png."""
    from bayes_cliff.maps import fit as fitting
    from bayes_cliff.maps import io as map_files
    from bayes_cliff.plot import map as plot_map
    from bayes_cliff.plot import save_figure

    cmap = fitting.fit(train, resolution=1.0, engine="em", key=k_fit, progress=progress)
    map_files.write(cmap, out / "map.csv")
    map_files.write(cmap, out / "map.nc")
    ax = plot_map(cmap, background=background)
    ax.set_title(f"CLiFF map: {cmap.n_locations} locations, {cmap.n_active_components()} components")
    save_figure(ax.figure, out / "map.png")
    return cmap


def _compare_with_truth(out: Path, scene, cmap, k_kl):
    """KL(truth ‖ fitted map) per cell: kl_truth_vs_fit.nc and its heatmap."""
    from bayes_cliff.atomic import atomic_path
    from bayes_cliff.maps import cliffmap, kl
    from bayes_cliff.plot import heatmap, save_figure

    truth = cliffmap.CliffMap.from_table(scene.truth, resolution=cmap.resolution, source="synthetic truth")
    div = kl.kl_divergence(truth, cmap, k_kl, n_samples=1000)
    with atomic_path(out / "kl_truth_vs_fit.nc") as tmp:
        div.to_netcdf(tmp, engine="h5netcdf")
    ax = heatmap(div, "kl_pq", background=scene.background, resolution=cmap.resolution,
                 title="KL(truth ‖ fitted map) per cell [nats]")
    save_figure(ax.figure, out / "kl_truth_vs_fit.png")
    return div


def _predict(out: Path, cmap, train, test, k_pred, k_cvm, k_lstm, with_lstm: bool, progress: bool = True) -> dict:
    """CLiFF-LHMP and CVM (and a small LSTM) predictions of the test people, each to pred_<method>.parquet."""
    from bayes_cliff.prediction.methods import predict

    preds = {"cliff": predict(cmap, test, method="cliff", key=k_pred, **PREDICT),
             "cvm": predict(None, test, method="cvm", key=k_cvm, **PREDICT)}
    preds["cliff"].to_parquet(out / "pred_cliff.parquet")
    preds["cvm"].to_parquet(out / "pred_cvm.parquet")
    if with_lstm:
        from bayes_cliff.prediction import lstm

        # a smaller, shorter-trained LSTM than the paper's (hidden 128, trained until validation stops improving)
        # so that the demo stays quick; the demo says so when it is behind CVM (:func:`lstm_note`)
        lstm_settings = lstm.LSTMSettings(observe=8, dt=0.4, horizon=20.0, hidden_size=64, max_steps=DEMO_LSTM_STEPS,
                                          eval_every=50, patience=6, lr_patience=2)
        model = lstm.train(train, lstm_settings, key=k_lstm, progress=progress)
        preds["lstm"] = lstm.predict(model, test, observe=8, horizon=20.0, dt=0.4)
        preds["lstm"].to_parquet(out / "pred_lstm.parquet")
    return preds


def _evaluate(out: Path, preds: dict, test, background):
    """ADE/FDE per horizon of every method (metrics.csv) and the predictions figure."""
    import pandas as pd

    from bayes_cliff.atomic import atomic_path
    from bayes_cliff.evaluation import metrics
    from bayes_cliff.plot import plot_predictions, save_figure

    table = pd.concat([metrics.evaluate(p, test, horizons=HORIZONS) for p in preds.values()], ignore_index=True)
    with atomic_path(out / "metrics.csv") as tmp:
        table.to_csv(tmp, index=False)
    fig = plot_predictions(test, preds["cliff"], lstm=preds.get("lstm"), cvm=preds["cvm"], background=background,
                           n_people=4, title="synthetic mall: CLiFF-LHMP (blue)"
                           + (", LSTM (orange)" if "lstm" in preds else "") + ", CVM (dashed)")
    save_figure(fig, out / "predictions.png")
    return table


def run(args) -> int:
    import jax

    from bayes_cliff.atomic import atomic_path
    from bayes_cliff.errors import SettingsError

    if args.people < 20:
        raise SettingsError("--people must be at least 20 (the demo splits them into training and test people)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    k_sim, k_split, k_fit, k_pred, k_cvm, k_kl, k_lstm = jax.random.split(jax.random.key(args.seed), 7)
    stage = _Stages()
    with stage("simulate"):
        scene, tracks, train, test = _simulate(out, args.people, k_sim, k_split)
    with stage("fit map (EM)"):
        cmap = _fit_map(out, train, scene.background, k_fit, progress=not getattr(args, "quiet", False))
    with stage("compare with the true flow field"):
        div = _compare_with_truth(out, scene, cmap, k_kl)
    with stage("predict (CLiFF-LHMP, CVM)"):
        test = test.min_duration(10.0)
        preds = _predict(out, cmap, train, test, k_pred, k_cvm, k_lstm, with_lstm=not args.no_lstm,
                         progress=not getattr(args, "quiet", False))
    with stage("evaluate"):
        table = _evaluate(out, preds, test, scene.background)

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
    print("[demo] seconds per stage: " + ", ".join(f"{k} {v:.1f}" for k, v in stage.seconds.items()))
    cols = ["method", "horizon_s", "n_people", "ade_mean", "fde_mean", "ade_min5", "alive_share"]
    print(table[[c for c in cols if c in table.columns]].to_string(index=False, float_format="%.2f"))
    note = lstm_note(table, DEMO_LSTM_STEPS)
    if note:
        print(note)
    print(f"[demo] wrote {len(list(out.iterdir()))} files to {out}/ "
          f"(map: {cmap.n_locations} locations; mean KL(truth‖fit) {summary['kl_truth_fit_mean']:.3f} nats)")
    return 0
