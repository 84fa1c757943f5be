"""``bayes-cliff train-lstm``: train the vanilla LSTM baseline and save it to one weights file, with its training
curves (``WEIGHTS`` with the suffix ``.curves.csv`` and ``.curves.png``) next to it."""

from __future__ import annotations

import dataclasses
import sys

from bayes_cliff.cli import common

HELP = "Train the vanilla LSTM baseline; save weights, normalisation and settings to one file."

#: command-line flag (argparse dest) -> LSTMSettings field; unset flags keep the model TOML's value
_OVERRIDES = {
    "observe": "observe",
    "horizon": "horizon",
    "dt": "dt",
    "min_duration": "min_duration",
    "max_steps": "max_steps",
    "hidden_size": "hidden_size",
    "patience": "patience",
}


def curves_paths(weights) -> tuple:
    """(CSV, PNG) paths of the training curves of a weights file: ``w.npz`` -> ``w.curves.csv``, ``w.curves.png``."""
    from pathlib import Path

    w = Path(weights)
    stem = w.with_suffix("") if w.suffix else w
    return stem.with_name(stem.name + ".curves.csv"), stem.with_name(stem.name + ".curves.png")


def write_curves(trained, weights) -> tuple:
    """Write the curves of ``trained`` next to ``weights`` (:func:`curves_paths`); return the two paths."""
    from bayes_cliff.atomic import atomic_path
    from bayes_cliff.plot import save_figure
    from bayes_cliff.plot.training import training_curves
    from bayes_cliff.prediction.lstm import curves_table

    csv, png = curves_paths(weights)
    table = curves_table(trained.info)
    with atomic_path(csv) as tmp:
        table.to_csv(tmp, index=False)
    info = trained.info
    label = f"{info.get('tracks', '?')} tracks, stopped by {info.get('stop_reason', '?')}"
    save_figure(training_curves({label: table}), png)
    return csv, png


def add_arguments(parser) -> None:
    common.add_dataset(parser, help="track file or a quoted glob of files of one format")
    common.add_out(parser, metavar="WEIGHTS", help="weights file to write (npz: weights + normalisation + settings)")
    parser.add_argument(
        "--tracks",
        type=int,
        default=None,
        help="train on N tracks drawn at random (with --seed) from those long enough",
    )
    common.add_seed(parser, help="random seed: track draw, initialisation, batches (default 0)")
    parser.add_argument(
        "--model", default=None, help="model TOML with an [lstm] table (e.g. models/lstm-atc-paper.toml)"
    )
    parser.add_argument("--observe", type=int, default=None, help="observed points at the prediction rate (default 3)")
    parser.add_argument("--horizon", type=float, default=None, help="trained horizon [s] (default 60)")
    parser.add_argument("--dt", type=float, default=None, help="prediction step [s] (default 1)")
    parser.add_argument("--min-duration", type=float, default=None, help="only tracks at least this long [s]")
    parser.add_argument("--max-steps", type=int, default=None, help="training step budget (default from [lstm])")
    parser.add_argument("--hidden-size", type=int, default=None, help="LSTM hidden size (default 128)")
    parser.add_argument("--patience", type=int, default=None,
                        help="validation checks without improvement before stopping (default from [lstm])")
    parser.add_argument("--no-curves", action="store_true",
                        help="do not write the training curves (by default WEIGHTS.curves.csv and WEIGHTS.curves.png,"
                             " the suffix of WEIGHTS replaced: train and validation loss, smoothed validation loss and"
                             " learning rate at every validation check)")


def run(args) -> int:
    import jax

    from bayes_cliff import config
    from bayes_cliff.data.readers import read
    from bayes_cliff.prediction import lstm

    model_path = str(args.model) if args.model else "<defaults>"
    settings = config.table(config.load(args.model), "lstm", source=model_path)
    overrides = {field: getattr(args, dest) for dest, field in _OVERRIDES.items() if getattr(args, dest) is not None}
    settings = dataclasses.replace(settings, **overrides).check()
    trajectories = read(args.data, args.format)
    trained = lstm.train(trajectories, settings, key=jax.random.key(args.seed), tracks=args.tracks,
                         progress=not getattr(args, "quiet", False))
    trained.info.update(seed=args.seed, model=model_path)
    lstm.save(trained, args.out)
    curves = () if args.no_curves else write_curves(trained, args.out)
    info = trained.info
    print(
        f"trained LSTM on {info['tracks']} tracks ({info['train_windows']} training / {info['val_windows']} validation"
        f" windows): {info['steps']} of at most {settings.max_steps} steps, ended by the {info['stop_reason']}"
        f" ({len(info['lr_cuts'])} learning-rate cut(s), final {info['final_learning_rate']:.3g}); best validation"
        f" loss {info['best_val_loss']:.4g} at step {info['best_step']}; wrote {args.out}"
        + (f", curves {curves[0]} and {curves[1]}" if curves else ""),
        file=sys.stdout,
    )
    return 0
