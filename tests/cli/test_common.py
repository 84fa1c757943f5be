"""The shared options: every command takes ``--format`` from readers.FORMATS, and the same --data/--seed/--json."""

from __future__ import annotations

import argparse
import importlib

import pytest

from bayes_cliff.cli import common
from bayes_cliff.cli import main as cli
from bayes_cliff.data.readers import FORMATS


def _actions(command: str) -> dict[str, argparse.Action]:
    parser = argparse.ArgumentParser()
    importlib.import_module(f"bayes_cliff.cli.{cli.COMMANDS[command]}").add_arguments(parser)
    return {a.dest: a for a in parser._actions}


@pytest.mark.parametrize("command", list(cli.COMMANDS))
def test_shared_options_are_the_same_everywhere(command):
    actions = _actions(command)
    if "format" in actions:
        assert tuple(actions["format"].choices) == tuple(FORMATS) == common.FORMAT_NAMES
        assert actions["format"].required and actions["data"].required
    if "seed" in actions:
        assert actions["seed"].type is int and actions["seed"].default == 0
    if "json" in actions:
        assert isinstance(actions["json"], argparse._StoreTrueAction)
    assert "out" in actions or command in ("info", "score")


def test_every_track_reading_command_has_data_and_format():
    readers = [c for c in cli.COMMANDS if "format" in _actions(c)]
    assert set(readers) == {"info", "fit", "score", "train-lstm", "predict", "evaluate", "update", "diagnose"}


def test_unknown_format_is_argparse_one_line_exit_2(capsys):
    assert cli.main(["info", "--data", "x.csv", "--format", "thor2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("bayes-cliff info: error: argument --format: invalid choice: 'thor2'")
    assert "atc-1hz" in err[0]


def test_help_and_version_return_zero(capsys):
    assert cli.main(["--version"]) == 0
    assert "bayes-cliff" in capsys.readouterr().out
    assert cli.main(["fit", "--help"]) == 0
    assert "--format FMT" in capsys.readouterr().out


def test_every_map_reading_command_takes_map_format():
    from bayes_cliff.maps.io import MAP_FORMATS

    assert common.MAP_FORMAT_NAMES == MAP_FORMATS
    readers = [c for c in cli.COMMANDS if {"map", "map_p"} & set(_actions(c))]
    # update reads only a NetCDF map (a CSV holds no sufficient statistics): no CSV layout to choose
    assert set(readers) - {"update"} == {"score", "predict", "kl", "diagnose"}
    readers.remove("update")
    for command in readers:
        action = _actions(command)["map_format"]
        assert tuple(action.choices) == MAP_FORMATS and action.default == "auto"
