"""Vanilla LSTM baseline for long-term motion prediction (equinox ``LSTMCell`` + optax Adam).

Model
    One ``LSTMCell`` and a linear read-out, run **autoregressively**: the cell reads the ``observe``
    observed displacements (metres per ``dt``, normalised per axis), then the read-out predicts the next
    displacement, which is fed back as the next input, ``horizon / dt`` times. Training feeds the model its
    own predictions too (no teacher forcing), so training and prediction run the same program and a model
    trained to 60 s can also be asked for any shorter horizon (a prefix of the same rollout).

Data
    Positions are linearly interpolated from each track on the grid of the prediction rate: the observed
    positions at ``t_a - (observe - j) dt`` (j = 0..observe, clamped at the track's first point) and the
    future at ``t_a + k dt`` (k = 1..horizon/dt), where ``a = observe`` is the anchor point, the first point
    after the observed window. Training uses every anchor ``a = s + observe`` (s = 0, stride, 2 stride, ...)
    whose future is complete; prediction anchors at point ``observe``. Tracks recorded at a rate other
    than ``1 / dt`` are first resampled to ``1 / dt`` (``Trajectories.resample``) so that ``observe`` counts
    points at the prediction rate.

Loss
    Mean squared error of the normalised per-step displacements over the whole horizon, with the model fed its own
    predictions. (On ATC, seed 0, the squared *position* error over the horizon, tried first with a slightly larger
    budget, was worse at every horizon: ADE at 10 s / 60 s of 3.1 / 12.2 m vs 1.8 / 10.1 m with 1,000 tracks,
    3.1 / 11.7 vs 2.1 / 11.3 m with 100.) Gradients are clipped to a global norm of ``clip_norm`` (1).

Budget rule (the same code and rule for 100 and for 1,000 tracks, nothing tuned per size)
    A fixed budget of ``max_steps`` Adam steps (1,500) of ``batch_size`` windows (64) drawn uniformly (with
    replacement) from the training windows, whatever the data size; ``val_fraction`` of the *tracks* (10 %, at
    least one) is held out; every ``eval_every`` steps (100) the validation loss is computed, training stops early
    after ``patience`` (5) checks without improvement, and the best-validation weights are kept. Fewer tracks thus
    see more epochs, and early stopping is what guards against over-fitting.

Everything random takes a ``jax.random`` key; the same key gives the same weights. In :func:`train`, the draw of
``tracks=N`` uses the key itself (``candidates.subset(N, key)``, the draw a map gets from the same key and the same
candidate set, :func:`training_candidates`); the validation split, initialisation and batches use
``fold_in(key, 1)``.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import os
import warnings
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from bayes_cliff.atomic import atomic_path
from bayes_cliff.errors import DataWarning, InputError, SettingsError

if TYPE_CHECKING:  # pragma: no cover
    from bayes_cliff.data.trajectories import Trajectories
    from bayes_cliff.predict.predictions import Predictions

FORMAT = "bayes-cliff-lstm"
VERSION = 1
#: relative tolerance between a dataset's rate and 1 / dt below which no resampling is done
RATE_TOLERANCE = 0.05


class TrainingDiverged(SettingsError):
    """The training loss became NaN or infinite; nothing is saved."""


@dataclass(frozen=True)
class LSTMSettings:
    """Defaults of the ``[lstm]`` table of a model TOML (units in the names' comments)."""

    observe: int = 3  # observed points at the prediction rate 1/dt
    dt: float = 1.0  # [s] prediction step
    horizon: float = 60.0  # [s] predicted (and trained) horizon
    min_duration: float = 0.0  # [s] extra filter on training tracks (complete windows are required anyway)
    hidden_size: int = 128  # paper
    learning_rate: float = 0.003  # paper (Adam)
    batch_size: int = 64  # windows per step
    max_steps: int = 1500  # fixed step budget, the same for every training-set size
    eval_every: int = 100  # steps between validation checks
    patience: int = 5  # validation checks without improvement before stopping
    val_fraction: float = 0.1  # share of tracks held out for validation (at least 1)
    window_stride: int = 1  # [points] between training anchors on one track
    clip_norm: float = 1.0  # global gradient-norm clip
    max_val_windows: int = 1024  # validation windows used (a fixed random subset when more)

    @property
    def horizon_steps(self) -> int:
        """Number of predicted steps after the anchor (``floor(horizon / dt)``)."""
        return int(math.floor(self.horizon / self.dt + 1e-9))

    def check(self) -> LSTMSettings:
        """Raise :class:`SettingsError` on values that cannot work; return self."""
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise SettingsError(f"lstm: dt must be > 0 s, got {self.dt}")
        if not (self.horizon > 0 and math.isfinite(self.horizon)) or self.horizon_steps < 1:
            raise SettingsError(f"lstm: horizon must be at least one step dt={self.dt} s, got {self.horizon}")
        ints = ("observe", "hidden_size", "batch_size", "max_steps", "eval_every", "patience", "window_stride")
        for name in (*ints, "max_val_windows"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise SettingsError(f"lstm: {name} must be a positive integer, got {value!r}")
        if not 0 < self.val_fraction < 1:
            raise SettingsError(f"lstm: val_fraction must be in (0, 1), got {self.val_fraction}")
        for name in ("learning_rate", "clip_norm"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise SettingsError(f"lstm: {name} must be a number > 0, got {value!r}")
        if self.min_duration < 0:
            raise SettingsError(f"lstm: min_duration must be >= 0 s, got {self.min_duration}")
        return self


# ---------------------------------------------------------------------------------------------------------------
# model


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


def displacements_loop(model: LSTM, norm: Normaliser, inputs: jax.Array, n_steps: int) -> jax.Array:
    """Reference for :func:`displacements`: a plain Python loop over time steps calling the cell (benchmarks)."""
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


def rollout(model: LSTM, norm: Normaliser, inputs: jax.Array, n_steps: int) -> jax.Array:
    """Batch of observed displacements (B, O, 2) [m per dt] -> future positions rel. to the anchor (B, n, 2) [m]."""
    return jnp.cumsum(displacements(model, norm, inputs, n_steps) * norm.std + norm.mean, axis=1)


def rollout_loop(model: LSTM, norm: Normaliser, inputs: jax.Array, n_steps: int) -> jax.Array:
    """:func:`rollout` through :func:`displacements_loop`."""
    return jnp.cumsum(displacements_loop(model, norm, inputs, n_steps) * norm.std + norm.mean, axis=1)


def window_losses(model: LSTM, norm: Normaliser, inputs: jax.Array, targets: jax.Array, *, loop: bool = False):
    """(B,) squared error of the normalised displacements, summed over x, y and averaged over the horizon.

    ``targets`` are future positions relative to the anchor (B, H, 2) [m]; the model runs autoregressively on its
    own predictions, so errors compound over the horizon in training as they do in prediction.
    """
    fn = displacements_loop if loop else displacements
    pred = fn(model, norm, inputs, targets.shape[1])
    steps = jnp.diff(targets, axis=1, prepend=jnp.zeros_like(targets[:, :1]))
    return jnp.mean(jnp.sum((pred - (steps - norm.mean) / norm.std) ** 2, axis=-1), axis=-1)


def loss_fn(model: LSTM, norm: Normaliser, inputs: jax.Array, targets: jax.Array, *, loop: bool = False) -> jax.Array:
    """Training loss: mean of :func:`window_losses` over the batch (dimensionless)."""
    return jnp.mean(window_losses(model, norm, inputs, targets, loop=loop))


def make_optimizer(settings: LSTMSettings) -> optax.GradientTransformation:
    """Adam with the paper's learning rate after a global-norm gradient clip."""
    return optax.chain(optax.clip_by_global_norm(settings.clip_norm), optax.adam(settings.learning_rate))


def make_train_step(optimizer: optax.GradientTransformation, batch_size: int, *, jit: bool = True, loop: bool = False):
    """A step ``(model, opt_state, norm, inputs, targets, n, key) -> (model, opt_state, loss)``.

    The batch (``batch_size`` windows, uniform with replacement among the first ``n``; rows past ``n`` are padding)
    is drawn inside the step from the full window arrays with ``key``. ``jit=False, loop=True`` is the plain
    Python-loop reference for benchmarks. (:func:`fit_arrays` uses :func:`cached_train_step` and pads the windows
    to a power of two, so repeated trainings compile once per size bucket.)
    """

    def step(model, opt_state, norm, inputs, targets, n, key):
        idx = jax.random.randint(key, (batch_size,), 0, n)
        loss, grads = eqx.filter_value_and_grad(loss_fn)(model, norm, inputs[idx], targets[idx], loop=loop)
        updates, opt_state = optimizer.update(grads, opt_state, eqx.filter(model, eqx.is_array))
        return eqx.apply_updates(model, updates), opt_state, loss

    return eqx.filter_jit(step) if jit else step


@functools.lru_cache(maxsize=16)
def cached_train_step(learning_rate: float, clip_norm: float, batch_size: int):
    """(optimizer, jitted step) for these settings, built once per process."""
    optimizer = make_optimizer(LSTMSettings(learning_rate=learning_rate, clip_norm=clip_norm))
    return optimizer, make_train_step(optimizer, batch_size)


@eqx.filter_jit
def _val_loss(model, norm, inputs, targets, n):
    """Mean window loss over the first ``n`` rows (the rest is padding)."""
    valid = jnp.arange(inputs.shape[0]) < n
    return jnp.sum(jnp.where(valid, window_losses(model, norm, inputs, targets), 0.0)) / n


def _pad_rows(a: np.ndarray) -> np.ndarray:
    """Zero rows appended up to the next power of two (at least 256): one compiled shape per size bucket."""
    size = max(256, 1 << max(a.shape[0] - 1, 0).bit_length())
    return np.concatenate([a, np.zeros((size - a.shape[0], *a.shape[1:]), a.dtype)])


#: :func:`rollout` compiled (``n_steps`` static); prediction calls it on chunks of :data:`PREDICT_CHUNK` people
rollout_jit = eqx.filter_jit(rollout)
_init_model = eqx.filter_jit(lambda hidden_size, key: LSTM(hidden_size, key=key))  # one compilation, not one per op


# ---------------------------------------------------------------------------------------------------------------
# windows from arrays


def track_windows(
    t: np.ndarray, xy: np.ndarray, *, observe: int, n_steps: int, dt: float, anchors: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Windows of one track at the given anchor indices.

    ``t`` (T,) [s], ``xy`` (T, 2) [m]. Returns observed displacements (A, observe, 2) [m per dt] between positions
    interpolated at ``t_a - (observe - j) dt`` (j = 0..observe; clamped at the first point) and future positions
    relative to the anchor point (A, n_steps, 2) [m] interpolated at ``t_a + k dt`` (k = 1..n_steps; clamped
    at the last point).
    """
    ta = t[anchors][:, None]
    t_obs = ta + dt * np.arange(-observe, 1)[None, :]
    t_fut = ta + dt * np.arange(1, n_steps + 1)[None, :]

    def at(times):
        return np.stack([np.interp(times, t, xy[:, 0]), np.interp(times, t, xy[:, 1])], axis=-1)

    obs = at(t_obs)
    obs[:, -1] = xy[anchors]  # the anchor itself, exactly
    inputs = np.diff(obs, axis=1)
    targets = at(t_fut) - xy[anchors][:, None, :]
    return inputs, targets


def windows(
    tracks: Sequence[tuple[np.ndarray, np.ndarray]], *, observe: int, n_steps: int, dt: float, stride: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All training windows with a complete future from tracks ``[(t (T,) [s], xy (T, 2) [m]), ...]``.

    Anchors are ``observe + s`` for s = 0, stride, ... (a stride longer than every track keeps only the first
    window, the one prediction uses); a window is kept if ``t_a + n_steps dt`` is within the track (1 ms slack).
    Returns inputs (N, observe, 2), targets (N, n_steps, 2) float32 and the index of each window's track (N,).
    """
    ins, outs, group = [], [], []
    for p, (tp, xyp) in enumerate(tracks):
        n = tp.shape[0]
        if n <= observe:
            continue
        anchors = np.arange(observe, n, stride)
        anchors = anchors[tp[anchors] + n_steps * dt <= tp[-1] + 1e-3]
        if anchors.size == 0:
            continue
        i, o = track_windows(tp, xyp, observe=observe, n_steps=n_steps, dt=dt, anchors=anchors)
        ins.append(i)
        outs.append(o)
        group.append(np.full(anchors.size, p))
    if not ins:
        return np.zeros((0, observe, 2), np.float32), np.zeros((0, n_steps, 2), np.float32), np.zeros(0, int)
    return (
        np.concatenate(ins).astype(np.float32),
        np.concatenate(outs).astype(np.float32),
        np.concatenate(group),
    )


def is_complete(t: np.ndarray, *, observe: int, n_steps: int, dt: float) -> bool:
    """Whether a track with times ``t`` [s] has a complete window: ``t_last - t_observe >= n_steps dt`` (1 ms)."""
    return t.shape[0] > observe and t[-1] - t[observe] + 1e-3 >= n_steps * dt


def padded_to_tracks(t: np.ndarray, xy: np.ndarray, lengths: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Padded arrays (P, T), (P, T, 2), (P,) -> ``[(t, xy), ...]`` without the padding."""
    return [(t[p, : int(n)], xy[p, : int(n)]) for p, n in enumerate(lengths)]


# ---------------------------------------------------------------------------------------------------------------
# training on arrays


@dataclass
class TrainedLSTM:
    """A trained model with everything needed to predict: weights, normalisation, settings, training record."""

    model: LSTM
    norm: Normaliser
    settings: LSTMSettings
    info: dict[str, Any] = field(default_factory=dict)
    path: str = "<memory>"


def fit_arrays(
    inputs: np.ndarray,
    targets: np.ndarray,
    groups: np.ndarray,
    settings: LSTMSettings,
    *,
    key: jax.Array,
    progress: bool = True,
) -> TrainedLSTM:
    """Train on windows (inputs (N, O, 2) [m per dt], targets (N, H, 2) [m]); ``groups`` (N,) = track of each window.

    Tracks (not windows) are split into training and validation sets, so that no track is on both sides.
    Raises :class:`SettingsError` with fewer than 2 tracks and :class:`TrainingDiverged` on a NaN loss.
    """
    from tqdm.auto import tqdm

    settings.check()
    tracks = np.unique(groups)
    if tracks.size < 2:
        raise SettingsError(
            f"lstm: {tracks.size} track(s) with a complete window; need at least 2 (train + validation)"
        )
    k_split, k_init, k_train = jax.random.split(key, 3)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(k_split)).tolist())  # host-side, from the key
    order = rng.permutation(tracks.size)
    n_val = min(max(1, round(settings.val_fraction * tracks.size)), tracks.size - 1)
    val_tracks = tracks[order[:n_val]]
    is_val = np.isin(groups, val_tracks)
    tr_in, tr_out = inputs[~is_val], targets[~is_val]
    va_in, va_out = inputs[is_val], targets[is_val]
    if va_in.shape[0] > settings.max_val_windows:
        pick = np.sort(rng.choice(va_in.shape[0], settings.max_val_windows, replace=False))
        va_in, va_out = va_in[pick], va_out[pick]

    norm = Normaliser.fit(tr_in, tr_out)
    model = _init_model(settings.hidden_size, k_init)
    optimizer, step = cached_train_step(settings.learning_rate, settings.clip_norm, settings.batch_size)
    opt_state = optimizer.init(eqx.filter(model, eqx.is_array))
    n_tr, n_va = jnp.int32(tr_in.shape[0]), jnp.int32(va_in.shape[0])
    tr_in, tr_out = jnp.asarray(_pad_rows(tr_in)), jnp.asarray(_pad_rows(tr_out))
    va_in, va_out = jnp.asarray(_pad_rows(va_in)), jnp.asarray(_pad_rows(va_out))

    best_loss, best_model, best_step, stale = math.inf, model, 0, 0
    history: list[tuple[int, float, float]] = []
    steps_done = 0
    bar = tqdm(total=settings.max_steps, desc="train-lstm", unit="step", disable=not progress, leave=False)
    history.append((0, math.nan, float(_val_loss(model, norm, va_in, va_out, n_va))))  # before training
    try:
        for i in range(settings.max_steps):
            model, opt_state, loss = step(model, opt_state, norm, tr_in, tr_out, n_tr, jax.random.fold_in(k_train, i))
            loss = float(loss)
            steps_done = i + 1
            bar.update(1)
            if not math.isfinite(loss):
                raise TrainingDiverged(
                    f"lstm: training loss became {loss} at step {steps_done} (learning rate {settings.learning_rate});"
                    " stopped, nothing saved: check the input for bad values or lower learning_rate"
                )
            if steps_done % settings.eval_every == 0 or steps_done == settings.max_steps:
                val = float(_val_loss(model, norm, va_in, va_out, n_va))
                history.append((steps_done, loss, val))
                bar.set_postfix(loss=f"{loss:.3g}", val=f"{val:.3g}")
                if not math.isfinite(val):
                    raise TrainingDiverged(f"lstm: validation loss became {val} at step {steps_done}; nothing saved")
                if val < best_loss:
                    best_loss, best_model, best_step, stale = val, model, steps_done, 0
                else:
                    stale += 1
                    if stale >= settings.patience:
                        break
    finally:
        bar.close()
    info = {
        "steps": steps_done,
        "best_step": best_step,
        "best_val_loss": best_loss,
        "stopped_early": steps_done < settings.max_steps,
        "train_windows": int(n_tr),
        "val_windows": int(n_va),
        "train_tracks": int(tracks.size - n_val),
        "val_tracks": int(n_val),
        "history": history,
    }
    return TrainedLSTM(best_model, norm, settings, info)


# ---------------------------------------------------------------------------------------------------------------
# trajectories level


def _at_rate(trajectories: Trajectories, dt: float) -> Trajectories:
    """Resample to 1/dt when the data's median rate differs from it by more than :data:`RATE_TOLERANCE`."""
    hz = float(trajectories.hz)
    if abs(hz * dt - 1.0) > RATE_TOLERANCE:
        warnings.warn(
            f"resampled {len(trajectories)} tracks from {hz:.3g} Hz to the prediction rate {1 / dt:.3g} Hz",
            DataWarning,
            stacklevel=3,
        )
        return trajectories.resample(1.0 / dt)
    return trajectories


def tracks_of(trajectories: Trajectories) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(t (T,) [s], xy (T, 2) [m]), ...]`` per person, in person_id order (views, no padding)."""
    if len(trajectories) == 0:
        return []
    f = trajectories.frame
    t = f["t"].to_numpy(np.float64)
    xy = f[["x", "y"]].to_numpy(np.float64)
    lengths = trajectories.lengths.to_numpy()
    starts = np.r_[0, np.cumsum(lengths)[:-1]]
    return [(t[a : a + n], xy[a : a + n]) for a, n in zip(starts, lengths, strict=True)]


def training_candidates(trajectories: Trajectories, settings: LSTMSettings) -> Trajectories:
    """The tracks the LSTM can train on: ``min_duration`` and at least one complete window (observe + horizon).

    ``--tracks N`` draws from exactly this set with ``Trajectories.subset(N, key)``.
    """
    settings.check()
    tr = _at_rate(trajectories, settings.dt)
    n_steps, dt = settings.horizon_steps, settings.dt
    tr = tr.min_duration(max(settings.min_duration, n_steps * dt - 1e-3))  # necessary for a complete window
    if len(tr) == 0:
        return tr
    ok = np.array([is_complete(t, observe=settings.observe, n_steps=n_steps, dt=dt) for t, _ in tracks_of(tr)])
    return tr.select(tr.person_ids[ok])


def train(
    trajectories: Trajectories,
    settings: LSTMSettings | None = None,
    *,
    key: jax.Array,
    tracks: int | None = None,
    progress: bool = True,
) -> TrainedLSTM:
    """Train the LSTM on tracks long enough for ``observe`` points + ``horizon``.

    ``tracks=N`` first draws N of those tracks with ``candidates.subset(N, key)`` (the draw a map gets for the
    same key); model initialisation, the validation split and batches use ``fold_in(key, 1)``.
    Raises :class:`SettingsError` when too few tracks are long enough.
    """
    settings = (settings or LSTMSettings()).check()
    if tracks is not None and tracks < 2:
        raise SettingsError(f"lstm: --tracks must be at least 2 (train + validation), got {tracks}")
    cand = training_candidates(trajectories, settings)
    need_s = settings.observe * settings.dt + settings.horizon
    need = max(2, tracks or 0)
    if len(cand) < need:
        raise SettingsError(
            f"lstm: found {len(cand)} track(s) of {len(trajectories)} in {trajectories.name or 'the data'} long enough"
            f" for {settings.observe} observed points + a {settings.horizon:g} s horizon (about {need_s:g} s"
            f" at dt {settings.dt:g} s); need {need}"
        )
    if tracks is not None:
        cand = cand.subset(tracks, key)
    inputs, targets, groups = windows(
        tracks_of(cand),
        observe=settings.observe,
        n_steps=settings.horizon_steps,
        dt=settings.dt,
        stride=settings.window_stride,
    )
    trained = fit_arrays(inputs, targets, groups, settings, key=jax.random.fold_in(key, 1), progress=progress)
    trained.info.update(tracks=len(cand), windows=int(inputs.shape[0]), data=trajectories.name)
    return trained


# ---------------------------------------------------------------------------------------------------------------
# file format: one .npz with a JSON header and the equinox-serialised leaves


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


# ---------------------------------------------------------------------------------------------------------------
# prediction


#: people per compiled prediction call (inputs are padded to a multiple of this: one compilation per model)
PREDICT_CHUNK = 256


def predict_tracks(trained: TrainedLSTM, tracks: Sequence[tuple[np.ndarray, np.ndarray]], *, n_steps: int):
    """Tracks ``[(t, xy), ...]`` -> (t (P, n+1) [s], xy (P, n+1, 2) [m]): step 0 = point ``observe``, then every dt.

    Every track must have more than ``observe`` points and ``n_steps`` must not exceed the trained horizon. The
    model always rolls out its trained horizon over chunks of :data:`PREDICT_CHUNK` people (one compilation) and
    the result is cut to ``n_steps``.
    """
    s = trained.settings
    o = s.observe
    if not 1 <= n_steps <= s.horizon_steps:
        raise SettingsError(f"lstm: n_steps must be in 1..{s.horizon_steps} (the trained horizon), got {n_steps}")
    ins = [track_windows(t, xy, observe=o, n_steps=1, dt=s.dt, anchors=np.array([o]))[0][0] for t, xy in tracks]
    inputs = np.stack(ins).astype(np.float32)
    pad = -len(ins) % PREDICT_CHUNK
    inputs = np.concatenate([inputs, np.zeros((pad, o, 2), np.float32)])
    rel = np.concatenate(
        [
            np.asarray(rollout_jit(trained.model, trained.norm, jnp.asarray(chunk), s.horizon_steps))
            for chunk in np.split(inputs, inputs.shape[0] // PREDICT_CHUNK)
        ]
    )[: len(ins), :n_steps].astype(np.float64)
    start = np.stack([xy[o] for _, xy in tracks])
    out_xy = np.concatenate([start[:, None], start[:, None] + rel], axis=1)
    out_t = np.array([t[o] for t, _ in tracks])[:, None] + s.dt * np.arange(n_steps + 1)[None, :]
    return out_t, out_xy


def predict(
    model_file_or_loaded: str | os.PathLike | TrainedLSTM,
    trajectories: Trajectories,
    *,
    observe: int,
    horizon: float,
    dt: float,
) -> Predictions:
    """One deterministic rollout per person (sample size 1) to the full ``horizon`` [s].

    Step 0 is point ``observe`` (the first point after the observed window) at its time; then every ``dt`` [s]
    up to ``floor(horizon / dt)`` steps, whatever the length of the track (evaluation cuts). ``observe`` and
    ``dt`` must be those the model was trained with and ``horizon`` at most its trained horizon, else
    :class:`InputError` naming the weights file. Tracks with too few points are dropped with a DataWarning.
    Data recorded at a rate more than 5 % away from ``1 / dt`` is first resampled to ``1 / dt`` (DataWarning), and
    step 0 is then point ``observe`` of the resampled track, as in training.
    """
    from bayes_cliff.predict.predictions import Predictions

    trained = model_file_or_loaded if isinstance(model_file_or_loaded, TrainedLSTM) else load(model_file_or_loaded)
    s = trained.settings
    if observe != s.observe or abs(dt - s.dt) > 1e-9 * max(1.0, s.dt) or horizon > s.horizon + 1e-9:
        raise InputError(
            trained.path,
            f"LSTM trained for observe={s.observe} points, dt={s.dt:g} s, horizon={s.horizon:g} s; asked for"
            f" observe={observe}, dt={dt:g} s, horizon={horizon:g} s (train a model for these settings)",
        )
    n_steps = int(math.floor(horizon / dt + 1e-9))
    if n_steps < 1:
        raise SettingsError(f"predict: horizon must be at least one step dt={dt:g} s, got {horizon:g}")
    tr = _at_rate(trajectories, dt) if len(trajectories) else trajectories
    tracks = tracks_of(tr)
    ok = np.array([t.shape[0] > observe for t, _ in tracks], bool)
    if not ok.all():
        warnings.warn(
            f"lstm: dropped {int((~ok).sum())} track(s) with {observe} or fewer points (nothing to predict)",
            DataWarning,
            stacklevel=2,
        )
    if not ok.any():
        raise SettingsError(f"predict: no track in {tr.name or 'the data'} has more than {observe} points")
    out_t, out_xy = predict_tracks(trained, [tk for tk, keep in zip(tracks, ok, strict=True) if keep], n_steps=n_steps)
    x = out_xy[:, None, :, 0].astype(np.float32)
    y = out_xy[:, None, :, 1].astype(np.float32)
    alive = np.ones(x.shape, bool)
    attrs = {
        "dt": float(dt),
        "horizon": float(horizon),
        "observe": int(observe),
        "weights": trained.path,
        "hidden_size": s.hidden_size,
    }
    return Predictions.from_arrays(tr.person_ids[ok], out_t, x, y, alive, "lstm", attrs)
