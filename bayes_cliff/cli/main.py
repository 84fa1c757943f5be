"""The ``bayes-cliff`` command line: a thin layer over the Python API.

Each subcommand lives in ``bayes_cliff/cli/<name>.py`` with ``HELP``, ``add_arguments(parser)``
(the shared options from :mod:`bayes_cliff.cli.common`) and ``run(args) -> int``. User mistakes
(:class:`~bayes_cliff.errors.BayesCliffError`) print one line on stderr and exit with status 2; never a traceback.

This module is the only place that changes process-wide state (:func:`configure_process`): the matplotlib
backend, how warnings are shown, and (``paper`` only) JAX's persistent compilation cache. Library code never does.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings
from pathlib import Path

from bayes_cliff.errors import BayesCliffError

#: subcommand name -> module under bayes_cliff.cli, in the order ``--help`` lists them
COMMANDS = {
    "demo": "demo",
    "info": "info",
    "fit": "fit",
    "score": "score",
    "train-lstm": "train_lstm",
    "predict": "predict",
    "evaluate": "evaluate",
    "kl": "kl",
    "paper": "paper",
}


#: commands whose ``--out`` is a folder (every other command's ``--out`` / ``--plot`` is a file)
FOLDER_OUTPUTS = ("demo", "paper")

#: the range of ``--seed`` (``jax.random.key`` takes a signed 64-bit integer)
SEED_MIN, SEED_MAX = -(2**63), 2**63 - 1


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse's own convention)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"warning: {message}", file=sys.stderr)


def _agg_backend() -> None:
    """Every command writes files and opens no window: matplotlib's Agg backend (no import when not loaded yet)."""
    if "matplotlib" in sys.modules:
        import matplotlib

        matplotlib.use("Agg")
    else:
        os.environ["MPLBACKEND"] = "Agg"


def configure_process(args) -> None:
    """The process-wide state of a command run: Agg backend, one-line warnings on stderr, and for ``paper``
    (unless ``--no-cache``) JAX's persistent compilation cache in ``OUT/cache/jax``."""
    _agg_backend()
    warnings.showwarning = _show_warning
    if args.command == "paper" and not getattr(args, "no_cache", False):
        from analysis.runner import enable_compilation_cache

        enable_compilation_cache(Path(args.out) / "cache" / "jax")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bayes-cliff", description="CLiFF maps of dynamics and long-term human motion prediction.")
    from bayes_cliff import __version__

    parser.add_argument("--version", action="version", version=f"bayes-cliff {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"bayes_cliff.cli.{module_name}")
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # --help, --version or a bad option: argparse has printed its one line
        return stop.code if isinstance(stop.code, int) else 2
    seed = getattr(args, "seed", None)
    if isinstance(seed, int) and not SEED_MIN <= seed <= SEED_MAX:  # jax.random.key takes a 64-bit integer
        print(f"bayes-cliff {args.command}: error: --seed must be an integer in [{SEED_MIN}, {SEED_MAX}], got {seed}",
              file=sys.stderr)
        return 2
    try:
        configure_process(args)
        if args.command not in FOLDER_OUTPUTS:  # a bad --out / --plot fails now, not after the work
            from bayes_cliff.atomic import check_target

            for name in ("out", "plot"):
                if getattr(args, name, None):
                    check_target(getattr(args, name))
        return int(args._run(args) or 0)
    except BayesCliffError as err:
        print(f"bayes-cliff {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bayes-cliff {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
