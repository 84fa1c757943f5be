"""``bayes-cliff predict``: CLiFF-LHMP / CVM / LSTM predictions for every track of a dataset, to Parquet."""

from __future__ import annotations

import sys

from bayes_cliff.cli import common
from bayes_cliff.errors import SettingsError
from bayes_cliff.prediction.settings import MODES, PRESETS  # no JAX: the parser needs only the names

HELP = "predict every track of a dataset with CLiFF-LHMP (a map), CVM or the LSTM baseline; writes Parquet"

def add_arguments(parser) -> None:
    parser.add_argument("--map", metavar="MAP", help="CLiFF map (.csv reference format or .nc); required for cliff")
    common.add_map_format(parser)
    common.add_dataset(parser)
    common.add_out(parser, metavar="PRED.parquet", help="predictions file to write")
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
    common.add_seed(parser)
    parser.add_argument("--plot", metavar="PNG", help="also draw some predictions over the background")
    parser.add_argument("--background", metavar="IMAGE",
                        help="background for --plot (yaml or known image; default: a known one beside the data)")


def apply_model(args):
    """The settings of the flags over the ``[rollout]`` table of ``--model`` over the preset
    (:func:`bayes_cliff.prediction.settings.resolve_settings`); sets ``args.preset`` and ``args.mode`` to those in force
    and returns the :class:`~bayes_cliff.prediction.settings.PredictSettings`."""
    from bayes_cliff.prediction.settings import resolve_mode, resolve_preset, resolve_settings

    model = getattr(args, "model", None)
    args.preset = resolve_preset(args.preset, config=model)
    args.mode = resolve_mode(args.mode, preset=args.preset, config=model)
    return resolve_settings(args.preset, config=model, dt=args.dt, horizon=args.horizon, beta=args.beta,
                            radius=args.radius, samples=args.samples, observe=args.observe,
                            min_duration=args.min_duration)


def run(args) -> int:
    import warnings

    from tqdm import tqdm

    settings = apply_model(args)

    if args.method == "cliff" and not args.map:
        raise SettingsError("predict: --method cliff needs --map MAP")
    if args.method == "lstm" and not args.weights:
        raise SettingsError("predict: --method lstm needs --weights FILE (from bayes-cliff train-lstm)")
    if not str(args.out).endswith(".parquet"):
        warnings.warn(f"predict: {args.out} does not end in .parquet (it is written as Parquet anyway)", stacklevel=1)

    import jax

    from bayes_cliff.data.readers import read
    from bayes_cliff.maps import io as map_files
    from bayes_cliff.prediction.methods import predict

    quiet = getattr(args, "quiet", False)
    with tqdm(total=4, desc="predict", unit="stage", file=sys.stderr, leave=False, disable=quiet) as bar:
        model = None
        if args.method == "cliff":
            bar.set_postfix_str("reading map")
            model = map_files.read(args.map, map_format=getattr(args, "map_format", "auto"))
        elif args.method == "lstm":
            model = args.weights
        bar.update()
        bar.set_postfix_str("reading data")
        tr = read(args.data, args.format)
        bar.update()
        bar.set_postfix_str(f"{args.method} rollouts")
        pred = predict(model, tr, method=args.method, mode=args.mode, preset=args.preset, settings=settings,
                       key=jax.random.key(args.seed), progress=not quiet)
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
        from bayes_cliff.plot import find_background, plot_predictions, save_figure

        background = find_background(args.background, args.data)
        save_figure(plot_predictions(tr, **{args.method: pred}, background=background), args.plot)
        print(f"figure -> {args.plot}")
    return 0
