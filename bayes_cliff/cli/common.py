"""The options commands share, defined once: ``--data``, ``--format``, ``--seed``, ``--json``, ``--out``,
``--map-format``, and ``--quiet`` (every command: the entry point adds it).

Each ``add_*`` adds one option to a command's parser; a command passes only what differs (whether it is
required, its help text). ``--format`` takes exactly the names of :data:`bayes_cliff.data.readers.FORMATS`.
"""

from __future__ import annotations

from bayes_cliff.data.readers import FORMATS

#: the names ``--format`` accepts, in the order ``--help`` lists them
FORMAT_NAMES = tuple(FORMATS)


def add_data(parser, *, required: bool = True, default=None, metavar: str = "PATH",
             help: str = "a file or a quoted glob of files") -> None:
    """``--data``: the dataset (a file or a quoted glob of files of one format)."""
    parser.add_argument("--data", required=required, default=default, metavar=metavar, help=help)


def add_format(parser, *, required: bool = True, help: str | None = None) -> None:
    """``--format``: one of :data:`FORMAT_NAMES` (anything else: argparse's one-line error, exit status 2)."""
    parser.add_argument("--format", required=required, choices=FORMAT_NAMES, metavar="FMT",
                        help=help or f"one of: {', '.join(FORMAT_NAMES)}")


def add_dataset(parser, *, help: str = "a file or a quoted glob of files") -> None:
    """``--data`` and ``--format``, both required: the tracks a command reads."""
    add_data(parser, help=help)
    add_format(parser)


def add_seed(parser, *, help: str = "random seed (default 0)") -> None:
    """``--seed N`` (default 0); the entry point checks that it fits ``jax.random.key`` (64-bit signed)."""
    parser.add_argument("--seed", type=int, default=0, metavar="N", help=help)


def add_json(parser, *, help: str = "print one line of JSON instead of a table") -> None:
    """``--json``: machine-readable output on stdout."""
    parser.add_argument("--json", action="store_true", help=help)


def add_out(parser, *, metavar: str, help: str, required: bool = True,
            default: str | None = None) -> None:
    """``--out``: the file (or, for ``demo`` and ``paper``, the folder) a command writes."""
    parser.add_argument("--out", required=required, default=default, metavar=metavar, help=help)


#: the CSV map layouts ``--map-format`` accepts (``auto``: by the column count, 11 reference, 10 online)
MAP_FORMAT_NAMES = ("auto", "reference", "online")


def add_map_format(parser, *, help: str | None = None) -> None:
    """``--map-format``: the layout of a CSV map (auto-detected by default; NetCDF maps ignore it)."""
    parser.add_argument("--map-format", default="auto", choices=MAP_FORMAT_NAMES, metavar="LAYOUT",
                        help=help or "CSV map layout: auto (default: 11 columns reference, 10 online), reference "
                        "(x, y, θ, ρ, Σ ×4, weight, motion ratio, observation ratio) or online (the online "
                        "CLiFF-map code: x, y, ρ, θ, Σ over (ρ, θ) ×4, weight, count)")


def add_quiet(parser) -> None:
    """``--quiet``: errors only on stderr (no warnings, no progress bars); the result on stdout stays."""
    parser.add_argument("--quiet", action="store_true",
                        help="errors only on stderr: no warnings, no progress bars (the result on stdout stays)")
