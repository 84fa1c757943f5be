"""The LSTM weights file: one ``.npz`` with a JSON header (format, version, settings, normaliser, training record)
and the equinox-serialised leaves of the model."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import zipfile
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from bayes_cliff.atomic import atomic_path
from bayes_cliff.errors import InputError, SettingsError
from bayes_cliff.prediction.lstm.model import LSTM, Normaliser, TrainedLSTM
from bayes_cliff.prediction.lstm.settings import LSTMSettings
from bayes_cliff.prediction.lstm.train import TrainingDiverged

FORMAT = "bayes-cliff-lstm"
VERSION = 1


def _all_finite(leaves) -> bool:
    return all(bool(np.isfinite(np.asarray(leaf)).all()) for leaf in leaves)


def save(trained: TrainedLSTM, path: str | os.PathLike) -> None:
    """Write weights + normalisation + settings + training record to one file, atomically."""
    if not _all_finite(jax.tree.leaves(eqx.filter(trained.model, eqx.is_array))):
        raise TrainingDiverged(f"{path}: refusing to save non-finite LSTM weights")
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, trained.model)
    header = {
        "format": FORMAT,
        "version": VERSION,
        "settings": dataclasses.asdict(trained.settings),
        "normaliser": {"mean": np.asarray(trained.norm.mean).tolist(), "std": np.asarray(trained.norm.std).tolist()},
        "info": trained.info,
    }
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, header=np.array(json.dumps(header)), weights=np.frombuffer(buf.getvalue(), np.uint8))


def load(path: str | os.PathLike) -> TrainedLSTM:
    """Read a file written by :func:`save`; :class:`InputError` naming the file if it is missing, corrupt, from
    another version or its weights do not fit its configuration."""
    p = str(path)
    if not Path(p).is_file():
        raise InputError(p, "LSTM weights file not found")
    try:
        with np.load(p, allow_pickle=False) as npz:
            header = json.loads(str(npz["header"]))
            raw = npz["weights"].tobytes()
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError, EOFError) as err:
        raise InputError(p, f"not a readable bayes-cliff LSTM weights file ({type(err).__name__}: {err})") from None
    fmt = header.get("format") if isinstance(header, dict) else None
    if fmt != FORMAT:
        raise InputError(p, f"not a bayes-cliff LSTM weights file (format {fmt!r}, expected {FORMAT!r})")
    if header.get("version") != VERSION:
        raise InputError(p, f"LSTM weights file version {header.get('version')!r}; this bayes-cliff reads {VERSION}")
    try:
        settings = LSTMSettings(**header["settings"]).check()
        norm = Normaliser(
            jnp.asarray(header["normaliser"]["mean"], jnp.float32),
            jnp.asarray(header["normaliser"]["std"], jnp.float32),
        )
        if norm.mean.shape != (2,) or norm.std.shape != (2,):
            raise ValueError("normaliser must have 2 values per field")
    except (KeyError, TypeError, ValueError, SettingsError) as err:
        raise InputError(p, f"LSTM settings in the file's header are not valid ({err})") from None
    try:
        like = eqx.filter_eval_shape(LSTM, settings.hidden_size, key=jax.random.key(0))  # shapes only
        model = eqx.tree_deserialise_leaves(io.BytesIO(raw), like)
    except Exception as err:  # equinox raises RuntimeError, TreePathError, ValueError, EOFError for bad bytes
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(p, f"LSTM weights do not match the configuration in the file's header ({msg})") from None
    leaves = jax.tree.leaves(eqx.filter(model, eqx.is_array)) + [norm.mean, norm.std]
    if not _all_finite(leaves) or not bool(np.all(np.asarray(norm.std) > 0)):
        raise InputError(p, "LSTM weights file holds non-finite values")
    return TrainedLSTM(model, norm, settings, header.get("info", {}), p)
