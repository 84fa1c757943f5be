"""Reduce-on-plateau and early stopping on a smoothed validation curve: exact small cases by hand."""

from __future__ import annotations

import dataclasses

import pytest

from bayes_cliff.errors import SettingsError
from bayes_cliff.prediction import lstm

S = lstm.LSTMSettings(learning_rate=0.004, val_smoothing=0.5, min_improvement=0.1, lr_factor=0.5, lr_patience=2,
                      patience=5, min_learning_rate=0.001)


def run(values, settings=S):
    p = lstm.Plateau.start(settings)
    out = []
    for v in values:
        p = p.update(v, settings)
        out.append(p)
    return out


def test_smoothing_improvement_cuts_and_stop_by_hand():
    # smoothed: 10, 0.5*10+0.5*8=9 (not < 10*0.9=9: stale 1), 0.5*9+0.5*7=8 (< 9: improves), then flat at 8
    ps = run([10.0, 8.0, 7.0, 8.0, 8.0, 8.0, 8.0, 8.0])
    assert [p.smoothed for p in ps[:3]] == [10.0, 9.0, 8.0]
    assert [p.stale for p in ps] == [0, 1, 0, 1, 2, 3, 4, 5]
    # lr_patience 2: cut at the 2nd and 4th stale check; the 3rd cut would go below min_learning_rate 0.001 -> kept
    assert [p.learning_rate for p in ps] == [0.004, 0.004, 0.004, 0.004, 0.002, 0.002, 0.001, 0.001]
    assert [p.cut for p in ps] == [False, False, False, False, True, False, True, False]
    assert [p.stop for p in ps] == [False] * 7 + [True]


def test_one_noisy_check_does_not_stop_and_constant_schedule_never_cuts():
    raw = dataclasses.replace(S, val_smoothing=0.0, min_improvement=0.0, patience=2, lr_schedule="constant")
    ps = run([5.0, 6.0, 4.0, 4.5, 3.9], raw)  # a bad check between improvements resets nothing but is forgiven
    assert [p.stale for p in ps] == [0, 1, 0, 1, 0]
    assert not any(p.stop for p in ps) and {p.learning_rate for p in ps} == {0.004}
    assert run([5.0, 5.0, 5.0], raw)[-1].stop


@pytest.mark.parametrize("field,value", [("lr_schedule", "cosine"), ("val_smoothing", 1.0), ("lr_factor", 0.0),
                                         ("min_improvement", -0.1), ("lr_patience", 0), ("min_learning_rate", 0.0)])
def test_bad_schedule_settings_are_settings_errors(field, value):
    with pytest.raises(SettingsError, match=field):
        dataclasses.replace(S, **{field: value}).check()
