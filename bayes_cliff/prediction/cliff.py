"""CLiFF-LHMP and CVM predictions of selected people: start states through the rollout program, in batches.

:func:`predict_cliff` lays out the map (:func:`bayes_cliff.prediction.rollout.prepare_map`, with the mode's radius
rule), runs :func:`bayes_cliff.prediction.rollout.rollout` over batches of at most ``batch_people`` people (one
jitted call per batch, S samples per person; the last batch padded to the same shape, so one compilation) and
returns :class:`~bayes_cliff.prediction.predictions.Predictions`. CVM is the same program without a map (one
deterministic sample). A person whose start point has no map location within the radius gets an empty
prediction (alive all False), counted in a DataWarning. People observed at zero speed are counted in the attribute
``n_zero_speed`` (their predictions are finite: see :func:`predict_cliff`).
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from bayes_cliff.errors import DataWarning
from bayes_cliff.prediction.predictions import Predictions
from bayes_cliff.prediction.rollout import Lasting, RolloutMap, prepare_map, rollout
from bayes_cliff.prediction.selection import Starts
from bayes_cliff.prediction.settings import PredictSettings, Rules

#: people per jitted rollout call by default (one compilation per batch shape; memory stays bounded)
BATCH_PEOPLE = 4096


def cliff_attrs(cmap, s: PredictSettings, rules: Rules) -> tuple[dict, float]:
    """Attributes a CLiFF-LHMP prediction records, and the neighbour threshold on the squared distance [m²]."""
    r = float(s.radius if s.radius is not None else cmap.resolution)
    radius_sq = r if rules.squared_radius else r * r
    attrs = dict(samples=int(s.samples), beta=float(s.beta), radius=r, radius_sq=radius_sq, select=rules.select,
                 speed_rule=rules.speed_rule, map_draws=int(cmap.n_draws or 0),
                 posterior_rule="sample s uses draw s mod D" if cmap.n_draws else "", step=rules.step)
    if rules.step == "lasting":
        attrs.update(component=rules.component, resample=bool(rules.resample), speed_pull=float(s.speed_pull),
                     heading_sd=float(s.heading_sd), speed_sd=float(s.speed_sd), pace_sd=float(s.pace_sd),
                     search_sd=float(s.search_sd), memory_s=float(s.memory_s), tries=int(s.tries),
                     resp_temp=float(s.resp_temp), blend_s=float(s.blend_s),
                     pace_mean=float(s.pace_mean),
                     follow_share=float(s.follow_share),
                     follow_beta=float(s.follow_beta), keep_speed=bool(rules.keep_speed))
    return attrs, radius_sq


def lasting_of(s: PredictSettings, rules: Rules) -> Lasting | None:
    """The default mode's step parameters (None for the reference step)."""
    if rules.step != "lasting":
        return None
    pull = 1.0 - (1.0 - float(s.speed_pull)) ** float(s.dt)  # per second -> per step
    memory = math.exp(-float(s.dt) / float(s.memory_s)) if s.memory_s > 0 else 0.0  # AR(1) coefficient per step
    return Lasting(speed_pull=jnp.float32(pull), heading_sd=jnp.float32(s.heading_sd),
                   speed_sd=jnp.float32(s.speed_sd), pace_sd=jnp.float32(s.pace_sd),
                   search_sd=jnp.float32(s.search_sd), memory=jnp.float32(memory),
                   resp_temp=jnp.float32(s.resp_temp),
                   pace_mean=jnp.float32(s.pace_mean),
                   follow_share=jnp.float32(s.follow_share), follow_beta=jnp.float32(s.follow_beta),
                   blend_rate=jnp.float32(float(s.dt) / float(s.blend_s) if s.blend_s > 0 else 1.0),
                   component=rules.component, tries=int(s.tries), resample=bool(rules.resample),
                   keep_speed=bool(rules.keep_speed), followers=bool(s.follow_share > 0))


def predict_cliff(cmap, st: Starts, s: PredictSettings, rules: Rules, attrs: dict, *, key: jax.Array | None,
                  method: str = "cliff", progress: bool = False, batch_people: int = BATCH_PEOPLE) -> Predictions:
    """Rollouts of the people of ``st`` (``method="cliff"`` with ``cmap``, or ``"cvm"``); ``attrs`` (the
    protocol's record) is completed with the method's settings."""
    attrs = dict(attrs)
    n_max = st.t.shape[1]
    lasting = None
    if method == "cvm":
        n_samples, rmap = 1, None
        attrs.update(samples=1, beta=float(s.beta))
        key = jax.random.key(0) if key is None else key
    else:
        extra, radius_sq = cliff_attrs(cmap, s, rules)
        attrs.update(extra)
        rmap = prepare_map(cmap, radius_sq, rules.select)
        n_samples = int(s.samples)
        lasting = lasting_of(s, rules)
    out = rollout_batches(key, st, rmap, n_max=n_max, n_samples=n_samples, dt=float(s.dt), beta=float(s.beta),
                          speed_rule=rules.speed_rule, progress=progress, batch_people=batch_people, lasting=lasting)
    alive = out["alive"] & (np.arange(n_max)[None, None, :] < st.n_steps[:, None, None])
    if method == "cliff":
        outside = ~alive[:, :, 0].any(1)
        if outside.any():
            warnings.warn(f"predict: {int(outside.sum())} of {len(outside)} people start where the map has no "
                          f"location within r_s = {attrs['radius']:g} m: their predictions are empty (alive = "
                          "False at every step)", DataWarning, stacklevel=3)
        attrs["n_outside_map"] = int(outside.sum())
    # observed at zero speed over the window (a standing start): well defined, never NaN — the reference keeps the
    # speed 0 (the prediction stands), the default mode's speed pull and noise may set the particles walking
    attrs["n_zero_speed"] = int((np.asarray(st.speed) <= 0).sum())
    attrs["n_steps"] = st.n_steps.astype(int).tolist()
    return Predictions.from_arrays(st.person_ids, st.t, out["x"], out["y"], alive, method=method, attrs=attrs)


def rollout_batches(key, st: Starts, rmap: RolloutMap | None, *, n_max: int, n_samples: int, dt: float,
                    beta: float, speed_rule: str, progress: bool = False,
                    batch_people: int = BATCH_PEOPLE, lasting: Lasting | None = None) -> dict:
    """Rollouts in batches of ``batch_people`` people (the last batch padded to the same shape); batch i uses
    ``fold_in(key, i)`` when there are several. Returns host arrays ``x, y, heading, alive`` (P, S, T)."""
    p = len(st.person_ids)
    b = min(p, int(batch_people))
    n_batches = -(-p // b)
    outs = []
    batches = range(n_batches)
    if progress and n_batches > 1:
        from tqdm import tqdm

        batches = tqdm(batches, desc="rollouts", unit="batch")
    for i in batches:
        sl = slice(i * b, min(p, (i + 1) * b))
        pad = b - (sl.stop - sl.start)

        def take(a, sl=sl, pad=pad):
            return np.concatenate([a[sl], np.repeat(a[sl][-1:], pad, 0)]) if pad else a[sl]

        k = key if n_batches == 1 else jax.random.fold_in(key, i)
        o = rollout(k, jnp.asarray(take(st.xy), jnp.float32), jnp.asarray(take(st.speed), jnp.float32),
                    jnp.asarray(take(st.heading), jnp.float32), rmap, n_steps=n_max, samples=n_samples,
                    dt=dt, beta=beta, speed_rule=speed_rule, lasting=lasting)
        outs.append({k2: np.asarray(v)[: sl.stop - sl.start] for k2, v in o.items()})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
