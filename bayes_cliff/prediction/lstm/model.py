"""The LSTM model: one ``LSTMCell`` and a linear read-out run autoregressively on normalised displacements.

:class:`TrainedLSTM` bundles what prediction needs (weights, normalisation, settings, training record).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from bayes_cliff.prediction.lstm.settings import LSTMSettings


class Normaliser(eqx.Module):
    """Per-axis mean and standard deviation of the displacements [m per dt]."""

    mean: jax.Array  # (2,)
    std: jax.Array  # (2,)

    @staticmethod
    def fit(inputs: np.ndarray, targets: np.ndarray) -> Normaliser:
        """From observed displacements (N, O, 2) and future positions relative to the anchor (N, H, 2) [m]."""
        steps = np.diff(targets, axis=1, prepend=np.zeros_like(targets[:, :1]))
        pooled = np.concatenate([inputs.reshape(-1, 2), steps.reshape(-1, 2)])
        mean = pooled.mean(axis=0)
        std = np.maximum(pooled.std(axis=0), 1e-3)
        return Normaliser(jnp.asarray(mean, jnp.float32), jnp.asarray(std, jnp.float32))


class LSTM(eqx.Module):
    """One LSTM cell and a linear read-out; displacements in, displacements out (both normalised)."""

    cell: eqx.nn.LSTMCell
    head: eqx.nn.Linear
    hidden_size: int = eqx.field(static=True)

    def __init__(self, hidden_size: int, *, key: jax.Array):
        k_cell, k_head = jax.random.split(key)
        self.hidden_size = hidden_size
        self.cell = eqx.nn.LSTMCell(2, hidden_size, key=k_cell)
        self.head = eqx.nn.Linear(hidden_size, 2, key=k_head)

    def __call__(self, inputs: jax.Array, n_steps: int) -> jax.Array:
        """One track: observed displacements (O, 2) -> predicted displacements (n_steps, 2), via ``lax.scan``."""
        zeros = jnp.zeros(self.hidden_size, inputs.dtype)

        def read(state, d):
            return self.cell(d, state), None

        state, _ = jax.lax.scan(read, (zeros, zeros), inputs)

        def write(state, _):
            d = self.head(state[0])
            return self.cell(d, state), d

        _, out = jax.lax.scan(write, state, None, length=n_steps)
        return out


def displacements(model: LSTM, norm: Normaliser, inputs: jax.Array, n_steps: int) -> jax.Array:
    """Batch of observed displacements (B, O, 2) [m per dt] -> normalised predicted displacements (B, n_steps, 2)."""
    z = (inputs - norm.mean) / norm.std
    return jax.vmap(lambda seq: model(seq, n_steps))(z)


def rollout(model: LSTM, norm: Normaliser, inputs: jax.Array, n_steps: int) -> jax.Array:
    """Batch of observed displacements (B, O, 2) [m per dt] -> future positions rel. to the anchor (B, n, 2) [m]."""
    return jnp.cumsum(displacements(model, norm, inputs, n_steps) * norm.std + norm.mean, axis=1)


def window_losses(model: LSTM, norm: Normaliser, inputs: jax.Array, targets: jax.Array, *, displace=displacements):
    """(B,) squared error of the normalised displacements, summed over x, y and averaged over the horizon.

    ``targets`` are future positions relative to the anchor (B, H, 2) [m]; the model runs autoregressively on its
    own predictions, so errors compound over the horizon in training as they do in prediction. ``displace``: the
    function that runs the model (:func:`displacements`; the plain-loop reference in :mod:`bayes_cliff.loops.lstm`).
    """
    pred = displace(model, norm, inputs, targets.shape[1])
    steps = jnp.diff(targets, axis=1, prepend=jnp.zeros_like(targets[:, :1]))
    return jnp.mean(jnp.sum((pred - (steps - norm.mean) / norm.std) ** 2, axis=-1), axis=-1)


def loss_fn(model: LSTM, norm: Normaliser, inputs: jax.Array, targets: jax.Array, *,
            displace=displacements) -> jax.Array:
    """Training loss: mean of :func:`window_losses` over the batch (dimensionless)."""
    return jnp.mean(window_losses(model, norm, inputs, targets, displace=displace))


#: :func:`rollout` compiled (``n_steps`` static); prediction calls it on chunks of people of one shape
rollout_jit = eqx.filter_jit(rollout)
init_model = eqx.filter_jit(lambda hidden_size, key: LSTM(hidden_size, key=key))  # one compilation, not one per op


@dataclass
class TrainedLSTM:
    """A trained model with everything needed to predict: weights, normalisation, settings, training record."""

    model: LSTM
    norm: Normaliser
    settings: LSTMSettings
    info: dict[str, Any] = field(default_factory=dict)
    path: str = "<memory>"
