"""``bayes-cliff predict``: CLiFF-LHMP / CVM / LSTM predictions for every track of a dataset, to Parquet."""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

from bayes_cliff.errors import SettingsError

HELP = "predict every track of a dataset with CLiFF-LHMP (a map), CVM or the LSTM baseline; writes Parquet"

#: the same names as bayes_cliff.predict.methods.MODES / PRESETS (kept here so that building the parser imports no JAX)
MODES = ("default", "reference")
PRESETS = ("atc-paper", "thor")


def add_arguments(parser) -> None:
    parser.add_argument("--map", metavar="MAP", help="CLiFF map (.csv reference format or .nc); required for cliff")
    parser.add_argument("--data", required=True, metavar="PATH", help="a file or a quoted glob of files")
    parser.add_argument("--format", required=True, metavar="FMT", help="atc, atc-1hz, thor, thor-magni, eth-ucy, csv")
    parser.add_argument("--out", required=True, metavar="PRED.parquet", help="predictions file to write")
    parser.add_argument("--method", default="cliff", choices=("cliff", "cvm", "lstm"), help="default: cliff")
    parser.add_argument("--weights", metavar="WEIGHTS", help="trained LSTM (train-lstm --out); for --method lstm")
    parser.add_argument("--mode", choices=MODES,
                        help="default (true radius) or reference (the published code, quirks included)")
    parser.add_argument("--model", metavar="TOML",
                        help="model configuration whose [rollout] table sets defaults (explicit flags override it)")
    parser.add_argument("--preset", choices=PRESETS, help="the paper's protocol; explicit flags override it")
    parser.add_argument("--dt", type=float, metavar="S", help="time step [s] (default 0.4, or the preset's)")
    parser.add_argument("--horizon", type=float, metavar="S", help="prediction horizon [s] (default 12)")
    parser.add_argument("--beta", type=float, metavar="B", help="heading-blend sharpness beta [1/rad^2] (default 1)")
    parser.add_argument("--radius", type=float, metavar="M", help="sampling radius r_s [m] (default: map resolution)")
    parser.add_argument("--samples", type=int, metavar="S", help="rollouts per person (default 20)")
    parser.add_argument("--observe", type=int, metavar="N", help="observed points per person (default 8)")
    parser.add_argument("--min-duration", type=float, metavar="S", help="only tracks at least this long [s]")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default 0)")
    parser.add_argument("--plot", metavar="PNG", help="also draw some predictions over the background")
    parser.add_argument("--background", metavar="IMAGE",
                        help="background for --plot (yaml or known image; default: a known one beside the data)")


@dataclass(frozen=True)
class RolloutTable:
    """The ``[rollout]`` table of a model TOML: defaults for ``predict`` (``None`` = the preset's or built-in)."""

    preset: str | None = None
    mode: str | None = None
    dt: float | None = None
    horizon: float | None = None
    beta: float | None = None
    radius: float | None = None
    samples: int | None = None
    observe: int | None = None
    min_duration: float | None = None


def apply_model(args) -> None:
    """Fill the flags the user left out from the ``[rollout]`` table of ``--model``; then default the mode."""
    if getattr(args, "model", None):
        from bayes_cliff import config

        table = config.section(config.load(args.model), "rollout", RolloutTable(), args.model)
        for name in dataclasses.fields(table):
            value = getattr(table, name.name)
            if value is not None and getattr(args, name.name, None) is None:
                setattr(args, name.name, value)
        if args.preset is not None and args.preset not in PRESETS:
            raise SettingsError(f"{args.model}: [rollout] preset must be one of {', '.join(PRESETS)}")
        if args.mode is not None and args.mode not in MODES:
            raise SettingsError(f"{args.model}: [rollout] mode must be one of {', '.join(MODES)}")
    if args.mode is None:
        args.mode = "default"


def run(args) -> int:
    import warnings

    from tqdm import tqdm

    from bayes_cliff.predict.methods import resolve_settings

    apply_model(args)

    if args.method == "cliff" and not args.map:
        raise SettingsError("predict: --method cliff needs --map MAP")
    if args.method == "lstm" and not args.weights:
        raise SettingsError("predict: --method lstm needs --weights FILE (from bayes-cliff train-lstm)")
    resolve_settings(args.preset, dt=args.dt, horizon=args.horizon, beta=args.beta, radius=args.radius,
                     samples=args.samples, observe=args.observe, min_duration=args.min_duration)
    if not str(args.out).endswith(".parquet"):
        warnings.warn(f"predict: {args.out} does not end in .parquet (it is written as Parquet anyway)", stacklevel=1)

    import jax

    from bayes_cliff.data.readers import read
    from bayes_cliff.maps import cliffmap
    from bayes_cliff.predict.methods import predict

    with tqdm(total=4, desc="predict", unit="stage", file=sys.stderr, leave=False) as bar:
        model = None
        if args.method == "cliff":
            bar.set_postfix_str("reading map")
            model = cliffmap.read(args.map)
        elif args.method == "lstm":
            model = args.weights
        bar.update()
        bar.set_postfix_str("reading data")
        tr = read(args.data, args.format)
        bar.update()
        bar.set_postfix_str(f"{args.method} rollouts")
        pred = predict(model, tr, method=args.method, mode=args.mode, preset=args.preset, dt=args.dt,
                       horizon=args.horizon, beta=args.beta, radius=args.radius, samples=args.samples,
                       observe=args.observe, min_duration=args.min_duration, key=jax.random.key(args.seed),
                       progress=True)
        pred.ds.attrs["seed"] = int(args.seed)
        bar.update()
        bar.set_postfix_str("writing")
        pred.to_parquet(args.out)
        bar.update()
    a = pred.ds.attrs
    print(f"predicted {pred.n_people} people x {pred.n_samples} samples x {pred.n_steps} steps "
          f"({args.method}, {args.mode} mode, dt {a['dt']:g} s, horizon {a['horizon']:g} s) -> {args.out}")
    skipped = {k: a.get(k, 0) for k in ("n_min_duration", "n_short", "n_no_future", "n_standing")}
    if any(skipped.values()):
        print(f"left out of {a['n_input']} tracks: {skipped['n_min_duration']} shorter than min-duration, "
              f"{skipped['n_short']} too short for the observation window, {skipped['n_no_future']} without "
              f"dt of future, {skipped['n_standing']} standing")
    if a.get("n_outside_map"):
        print(f"{a['n_outside_map']} people start outside the map: their predictions are empty")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")

        from bayes_cliff.atomic import atomic_path
        from bayes_cliff.plot.predictions import find_background, plot_predictions

        background = find_background(args.background, args.data)
        fig = plot_predictions(tr, **{args.method: pred}, background=background)
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, dpi=150, format=Path(args.plot).suffix.lstrip(".") or "png")
        print(f"figure -> {args.plot}")
    return 0
