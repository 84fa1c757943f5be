"""Training the LSTM: Adam steps on random batches of windows until validation on held-out tracks stops improving.

Loss: mean squared error of the normalised per-step displacements over the whole horizon, with the model fed its
own predictions (:func:`bayes_cliff.prediction.lstm.model.loss_fn`). Gradients are clipped to a global norm of
``clip_norm``. ``val_fraction`` of the *tracks* (at least one) is held out; every ``eval_every`` steps the
validation loss is computed and fed to the reduce-on-plateau schedule (:mod:`.schedule`: a smoothed validation
curve, learning-rate cuts after ``lr_patience`` checks without improvement, a stop after ``patience``); the
best-validation weights are kept. ``max_steps`` is only a safety budget: the record says which of the two ended
training (``stop_reason``: "patience" or "budget").
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from bayes_cliff.errors import SettingsError
from bayes_cliff.prediction.lstm.model import Normaliser, TrainedLSTM, displacements, init_model, loss_fn, window_losses
from bayes_cliff.prediction.lstm.schedule import Plateau
from bayes_cliff.prediction.lstm.settings import LSTMSettings
from bayes_cliff.prediction.lstm.windows import tracks_of, training_candidates, windows

if TYPE_CHECKING:  # pragma: no cover
    from bayes_cliff.data.trajectories import Trajectories


class TrainingDiverged(SettingsError):
    """The training loss became NaN or infinite; nothing is saved."""


def make_optimizer(settings: LSTMSettings) -> optax.GradientTransformation:
    """Adam with the paper's learning rate after a global-norm gradient clip."""
    return optax.chain(optax.clip_by_global_norm(settings.clip_norm), optax.adam(settings.learning_rate))


def make_train_step(optimizer: optax.GradientTransformation, batch_size: int, *, jit: bool = True,
                    displace=displacements):
    """A step ``(model, opt_state, norm, inputs, targets, n, key[, lr_scale]) -> (model, opt_state, loss)``.

    ``lr_scale`` multiplies the optimizer's updates (for Adam: the learning rate; pass a JAX scalar so that a new
    value does not compile a new step).

    The batch (``batch_size`` windows, uniform with replacement among the first ``n``; rows past ``n`` are padding)
    is drawn inside the step from the full window arrays with ``key``. ``displace`` runs the model
    (:func:`~bayes_cliff.prediction.lstm.model.displacements`; :func:`bayes_cliff.loops.lstm.make_train_step_loop` is
    the plain-loop reference). (:func:`fit_arrays` uses :func:`cached_train_step` and pads the windows to a power of
    two, so repeated trainings compile once per size bucket.)
    """

    def step(model, opt_state, norm, inputs, targets, n, key, lr_scale=1.0):
        idx = jax.random.randint(key, (batch_size,), 0, n)
        loss, grads = eqx.filter_value_and_grad(loss_fn)(model, norm, inputs[idx], targets[idx], displace=displace)
        updates, opt_state = optimizer.update(grads, opt_state, eqx.filter(model, eqx.is_array))
        updates = jax.tree.map(lambda u: u * lr_scale, updates)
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


def split_tracks(inputs: np.ndarray, targets: np.ndarray, groups: np.ndarray, settings: LSTMSettings, key):
    """Training and validation windows, split by track: ``((tr_in, tr_out), (va_in, va_out), n_val_tracks)``.

    ``val_fraction`` of the tracks (at least one, at most all but one) is held out; at most ``max_val_windows``
    validation windows are kept (a fixed random subset). Host-side, from ``key``.
    """
    tracks = np.unique(groups)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).tolist())  # host-side, from the key
    order = rng.permutation(tracks.size)
    n_val = min(max(1, round(settings.val_fraction * tracks.size)), tracks.size - 1)
    is_val = np.isin(groups, tracks[order[:n_val]])
    tr_in, tr_out = inputs[~is_val], targets[~is_val]
    va_in, va_out = inputs[is_val], targets[is_val]
    if va_in.shape[0] > settings.max_val_windows:
        pick = np.sort(rng.choice(va_in.shape[0], settings.max_val_windows, replace=False))
        va_in, va_out = va_in[pick], va_out[pick]
    return (tr_in, tr_out), (va_in, va_out), n_val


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
    settings.check()
    n_tracks = np.unique(groups).size
    if n_tracks < 2:
        raise SettingsError(
            f"lstm: {n_tracks} track(s) with a complete window; need at least 2 (train + validation)"
        )
    k_split, k_init, k_train = jax.random.split(key, 3)
    (tr_in, tr_out), (va_in, va_out), n_val = split_tracks(inputs, targets, groups, settings, k_split)
    norm = Normaliser.fit(tr_in, tr_out)
    model = init_model(settings.hidden_size, k_init)
    n_tr, n_va = jnp.int32(tr_in.shape[0]), jnp.int32(va_in.shape[0])
    train_set = (jnp.asarray(_pad_rows(tr_in)), jnp.asarray(_pad_rows(tr_out)), n_tr)
    val_set = (jnp.asarray(_pad_rows(va_in)), jnp.asarray(_pad_rows(va_out)), n_va)
    best_model, info = _train_loop(model, norm, train_set, val_set, settings, k_train, progress)
    info.update(train_windows=int(n_tr), val_windows=int(n_va), train_tracks=int(n_tracks - n_val),
                val_tracks=int(n_val))
    info["history"] = info.pop("history")  # keep the record's key order
    return TrainedLSTM(best_model, norm, settings, info)


def _train_loop(model, norm, train_set, val_set, settings: LSTMSettings, key, progress: bool):
    """Adam steps with validation checks, reduce-on-plateau and early stopping; returns (best model, record).

    ``history`` rows: (step, mean training loss since the previous check, validation loss, smoothed validation loss,
    learning rate during those steps); row 0 is the untrained model.
    """
    from tqdm.auto import tqdm

    optimizer, step = cached_train_step(settings.learning_rate, settings.clip_norm, settings.batch_size)
    opt_state = optimizer.init(eqx.filter(model, eqx.is_array))
    tr_in, tr_out, n_tr = train_set
    va_in, va_out, n_va = val_set
    best_loss, best_model, best_step = math.inf, model, 0
    plateau = Plateau.start(settings)
    val0 = float(_val_loss(model, norm, va_in, va_out, n_va))
    history: list[tuple[int, float, float, float, float]] = [(0, math.nan, val0, val0, plateau.learning_rate)]
    lr_cuts: list[int] = []
    steps_done, running = 0, []
    bar = tqdm(total=settings.max_steps, desc="train-lstm", unit="step", disable=not progress, leave=False)
    try:
        for i in range(settings.max_steps):
            scale = jnp.float32(plateau.learning_rate / settings.learning_rate)
            model, opt_state, loss = step(model, opt_state, norm, tr_in, tr_out, n_tr, jax.random.fold_in(key, i),
                                          scale)
            loss = float(loss)
            steps_done = i + 1
            running.append(loss)
            bar.update(1)
            if not math.isfinite(loss):
                raise TrainingDiverged(
                    f"lstm: training loss became {loss} at step {steps_done} (learning rate {settings.learning_rate});"
                    " stopped, nothing saved: check the input for bad values or lower learning_rate"
                )
            if steps_done % settings.eval_every == 0 or steps_done == settings.max_steps:
                val = float(_val_loss(model, norm, va_in, va_out, n_va))
                if not math.isfinite(val):
                    raise TrainingDiverged(f"lstm: validation loss became {val} at step {steps_done}; nothing saved")
                lr = plateau.learning_rate
                plateau = plateau.update(val, settings)
                history.append((steps_done, float(np.mean(running)), val, plateau.smoothed, lr))
                running = []
                bar.set_postfix(loss=f"{history[-1][1]:.3g}", val=f"{val:.3g}", lr=f"{lr:.2g}")
                if val < best_loss:
                    best_loss, best_model, best_step = val, model, steps_done
                if plateau.cut:
                    lr_cuts.append(steps_done)
                if plateau.stop:
                    break
    finally:
        bar.close()
    info = {"steps": steps_done, "best_step": best_step, "best_val_loss": best_loss,
            "stop_reason": "patience" if plateau.stop else "budget", "stopped_early": steps_done < settings.max_steps,
            "lr_cuts": lr_cuts, "final_learning_rate": plateau.learning_rate, "history": history}
    return best_model, info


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


