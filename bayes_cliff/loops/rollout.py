"""Plain-Python references of the CLiFF-LHMP rollout, for tests and benchmarks only (slow, obviously correct).

:func:`rollout_loop` is :func:`bayes_cliff.prediction.rollout.rollout` one particle and one step at a time with
numpy's sampler and a dense distance check (the reference step), :func:`rollout_loop_lasting` the same for the
default mode's step; :func:`neighbours_dense` is the brute-force neighbour test that
:class:`bayes_cliff.prediction.neighbours.GridIndex` is checked against.
"""

from __future__ import annotations

import math

import numpy as np

from bayes_cliff.angles import TWO_PI
from bayes_cliff.maps.cliffmap import CliffMap


def neighbours_dense(centres, xy, radius_sq: float) -> np.ndarray:
    """(Q, L) bool, squared distance < ``radius_sq``: the brute-force check the index is tested against."""
    centres = np.asarray(centres, np.float64)
    xy = np.asarray(xy, np.float64)
    return ((xy[:, None, :] - centres[None, :, :]) ** 2).sum(-1) < radius_sq


def rollout_loop(rng: np.random.Generator, xy0, speed0, heading0, cmap: CliffMap | None, *, n_steps: int,
                 samples: int, dt: float, beta: float, radius_sq: float, select: str = "ratio",
                 speed_rule: str = "observed"):
    """The same rollout as :func:`rollout`, one particle and one step at a time in plain Python/numpy.

    For benchmarks and tests (a dense distance check, numpy's sampler): same outputs as :func:`rollout`.
    """
    xy0, speed0, heading0 = (np.asarray(a, np.float64) for a in (xy0, speed0, heading0))
    p = len(speed0)
    out = {k: np.zeros((p, samples, n_steps)) for k in ("x", "y", "heading")}
    out["alive"] = np.zeros((p, samples, n_steps), bool)
    if cmap is not None:
        centres = np.asarray(cmap.centres, np.float64)
        ratio = np.asarray(cmap.observation_ratio, np.float64)
        lead = (lambda a: np.asarray(a)) if cmap.n_draws is not None else (lambda a: np.asarray(a)[None])
        weights, means, covs, mask = lead(cmap.weights), lead(cmap.means), lead(cmap.covs), lead(cmap.mask)
    for i in range(p):
        for s in range(samples):
            pos, heading, speed, alive = xy0[i].copy(), heading0[i] % TWO_PI, speed0[i], True
            last = pos.copy()
            for k in range(n_steps):
                if cmap is not None and alive:
                    near = np.flatnonzero(((centres - pos) ** 2).sum(1) < radius_sq)
                    if len(near) == 0:
                        alive = False
                    else:
                        if select == "nearest":
                            loc = near[np.argmin(((centres[near] - pos) ** 2).sum(1))]
                        else:
                            best = None
                            for j in near:  # the reference loop, with its `not max_ratio` quirk
                                if best is None or not ratio[best] or ratio[j] > ratio[best]:
                                    best = j
                            loc = best
                        d = s % weights.shape[0]
                        w = np.where(mask[d, loc], weights[d, loc], 0.0)
                        comp = rng.choice(len(w), p=w / w.sum())
                        theta_s, rho_s = rng.multivariate_normal(means[d, loc, comp], covs[d, loc, comp])
                        theta_s %= TWO_PI
                        dd = theta_s - heading
                        delta = abs(math.atan2(math.sin(dd), math.cos(dd)))
                        lam = math.exp(-beta * delta**2) if delta > 0 else 1.0
                        heading = (heading + math.atan2(lam * math.sin(dd), (1 - lam) + lam * math.cos(dd))) % TWO_PI
                        if speed_rule == "sampled":
                            speed = max(rho_s, 0.0)
                        elif speed_rule == "blend":
                            speed = lam * max(rho_s, 0.0) + (1 - lam) * speed
                rec = pos.copy() if alive else last
                out["x"][i, s, k], out["y"][i, s, k] = rec
                out["heading"][i, s, k], out["alive"][i, s, k] = heading, alive
                last = rec
                if alive:
                    pos = pos + speed * np.array([math.cos(heading), math.sin(heading)]) * dt
    return out


def _map_arrays(cmap: CliffMap):
    """Host arrays of a map for the loops: centres, ratio, and per draw weights, means, Cholesky factors."""
    from bayes_cliff.maps.cliffmap import repair_covariances

    lead = (lambda a: np.asarray(a, np.float64)) if cmap.n_draws is not None else (
        lambda a: np.asarray(a, np.float64)[None])
    weights, means, covs, mask = lead(cmap.weights), lead(cmap.means), lead(cmap.covs), lead(cmap.mask) > 0
    weights = np.where(mask, weights, 0.0)
    covs, _ = repair_covariances(np.where(mask[..., None, None], covs, np.eye(2)), floor=1e-14)
    return (np.asarray(cmap.centres, np.float64), np.asarray(cmap.observation_ratio, np.float64), weights, means,
            np.linalg.cholesky(covs))


def _pick_location(centres, ratio, pos, radius_sq):
    """The reference loop's location (highest observation ratio, its tie quirk), or None off the map."""
    near = np.flatnonzero(((centres - pos) ** 2).sum(1) < radius_sq)
    best = None
    for j in near:
        if best is None or not ratio[best] or ratio[j] > ratio[best]:
            best = j
    return best


def _lasting_candidate(rng, w, means, tril, heading, speed, z, *, beta, dt, par, r):
    """One try of the default step for one particle: (heading, speed, z) of the candidate."""
    wrap = lambda a: math.atan2(math.sin(a), math.cos(a))  # noqa: E731
    logits = np.full(len(w), -np.inf)
    for c in np.flatnonzero(w > 0):  # responsibility: weight x density of the current (θ, ρ)
        a, b, cc = tril[c, 0, 0], tril[c, 1, 0], tril[c, 1, 1]
        z1 = wrap(heading - means[c, 0]) / a
        z2 = (speed - means[c, 1] - b * z1) / cc
        loglik = -0.5 * (z1 * z1 + z2 * z2) - math.log(a) - math.log(cc)
        logits[c] = math.log(w[c]) + loglik / par.get("resp_temp", 1.0)
    if par["component"] != "responsibility" or not np.isfinite(logits).any():
        logits = np.where(w > 0, np.log(np.where(w > 0, w, 1.0)), -np.inf)
    p = np.exp(logits - logits.max())
    comp = rng.choice(len(w), p=p / p.sum())
    eps = rng.standard_normal(2)
    turn = rng.standard_normal() * par["heading_sd"] * math.sqrt(dt)
    accel = rng.standard_normal() * par["speed_sd"] * math.sqrt(dt)
    turn += rng.standard_normal() * par["search_sd"] * r / max(par["tries"] - 1, 1)
    zc = par["memory"] * z + math.sqrt(1.0 - par["memory"] ** 2) * eps
    theta_s, rho_s = means[comp] + tril[comp] @ zc
    dd = (theta_s % TWO_PI) - heading
    delta = abs(math.atan2(math.sin(dd), math.cos(dd)))
    lam = math.exp(-beta * delta**2) if delta > 0 else 1.0
    lam = 1.0 - max(1.0 - lam, 0.0) ** par.get("blend_rate", 1.0)
    h = (heading + math.atan2(lam * math.sin(dd), (1 - lam) + lam * math.cos(dd)) + turn) % TWO_PI
    sp = max(speed + par["speed_pull"] * (max(rho_s, 0.0) - speed) + accel, 0.0)
    return h, sp, zc


def rollout_loop_lasting(rng: np.random.Generator, xy0, speed0, heading0, cmap: CliffMap, *, n_steps: int,
                         samples: int, dt: float, beta: float, radius_sq: float, par: dict):
    """The default mode's rollout (:func:`bayes_cliff.prediction.rollout.lasting_step`) one person, step and
    particle at a time: ``par`` has the :class:`~bayes_cliff.prediction.rollout.Lasting` fields as floats
    (``speed_pull`` and ``memory`` per step) plus ``component``, ``tries``, ``resample`` (and optionally
    ``keep_speed``, ``resp_temp``, ``blend_rate``, ``pace_mean``, ``follow_share``, ``follow_beta``). Same outputs as
    :func:`rollout`; the same distribution, not the same draws (numpy's sampler)."""
    from bayes_cliff.prediction.rollout import PACE_MAX

    centres, ratio, weights, means, tril = _map_arrays(cmap)
    on_map = lambda q: bool((((centres - q) ** 2).sum(1) < radius_sq).any())  # noqa: E731
    xy0, speed0, heading0 = (np.asarray(a, np.float64) for a in (xy0, speed0, heading0))
    out = {k: np.zeros((len(speed0), samples, n_steps)) for k in ("x", "y", "heading")}
    out["alive"] = np.zeros((len(speed0), samples, n_steps), bool)
    # the map followers: the last round(follow_share · samples) samples of every person blend with follow_beta
    follower = np.arange(samples) >= samples - round(par.get("follow_share", 0.0) * samples)
    betas = np.where(follower, par.get("follow_beta", 0.0), beta)
    for i in range(len(speed0)):
        pos = np.repeat(xy0[i][None], samples, 0)
        last, heading, alive = pos.copy(), np.full(samples, heading0[i] % TWO_PI), np.ones(samples, bool)
        pace = par.get("pace_mean", 1.0) + par["pace_sd"] * rng.standard_normal(samples)
        speed = speed0[i] * np.clip(pace, 0.0, PACE_MAX)
        z = rng.standard_normal((samples, 2))
        for k in range(n_steps):
            nxt, stays = pos.copy(), np.zeros(samples, bool)
            for s in range(samples):
                loc = _pick_location(centres, ratio, pos[s], radius_sq) if alive[s] else None
                alive[s] = loc is not None
                if not alive[s]:
                    continue
                d = s % weights.shape[0]
                first = None
                for r in range(par["tries"]):
                    h, sp, zc = _lasting_candidate(rng, weights[d, loc], means[d, loc], tril[d, loc], heading[s],
                                                   speed[s], z[s], beta=betas[s], dt=dt, par=par, r=r)
                    cand = pos[s] + sp * np.array([math.cos(h), math.sin(h)]) * dt
                    first = first or (h, sp, zc)
                    if on_map(cand):
                        nxt[s], stays[s], first = cand, True, (h, sp, zc)
                        break
                heading[s], speed[s], z[s] = first
            if par["resample"] and stays.any():
                for s in np.flatnonzero(alive & ~stays):  # resample from the survivors (their new states)
                    own = stays & (follower == follower[s])  # of its own stratum when it has survivors
                    j = rng.choice(np.flatnonzero(own if own.any() else stays))
                    nxt[s], heading[s], z[s] = nxt[j], heading[j], z[j]
                    speed[s] = speed[s] if par.get("keep_speed", False) else speed[j]
            last = np.where(alive[:, None], pos, last)
            out["x"][i, :, k], out["y"][i, :, k] = last[:, 0], last[:, 1]
            out["heading"][i, :, k], out["alive"][i, :, k] = heading, alive
            pos = np.where(alive[:, None], nxt, pos)
    return out
