"""Every named configuration in models/ is read by every stage that owns one of its tables."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from bayes_cliff import config
from bayes_cliff.cli import predict as predict_command
from bayes_cliff.errors import InputError
from bayes_cliff.maps import fit as fitting
from bayes_cliff.predict import lstm

MODELS = sorted((Path(__file__).resolve().parents[1] / "models").glob("*.toml"))


@pytest.mark.parametrize("path", MODELS, ids=[p.stem for p in MODELS])
def test_named_models_are_valid_for_every_stage(path):
    cfg = config.load(path)
    known = {"name", "description", "grid", "priors", "fit", "rollout", "lstm"}
    assert set(cfg) <= known, f"{path.name}: unknown tables {set(cfg) - known}"
    fitting.settings(cfg, str(path))
    config.section(cfg, "lstm", lstm.LSTMSettings(), str(path)).check()
    config.section(cfg, "rollout", predict_command.RolloutTable(), str(path))


def test_atc_paper_model_sets_the_papers_protocol():
    cfg = config.load(next(p for p in MODELS if p.stem == "atc-paper"))
    assert cfg["grid"]["resolution"] == 1.0 and cfg["rollout"]["preset"] == "atc-paper"
    assert cfg["lstm"]["hidden_size"] == 128 and cfg["lstm"]["learning_rate"] == 0.003


def _args(**kw):
    base = dict(model=None, preset=None, mode=None, dt=None, horizon=None, beta=None, radius=None, samples=None,
                observe=None, min_duration=None)
    return argparse.Namespace(**{**base, **kw})


def test_rollout_table_fills_only_what_the_flags_left_out(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text('[rollout]\npreset = "thor"\nbeta = 3.0\nsamples = 7\nmode = "reference"\n')
    args = _args(model=str(f), samples=2)
    predict_command.apply_model(args)
    assert (args.preset, args.beta, args.samples, args.mode) == ("thor", 3.0, 2, "reference")
    args = _args()
    predict_command.apply_model(args)
    assert args.mode == "default" and args.beta is None
    f.write_text("[rollout]\nspeed = 1\n")
    with pytest.raises(InputError, match="unknown key"):
        predict_command.apply_model(_args(model=str(f)))
