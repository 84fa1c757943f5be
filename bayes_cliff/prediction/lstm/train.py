"""Training the LSTM: Adam steps on random batches of windows until validation on held-out tracks stops improving.

Loss: mean squared error of the normalised per-step displacements over the whole horizon, with the model fed its
own predictions (:func:`bayes_cliff.prediction.lstm.model.loss_fn`). Gradients are clipped to a global norm of
``clip_norm``. ``val_fraction`` of the *tracks* (at least one) is held out; every ``eval_every`` steps the
validation loss is computed and fed to the reduce-on-plateau schedule (:mod:`.schedule`: a smoothed validation
curve, learning-rate cuts after ``lr_patience`` checks without improvement, a stop after ``patience``); the
best-validation weights are kept. ``max_steps`` is only a safety budget: the record says which of the two ended
training (``stop_reason``: "patience" or "budget").

One program trains M models at once (:func:`fit_many`, :func:`train_many`; :func:`fit_arrays` and :func:`train` are
the M = 1 case, so there is one copy of the recipe): the ``eval_every`` steps between two checks run as one
``lax.scan`` of a step ``vmap``-ed over the models, each with its own windows (padded to one row count), key,
schedule, early stop and best weights; a stopped model is frozen while the others go on. On a CPU the step is
compute-bound, so batching gains nothing there (``benchmarks/bench_lstm.py --batch-draws 5``: 0.76x to 1.12x the
sequential wall time); it is meant for accelerators. A model trained in a batch equals its training alone up to
float rounding on short runs (tests); over hundreds of Adam steps on real data the rounding differences grow, so a
batched model is another training of the same recipe, not the same weights.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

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
    the plain-loop reference). (:func:`fit_arrays` runs it ``vmap``-ed inside :func:`cached_chunk` and pads the
    windows to a power of two, so repeated trainings compile once per size bucket.)
    """

    def step(model, opt_state, norm, inputs, targets, n, key, lr_scale=1.0):
        idx = jax.random.randint(key, (batch_size,), 0, n)
        loss, grads = eqx.filter_value_and_grad(loss_fn)(model, norm, inputs[idx], targets[idx], displace=displace)
        updates, opt_state = optimizer.update(grads, opt_state, eqx.filter(model, eqx.is_array))
        updates = jax.tree.map(lambda u: u * lr_scale, updates)
        return eqx.apply_updates(model, updates), opt_state, loss

    return eqx.filter_jit(step) if jit else step


def _val_loss_of(model, norm, inputs, targets, n):
    """Mean window loss over the first ``n`` rows (the rest is padding)."""
    valid = jnp.arange(inputs.shape[0]) < n
    return jnp.sum(jnp.where(valid, window_losses(model, norm, inputs, targets), 0.0)) / n


_val_loss = eqx.filter_jit(_val_loss_of)
_val_losses = eqx.filter_jit(jax.vmap(_val_loss_of))  # stacked models -> (M,)


def _pad_rows(a: np.ndarray, rows: int = 0) -> np.ndarray:
    """Zero rows appended up to the next power of two >= max(rows, len(a), 256): one compiled shape per bucket."""
    size = max(256, 1 << max(max(a.shape[0], rows) - 1, 0).bit_length())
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


def _stack(trees):
    """Pytrees of one structure -> one pytree with a leading model axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _take(tree, m: int):
    """Model ``m`` of a stacked pytree."""
    return jax.tree.map(lambda x: x[m], tree)


def _where(mask, new, old):
    """Per model (``mask`` (M,)): the leaves of ``new`` where True, of ``old`` elsewhere."""
    return jax.tree.map(lambda a, b: jnp.where(mask.reshape(-1, *(1,) * (a.ndim - 1)), a, b), new, old)


_select = eqx.filter_jit(_where)


@functools.lru_cache(maxsize=16)
def cached_chunk(learning_rate: float, clip_norm: float, batch_size: int):
    """(optimizer, jitted chunk) for these settings, built once per process.

    ``chunk(models, opt_states, norms, train, val, keys, scales, active, start, length)`` runs ``length`` (static)
    training steps ``start, start + 1, ...`` of M stacked models (``lax.scan`` over steps, ``vmap`` over models;
    step i of model m draws its batch with ``fold_in(keys[m], i)`` and scales its updates by ``scales[m]``), leaves
    the models whose ``active`` is False unchanged and returns (models, opt_states, training losses (length, M),
    validation losses (M,) after the last step). ``train`` and ``val``: stacked ``(inputs, targets, n)``.
    """
    optimizer = make_optimizer(LSTMSettings(learning_rate=learning_rate, clip_norm=clip_norm))
    step = jax.vmap(make_train_step(optimizer, batch_size, jit=False))

    def chunk(models, opt_states, norms, train, val, keys, scales, active, start, length):
        def body(carry, i):
            ms, st = carry
            k = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, start + i)
            new_ms, new_st, loss = step(ms, st, norms, *train, k, scales)
            return (_where(active, new_ms, ms), _where(active, new_st, st)), loss

        (models, opt_states), losses = jax.lax.scan(body, (models, opt_states), jnp.arange(length))
        return models, opt_states, losses, jax.vmap(_val_loss_of)(models, norms, *val)

    return optimizer, eqx.filter_jit(chunk)


class _Prepared(NamedTuple):
    """One model's start: initial weights, normaliser, (inputs, targets) of training and validation, counts."""

    model: Any
    norm: Normaliser
    train: tuple[np.ndarray, np.ndarray]
    val: tuple[np.ndarray, np.ndarray]
    n_tracks: int
    n_val: int


def _prepare(inputs, targets, groups, settings: LSTMSettings, key) -> tuple[_Prepared, jax.Array]:
    """The model's start and its training key (the split of ``key`` a single training makes)."""
    n_tracks = np.unique(groups).size
    if n_tracks < 2:
        raise SettingsError(
            f"lstm: {n_tracks} track(s) with a complete window; need at least 2 (train + validation)"
        )
    k_split, k_init, k_train = jax.random.split(key, 3)
    train_xy, val_xy, n_val = split_tracks(inputs, targets, groups, settings, k_split)
    norm = Normaliser.fit(*train_xy)
    return _Prepared(init_model(settings.hidden_size, k_init), norm, train_xy, val_xy, n_tracks, n_val), k_train


def _stacked_sets(prepared: Sequence[_Prepared]):
    """Training and validation sets of all models, padded to one row count: ((in, out, n), (in, out, n))."""
    out = []
    for part in ("train", "val"):
        rows = max(getattr(p, part)[0].shape[0] for p in prepared)
        ins = jnp.asarray(np.stack([_pad_rows(getattr(p, part)[0], rows) for p in prepared]))
        tgs = jnp.asarray(np.stack([_pad_rows(getattr(p, part)[1], rows) for p in prepared]))
        out.append((ins, tgs, jnp.asarray([getattr(p, part)[0].shape[0] for p in prepared], jnp.int32)))
    return tuple(out)


def fit_many(
    datasets: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    settings: LSTMSettings,
    *,
    keys: Sequence[jax.Array],
    progress: bool = True,
) -> list[TrainedLSTM]:
    """Train M independent LSTMs at once, one per ``(inputs, targets, groups)`` of ``datasets`` with its key.

    Each model gets what :func:`fit_arrays` would give it alone with the same key (its own track split, normaliser,
    initial weights, batches drawn from its own windows, schedule, early stop and best weights), up to float
    rounding (which grows over a long run: see the module docstring); the M training steps run as one
    ``vmap``-ed program, a stopped model is frozen while the others go on.
    """
    settings.check()
    if len(datasets) != len(keys) or not datasets:
        raise ValueError(f"fit_many: {len(datasets)} data sets and {len(keys)} keys; need the same number (>= 1)")
    prepared, train_keys = zip(*(_prepare(*d, settings, k) for d, k in zip(datasets, keys, strict=True)),
                               strict=True)
    train_set, val_set = _stacked_sets(prepared)
    keys = jax.random.wrap_key_data(jnp.stack([jax.random.key_data(k) for k in train_keys]))
    models, norms = _stack([p.model for p in prepared]), _stack([p.norm for p in prepared])
    best, infos = _train_loop(models, norms, train_set, val_set, settings, keys, progress)
    out = []
    for m, (p, info) in enumerate(zip(prepared, infos, strict=True)):
        info.update(train_windows=int(p.train[0].shape[0]), val_windows=int(p.val[0].shape[0]),
                    train_tracks=int(p.n_tracks - p.n_val), val_tracks=int(p.n_val))
        info["history"] = info.pop("history")  # keep the record's key order
        out.append(TrainedLSTM(_take(best, m), _take(norms, m), settings, info))
    return out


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
    (:func:`fit_many` with one model: one copy of the recipe.)
    """
    return fit_many([(inputs, targets, groups)], settings, keys=[key], progress=progress)[0]


class _Record:
    """Host-side state of one model's training: schedule, best check, history (rows as in :func:`_train_loop`)."""

    def __init__(self, settings: LSTMSettings, val0: float):
        self.plateau = Plateau.start(settings)
        self.history = [(0, math.nan, val0, val0, self.plateau.learning_rate)]
        self.best_loss, self.best_step, self.steps, self.lr_cuts = math.inf, 0, 0, []

    def check(self, step: int, losses: np.ndarray, val: float, settings: LSTMSettings, label: str) -> bool:
        """Record one validation check after ``step`` steps; True if it is the best so far."""
        bad = np.flatnonzero(~np.isfinite(losses))
        if bad.size:
            raise TrainingDiverged(
                f"lstm{label}: training loss became {losses[bad[0]]} at step {step - losses.size + bad[0] + 1}"
                f" (learning rate {settings.learning_rate}); stopped, nothing saved: check the input for bad values"
                " or lower learning_rate"
            )
        if not math.isfinite(val):
            raise TrainingDiverged(f"lstm{label}: validation loss became {val} at step {step}; nothing saved")
        self.steps, lr = step, self.plateau.learning_rate
        self.plateau = self.plateau.update(val, settings)
        self.history.append((step, float(np.mean(losses, dtype=np.float64)), val, self.plateau.smoothed, lr))
        if self.plateau.cut:
            self.lr_cuts.append(step)
        if val < self.best_loss:
            self.best_loss, self.best_step = val, step
            return True
        return False

    def info(self, settings: LSTMSettings) -> dict:
        p = self.plateau
        return {"steps": self.steps, "best_step": self.best_step, "best_val_loss": self.best_loss,
                "stop_reason": "patience" if p.stop else "budget", "stopped_early": self.steps < settings.max_steps,
                "lr_cuts": self.lr_cuts, "final_learning_rate": p.learning_rate, "history": self.history}


def _train_loop(models, norms, train_set, val_set, settings: LSTMSettings, keys, progress: bool):
    """Adam steps of M stacked models with validation checks, reduce-on-plateau and early stopping.

    Returns (stacked best-validation models, one record per model). ``history`` rows: (step, mean training loss since
    the previous check, validation loss, smoothed validation loss, learning rate during those steps); row 0 is the
    untrained model. Every ``eval_every`` steps (and at ``max_steps``) one chunk ends and each running model is
    checked; a model whose patience ran out is frozen.
    """
    from tqdm.auto import tqdm

    optimizer, chunk = cached_chunk(settings.learning_rate, settings.clip_norm, settings.batch_size)
    opt_states = jax.vmap(optimizer.init)(eqx.filter(models, eqx.is_array))
    n_models = int(keys.shape[0])
    records = [_Record(settings, float(v)) for v in np.asarray(_val_losses(models, norms, *val_set))]
    active, best, done = np.ones(n_models, bool), models, 0
    bar = tqdm(total=settings.max_steps, desc=f"train-lstm x{n_models}" if n_models > 1 else "train-lstm",
               unit="step", disable=not progress, leave=False)
    try:
        while done < settings.max_steps and active.any():
            length = min(settings.eval_every, settings.max_steps - done)
            scales = jnp.asarray([r.plateau.learning_rate / settings.learning_rate for r in records], jnp.float32)
            models, opt_states, losses, val = chunk(models, opt_states, norms, train_set, val_set, keys, scales,
                                                    jnp.asarray(active), jnp.int32(done), length)
            losses, val, done = np.asarray(losses), np.asarray(val), done + length
            improved = np.zeros(n_models, bool)
            for m in np.flatnonzero(active):
                label = f" (model {m + 1} of {n_models})" if n_models > 1 else ""
                improved[m] = records[m].check(done, losses[:, m], float(val[m]), settings, label)
                active[m] = not records[m].plateau.stop
            if improved.any():
                best = _select(jnp.asarray(improved), models, best)
            bar.update(length)
            run_val = [float(val[m]) for m in range(n_models) if active[m]]
            bar.set_postfix(running=int(active.sum()), val=f"{min(run_val):.3g}" if run_val else "-")
    finally:
        bar.close()
    return best, [r.info(settings) for r in records]


def _draw_windows(trajectories: Trajectories, settings: LSTMSettings, key, tracks: int | None):
    """(inputs, targets, groups, candidates) of ``tracks`` tracks (all when None) long enough for one window."""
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
    return inputs, targets, groups, cand


def train_many(
    trajectories: Sequence[Trajectories],
    settings: LSTMSettings | None = None,
    *,
    keys: Sequence[jax.Array],
    tracks: int | None = None,
    progress: bool = True,
) -> list[TrainedLSTM]:
    """One LSTM per track set of ``trajectories``, trained together (:func:`fit_many`); model m gets what
    ``train(trajectories[m], settings, key=keys[m], tracks=tracks)`` gives, up to float rounding (module docstring)."""
    settings = (settings or LSTMSettings()).check()
    drawn = [_draw_windows(t, settings, k, tracks) for t, k in zip(trajectories, keys, strict=True)]
    trained = fit_many([d[:3] for d in drawn], settings, keys=[jax.random.fold_in(k, 1) for k in keys],
                       progress=progress)
    for t, (inputs, _, _, cand), tr in zip(trajectories, drawn, trained, strict=True):
        tr.info.update(tracks=len(cand), windows=int(inputs.shape[0]), data=t.name)
    return trained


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
    return train_many([trajectories], settings, keys=[key], tracks=tracks, progress=progress)[0]
