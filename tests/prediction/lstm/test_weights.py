"""The LSTM weights file: round trip, another configuration, damaged files name the file."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

from bayes_cliff.errors import InputError
from bayes_cliff.prediction import lstm


def test_save_load_round_trip_gives_identical_predictions(trained, saved, tracks):
    loaded = lstm.load(saved)
    assert loaded.settings == trained.settings and loaded.path == str(saved)
    a = lstm.predict(trained, tracks, observe=3, horizon=8.0, dt=1.0)
    b = lstm.predict(saved, tracks, observe=3, horizon=8.0, dt=1.0)
    assert np.array_equal(a.ds["x"].values, b.ds["x"].values) and np.array_equal(a.ds["y"].values, b.ds["y"].values)
    assert b.ds.attrs["weights"] == str(saved)


@pytest.mark.parametrize(("observe", "horizon", "dt"), [(4, 8.0, 1.0), (3, 8.0, 0.5), (3, 12.0, 1.0)])
def test_weights_from_another_configuration_name_the_file(saved, tracks, observe, horizon, dt):
    with pytest.raises(InputError, match="trained for observe=3") as err:
        lstm.predict(saved, tracks, observe=observe, horizon=horizon, dt=dt)
    assert str(saved) in str(err.value)


def _rewrite(src, dst, header=None, weights=None):
    with np.load(src) as npz:
        h, w = json.loads(str(npz["header"])), npz["weights"]
    if header:
        header(h)
    with open(dst, "wb") as fh:
        np.savez(fh, header=np.array(json.dumps(h)), weights=w if weights is None else weights)
    return dst


def test_bad_weights_files_raise_input_error_naming_the_file(saved, tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(saved.read_bytes()[:200])
    cases = {
        tmp_path / "missing.npz": "not found",
        garbage: "not a readable",
        truncated: "not a readable",
        _rewrite(saved, tmp_path / "v99.npz", header=lambda h: h.update(version=99)): "version 99",
        _rewrite(saved, tmp_path / "fmt.npz", header=lambda h: h.update(format="other")): "not a bayes-cliff",
        _rewrite(saved, tmp_path / "hid.npz", header=lambda h: h["settings"].update(hidden_size=32)): "do not match",
        _rewrite(saved, tmp_path / "cut.npz", weights=np.zeros(10, np.uint8)): "do not match",
    }
    for path, message in cases.items():
        with pytest.raises(InputError, match=message) as err:
            lstm.load(path)
        assert str(path) in str(err.value)
    with zipfile.ZipFile(tmp_path / "nohdr.npz", "w") as zf:
        buf = io.BytesIO()
        np.save(buf, np.zeros(3))
        zf.writestr("weights.npy", buf.getvalue())
    with pytest.raises(InputError, match="nohdr.npz"):
        lstm.load(tmp_path / "nohdr.npz")
