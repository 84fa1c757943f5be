"""People walking through the synthetic scene: random draws, route choice, and the closed-form motion.

All lengths in m, times in s, angles in rad.

* Each person: an entrance uniform over the doors; ``n`` goals (``n`` uniform over ``goals_per_person``), the
  first uniform, each next one uniform over the goals reachable with a turn <= ``max_turn_deg`` (people do not
  double back; the gentlest turns when nothing else is left); then an exit chosen the same way. Preferred speed
  ~ N(speed_mean, speed_std) clipped to [speed_min, speed_max], modulated in time by two slow sinusoids of
  relative amplitude ``speed_wobble``.
* Heading noise: a lateral sway d(s) = sum_m a sin(k_m s + phi_m) off the route centre line (s: arclength; 4
  random wavelengths in ``sway_wavelength``, random phases). Its slope is the heading deviation, with standard
  deviation ``heading_noise_deg``; the sway is bounded (|d| <= 4a, 0.25 m by default), so tracks keep clear of
  obstacles. Positions, speed and heading are exact (closed form) at every sample time.

Everything is vectorised over (people x samples) in NumPy float64; every random draw comes from ``jax.random``
with the given key, so the same key gives a byte-identical frame.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy.special import ndtri

from bayes_cliff.angles import TWO_PI, wrap_pi
from bayes_cliff.data.background import Background
from bayes_cliff.data.synthetic.layout import FloorPlan, default_layout, occupancy
from bayes_cliff.data.synthetic.routes import RouteNetwork, allowed, centre_line, pick, route_network
from bayes_cliff.data.synthetic.settings import N_SWAY, Settings, resolve_settings, sway_amplitude
from bayes_cliff.data.synthetic.truth import ground_truth
from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.errors import SettingsError

__all__ = ["Scene", "choose_routes", "draws", "simulate"]

_N_WOBBLE = 2  # sinusoids in the speed modulation
_WOBBLE_PERIOD = (8.0, 25.0)  # [s]
_BLOCK = 1024  # people per random block (part of the random stream: changing it changes every scene)


class Scene(NamedTuple):
    """The result of :func:`simulate`.

    trajectories: ``Trajectories`` (person_id, t [s], x, y [m], speed [m/s], heading [rad, in [-pi, pi)]).
    background: ``Background(image, extent)`` occupancy image (see :func:`~.layout.occupancy`).
    truth: ground-truth CLiFF table (see :func:`~.truth.ground_truth`). layout: the ``FloorPlan``.
    """

    trajectories: Trajectories
    background: Background
    truth: pd.DataFrame
    layout: FloorPlan


def simulate(n_people: int, key: jax.Array, *, hz: float = 2.5, layout: FloorPlan | None = None,
             settings: Settings | None = None, **overrides: Any) -> Scene:
    """Simulate ``n_people`` walking through ``layout`` (default: :func:`default_layout`), sampled at ``hz`` Hz.

    ``key``: a ``jax.random`` key; same key (and settings) => byte-identical tracks. Overrides are
    :class:`Settings` fields, e.g. ``simulate(200, key, heading_noise_deg=3.0)``. Person ids are 0..n-1 in entry
    order; each track starts at its entry time on a common frame clock (multiples of 1/hz) and ends on reaching
    its exit. speed and heading are those of the actual (continuous) motion at each sample. Person p's draws
    depend only on (key, p), so ``simulate(n, key)`` is a prefix of ``simulate(m > n, key)``.
    With the default layout about 84% of the tracks last >= 60 s (median ~80 s): 2,600 people give > 2,000 such
    tracks, in about 2 s. Returns a :class:`Scene` (trajectories, background, truth, layout).
    """
    if int(n_people) < 1:
        raise SettingsError(f"n_people must be >= 1, got {n_people}")
    if not hz > 0:
        raise SettingsError(f"hz must be > 0, got {hz}")
    layout = default_layout() if layout is None else layout
    s = resolve_settings(settings, overrides)
    frame = _simulate_frame(int(n_people), key, float(hz), layout, s)
    tracks = Trajectories(frame, name=f"synthetic-{layout.name}")
    return Scene(tracks, occupancy(layout, s.pixel), ground_truth(layout, s), layout)


# ----------------------------------------------------------------------------------------------------------------
# Draws


@functools.partial(jax.jit, static_argnums=1)
def _uniform_block(key: jax.Array, cols: int, i: jax.Array) -> jax.Array:
    return jax.random.uniform(jax.random.fold_in(key, i), (_BLOCK, cols))


def _uniforms(key: jax.Array, n: int, cols: int) -> np.ndarray:
    """(n, cols) uniforms in (0, 1), float64; row p depends only on (key, p), so smaller scenes are prefixes."""
    cols = max(32, cols)  # one compiled shape for every scene size and the default layout
    blocks = [np.asarray(_uniform_block(key, cols, jnp.uint32(i))) for i in range(-(-n // _BLOCK))]
    return np.concatenate(blocks)[:n].astype(np.float64) + 2.0**-25  # strictly inside (0, 1)


def draws(n: int, key: jax.Array, s: Settings) -> dict[str, np.ndarray]:
    """All per-person random numbers, from one compiled ``jax.random.uniform`` block, transformed in NumPy."""
    n_max = max(s.goals_per_person)
    u = _uniforms(key, n, 5 + (n_max + 1) + 2 * N_SWAY + 2 * _N_WOBBLE)
    c = 5 + n_max + 1
    lam1, lam2 = s.sway_wavelength
    return {
        "entrance": u[:, 0],
        "n_goals": u[:, 1],
        "gap": -np.log1p(-u[:, 2]) / s.arrival_rate,  # exponential inter-arrival times [s]
        "speed": np.clip(s.speed_mean + s.speed_std * ndtri(u[:, 3]), s.speed_min, s.speed_max),
        "choice": u[:, 5:c],  # first goal, next goals..., exit
        "wavelength": lam1 + (lam2 - lam1) * u[:, c:c + N_SWAY],
        "sway_phase": TWO_PI * u[:, c + N_SWAY:c + 2 * N_SWAY],
        "period": _WOBBLE_PERIOD[0] + (_WOBBLE_PERIOD[1] - _WOBBLE_PERIOD[0]) * u[:, c + 2 * N_SWAY:c + 2 * N_SWAY
                                                                                  + _N_WOBBLE],
        "wobble_phase": TWO_PI * u[:, c + 2 * N_SWAY + _N_WOBBLE:c + 2 * N_SWAY + 2 * _N_WOBBLE],
    }


def choose_routes(net: RouteNetwork, r: dict[str, np.ndarray], s: Settings) -> tuple[np.ndarray, np.ndarray]:
    """Per person, the special points visited (P, n_max + 2; the exit repeated after it) and the goal count."""
    n_e, n_x, n_g = net.n_entrances, net.n_exits, net.n_goals
    goals, exits = n_e + n_x + np.arange(n_g), n_e + np.arange(n_x)
    counts = np.asarray(s.goals_per_person, dtype=np.int64)
    n_goals = counts[np.minimum((r["n_goals"] * len(counts)).astype(np.int64), len(counts) - 1)]
    n_max, n = int(counts.max()), len(n_goals)
    max_turn = np.deg2rad(s.max_turn_deg)
    chain = np.zeros((n, n_max + 2), np.int64)
    chain[:, 0] = np.minimum((r["entrance"] * n_e).astype(np.int64), n_e - 1)
    chain[:, 1] = goals[np.minimum((r["choice"][:, 0] * n_g).astype(np.int64), n_g - 1)]
    for step in range(1, n_max + 1):
        prev, cur = chain[:, step - 1], chain[:, step]
        to_goal = allowed(net, prev, cur, goals, max_turn) & (goals[None, :] != cur[:, None])
        to_goal[~to_goal.any(axis=1)] = True  # rows past the exit (never used)
        nxt_goal = goals[pick(to_goal, r["choice"][:, step])]
        nxt_exit = exits[pick(allowed(net, prev, cur, exits, max_turn) | (step > n_goals)[:, None],
                              r["choice"][:, step])]
        chain[:, step + 1] = np.where(step < n_goals, nxt_goal, np.where(step == n_goals, nxt_exit, cur))
    return chain, n_goals


# ----------------------------------------------------------------------------------------------------------------
# Motion


def _simulate_frame(n_people: int, key: jax.Array, hz: float, layout: FloorPlan, s: Settings) -> pd.DataFrame:
    """The track table (person_id, t, x, y, speed, heading), sorted by (person_id, t)."""
    net = route_network(layout, s)
    r = draws(n_people, key, s)
    chain, _ = choose_routes(net, r, s)
    p = np.arange(n_people)
    n_max = chain.shape[1] - 2
    # parts: core(c0, c1), joint(c0, c1, c2), core(c1, c2), ..., core(c_n, exit); zero-length padding after
    parts = np.zeros((n_people, 2 * n_max + 1), np.int64)
    parts[:, 0::2] = net.core(chain[:, :-1], chain[:, 1:])
    parts[:, 1::2] = net.joint(chain[:, :-2], chain[:, 1:-1], chain[:, 2:])
    part_len = net.length[parts]
    part_start = np.concatenate([np.zeros((n_people, 1)), np.cumsum(part_len, axis=1)[:, :-1]], axis=1)
    part_start = np.where(part_len > 0, part_start, np.inf)  # never pick a padding part
    total = part_len.sum(axis=1)
    # time -> arclength: s(tau) = v [tau + sum_j b/w_j (cos psi_j - cos(w_j tau + psi_j))]
    v, b = r["speed"], s.speed_wobble
    omega, psi = TWO_PI / r["period"], r["wobble_phase"]

    def arclength(tt: np.ndarray, who: np.ndarray) -> np.ndarray:
        wob = (b / omega[who]) * (np.cos(psi[who]) - np.cos(omega[who] * tt[:, None] + psi[who]))
        return v[who] * (tt + wob.sum(axis=1))

    def rate(tt: np.ndarray, who: np.ndarray) -> np.ndarray:
        return v[who] * (1.0 + np.sum(b * np.sin(omega[who] * tt[:, None] + psi[who]), axis=1))

    t_end = total / v  # Newton on s(t_end) = total (s is strictly increasing, s' ~ v)
    for _ in range(8):
        t_end -= (arclength(t_end, p) - total) / rate(t_end, p)
    counts = np.floor(t_end * hz + 1e-9).astype(np.int64) + 1  # samples at k / hz <= t_end
    who = np.repeat(p, counts)
    step = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    tt = step / hz
    sg = np.minimum(arclength(tt, who), total[who])
    ds_dt = rate(tt, who)
    j = np.maximum(np.sum(sg[:, None] >= part_start[who], axis=1) - 1, 0)
    x, y, h, kappa, w, dw = centre_line(net, parts[who, j], sg - part_start[who, j])
    # lateral sway d(s) and its slope dd/ds, pinned (w) at sharp corners
    a, _ = sway_amplitude(s)
    k = TWO_PI / r["wavelength"][who]
    arg = k * sg[:, None] + r["sway_phase"][who]
    sway = a * np.sin(arg).sum(axis=1)
    d, dd = w * sway, dw * sway + w * a * (k * np.cos(arg)).sum(axis=1)
    along = 1.0 - kappa * d
    t0 = np.round(np.cumsum(r["gap"]) * hz)  # entry frame on the common clock
    frame = pd.DataFrame({
        "person_id": who.astype(np.int64),
        "t": (t0[who] + step) / hz,
        "x": x - d * np.sin(h),
        "y": y + d * np.cos(h),
        "speed": ds_dt * np.hypot(along, dd),
        "heading": wrap_pi(h + np.arctan2(dd, along)),
    })
    return frame[np.repeat(counts >= 2, counts)].reset_index(drop=True)
