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
    Mean squared position error over the whole horizon, positions = cumulative sum of the de-normalised
    displacements, in units of the displacement standard deviation (the quantity ADE/FDE measure).

Budget rule (the same code and rule for 100 and for 1,000 tracks, nothing tuned per size)
    A fixed budget of ``max_steps`` Adam steps of ``batch_size`` windows drawn uniformly (with replacement)
    from the training windows, whatever the data size; ``val_fraction`` of the *tracks* (at least one) is
    held out; every ``eval_every`` steps the validation loss is computed and training stops early after
    ``patience`` evaluations without improvement; the best-validation weights are kept. Fewer tracks thus
    see more epochs, and early stopping is what guards against over-fitting.

Everything random takes a ``jax.random`` key; the same key gives the same weights.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .atomic import atomic_path
from .errors import DataWarning, InputError, SettingsError

if TYPE_CHECKING:  # pragma: no cover
    from .predictions import Predictions
    from .trajectories import Trajectories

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
    eval_every: int = 50  # steps between validation checks
    patience: int = 6  # validation checks without improvement before stopping
    val_fraction: float = 0.1  # share of tracks held out for validation (at least 1)
    window_stride: int = 1  # [points] between training anchors on one track
    clip_norm: float = 1.0  # global gradient-norm clip
    max_val_windows: int = 2048  # validation windows used (a fixed random subset when more)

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
        for name in ("observe", "hidden_size", "batch_size", "max_steps", "eval_every", "patience", "window_stride"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise SettingsError(f"lstm: {name} must be a positive integer, got {value!r}")
        if not 0 < self.val_fraction < 1:
            raise SettingsError(f"lstm: val_fraction must be in (0, 1), got {self.val_fraction}")
        if not self.learning_rate > 0:
            raise SettingsError(f"lstm: learning_rate must be > 0, got {self.learning_rate}")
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


def rollout(model: LSTM, norm: Normaliser, inputs: jax.Array, n_steps: int) -> jax.Array:
    """Batch of observed displacements (B, O, 2) [m per dt] -> future positions rel. to the anchor (B, n, 2) [m]."""
    z = (inputs - norm.mean) / norm.std
    out = jax.vmap(lambda seq: model(seq, n_steps))(z)
    return jnp.cumsum(out * norm.std + norm.mean, axis=1)


def rollout_loop(model: LSTM, norm: Normaliser, inputs: jax.Array, n_steps: int) -> jax.Array:
    """Reference for :func:`rollout`: a plain Python loop over time steps calling the cell (for benchmarks/tests)."""
    z = (inputs - norm.mean) / norm.std
    batch = z.shape[0]
    h = jnp.zeros((batch, model.hidden_size), z.dtype)
    state = (h, h)
    cell = jax.vmap(model.cell)
    for j in range(z.shape[1]):
        state = cell(z[:, j], state)
    outs = []
    for _ in range(n_steps):
        d = jax.vmap(model.head)(state[0])
        outs.append(d)
        state = cell(d, state)
    out = jnp.stack(outs, axis=1)
    return jnp.cumsum(out * norm.std + norm.mean, axis=1)


def loss_fn(model: LSTM, norm: Normaliser, inputs: jax.Array, targets: jax.Array, *, loop: bool = False) -> jax.Array:
    """Mean squared position error over the horizon, in units of the mean displacement std (dimensionless)."""
    fn = rollout_loop if loop else rollout
    pred = fn(model, norm, inputs, targets.shape[1])
    scale = jnp.mean(norm.std)
    return jnp.mean(jnp.sum((pred - targets) ** 2, axis=-1)) / scale**2


def make_optimizer(settings: LSTMSettings) -> optax.GradientTransformation:
    """Adam with the paper's learning rate after a global-norm gradient clip."""
    return optax.chain(optax.clip_by_global_norm(settings.clip_norm), optax.adam(settings.learning_rate))


def make_train_step(optimizer: optax.GradientTransformation, batch_size: int, *, jit: bool = True, loop: bool = False):
    """A step ``(model, opt_state, norm, inputs, targets, key) -> (model, opt_state, loss)``.

    The batch (``batch_size`` windows, uniform with replacement) is drawn inside the step from the full window
    arrays with ``key``. ``jit=False, loop=True`` is the plain Python-loop reference for benchmarks.
    """

    def step(model, opt_state, norm, inputs, targets, key):
        idx = jax.random.randint(key, (batch_size,), 0, inputs.shape[0])
        loss, grads = eqx.filter_value_and_grad(loss_fn)(model, norm, inputs[idx], targets[idx], loop=loop)
        updates, opt_state = optimizer.update(grads, opt_state, eqx.filter(model, eqx.is_array))
        return eqx.apply_updates(model, updates), opt_state, loss

    return eqx.filter_jit(step) if jit else step


@eqx.filter_jit
def _val_loss(model, norm, inputs, targets):
    return loss_fn(model, norm, inputs, targets)


_predict_jit = eqx.filter_jit(rollout)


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


def windows_from_padded(
    t: np.ndarray, xy: np.ndarray, lengths: np.ndarray, *, observe: int, n_steps: int, dt: float, stride: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All training windows with a complete future: padded ``t`` (P, T), ``xy`` (P, T, 2), ``lengths`` (P,).

    Anchors are ``observe + s`` for s = 0, stride, ...; a window is kept if ``t_a + n_steps dt`` is within the
    track (1 ms slack). Returns inputs (N, observe, 2), targets (N, n_steps, 2) float32 and the track index (N,).
    """
    ins, outs, group = [], [], []
    for p in range(t.shape[0]):
        n = int(lengths[p])
        tp, xyp = t[p, :n], xy[p, :n]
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


def complete_mask(t: np.ndarray, lengths: np.ndarray, *, observe: int, n_steps: int, dt: float) -> np.ndarray:
    """(P,) bool: tracks with at least one complete window (``t_last - t_observe >= n_steps dt``, 1 ms slack)."""
    ok = lengths > observe
    idx = np.clip(np.minimum(observe, lengths - 1), 0, None)
    rows = np.arange(t.shape[0])
    span = t[rows, np.maximum(lengths - 1, 0)] - t[rows, idx]
    return ok & (span + 1e-3 >= n_steps * dt)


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
        raise SettingsError(f"lstm: {tracks.size} track(s) with a complete window; need at least 2 (train + validation)")
    k_split, k_init, k_train, k_val = jax.random.split(key, 4)
    order = np.asarray(jax.random.permutation(k_split, tracks.size))
    n_val = min(max(1, round(settings.val_fraction * tracks.size)), tracks.size - 1)
    val_tracks = tracks[order[:n_val]]
    is_val = np.isin(groups, val_tracks)
    tr_in, tr_out = inputs[~is_val], targets[~is_val]
    va_in, va_out = inputs[is_val], targets[is_val]
    if va_in.shape[0] > settings.max_val_windows:
        pick = np.sort(np.asarray(jax.random.choice(k_val, va_in.shape[0], (settings.max_val_windows,), replace=False)))
        va_in, va_out = va_in[pick], va_out[pick]

    norm = Normaliser.fit(tr_in, tr_out)
    model = LSTM(settings.hidden_size, key=k_init)
    optimizer = make_optimizer(settings)
    opt_state = optimizer.init(eqx.filter(model, eqx.is_array))
    step = make_train_step(optimizer, settings.batch_size)
    tr_in, tr_out = jnp.asarray(tr_in), jnp.asarray(tr_out)
    va_in, va_out = jnp.asarray(va_in), jnp.asarray(va_out)

    best_loss, best_model, best_step, stale = math.inf, model, 0, 0
    history: list[tuple[int, float, float]] = []
    steps_done = 0
    bar = tqdm(total=settings.max_steps, desc="train-lstm", unit="step", disable=not progress, leave=False)
    try:
        for i in range(settings.max_steps):
            model, opt_state, loss = step(model, opt_state, norm, tr_in, tr_out, jax.random.fold_in(k_train, i))
            loss = float(loss)
            steps_done = i + 1
            bar.update(1)
            if not math.isfinite(loss):
                raise TrainingDiverged(
                    f"lstm: training loss became {loss} at step {steps_done} (learning rate {settings.learning_rate});"
                    " stopped, nothing saved: check the input for bad values or lower learning_rate"
                )
            if steps_done % settings.eval_every == 0 or steps_done == settings.max_steps:
                val = float(_val_loss(model, norm, va_in, va_out))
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
        "train_windows": int(tr_in.shape[0]),
        "val_windows": int(va_in.shape[0]),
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
        warnings.warn(f"resampled {len(trajectories)} tracks from {hz:.3g} Hz to the prediction rate {1 / dt:.3g} Hz",
                      DataWarning, stacklevel=3)
        return trajectories.resample(1.0 / dt)
    return trajectories


def _arrays(trajectories: Trajectories) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    values, lengths = trajectories.padded(columns=("t", "x", "y"))
    return values[..., 0], values[..., 1:3], np.asarray(lengths)


def training_candidates(trajectories: Trajectories, settings: LSTMSettings) -> Trajectories:
    """The tracks the LSTM can train on: ``min_duration`` and at least one complete window (observe + horizon).

    ``--tracks N`` draws from exactly this set with ``Trajectories.subset(N, key)``.
    """
    settings.check()
    tr = _at_rate(trajectories, settings.dt)
    if settings.min_duration > 0:
        tr = tr.min_duration(settings.min_duration)
    if len(tr) == 0:
        return tr
    t, _, lengths = _arrays(tr)
    ok = complete_mask(t, lengths, observe=settings.observe, n_steps=settings.horizon_steps, dt=settings.dt)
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
        if tracks < 2:
            raise SettingsError(f"lstm: --tracks must be at least 2 (train + validation), got {tracks}")
        cand = cand.subset(tracks, key)
    t, xy, lengths = _arrays(cand)
    inputs, targets, groups = windows_from_padded(
        t, xy, lengths, observe=settings.observe, n_steps=settings.horizon_steps, dt=settings.dt,
        stride=settings.window_stride,
    )
    trained = fit_arrays(inputs, targets, groups, settings, key=jax.random.fold_in(key, 1), progress=progress)
    trained.info.update(tracks=len(cand), windows=int(inputs.shape[0]), data=trajectories.name)
    return trained


# ---------------------------------------------------------------------------------------------------------------
# file format: one .npz with a JSON header and the equinox-serialised leaves


def save(trained: TrainedLSTM, path: str | os.PathLike) -> None:
    """Write weights + normalisation + settings + training record to one file, atomically."""
    leaves = jax.tree.leaves(eqx.filter(trained.model, eqx.is_array))
    if not all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in leaves):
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
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise InputError(p, f"not a bayes-cliff LSTM weights file (format {header.get('format')!r})")
    if header.get("version") != VERSION:
        raise InputError(p, f"LSTM weights file version {header.get('version')!r}; this bayes-cliff reads {VERSION}")
    try:
        settings = LSTMSettings(**header["settings"]).check()
        norm = Normaliser(jnp.asarray(header["normaliser"]["mean"], jnp.float32),
                          jnp.asarray(header["normaliser"]["std"], jnp.float32))
        if norm.mean.shape != (2,) or norm.std.shape != (2,):
            raise ValueError("normaliser must have 2 values per field")
        like = LSTM(settings.hidden_size, key=jax.random.key(0))
        model = eqx.tree_deserialise_leaves(io.BytesIO(raw), like)
    except (KeyError, TypeError, ValueError, SettingsError, RuntimeError) as err:
        raise InputError(p, f"LSTM weights do not match the configuration in the file's header ({err})") from None
    leaves = jax.tree.leaves(eqx.filter(model, eqx.is_array)) + [norm.mean, norm.std]
    if not all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in leaves) or not bool(jnp.all(norm.std > 0)):
        raise InputError(p, "LSTM weights file holds non-finite values")
    return TrainedLSTM(model, norm, settings, header.get("info", {}), p)


# ---------------------------------------------------------------------------------------------------------------
# prediction


def predict_arrays(trained: TrainedLSTM, t: np.ndarray, xy: np.ndarray, lengths: np.ndarray, *, n_steps: int):
    """Padded tracks -> (t (P, n+1) [s], xy (P, n+1, 2) [m]): step 0 = point ``observe``, then every dt.

    Every track must have more than ``observe`` points.
    """
    s = trained.settings
    o = s.observe
    ins = []
    for p in range(t.shape[0]):
        n = int(lengths[p])
        i, _ = track_windows(t[p, :n], xy[p, :n], observe=o, n_steps=1, dt=s.dt, anchors=np.array([o]))
        ins.append(i[0])
    inputs = jnp.asarray(np.stack(ins), jnp.float32)
    rel = np.asarray(_predict_jit(trained.model, trained.norm, inputs, n_steps), np.float64)
    start = xy[:, o]
    out_xy = np.concatenate([start[:, None], start[:, None] + rel], axis=1)
    out_t = t[:, o][:, None] + s.dt * np.arange(n_steps + 1)[None, :]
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
    """
    from .predictions import Predictions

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
    tr = _at_rate(trajectories, dt)
    t, xy, lengths = _arrays(tr) if len(tr) else (np.zeros((0, 1)), np.zeros((0, 1, 2)), np.zeros(0, int))
    ok = lengths > observe
    if not ok.all():
        warnings.warn(f"lstm: dropped {int((~ok).sum())} track(s) with {observe} or fewer points (nothing to predict)",
                      DataWarning, stacklevel=2)
    if not ok.any():
        raise SettingsError(f"predict: no track in {tr.name or 'the data'} has more than {observe} points")
    out_t, out_xy = predict_arrays(trained, t[ok], xy[ok], lengths[ok], n_steps=n_steps)
    x = out_xy[:, None, :, 0].astype(np.float32)
    y = out_xy[:, None, :, 1].astype(np.float32)
    alive = np.ones(x.shape, bool)
    attrs = {"dt": float(dt), "horizon": float(horizon), "observe": int(observe), "weights": trained.path,
             "hidden_size": s.hidden_size}
    return Predictions.from_arrays(tr.person_ids[ok], out_t, x, y, alive, "lstm", attrs)
