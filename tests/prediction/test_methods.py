"""predict(): settings from a preset, a configuration or a PredictSettings; the same rollouts either way."""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest

from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.prediction.methods import predict
from bayes_cliff.prediction.settings import PredictSettings, resolve_settings
from tests.prediction.test_cliff import KW, scene  # noqa: F401 (the fixture)


def test_config_and_settings_give_what_the_arguments_give(scene, tmp_path):  # noqa: F811
    cmap, tr = scene
    f = tmp_path / "m.toml"
    f.write_text("[rollout]\n" + "\n".join(f"{k} = {float(v) if k != 'samples' and k != 'observe' else v}"
                                           for k, v in KW.items()) + '\nmode = "reference"\n')
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        by_args = predict(cmap, tr, key=jax.random.key(3), mode="reference", **KW)
        by_config = predict(cmap, tr, key=jax.random.key(3), config=f)
        by_loaded = predict(cmap, tr, key=jax.random.key(3), config={"rollout": {**KW, "mode": "reference"}})
        by_settings = predict(cmap, tr, key=jax.random.key(3), mode="reference",
                              settings=resolve_settings(**KW))
    for other in (by_config, by_loaded, by_settings):
        np.testing.assert_array_equal(other.ds["x"].values, by_args.ds["x"].values)
        assert other.ds.attrs["mode"] == "reference"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        more = predict(cmap, tr, key=jax.random.key(3), config=f, samples=2)  # explicit over the table
    assert more.ds["x"].shape[1] == 2


def test_preset_names_the_predictions_and_bad_names(scene):  # noqa: F811
    cmap, tr = scene
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWarning)
        pred = predict(None, tr, method="cvm", preset="thor", settings=PredictSettings(**{**KW, "samples": 1}))
    assert pred.ds.attrs["preset"] == "thor" and pred.ds.attrs["dt"] == 1.0  # settings= over the preset's
    with pytest.raises(SettingsError, match="unknown method"):
        predict(cmap, tr, method="nope")
    with pytest.raises(SettingsError, match="unknown mode"):
        predict(cmap, tr, mode="nope", key=jax.random.key(0))


def test_bc_predict_and_evaluate_stay_callable_after_a_submodule_import():
    import subprocess
    import sys

    code = ("import bayes_cliff.prediction.settings, bayes_cliff.evaluation.metrics, inspect; "
            "import bayes_cliff as bc; "
            "print(callable(bc.predict), callable(bc.evaluate), 'config' in inspect.signature(bc.predict).parameters)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["True", "True", "True"]
