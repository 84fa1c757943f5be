"""The one configuration loader: every shipped model validates, presets are the [rollout] tables, packaging."""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import pytest

from bayes_cliff import config
from bayes_cliff.cli import predict as predict_command
from bayes_cliff.errors import InputError
from bayes_cliff.prediction import settings as ps

ROOT = Path(__file__).resolve().parents[1]
MODELS = sorted((ROOT / "models").glob("*.toml"))


@pytest.mark.parametrize("path", MODELS, ids=[p.stem for p in MODELS])
def test_named_models_are_valid_for_every_stage(path):
    cfg = config.load(path)
    tables = config.check(cfg, str(path))
    assert set(tables) == set(cfg) - {"name", "description"}
    if "lstm" in tables:
        tables["lstm"].check()
    assert config.load(path.stem) == cfg  # the shipped copy (package data) is the same file


def test_every_table_has_a_dataclass_and_unknown_tables_are_refused(tmp_path):
    assert set(config.TABLES) == {"grid", "priors", "fit", "rollout", "lstm"}
    for name in config.TABLES:
        config.defaults_of(name)
    with pytest.raises(InputError, match="unknown table"):
        config.check({"rolout": {}}, "m.toml")
    with pytest.raises(InputError, match=r"\[rollout\] dt = 'x' is not of type float"):
        config.check({"rollout": {"dt": "x"}}, "m.toml")
    with pytest.raises(InputError, match="report_horizons"):
        config.check({"rollout": {"report_horizons": ["a"]}}, "m.toml")
    with pytest.raises(InputError, match="not found"):
        config.load(tmp_path / "nope.toml")


def _args(**kw):
    base = dict(model=None, preset=None, mode=None, dt=None, horizon=None, beta=None, radius=None, samples=None,
                observe=None, min_duration=None)
    return argparse.Namespace(**{**base, **kw})


def test_cli_flags_over_the_model_table_over_the_preset(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text('[rollout]\npreset = "thor"\nbeta = 3.0\nsamples = 7\nmode = "reference"\n')
    args = _args(model=str(f), samples=2)
    s = predict_command.apply_model(args)
    assert (args.preset, args.mode, s.beta, s.samples, s.dt) == ("thor", "reference", 3.0, 2, 0.4)
    args = _args()
    s = predict_command.apply_model(args)
    assert args.mode == "default" and s == ps.PredictSettings()
    assert predict_command.apply_model(_args(model="atc-paper")) == ps.PRESETS["atc-paper"]
    assert set(predict_command.PRESETS) == set(ps.PRESETS) and set(predict_command.MODES) == set(ps.MODES)


def test_pyproject_ships_every_package_and_the_models():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(meta["packages"])
    found = {".".join(p.relative_to(ROOT).parent.parts) for p in ROOT.glob("bayes_cliff/**/__init__.py")}
    found |= {"analysis"}
    assert found | {"bayes_cliff.models"} == listed, "pyproject.toml [tool.setuptools] packages is out of date"
    assert meta["package-dir"]["bayes_cliff.models"] == "models"
    assert meta["package-data"]["bayes_cliff.models"] == ["*.toml"]
    assert set(config.model_names()) == {p.stem for p in MODELS}
