"""Plain-loop references of the LSTM, for tests and benchmarks only: a Python loop over time steps calling the
cell, where :mod:`bayes_cliff.prediction.lstm.model` uses ``lax.scan``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from bayes_cliff.prediction.lstm.model import LSTM, Normaliser
from bayes_cliff.prediction.lstm.train import make_train_step


def displacements_loop(model: LSTM, norm: Normaliser, inputs: jax.Array, n_steps: int) -> jax.Array:
    """Reference for :func:`~bayes_cliff.prediction.lstm.model.displacements`: observed displacements (B, O, 2)
    [m per dt] -> normalised predicted displacements (B, n_steps, 2), one cell call per time step."""
    z = (inputs - norm.mean) / norm.std
    h = jnp.zeros((z.shape[0], model.hidden_size), z.dtype)
    state = (h, h)
    cell, head = jax.vmap(model.cell), jax.vmap(model.head)
    for j in range(z.shape[1]):
        state = cell(z[:, j], state)
    outs = []
    for _ in range(n_steps):
        d = head(state[0])
        outs.append(d)
        state = cell(d, state)
    return jnp.stack(outs, axis=1)


def rollout_loop(model: LSTM, norm: Normaliser, inputs: jax.Array, n_steps: int) -> jax.Array:
    """:func:`~bayes_cliff.prediction.lstm.model.rollout` through :func:`displacements_loop`: future positions
    relative to the anchor (B, n_steps, 2) [m]."""
    return jnp.cumsum(displacements_loop(model, norm, inputs, n_steps) * norm.std + norm.mean, axis=1)


def make_train_step_loop(optimizer: optax.GradientTransformation, batch_size: int):
    """The training step of :func:`~bayes_cliff.prediction.lstm.train.make_train_step`, eager and through
    :func:`displacements_loop` (the plain-Python reference of the benchmark)."""
    return make_train_step(optimizer, batch_size, jit=False, displace=displacements_loop)
