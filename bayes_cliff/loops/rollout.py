"""Plain-Python references of the CLiFF-LHMP rollout, for tests and benchmarks only (slow, obviously correct).

:func:`rollout_loop` is :func:`bayes_cliff.prediction.rollout.rollout` one particle and one step at a time with
numpy's sampler and a dense distance check; :func:`neighbours_dense` is the brute-force neighbour test that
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
