"""Shared helpers of the analysis scripts: data (ATC, or the synthetic scene when absent), nested draws, cached
maps / LSTMs / metrics, figure style, and the ``main()`` every script shares.

Every expensive result goes through ``ctx.cache`` (see :mod:`analysis.runner`), keyed by the settings it
depends on, so the stages share work: the horizon study reuses the sweep's metrics, the KL study its maps.

Draws are *nested*: for repetition r a permutation of the training pool is drawn once
(``jax.random.permutation(fold_in(key(seed), r))``) and the training set of size N is its first N tracks, so
the 1000-track set of a repetition contains its 900-track set, and so on. The LSTM gets exactly the same
tracks as the map.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pandas as pd

from analysis.runner import Context, PaperSettings, StageResult, fingerprint, make_context, write_tables
from bayes_cliff.plot.background import draw_background as _draw_background
from bayes_cliff.plot.kl import cell_squares
from bayes_cliff.plot.style import COLORS, LABELS
from bayes_cliff.plot.style import save_figure as _save_figure

__all__ = ["COLORS", "LABELS", "cell_squares"]  # the one palette and cell drawer of bayes_cliff.plot, re-exported

ATC_TRAIN = "atc/atc-1024-*_train.csv"
ATC_TEST = "atc/atc-1024-*_test.csv"
ATC_BACKGROUNDS = ("atc/atc-map.jpg", "atc/atc-occupancy.yaml")


# ---------------------------------------------------------------------------------------------------------------
# keys


def key(seed: int, *tags: int | str) -> jax.Array:
    """``jax.random.key(seed)`` folded with each tag (strings by CRC32): one independent stream per purpose."""
    k = jax.random.key(int(seed))
    for tag in tags:
        k = jax.random.fold_in(k, zlib.crc32(tag.encode()) if isinstance(tag, str) else int(tag))
    return k


# ---------------------------------------------------------------------------------------------------------------
# data


@dataclass
class Data:
    """Training pool, test tracks and background of one run.

    ``train``: the training pool, tracks >= ``min_duration`` that also hold a complete LSTM window (observed points
    + horizon), so that a draw gives the map and the LSTM the same tracks. ``test``: test tracks >=
    ``min_duration``. ``info``: what the report says about the data.
    """

    train: Any
    test: Any
    background: Any
    source: str
    info: dict[str, Any] = field(default_factory=dict)
    truth: pd.DataFrame | None = None

    @functools.cached_property
    def train_fp(self) -> str:
        return fingerprint(self.train)

    @functools.cached_property
    def test_fp(self) -> str:
        return fingerprint(self.test)


def _say(message: str) -> None:
    print(message, file=sys.stderr)


def load_data(ctx: Context) -> Data:
    """ATC from ``ctx.data_dir`` (default ``bayes_cliff.data.paths.shared_data_dir()``), else the synthetic scene."""
    from bayes_cliff.data.paths import shared_data_dir

    root = Path(ctx.data_dir) if ctx.data_dir is not None else shared_data_dir()
    if sorted(root.glob(ATC_TRAIN)) and sorted(root.glob(ATC_TEST)):
        return _load_atc(ctx, root)
    _say(f"paper: ATC data not found under {root} (looked for {ATC_TRAIN}); falling back to the built-in "
         "synthetic scene (bayes_cliff.data.synthetic.simulate): the numbers will not be ATC's")
    return _load_synthetic(ctx, looked_for=str(root / ATC_TRAIN))


def _pool_and_test(train, test, s: PaperSettings, seed_tag: str):
    from bayes_cliff.prediction import lstm

    long_train = train.min_duration(s.min_duration)
    pool = lstm.training_candidates(long_train, s.lstm_settings())
    long_test = test.min_duration(s.min_duration)
    if s.test_limit and len(long_test) > s.test_limit:
        long_test = long_test.subset(s.test_limit, key(s.seed, seed_tag))
    biggest = max([*s.sizes, *s.uncertainty_sizes])
    if len(pool) < biggest:
        from bayes_cliff.errors import SettingsError

        raise SettingsError(f"paper: the training pool has {len(pool)} tracks >= {s.min_duration:g} s with a "
                            f"complete {s.horizon:g} s window; the largest training set asks for {biggest}")
    return long_train, pool, long_test


def _load_atc(ctx: Context, root: Path) -> Data:
    from bayes_cliff.data.background import read_background
    from bayes_cliff.data.readers import read

    s = ctx.settings
    train = read(str(root / ATC_TRAIN), format="atc-1hz")
    test = read(str(root / ATC_TEST), format="atc-1hz")
    long_train, pool, long_test = _pool_and_test(train, test, s, "test-limit")
    background, bg_path = None, None
    for name in ATC_BACKGROUNDS:
        if (root / name).is_file():
            background, bg_path = read_background(root / name), root / name
            break
    files = sorted(p.name for p in root.glob(ATC_TRAIN))
    info = {
        "source": f"ATC, 24 Oct 2012 (`{root / 'atc'}`), format `atc-1hz`",
        "training files": f"{len(files)} hourly `_train` files ({', '.join(files)})",
        "test files": f"{len(sorted(root.glob(ATC_TEST)))} hourly `_test` files",
        "training tracks": f"{len(train)} ({train.n_rows} rows, {train.hz:.2f} Hz); {len(long_train)} last >= "
                           f"{s.min_duration:g} s; pool = {len(pool)} of those that also hold a complete LSTM "
                           f"window ({s.observe} observed points + {s.horizon:g} s)",
        "test tracks": f"{len(test)}; {len(test.min_duration(s.min_duration))} last >= {s.min_duration:g} s"
                       + (f", of which a seeded random {len(long_test)} are used (test_limit)" if s.test_limit
                          and len(long_test) < len(test.min_duration(s.min_duration)) else ""),
        "background": f"`{bg_path}`" if bg_path else "none found",
        "notes": [
            "The paper used ATC at 2.5 Hz with 8 observed points (3.2 s). Our copy is 1 Hz, so the observation window "
            f"is {s.observe} points (~{s.observe * s.dt:g} s; the observed velocity averages 3 finite differences "
            "instead of 8, a noisier start), the LSTM sees 3 inputs, and maps are built from 2.5x fewer velocity "
            "samples per track. The prediction step (1 s) and the 60 s horizon are the paper's. Test tracks come "
            "from the same day (10% of the people of each hour held out), not from the paper's three later days.",
        ],
    }
    return Data(pool, long_test, background, "atc", info)


def _load_synthetic(ctx: Context, looked_for: str) -> Data:
    from bayes_cliff.data import synthetic

    s = ctx.settings
    scene = synthetic.simulate(s.synthetic_people, key(s.seed, "synthetic"), hz=1.0 / s.dt)
    tracks = scene.trajectories
    ids = tracks.person_ids
    perm = np.asarray(jax.random.permutation(key(s.seed, "synthetic-split"), len(ids)))
    n_test = max(10, len(ids) // 7)
    test = tracks.select(np.sort(ids[perm[:n_test]]))
    train = tracks.select(np.sort(ids[perm[n_test:]]))
    long_train, pool, long_test = _pool_and_test(train, test, s, "test-limit")
    background = scene.background  # row 0 at the top, like every Background
    info = {
        "synthetic": True,
        "looked_for": looked_for,
        "source": f"synthetic mall scene, {s.synthetic_people} people simulated at {1 / s.dt:g} Hz "
                  f"(seed {s.seed}), split 6:1 into training and test people",
        "training tracks": f"{len(train)}; pool = {len(pool)} tracks >= {s.min_duration:g} s with a complete LSTM "
                           "window",
        "test tracks": f"{len(long_test)} tracks >= {s.min_duration:g} s",
        "notes": ["Synthetic fallback: ATC was not found, so the comparison with the paper's numbers is only "
                  "qualitative."],
    }
    return Data(pool, long_test, background, "synthetic", info, truth=scene.truth)


# ---------------------------------------------------------------------------------------------------------------
# nested draws


@functools.lru_cache(maxsize=64)
def _permutation(seed: int, repetition: int, n: int) -> np.ndarray:
    return np.asarray(jax.random.permutation(key(seed, "draw", repetition), n))


def nested_ids(person_ids: np.ndarray, n: int, repetition: int, seed: int) -> np.ndarray:
    """The ``n`` training ids of repetition ``repetition``: the first ``n`` of one seeded permutation (sorted).

    For n1 < n2, ``nested_ids(ids, n1, r, s)`` is a subset of ``nested_ids(ids, n2, r, s)``.
    """
    person_ids = np.asarray(person_ids)
    if not 0 < n <= len(person_ids):
        raise ValueError(f"asked for {n} tracks from a pool of {len(person_ids)}")
    return np.sort(person_ids[_permutation(int(seed), int(repetition), len(person_ids))[:n]])


def training_set(ctx: Context, n: int, repetition: int):
    """The nested training draw (n tracks, repetition r) as Trajectories."""
    pool = ctx.data.train
    return pool.select(nested_ids(pool.person_ids, n, repetition, ctx.settings.seed))


# ---------------------------------------------------------------------------------------------------------------
# cached building blocks (settings dicts are what the cache hashes)


def _base(ctx: Context) -> dict[str, Any]:
    s = ctx.settings
    return {"train": ctx.data.train_fp, "seed": s.seed, "min_duration": s.min_duration}


def map_settings(ctx: Context, n: int, repetition: int, engine: str | None = None, **extra) -> dict[str, Any]:
    """The cache key of a map: the fit configuration it receives (``PaperSettings.fit_config``) and the draw."""
    s = ctx.settings
    return {**_base(ctx), "what": "map", "n": int(n), "repetition": int(repetition), "engine": engine or s.engine,
            "config": s.fit_config(), **extra}


def fit_map(ctx: Context, n: int, repetition: int):
    """The EM (point) map of the nested draw (n, r), cached."""
    import bayes_cliff as bc

    s = ctx.settings
    settings = map_settings(ctx, n, repetition)

    def compute():
        return bc.fit(training_set(ctx, n, repetition), config=s.fit_config(), key=key(s.seed, "fit", repetition, n),
                      progress=False)

    return ctx.cache.get(f"map-{s.engine}-N{n}-r{repetition}", settings, compute, kind="map")


def lstm_settings_dict(ctx: Context, n: int, repetition: int) -> dict[str, Any]:
    return {**_base(ctx), "what": "lstm", "n": int(n), "repetition": int(repetition),
            "lstm": dataclasses.asdict(ctx.settings.lstm_settings())}


def train_lstm(ctx: Context, n: int, repetition: int):
    """The LSTM trained on the same nested draw as the map, cached (``bayes_cliff.prediction.lstm.TrainedLSTM``)."""
    from bayes_cliff.prediction import lstm

    s = ctx.settings

    def compute():
        return lstm.train(training_set(ctx, n, repetition), s.lstm_settings(),
                          key=key(s.seed, "lstm", repetition, n), progress=ctx.progress)

    return ctx.cache.get(f"lstm-N{n}-r{repetition}", lstm_settings_dict(ctx, n, repetition), compute, kind="lstm")


def predict_kwargs(ctx: Context) -> dict[str, Any]:
    """What every ``bc.predict`` of the run receives (and its cache key hashes): the preset's name, the mode and
    the complete ``PredictSettings`` (``PaperSettings.predict_settings``: the run's horizon, samples, ...)."""
    s = ctx.settings
    return {"preset": s.preset, "mode": s.mode, "settings": s.predict_settings()}


def eval_settings(ctx: Context, **what) -> dict[str, Any]:
    s = ctx.settings
    return {**_base(ctx), "test": ctx.data.test_fp, "predict": predict_kwargs(ctx), "horizons": list(s.horizons),
            **what}


def evaluate(pred, ctx: Context, protocol: str = "paper"):
    """``bayes_cliff.evaluation`` of predictions on the test tracks, one row per (method, horizon_s)."""
    import bayes_cliff as bc

    s = ctx.settings
    horizons = [k * s.dt for k in range(1, int(round(s.horizon / s.dt)) + 1)]
    table = bc.evaluate(pred, ctx.data.test, horizons=horizons, protocol=protocol)
    return pd.DataFrame(table).reset_index(drop=True)


def predict_cliff(ctx: Context, cmap, repetition: int, n: int, **overrides):
    import bayes_cliff as bc

    s = ctx.settings
    return bc.predict(cmap, ctx.data.test, method="cliff", key=key(s.seed, "predict", repetition, n),
                      **{**predict_kwargs(ctx), **overrides})


def cliff_metrics(ctx: Context, n: int, repetition: int) -> pd.DataFrame:
    """CLiFF-LHMP metrics of the map (n, r) on the test tracks (all horizons), cached."""
    settings = eval_settings(ctx, what="metrics-cliff", map=map_settings(ctx, n, repetition))

    def compute():
        pred = predict_cliff(ctx, fit_map(ctx, n, repetition), repetition, n)
        return evaluate(pred, ctx)

    table = ctx.cache.get(f"metrics-cliff-N{n}-r{repetition}", settings, compute, kind="frame")
    return table.assign(n_train=n, repetition=repetition)


def lstm_metrics(ctx: Context, n: int, repetition: int) -> pd.DataFrame:
    """LSTM metrics (one deterministic rollout per person), cached."""
    import bayes_cliff as bc

    settings = eval_settings(ctx, what="metrics-lstm", lstm=lstm_settings_dict(ctx, n, repetition))

    def compute():
        model = train_lstm(ctx, n, repetition)
        pred = bc.predict(model, ctx.data.test, method="lstm", **predict_kwargs(ctx))
        return evaluate(pred, ctx)

    table = ctx.cache.get(f"metrics-lstm-N{n}-r{repetition}", settings, compute, kind="frame")
    return table.assign(n_train=n, repetition=repetition)


def cvm_metrics(ctx: Context, repetition: int) -> pd.DataFrame:
    """Constant-velocity metrics (no training data), cached; the same for every N."""
    import bayes_cliff as bc

    s = ctx.settings
    settings = eval_settings(ctx, what="metrics-cvm", repetition=repetition)

    def compute():
        pred = bc.predict(None, ctx.data.test, method="cvm", key=key(s.seed, "predict-cvm", repetition),
                          **predict_kwargs(ctx))
        return evaluate(pred, ctx)

    return ctx.cache.get(f"metrics-cvm-r{repetition}", settings, compute, kind="frame").assign(repetition=repetition)


#: the methods compared on the same people (the two CLiFF-LHMP modes, the LSTM, CVM) and the protocols they are
#: scored under (bayes_cliff.evaluation: ``paper`` scores a stopped rollout up to its last point, ``complete`` every
#: sample at every step the track reaches, a stopped one held where it stopped)
COMPARED = ("reference", "default", "lstm", "cvm")
PROTOCOLS = ("paper", "complete")
COMPARED_LABELS = {"reference": "CLiFF-LHMP (reference)", "default": "CLiFF-LHMP (default)", "lstm": "LSTM",
                   "cvm": "CVM"}
COMPARED_COLORS = {"reference": "#7fb2e0", "default": COLORS["cliff"], "lstm": COLORS["lstm"], "cvm": COLORS["cvm"]}


def compared_metrics(ctx: Context, n: int, repetition: int) -> pd.DataFrame:
    """:data:`COMPARED` of the draw (n, r) on the same people (``bayes_cliff.evaluation.common_people``: every
    method has a non-empty prediction for them) under both :data:`PROTOCOLS`, all horizons; cached. Columns of
    ``evaluate`` with ``method`` one of :data:`COMPARED`, plus ``protocol``, ``n_common`` (people kept),
    ``n_train``, ``repetition``."""
    import bayes_cliff as bc
    from bayes_cliff.evaluation import common_people, restrict

    s = ctx.settings
    settings = eval_settings(ctx, what="metrics-compared", map=map_settings(ctx, n, repetition),
                             lstm=lstm_settings_dict(ctx, n, repetition), methods=list(COMPARED),
                             protocols=list(PROTOCOLS))

    def compute():
        cmap = fit_map(ctx, n, repetition)
        preds = {m: predict_cliff(ctx, cmap, repetition, n, mode=m) for m in ("reference", "default")}
        preds["lstm"] = bc.predict(train_lstm(ctx, n, repetition), ctx.data.test, method="lstm",
                                   **predict_kwargs(ctx))
        preds["cvm"] = bc.predict(None, ctx.data.test, method="cvm", key=key(s.seed, "predict-cvm", repetition),
                                  **predict_kwargs(ctx))
        ids = common_people(*preds.values())
        return pd.concat([evaluate(restrict(p, ids), ctx, protocol=pr).assign(method=m, protocol=pr,
                                                                               n_common=len(ids))
                          for pr in PROTOCOLS for m, p in preds.items()], ignore_index=True)

    table = ctx.cache.get(f"metrics-compared-N{n}-r{repetition}", settings, compute, kind="frame")
    return table.assign(n_train=n, repetition=repetition)


def protocol_claims(summary: pd.DataFrame, horizon: float, what: str) -> list[dict]:
    """Claim rows "the reference CLiFF-LHMP beats the LSTM / CVM at ``horizon``", one per protocol, from a
    :func:`mean_std` summary over (``protocol``, ``method``, ...) at that horizon; ``what``: where (e.g. "for
    every N")."""
    out = []
    for rival in ("lstm", "cvm"):
        for pr in PROTOCOLS:
            g = summary[summary["protocol"] == pr]
            ref = g[g["method"] == "reference"]["ade_mean"].to_numpy()
            other = g[g["method"] == rival]["ade_mean"].to_numpy()
            if not len(ref) or len(ref) != len(other):
                continue
            people = g[g["method"] == "reference"]["n_people"].mean()
            out.append({"claim": f"CLiFF-LHMP (reference) has a lower ADE than {COMPARED_LABELS[rival]} at "
                                 f"{horizon:g} s {what} ({pr} protocol, same people)",
                        "paper": "yes (paper protocol)",
                        "this_run": f"{int((ref < other).sum())}/{len(ref)}; ADE {ref.mean():.2f} vs "
                                    f"{other.mean():.2f} m over ~{people:.0f} people",
                        "holds": bool((ref < other).all())})
    return out


def only_under_paper(claims: list[dict]) -> str:
    """The report's sentence naming the claims (of :func:`protocol_claims`) that hold under the paper's protocol
    but not the complete one (a template filled from the numbers)."""
    def base(c, pr):
        tail = f" ({pr} protocol, same people)"
        return c["claim"][: -len(tail)] if c["claim"].endswith(tail) else None

    held = {base(c, "paper"): c["holds"] for c in claims if base(c, "paper")}
    comp = {base(c, "complete"): c["holds"] for c in claims if base(c, "complete")}
    only = [k for k, v in held.items() if v and not comp.get(k, True)]
    both = [k for k, v in held.items() if v and comp.get(k, False)]
    neither = [k for k, v in held.items() if not v]
    parts = []
    if only:
        parts.append("Holds only under the paper's protocol (a stopped rollout scored up to its last point): "
                     + "; ".join(only) + ".")
    if both:
        parts.append("Holds under both protocols: " + "; ".join(both) + ".")
    if neither:
        parts.append("Does not hold even under the paper's protocol: " + "; ".join(neither) + ".")
    return " ".join(parts)


# ---------------------------------------------------------------------------------------------------------------
# tables


def at_horizon(table: pd.DataFrame, horizon: float, tol: float = 1e-6) -> pd.DataFrame:
    """Rows of a metrics table at ``horizon`` [s]."""
    return table[np.abs(table["horizon_s"].astype(float) - horizon) < tol]


def mean_std(table: pd.DataFrame, by: list[str], columns: list[str]) -> pd.DataFrame:
    """Mean and sample std over repetitions: columns ``<c>`` (mean), ``<c>_std``, plus ``repetitions``."""
    g = table.groupby(by, sort=True)
    out = g[columns].mean()
    std = g[columns].std(ddof=1).fillna(0.0).add_suffix("_std")
    count = g.size().rename("repetitions")
    res = pd.concat([out, std, count], axis=1).reset_index()
    order = by + [c for col in columns for c in (col, f"{col}_std")] + ["repetitions"]
    return res[order]


def pm(mean: float, std: float, digits: int = 2) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


# ---------------------------------------------------------------------------------------------------------------
# figures


def style():
    """pyplot with the report's style (rcParams: fonts, grid, no top/right spines); the backend is the CLI's."""
    import matplotlib.pyplot as plt

    plt.rcParams.update({
        "figure.dpi": 110, "savefig.dpi": 150, "savefig.bbox": "tight", "font.size": 10,
        "axes.spines.top": False, "axes.spines.right": False, "axes.grid": True, "grid.alpha": 0.25,
        "axes.titlesize": 11, "axes.titleweight": "bold", "legend.frameon": False, "image.cmap": "viridis",
    })
    return plt


def draw_background(ax, background, alpha: float = 0.55):
    """The dataset's floor plan under a panel (:func:`bayes_cliff.plot.background.draw_background`, in grey),
    limits set to its extent."""
    _draw_background(ax, background, alpha=alpha, fit=True)
    return ax


def save_figure(fig, ctx: Context, name: str) -> str:
    """Save ``figures/<name>.png`` and ``.pdf`` (:func:`bayes_cliff.plot.style.save_figure`: atomic); return the path
    relative to the out folder."""
    import matplotlib.pyplot as plt

    for suffix in (".png", ".pdf"):
        _save_figure(fig, ctx.figures / f"{name}{suffix}", close=False)
    plt.close(fig)
    return f"figures/{name}.png"


# ---------------------------------------------------------------------------------------------------------------
# progress


def progress(iterable, ctx: Context, desc: str, total: int | None = None):
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=desc, total=total, disable=not ctx.progress, file=sys.stderr, dynamic_ncols=True)


# ---------------------------------------------------------------------------------------------------------------
# script entry point


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="the small settings of `bayes-cliff paper --quick`")
    p.add_argument("--out", default="paper/build", help="output folder (figures/, tables/, cache/)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None, help="folder with atc/ (default: ../shared/data)")
    p.add_argument("--no-cache", action="store_true", help="recompute everything")
    p.add_argument("--no-progress", action="store_true")
    return p


def script_main(run, description: str, argv: list[str] | None = None) -> StageResult:
    """``main()`` of an analysis script: parse the shared options, run the stage, write and print its tables."""
    args = parser(description).parse_args(argv)
    s = PaperSettings.quick(seed=args.seed) if args.quick else PaperSettings.full(seed=args.seed)
    ctx = make_context(s, args.out, data_dir=args.data, use_cache=not args.no_cache, progress=not args.no_progress)
    result = run(ctx)
    write_tables(ctx.out, result)
    for name, table in result.tables.items():
        print(f"\n## {name}\n{table.to_string(index=False)}")
    for path, caption in result.figures:
        print(f"figure: {ctx.out / path}  ({caption})")
    return result
