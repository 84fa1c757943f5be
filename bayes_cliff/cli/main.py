"""The ``bayes-cliff`` command line: a thin layer over the Python API.

Each subcommand lives in ``bayes_cliff/cli/<name>.py`` with ``HELP``, ``add_arguments(parser)``
(the shared options from :mod:`bayes_cliff.cli.common`) and ``run(args) -> int``. User mistakes
(:class:`~bayes_cliff.errors.BayesCliffError`) print one line on stderr and exit with status 2; never a traceback.

This module is the only place that changes process-wide state (:func:`configure_process`): the matplotlib
backend, how warnings are shown, and (``paper`` only) JAX's persistent compilation cache. Library code never does.

Messages: a warning prints as one line ``warning: ...`` on stderr through ``tqdm.write`` (so it lands above a
progress bar, never inside one); each kind (the message with its numbers left out) prints once, and a kind that
came again gets one count line at the end of the command. ``--quiet`` (every command) keeps errors only.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import re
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
    "diagnose": "diagnose",
    "update": "update",
    "paper": "paper",
}


#: commands whose ``--out`` is a folder (every other command's ``--out`` / ``--plot`` is a file)
FOLDER_OUTPUTS = ("demo", "paper", "diagnose")

#: the range of ``--seed`` (``jax.random.key`` takes a signed 64-bit integer)
SEED_MIN, SEED_MAX = -(2**63), 2**63 - 1


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse's own convention)
        self.exit(2, f"{self.prog}: error: {message}\n")


#: numbers in a warning's text; a warning's *kind* is its category and text without them
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def _write_line(text: str) -> None:
    """One line on stderr through tqdm's writer: an open bar is cleared, the line printed, the bar redrawn."""
    from tqdm import tqdm

    tqdm.write(text, file=sys.stderr)


class WarningLog:
    """Shows the first warning of each kind as one line and counts the repeats (:meth:`summary` reports them)."""

    def __init__(self):
        self.kinds: dict[tuple[str, str], list] = {}  # kind -> [first message, count]

    def show(self, message, category, filename, lineno, file=None, line=None):
        text = " ".join(str(message).split())  # one line, whatever the library wrote
        kind = (getattr(category, "__name__", str(category)), _NUMBER.sub("#", text))
        seen = self.kinds.setdefault(kind, [text, 0])
        seen[1] += 1
        if seen[1] == 1:
            _write_line(f"warning: {text}")

    def summary(self) -> None:
        """One line per kind that came more than once: how often, and its first message (shortened)."""
        for first, n in self.kinds.values():
            if n > 1:
                short = first if len(first) <= 90 else first[:87] + "..."
                _write_line(f"warning: {n - 1} more like this one (not shown; {n} in all): {short}")


def _agg_backend() -> None:
    """Every command writes files and opens no window: matplotlib's Agg backend (no import when not loaded yet)."""
    if "matplotlib" in sys.modules:
        import matplotlib

        matplotlib.use("Agg")
    else:
        os.environ["MPLBACKEND"] = "Agg"


def configure_process(args) -> WarningLog:
    """The process-wide state of a command run: Agg backend, warnings shown by a :class:`WarningLog` (none with
    ``--quiet``), and JAX's persistent compilation cache: for ``paper`` (unless ``--no-cache``) in
    ``OUT/cache/jax``, for the other commands that compile in :func:`jax_cache_folder`. Returns the log
    (:func:`command_state` restores the warning settings afterwards)."""
    _agg_backend()
    log = WarningLog()
    warnings.showwarning = log.show
    if getattr(args, "quiet", False):
        warnings.simplefilter("ignore")
    else:  # every repeat reaches the log, which shows a kind once and counts the rest
        warnings.filterwarnings("always", category=UserWarning)
    if args.command == "paper":
        if not getattr(args, "no_cache", False):  # the run's own cache folder, unless the environment names one
            enable_jax_cache(Path(os.environ.get("JAX_COMPILATION_CACHE_DIR") or Path(args.out) / "cache" / "jax"))
    elif args.command in JAX_CACHED:
        folder = jax_cache_folder(os.environ)
        if folder is not None:
            enable_jax_cache(folder)
    return log


#: commands that compile JAX programs: they share a persistent compilation cache (:func:`jax_cache_folder`)
JAX_CACHED = ("demo", "fit", "score", "train-lstm", "predict", "kl", "update", "diagnose")


def jax_cache_folder(env) -> Path | None:
    """Where the commands keep JAX's persistent compilation cache: ``$JAX_COMPILATION_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/bayes-cliff/jax`` (``~/.cache/bayes-cliff/jax``); None when ``BAYES_CLIFF_JAX_CACHE=0``.
    A second ``predict`` of the same shapes then skips most compilation (ATC, 400 people: 12.8 s -> 6.0 s)."""
    if env.get("BAYES_CLIFF_JAX_CACHE", "1") == "0":
        return None
    if env.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(env["JAX_COMPILATION_CACHE_DIR"])
    base = Path(env["XDG_CACHE_HOME"]) if env.get("XDG_CACHE_HOME") else Path.home() / ".cache"
    return base / "bayes-cliff" / "jax"


def enable_jax_cache(folder: Path) -> None:
    """Point JAX's persistent compilation cache at ``folder`` (nothing if one is set or the folder cannot be made)."""
    import jax

    if jax.config.jax_compilation_cache_dir:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@contextlib.contextmanager
def command_state(args):
    """:func:`configure_process` for the length of one command; the warning filters and display are restored
    afterwards, and the repeated kinds are counted (also when the command fails)."""
    with warnings.catch_warnings():
        log = configure_process(args)
        try:
            yield log
        finally:
            log.summary()


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="bayes-cliff", description="CLiFF maps of dynamics and long-term human motion prediction.")
    from bayes_cliff import __version__
    from bayes_cliff.cli import common

    parser.add_argument("--version", action="version", version=f"bayes-cliff {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"bayes_cliff.cli.{module_name}")
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        common.add_quiet(p)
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
        with command_state(args):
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
