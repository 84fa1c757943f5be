"""`bayes-cliff demo`: its options (shared --out/--seed) and checks; the full run: tests/test_determinism.py."""

from __future__ import annotations

import argparse

from bayes_cliff.cli import demo
from bayes_cliff.cli import main as cli


def test_options():
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    args = parser.parse_args([])
    assert (args.out, args.people, args.seed, args.no_lstm) == ("demo", 500, 0, False)
    assert demo.HORIZONS[-1] == demo.PREDICT["horizon"]


def test_too_few_people_is_one_line(tmp_path, capsys):
    assert cli.main(["demo", "--people", "5", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == ("bayes-cliff demo: error: --people must be at least 20 (the demo splits them into training and "
                       "test people)")
    assert not (tmp_path / "d").exists()


def test_stages_are_timed_and_announced(capsys):
    stage = demo._Stages()
    with stage("one"):
        pass
    assert capsys.readouterr().out == "[demo] one ...\n" and stage.seconds["one"] >= 0


def test_lstm_note_only_when_the_lstm_is_behind_cvm_at_the_shortest_horizon():
    import pandas as pd

    t = pd.DataFrame({"method": ["cvm", "lstm", "cvm", "lstm"], "horizon_s": [4.0, 4.0, 8.0, 8.0],
                      "ade_mean": [0.30, 0.74, 1.1, 1.0]})
    note = demo.lstm_note(t, 400)
    assert note.startswith("[demo] note: the LSTM is behind CVM at 4 s (ADE 0.74 vs 0.30 m)") and "\n" not in note
    assert demo.lstm_note(t.assign(ade_mean=[0.3, 0.3, 1.1, 2.0]), 400) is None
    assert demo.lstm_note(t[t["method"] == "cvm"], 400) is None  # --no-lstm
