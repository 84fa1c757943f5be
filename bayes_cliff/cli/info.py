"""``bayes-cliff info``: what a dataset holds (people, rows, rate, track durations, extent)."""

from __future__ import annotations

import json
import math

import numpy as np

from bayes_cliff.cli import common
from bayes_cliff.data.readers import expand, read

HELP = "people, rows, sampling rate, duration quantiles, extent and tracks >= 60 s of a dataset"

#: duration quantiles reported (label -> quantile)
QUANTILES = {"min": 0.0, "q25": 0.25, "median": 0.5, "q75": 0.75, "q90": 0.9, "max": 1.0}


def add_arguments(parser) -> None:
    common.add_dataset(parser)
    common.add_json(parser)


def summary(tr) -> dict:
    """The numbers ``info`` prints, as a JSON-ready dict (durations [s], rate [Hz], extent [m])."""
    d = tr.durations().to_numpy()
    q = np.quantile(d, list(QUANTILES.values())) if len(d) else [math.nan] * len(QUANTILES)
    hz = tr.hz
    xmin, xmax, ymin, ymax = tr.extent()
    return {
        "people": tr.n_people,
        "rows": tr.n_rows,
        "hz": None if math.isnan(hz) else round(hz, 4),
        "tracks_ge_60s": int((d >= 60.0).sum()),
        "duration_median_s": round(float(q[2]), 3),
        "duration_s": {k: round(float(v), 3) for k, v in zip(QUANTILES, q, strict=True)},
        "extent_m": {"xmin": round(xmin, 3), "xmax": round(xmax, 3), "ymin": round(ymin, 3), "ymax": round(ymax, 3)},
        "time_span_s": round(float(tr.frame["t"].max() - tr.frame["t"].min()), 3),
    }


def run(args) -> int:
    files = expand(args.data)
    tr = read(args.data, args.format)
    info = {"data": str(args.data), "format": args.format, "files": len(files), **summary(tr)}
    if args.json:
        print(json.dumps(info, separators=(",", ":")))
        return 0
    d, e = info["duration_s"], info["extent_m"]
    rate = "n/a (no track has two points)" if info["hz"] is None else f"{info['hz']:.3f} Hz"
    rows = [
        ("data", f"{info['data']} ({info['files']} file{'s' if info['files'] != 1 else ''}, format {args.format})"),
        ("people", f"{info['people']:,}"),
        ("rows", f"{info['rows']:,}"),
        ("rate", rate),
        ("duration", "  ".join(f"{k} {v:.1f} s" for k, v in d.items())),
        ("extent", f"x {e['xmin']:.2f} .. {e['xmax']:.2f} m, y {e['ymin']:.2f} .. {e['ymax']:.2f} m"),
        (">= 60 s", f"{info['tracks_ge_60s']:,} tracks"),
    ]
    for label, value in rows:
        print(f"{label:<9} {value}")
    return 0
