"""The paper pipeline: every figure and table of CLiFF-LHMP's evaluation, regenerated from data, with a report.

``bayes-cliff paper [--quick] [--out paper/build]`` runs the stages of :data:`STAGES` in order. Each stage is an
analysis script (``analysis/<stage>.py``, an importable module with ``run(ctx) -> StageResult`` and a ``main()``
of its own) and returns tables (pandas), figures (files it wrote under ``out/figures``) and a few numbers that
the report sets next to the paper's claims. The pipeline writes the tables (CSV + Markdown) under
``out/tables``, and ``out/report.md`` with the settings, the data used, library versions and the wall time of
each stage.

Caching (so that a rerun after a crash resumes)
    Every expensive intermediate result (a map for one (N, repetition), an LSTM, a metrics table, a KL
    dataset, ...) goes through :meth:`Cache.get`: it is stored as one small file
    ``out/cache/<kind>/<name>-<hash>.<ext>`` where ``hash`` is a SHA-256 of the *settings that determine it*
    (canonical JSON, including a fingerprint of the input data, the package version and :data:`CACHE_VERSION`).
    A result whose file exists is loaded instead of recomputed; a changed setting changes the hash and so
    invalidates exactly the results it affects (changing ``sizes`` does not refit the maps of the other sizes).
    Files are written atomically (:func:`bayes_cliff.atomic.atomic_path`), so a crash never leaves a half file
    that a rerun would trust; a file that fails to load is recomputed. ``--no-cache`` turns the cache off.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from bayes_cliff.atomic import atomic_path
from bayes_cliff.errors import BayesCliffError, SettingsError

#: bump to invalidate every cached result (e.g. after a change of what a cached function computes)
CACHE_VERSION = 1

#: stage name -> module under ``analysis/``, in the order they run (later stages reuse earlier caches)
STAGES = ("data_efficiency", "lstm_curves", "horizons", "map_kl", "uncertainty", "qualitative")

#: libraries whose versions the report lists
LIBRARIES = ("bayes_cliff", "jax", "jaxlib", "numpyro", "arviz", "xarray", "pandas", "numpy", "scipy", "matplotlib",
             "equinox", "optax", "h5netcdf", "pyarrow", "tqdm")


# ---------------------------------------------------------------------------------------------------------------
# settings


@functools.cache
def _protocol() -> dict[str, Any]:
    """The paper's protocol as the objects the computations receive: the ``atc-paper`` preset
    (``models/atc-paper.toml``: ``[rollout]``, ``[grid]``, ``[priors]``) and ``models/lstm-atc-paper.toml``'s
    ``[lstm]``."""
    from bayes_cliff import config
    from bayes_cliff.prediction.settings import PRESETS

    atc = config.check(config.load("atc-paper"), "models/atc-paper.toml")
    lstm = config.table(config.load("lstm-atc-paper"), "lstm", source="models/lstm-atc-paper.toml").check()
    return {"rollout": PRESETS["atc-paper"], "mode": PRESETS.mode("atc-paper"), "grid": atc["grid"],
            "priors": atc["priors"], "lstm": lstm}


def _from(table: str, name: str | None = None, convert=None):
    """A field whose default is ``name`` of the protocol's ``table`` (:func:`_protocol`), read when first needed."""
    def default():
        value = _protocol()[table] if name is None else getattr(_protocol()[table], name)
        return convert(value) if convert else value

    return field(default_factory=default)


@dataclass(frozen=True)
class PaperSettings:
    """Everything a paper run depends on (units in the comments). ``quick()`` and ``full()`` are the two presets.

    The evaluation protocol is the paper's and is *read*, not repeated: the defaults of the protocol's fields come
    from the ``atc-paper`` preset (``models/atc-paper.toml``: ATC, tracks >= ``min_duration`` for training and
    testing, 1 m grid, r_s 1 m, beta 1, dt 1 s, 20 samples, horizon 60 s) and from ``models/lstm-atc-paper.toml``
    (hidden size 128, learning rate 0.003). Our ATC copy is 1 Hz, so the observation window is ``observe`` = 3
    points (about 3 s) instead of 8 points at 2.5 Hz (3.2 s). The computations receive the objects of
    :meth:`predict_settings`, :meth:`lstm_settings`, :meth:`grid_settings` and :meth:`priors`, and the cache keys
    hash those same objects.
    """

    quick_run: bool = False  # set by quick()
    seed: int = 0
    sizes: tuple[int, ...] = (100, 200, 300, 400, 500, 600, 700, 800, 900, 1000)  # training tracks N
    repetitions: int = 5  # random (nested) draws per N
    min_duration: float = _from("rollout", "min_duration")  # [s] tracks used for training and testing
    horizon: float = _from("rollout", "horizon")  # [s] maximum prediction horizon
    horizons: tuple[float, ...] = _from("rollout", "report_horizons", tuple)  # [s] reported horizons
    horizon_sizes: tuple[int, ...] = (200, 600, 1000)  # N shown in the horizon figure
    kl_pairs: tuple[tuple[int, int], ...] = ((1000, 100), (200, 100), (600, 500), (1000, 900))  # (N_p, N_q)
    kl_samples: int = 2000  # Monte Carlo draws per cell
    resolution: float = _from("grid", "resolution")  # [m] map grid
    radius: float = _from("rollout", "radius")  # [m] gathering radius of the map fit (= r_s)
    engine: str = "em"  # map fit of the sweep
    preset: str = "atc-paper"  # rollout protocol
    mode: str = _from("mode")  # rollout rules ("reference": the published code's quirks)
    samples: int = _from("rollout", "samples")  # rollouts per person
    observe: int = _from("lstm", "observe")  # observed points (1 Hz: ~3 s), rollouts and LSTM alike
    dt: float = _from("rollout", "dt")  # [s] prediction step
    test_limit: int = 0  # 0 = every test track; else the first k (by id) of them
    lstm_hidden: int = _from("lstm", "hidden_size")  # paper
    lstm_learning_rate: float = _from("lstm", "learning_rate")  # paper
    lstm_batch_size: int = _from("lstm", "batch_size")
    lstm_max_steps: int = _from("lstm", "max_steps")  # safety budget; early stopping on validation decides, every N
    lstm_eval_every: int = _from("lstm", "eval_every")  # steps between validation checks
    lstm_patience: int = _from("lstm", "patience")  # checks without (smoothed) improvement before stopping
    uncertainty_sizes: tuple[int, ...] = (100, 1000)  # N of the calibration study (scarce vs plenty)
    uncertainty_repetitions: int = 2
    svi_steps: int = 1500
    svi_draws: int = 100  # posterior map draws
    nuts_cells: int = 3  # cells given to NUTS for R-hat / ESS (smallest N only; NUTS is slow here)
    nuts_warmup: int = 300
    nuts_samples: int = 300
    nuts_chains: int = 2
    calibration_samples: int = 50  # rollouts per person in the calibration study
    qualitative_tracks: int = 4
    synthetic_people: int = 1700  # people simulated when the real data are absent

    @classmethod
    def full(cls, **overrides) -> PaperSettings:
        return cls(**overrides).check()

    @classmethod
    def quick(cls, **overrides) -> PaperSettings:
        """A small run (CI smoke test, a few minutes): 2 sizes, 2 draws, 20 s horizon, short SVI/NUTS/LSTM."""
        base = dict(
            quick_run=True,
            sizes=(100, 200),
            repetitions=2,
            horizon=20.0,
            horizons=(5.0, 10.0, 15.0, 20.0),
            horizon_sizes=(100, 200),
            kl_pairs=((200, 100),),
            kl_samples=500,
            test_limit=100,
            lstm_max_steps=60,
            lstm_eval_every=20,
            lstm_patience=3,
            uncertainty_sizes=(100,),
            uncertainty_repetitions=1,
            svi_steps=300,
            svi_draws=20,
            nuts_cells=1,
            nuts_warmup=30,
            nuts_samples=30,
            calibration_samples=20,
            qualitative_tracks=3,
            synthetic_people=700,
        )
        base.update(overrides)
        return cls(**base).check()

    def check(self) -> PaperSettings:
        """Raise :class:`SettingsError` for settings that cannot run; return self."""
        if not self.sizes or min(self.sizes) < 2:
            raise SettingsError(f"paper: sizes must be training-set sizes >= 2, got {self.sizes}")
        if self.repetitions < 1:
            raise SettingsError(f"paper: repetitions must be >= 1, got {self.repetitions}")
        if any(p <= q for p, q in self.kl_pairs):
            raise SettingsError(f"paper: kl_pairs must be (larger N, smaller N), got {self.kl_pairs}")
        if any(h > self.horizon + 1e-9 for h in self.horizons):
            raise SettingsError(f"paper: horizons {self.horizons} exceed the horizon {self.horizon} s")
        return self

    def to_dict(self) -> dict[str, Any]:
        return _canonical(dataclasses.asdict(self))

    def lstm_settings(self):
        """The :class:`bayes_cliff.prediction.lstm.LSTMSettings` of the sweep: ``models/lstm-atc-paper.toml`` with this
        run's window, horizon, model size and step budget."""
        return dataclasses.replace(
            _protocol()["lstm"],
            observe=self.observe,
            dt=self.dt,
            horizon=self.horizon,
            hidden_size=self.lstm_hidden,
            learning_rate=self.lstm_learning_rate,
            batch_size=self.lstm_batch_size,
            max_steps=self.lstm_max_steps,
            eval_every=self.lstm_eval_every,
            patience=self.lstm_patience,
        ).check()

    def predict_settings(self):
        """The :class:`bayes_cliff.prediction.settings.PredictSettings` every rollout of the run receives: the preset
        with this run's window, step, horizon, sample count and minimum duration."""
        from bayes_cliff.prediction.settings import resolve_settings

        return resolve_settings(self.preset, observe=self.observe, dt=self.dt, horizon=self.horizon,
                                samples=self.samples, min_duration=self.min_duration)

    def grid_settings(self):
        """The :class:`bayes_cliff.maps.fit.GridSettings` of every map fit: the preset's ``[grid]`` with this run's
        resolution and radius."""
        return dataclasses.replace(_protocol()["grid"], resolution=self.resolution, radius=self.radius)

    def priors(self):
        """The :class:`bayes_cliff.maps.priors.Priors` of every map fit (the preset's ``[priors]``)."""
        return _protocol()["priors"]

    def fit_config(self) -> dict[str, dict[str, Any]]:
        """The model configuration ``bc.fit(config=...)`` receives: :meth:`grid_settings`, :meth:`priors` and the
        engine, as tables."""
        return {"grid": dataclasses.asdict(self.grid_settings()), "priors": dataclasses.asdict(self.priors()),
                "fit": {"engine": self.engine}}


# ---------------------------------------------------------------------------------------------------------------
# hashing and the cache


def _canonical(value: Any) -> Any:
    """JSON-able, order-stable form of settings (tuples -> lists, numpy scalars -> Python, dataclasses -> dicts)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _canonical(dataclasses.asdict(value))
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, np.ndarray):
        return _canonical(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return repr(value)


def settings_hash(settings: Mapping[str, Any]) -> str:
    """16 hex digits of SHA-256 over the canonical JSON of ``settings`` (+ cache and package versions)."""
    from bayes_cliff import __version__

    payload = {"settings": _canonical(settings), "cache_version": CACHE_VERSION, "bayes_cliff": __version__}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def fingerprint(trajectories) -> str:
    """A short hash of a Trajectories' content (ids, times, positions, velocities) for cache keys."""
    frame = trajectories.frame
    h = hashlib.sha256()
    for column in ("person_id", "t", "x", "y", "speed", "heading"):
        h.update(np.ascontiguousarray(frame[column].to_numpy()).tobytes())
    return h.hexdigest()[:16]


def _save_json(value, path):
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(_canonical(value), indent=1))


def _load_json(path):
    return json.loads(Path(path).read_text())


def _save_frame(value: pd.DataFrame, path):
    with atomic_path(path) as tmp:
        value.reset_index(drop=True).to_parquet(tmp, index=False)


def _save_netcdf(value, path):
    """An xarray Dataset or DataTree (both have ``to_netcdf``), atomically."""
    with atomic_path(path) as tmp:
        value.to_netcdf(tmp, engine="h5netcdf")


def _load_dataset(path):
    import xarray as xr

    with xr.open_dataset(path, engine="h5netcdf") as ds:
        return ds.load()


def _load_datatree(path):
    import xarray as xr

    with xr.open_datatree(path, engine="h5netcdf") as dt:
        return dt.load()


def _save_map(value, path):
    from bayes_cliff.maps.io import write

    write(value, path)  # atomic itself


def _load_map(path):
    from bayes_cliff.maps.io import read

    return read(path)


def _save_lstm(value, path):
    from bayes_cliff.prediction.lstm import save

    save(value, path)  # atomic itself


def _load_lstm(path):
    from bayes_cliff.prediction.lstm import load

    return load(path)


#: kind -> (file suffix, save(value, path), load(path))
KINDS: dict[str, tuple[str, Callable, Callable]] = {
    "json": (".json", _save_json, _load_json),
    "frame": (".parquet", _save_frame, pd.read_parquet),
    "dataset": (".nc", _save_netcdf, _load_dataset),
    "datatree": (".nc", _save_netcdf, _load_datatree),
    "map": (".nc", _save_map, _load_map),
    "lstm": (".npz", _save_lstm, _load_lstm),
}


@dataclass
class Cache:
    """Results keyed by a hash of their settings, one file each under ``root`` (``root=None``: never cache).

    ``stats[stage] = [hits, misses, reused_s]`` counts what each stage found (``reused_s``: the compute time,
    when first computed, of the results it reused, from their ``.meta.json``); set ``stage`` before a stage runs.
    """

    root: Path | None
    stage: str = "-"
    stats: dict[str, list[float]] = field(default_factory=dict)

    def path(self, name: str, settings: Mapping[str, Any], kind: str) -> Path | None:
        if self.root is None:
            return None
        suffix = KINDS[kind][0]
        safe = "".join(c if c.isalnum() or c in "-_.=" else "_" for c in name)
        return Path(self.root) / kind / f"{safe}-{settings_hash(settings)}{suffix}"

    def has(self, name: str, settings: Mapping[str, Any], kind: str = "json") -> bool:
        path = self.path(name, settings, kind)
        return path is not None and path.is_file()

    def _count(self, hit: bool, reused_s: float = 0.0):
        row = self.stats.setdefault(self.stage, [0, 0, 0.0])
        row[0 if hit else 1] += 1
        row[2] += reused_s

    @staticmethod
    def _compute_s(path: Path) -> float:
        try:
            return float(json.loads(path.with_name(path.name + ".meta.json").read_text()).get("compute_s", 0.0))
        except (OSError, ValueError, AttributeError):
            return 0.0

    def get(self, name: str, settings: Mapping[str, Any], compute: Callable[[], Any], kind: str = "json"):
        """The cached value for (``name``, ``settings``), or ``compute()`` (stored before it is returned)."""
        if kind not in KINDS:
            raise ValueError(f"unknown cache kind {kind!r}; known: {', '.join(KINDS)}")
        path = self.path(name, settings, kind)
        _, save, load = KINDS[kind]
        if path is not None and path.is_file():
            try:
                value = load(path)
            except Exception as err:  # noqa: BLE001 (a damaged cache file is recomputed, never trusted)
                warnings.warn(f"cache: could not read {path} ({type(err).__name__}: {err}); recomputing",
                              stacklevel=2)
            else:
                self._count(True, self._compute_s(path))
                return value
        t0 = time.perf_counter()
        value = compute()
        compute_s = time.perf_counter() - t0
        self._count(False)
        if path is not None:
            save(value, path)
            _save_json({"name": name, "kind": kind, "settings": settings, "compute_s": compute_s,
                        "written": datetime.now(UTC).isoformat(timespec="seconds")},
                       path.with_name(path.name + ".meta.json"))
        return value


# ---------------------------------------------------------------------------------------------------------------
# stage results and the run context


@dataclass
class StageResult:
    """What a stage hands to the report.

    tables: name -> DataFrame (written to ``tables/<name>.csv`` and ``.md``); figures: (path relative to the out
    folder, caption); text: Markdown paragraphs; claims: rows ``{claim, paper, this_run, holds}`` for the
    "paper vs this run" table; numbers: anything else worth keeping (written to ``results.json``); inline: the
    tables printed in the report (the rest are only linked).
    """

    name: str
    title: str
    text: str = ""
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    figures: list[tuple[str, str]] = field(default_factory=list)
    claims: list[dict[str, Any]] = field(default_factory=list)
    numbers: dict[str, Any] = field(default_factory=dict)
    inline: tuple[str, ...] | None = None  # tables shown in the report (None: all); the others are linked


@dataclass
class StageRecord:
    name: str
    wall_s: float
    hits: int = 0
    misses: int = 0
    status: str = "ok"
    error: str = ""
    reused_s: float = 0.0  # compute time (when first computed) of the cached results the stage reused


@dataclass
class Context:
    """What a stage gets: settings, output folder, cache, data (loaded once, on first use), progress flag."""

    settings: PaperSettings
    out: Path
    cache: Cache
    data_dir: Path | None = None
    progress: bool = True
    loader: Callable[[Context], Any] | None = None  # default: analysis.common.load_data
    _data: Any = None

    @property
    def data(self):
        if self._data is None:
            loader = self.loader or analysis_module("common").load_data
            self._data = loader(self)
        return self._data

    @property
    def figures(self) -> Path:
        path = self.out / "figures"
        path.mkdir(parents=True, exist_ok=True)
        return path

    def log(self, message: str) -> None:
        from tqdm.auto import tqdm

        tqdm.write(message, file=sys.stderr)


def make_context(settings: PaperSettings, out: str | Path, *, data_dir: str | Path | None = None,
                 use_cache: bool = True, progress: bool = True) -> Context:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return Context(settings=settings, out=out, cache=Cache(out / "cache" if use_cache else None),
                   data_dir=None if data_dir is None else Path(data_dir), progress=progress)


def analysis_module(name: str):
    """The stage module ``analysis.<name>``."""
    return importlib.import_module(f"analysis.{name}")


# ---------------------------------------------------------------------------------------------------------------
# running


@dataclass
class PaperRun:
    report: Path
    records: list[StageRecord]
    results: dict[str, StageResult]

    @property
    def ok(self) -> bool:
        return all(r.status == "ok" for r in self.records)


def run_stage(ctx: Context, name: str, fn: Callable[[Context], StageResult]) -> tuple[StageRecord, StageResult | None]:
    """Run one stage, timing it and counting its cache hits; a failure is recorded, not raised."""
    ctx.cache.stage = name
    ctx.cache.stats[name] = [0, 0, 0.0]
    t0 = time.perf_counter()
    result, status, error = None, "ok", ""
    try:
        result = fn(ctx)
    except KeyboardInterrupt:
        raise
    except Exception as err:  # noqa: BLE001 (one failed stage must not lose the others' report)
        import traceback

        status, error = "failed", f"{type(err).__name__}: {err}"
        ctx.log(f"paper: stage {name} failed: {error}")
        if not isinstance(err, BayesCliffError):
            traceback.print_exc(file=sys.stderr)
    wall = time.perf_counter() - t0
    hits, misses, reused_s = ctx.cache.stats.get(name, [0, 0, 0.0])
    if result is not None:
        write_tables(ctx.out, result)
    return StageRecord(name, wall, int(hits), int(misses), status, error, float(reused_s)), result


def run(settings: PaperSettings, out: str | Path, *, data_dir: str | Path | None = None,
        stages: Iterable[str] | None = None, use_cache: bool = True, progress: bool = True,
        command: str = "", loader: Callable[[Context], Any] | None = None) -> PaperRun:
    """Run the stages (default: all of :data:`STAGES`) and write ``out/report.md``; returns a :class:`PaperRun`."""
    stages = list(STAGES if stages is None else stages)
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise SettingsError(f"paper: unknown stage(s) {', '.join(unknown)}; known: {', '.join(STAGES)}")
    ctx = make_context(settings, out, data_dir=data_dir, use_cache=use_cache, progress=progress)
    ctx.loader = loader  # the JAX compilation cache is the CLI's to enable (bayes_cliff.cli.main.configure_process)
    t0 = time.perf_counter()
    records: list[StageRecord] = []
    results: dict[str, StageResult] = {}
    load_s = 0.0
    if stages:
        t_load = time.perf_counter()
        _ = ctx.data
        load_s = time.perf_counter() - t_load
    for name in stages:
        ctx.log(f"paper: stage {name} ...")
        record, result = run_stage(ctx, name, lambda c, n=name: analysis_module(n).run(c))
        ctx.log(f"paper: stage {name} {record.status} in {record.wall_s:.1f} s "
                f"(cache: {record.hits} hit(s), {record.misses} computed)")
        records.append(record)
        if result is not None:
            results[name] = result
    total = time.perf_counter() - t0
    data_info = getattr(ctx._data, "info", {}) if ctx._data is not None else {}
    append_history(ctx.out, records, total, command or "bayes-cliff paper")
    report = write_report(ctx.out, settings, data_info, records, results, total_s=total, load_s=load_s,
                          command=command, data_root=ctx.data_dir)
    return PaperRun(report, records, results)


# ---------------------------------------------------------------------------------------------------------------
# report


def markdown_table(df: pd.DataFrame, floatfmt: str = ".3g", index: bool = False) -> str:
    """A GitHub-flavoured Markdown table (no tabulate dependency)."""
    if index:
        df = df.reset_index()
    cols = [str(c) for c in df.columns]

    def fmt(v):
        if isinstance(v, (float, np.floating)):
            return "" if not np.isfinite(v) else format(float(v), floatfmt)
        if isinstance(v, (bool, np.bool_)):
            return "yes" if v else "no"
        return str(v).replace("|", "\\|")

    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(fmt(v) for v in row) + " |")
    return "\n".join(lines)


def write_tables(out: Path, result: StageResult) -> None:
    folder = Path(out) / "tables"
    for name, table in result.tables.items():
        with atomic_path(folder / f"{name}.csv") as tmp:
            table.to_csv(tmp, index=False)
        with atomic_path(folder / f"{name}.md") as tmp:
            tmp.write_text(markdown_table(table) + "\n")


def versions() -> dict[str, str]:
    """Python, platform and library versions (``-`` for a library that is not installed)."""
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for lib in LIBRARIES:
        try:
            out[lib] = metadata.version(lib.replace("_", "-"))
        except metadata.PackageNotFoundError:
            out[lib] = "-"
    try:
        root = Path(__file__).resolve().parents[1]
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        if commit:
            out["bayes_cliff commit"] = commit + (" (+ uncommitted changes)" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        import jax

        out["jax devices"] = ", ".join(str(d) for d in jax.devices())
    except Exception:  # noqa: BLE001
        pass
    return out


def _fmt_s(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def append_history(out: Path, records: list[StageRecord], total_s: float, command: str) -> None:
    """One line per run in ``out/runs.jsonl``: date, command, total and per-stage wall time [s], cache counts."""
    line = {"date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"), "command": command, "total_s": total_s,
            "stages": {r.name: [round(r.wall_s, 1), r.hits, r.misses, r.status] for r in records}}
    path = Path(out) / "runs.jsonl"
    old = path.read_text() if path.is_file() else ""
    with atomic_path(path) as tmp:
        tmp.write_text(old + json.dumps(line) + "\n")


def read_history(out: Path) -> pd.DataFrame:
    path = Path(out) / "runs.jsonl"
    rows = []
    if path.is_file():
        for text in path.read_text().splitlines():
            try:
                d = json.loads(text)
            except ValueError:
                continue
            row = {"date": d.get("date", ""), "command": d.get("command", ""),
                   "total [min]": d.get("total_s", 0) / 60}
            for name, (wall, hits, misses, status) in d.get("stages", {}).items():
                row[name] = f"{wall:.0f} s, {misses} new / {hits} reused" + ("" if status == "ok" else f", {status}")
            rows.append(row)
    return pd.DataFrame(rows)


#: an absolute path in a text (not a URL's ``//``, not the ``/`` of ``m/s`` or ``1/4``)
_ABS_PATH = re.compile(r"(?<![\w.:/~$-])/(?=[\w.~-])[^\s`'\"|()\[\],;]*")

#: how committed reports name the data root: its default place beside the checkout (README, ``--data``)
DATA_ROOT_NAME = "../shared/data"


def portable_paths(text: str, *, data_root: str | Path | None = None, cwd: str | Path | None = None) -> str:
    """``text`` with every absolute path named as any reader can use it: under ``data_root`` as
    ``../shared/data/REL``, under ``cwd`` (default: the working folder) relative to it, anything else (a
    scratch folder, a virtual environment) by its last component."""
    roots = []
    if data_root is not None:
        roots.append((Path(os.path.abspath(data_root)), DATA_ROOT_NAME))
    roots.append((Path(os.path.abspath(cwd or Path.cwd())), ""))

    def name(match: re.Match) -> str:
        path = Path(os.path.normpath(match.group(0)))
        for root, label in roots:
            if path == root or root in path.parents:
                rel = path.relative_to(root).as_posix()
                return "/".join(p for p in (label, "" if rel == "." else rel) if p) or "."
        return path.name or match.group(0)

    return _ABS_PATH.sub(name, text)


def _portable(value, **kw):
    """:func:`portable_paths` on every string of a JSON-like value."""
    if isinstance(value, str):
        return portable_paths(value, **kw)
    if isinstance(value, Mapping):
        return {k: _portable(v, **kw) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_portable(v, **kw) for v in value]
    return value


def _data_lines(data_info: Mapping[str, Any]) -> list[str]:
    """The report's data section."""
    lines = ["## Data", ""]
    if data_info.get("synthetic"):
        lines += ["> **The real data were not found; every number below comes from the built-in synthetic scene "
                  "(`bayes_cliff.data.synthetic.simulate`), not from ATC.** "
                  f"Looked for: `{data_info.get('looked_for')}`.",
                  ""]
    for key, value in data_info.items():
        if key in ("synthetic", "looked_for", "notes"):
            continue
        lines.append(f"- {key.replace('_', ' ')}: {value}")
    for note in data_info.get("notes", []):
        lines.append(f"- {note}")
    lines.append("")
    return lines


def _stage_time_lines(records: list[StageRecord], history: pd.DataFrame, load_s: float) -> list[str]:
    """The report's stage and wall-time section (and the history of runs into the folder)."""
    lines = ["## Stages and wall time", ""]
    rec = pd.DataFrame([dataclasses.asdict(r) for r in records], columns=["name", "wall_s", "hits", "misses",
                                                                           "reused_s", "status", "error"])
    if len(rec):
        rec = rec.rename(columns={"name": "stage", "wall_s": "wall time [s]", "hits": "cached results reused",
                                  "misses": "results computed", "reused_s": "compute time of the reused [s]"})
        lines += [markdown_table(rec, floatfmt=".1f"), ""]
    lines += [f"Data loading took {load_s:.1f} s. Wall times are on this machine (2 cores shared with other jobs, "
              "so under load). A stage whose results were cached only reloads them; the last column is what "
              "those results cost when they were computed (0 where an older cache did not record it).", ""]
    if len(history) > 1:
        lines += ["Runs into this folder (newest last):", "", markdown_table(history, floatfmt=".1f"), ""]
    return lines


def _stage_lines(records: list[StageRecord], results: Mapping[str, StageResult]) -> list[str]:
    """One section per stage: its text, figures and tables (long tables linked, not inlined)."""
    lines: list[str] = []
    for name in [r.name for r in records]:
        result = results.get(name)
        if result is None:
            continue
        lines += [f"## {result.title}", ""]
        if result.text:
            lines += [result.text.strip(), ""]
        for path, caption in result.figures:
            lines += [f"![{caption}]({path})", "", f"*{caption}*", ""]
        linked = []
        for tname, table in result.tables.items():
            if (result.inline is not None and tname not in result.inline) or len(table) > 60:
                linked.append(f"[{tname}](tables/{tname}.csv) ({len(table)} rows)")
                continue
            lines += [f"**Table `{tname}`** ([csv](tables/{tname}.csv))", "", markdown_table(table), ""]
        if linked:
            lines += ["More tables: " + ", ".join(linked) + ".", ""]
    return lines


def _settings_lines(settings: PaperSettings) -> list[str]:
    """The report's settings, versions and caching sections."""
    lines = ["## Settings", "", "| setting | value |", "| --- | --- |"]
    for key, value in settings.to_dict().items():
        lines.append(f"| {key} | `{json.dumps(value)}` |")
    lines += ["", "## Versions", "", "| library | version |", "| --- | --- |"]
    for key, value in versions().items():
        lines.append(f"| {key} | {value} |")
    lines += ["", "## Caching", "",
              "Intermediate results are cached under `cache/` (one file per result, named by a hash of the settings "
              "it depends on); rerunning the same command reuses them, a changed setting recomputes what it "
              "affects. Delete `cache/` (or pass `--no-cache`) to recompute everything.", ""]
    return lines


def write_report(out: str | Path, settings: PaperSettings, data_info: Mapping[str, Any],
                 records: list[StageRecord], results: Mapping[str, StageResult], *, total_s: float,
                 load_s: float = 0.0, command: str = "", data_root: str | Path | None = None) -> Path:
    """Write ``out/report.md`` (and ``out/results.json``) from the stage records and results; returns its path.

    Neither names the machine: absolute paths become :func:`portable_paths` (data under ``data_root``, default
    :func:`~bayes_cliff.data.paths.shared_data_dir`, as ``../shared/data/...``; the rest relative or by name).
    """
    out = Path(out)
    if data_root is None:
        from bayes_cliff.data.paths import shared_data_dir

        data_root = shared_data_dir()
    portable = functools.partial(portable_paths, data_root=data_root)
    lines: list[str] = []
    kind = "quick (smoke-test size)" if settings.quick_run else "full"
    history = read_history(out)
    longest = ""
    if len(history) > 1:
        longest = (f" (it reused cached results; the longest run into this folder took "
                   f"{history['total [min]'].max():.1f} min, see the run history below)")
    lines += [
        "# CLiFF-LHMP with bayes-cliff: data efficiency of maps of dynamics",
        "",
        f"Generated {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')} by `{command or 'bayes-cliff paper'}` "
        f"({kind} run), total wall time **{_fmt_s(total_s)}**{longest}.",
        "Reproduces the evaluation of *A Data-Efficient Approach for Long-Term Human Motion Prediction Using Maps "
        "of Dynamics* (CLiFF-LHMP): ADE/FDE against the number of training tracks for CLiFF-LHMP, an LSTM and "
        "constant velocity (CVM), errors against the prediction horizon, KL divergence between maps built from "
        "nested training sets, plus Bayesian diagnostics of the map that the paper does not have.",
        "",
    ]
    failed = [r for r in records if r.status != "ok"]
    if failed:
        lines += ["> **Incomplete run:** " + "; ".join(f"stage `{r.name}` failed ({r.error})" for r in failed), ""]

    lines += _data_lines(data_info)
    # claims
    claims = [c for r in results.values() for c in r.claims]
    if claims:
        lines += ["## The paper's claims next to this run", ""]
        lines += [markdown_table(pd.DataFrame(claims, columns=["claim", "paper", "this_run", "holds"])), ""]

    lines += _stage_time_lines(records, history, load_s)
    lines += _stage_lines(records, results)
    lines += _settings_lines(settings)
    report = out / "report.md"
    with atomic_path(report) as tmp:
        tmp.write_text(portable("\n".join(lines)))
    summary = {"settings": settings.to_dict(), "data": dict(data_info), "total_s": total_s,
               "stages": [dataclasses.asdict(r) for r in records],
               "numbers": {name: r.numbers for name, r in results.items()}}
    _save_json(_portable(summary, data_root=data_root), out / "results.json")
    return report
