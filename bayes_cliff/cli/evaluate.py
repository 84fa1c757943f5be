"""``bayes-cliff evaluate``: ADE/FDE per horizon of a predictions file against the dataset, to METRICS.csv."""

from __future__ import annotations

import json
import math

from bayes_cliff.cli import common
from bayes_cliff.errors import SettingsError
from bayes_cliff.prediction.settings import MODES  # no JAX

HELP = "ADE/FDE (mean and best-of-k), NLL, energy score and alive share per horizon; writes METRICS.csv"


def add_arguments(parser) -> None:
    parser.add_argument("--pred", required=True, metavar="PRED.parquet", help="predictions (bayes-cliff predict)")
    common.add_dataset(parser, help="the dataset the predictions are of")
    common.add_out(parser, metavar="METRICS.csv", help="table to write")
    parser.add_argument("--horizons", metavar="S,S,...",
                        help="report horizons [s] (default: the preset's, or every whole second)")
    parser.add_argument("--mode", choices=MODES, help="scoring rules (default: the predictions')")
    parser.add_argument("--protocol", choices=("paper", "complete"), default="paper",
                        help="paper: a stopped rollout is scored up to its last point (the paper's rule, default); "
                             "complete: every person whose track reaches the horizon, every sample, a stopped "
                             "rollout held at its last position")
    common.add_json(parser, help="print the rows as one line of JSON")


def _horizons(text: str | None):
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise SettingsError(f"evaluate: --horizons must be numbers separated by commas, got {text!r}") from None


def run(args) -> int:
    from bayes_cliff.atomic import atomic_path
    from bayes_cliff.data.readers import read
    from bayes_cliff.evaluation.metrics import evaluate
    from bayes_cliff.prediction.predictions import Predictions

    horizons = _horizons(args.horizons)
    pred = Predictions.read_parquet(args.pred)
    tr = read(args.data, args.format)
    table = evaluate(pred, tr, horizons=horizons, mode=args.mode, protocol=args.protocol)
    with atomic_path(args.out) as tmp:
        table.to_csv(tmp, index=False, float_format="%.6g")
    if args.json:
        rows = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()}
                for r in table.to_dict(orient="records")]
        print(json.dumps(rows, separators=(",", ":"), default=lambda v: v.item() if hasattr(v, "item") else str(v)))
    else:
        print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
        print(f"-> {args.out}")
    return 0
