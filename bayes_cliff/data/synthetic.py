"""The built-in synthetic scene: people walking in a mall-like floor plan, with its exact velocity field.

``simulate(n_people, key)`` walks people from an entrance through a few intermediate goals (shop fronts) to an
exit, around convex obstacles (shops, a kiosk, pillars), at realistic speeds with a smooth heading perturbation.
It returns the tracks as :class:`~bayes_cliff.data.trajectories.Trajectories`, an occupancy image of the floor plan
and the *ground-truth* CLiFF table: per grid cell, the semi-wrapped Gaussian mixture over (heading, speed) that
the route model implies, derived analytically from the routes (never fitted to the simulated samples), so fitted
maps can be scored against it.

Motion model (all lengths in m, times in s, angles in rad):

* Routes: a visibility graph over the obstacles inflated by ``clearance``; every leg (door -> goal, goal -> goal,
  goal -> exit) is the shortest path, its corners rounded with circular arcs of radius <= ``turn_radius``; the
  turn at each goal is rounded too (it depends on the legs before and after it).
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

import dataclasses
import functools
import hashlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from scipy.sparse.csgraph import shortest_path
from scipy.special import ndtri

from bayes_cliff.angles import TWO_PI, wrap_pi, wrap_positive
from bayes_cliff.errors import SettingsError

if TYPE_CHECKING:
    from bayes_cliff.data.trajectories import Trajectories

__all__ = [
    "FloorPlan",
    "Scene",
    "Settings",
    "default_layout",
    "ground_truth",
    "occupancy",
    "simulate",
    "TRUTH_COLUMNS",
]

TRUTH_COLUMNS = ["x", "y", "theta", "rho", "c_tt", "c_tr", "c_rt", "c_rr", "weight", "motion_ratio",
                 "observation_ratio"]
_N_SWAY = 4  # sinusoids in the lateral sway
_N_WOBBLE = 2  # sinusoids in the speed modulation
_WOBBLE_PERIOD = (8.0, 25.0)  # [s]
_TAPER = 2.0  # [m] the sway fades to 0 over (at most) this length around a corner too sharp to round


# ----------------------------------------------------------------------------------------------------------------
# Layout


class FloorPlan(NamedTuple):
    """A floor plan: a rectangular hall with convex obstacles and named points, all in metres.

    bounds: (xmin, xmax, ymin, ymax) of the outer walls. obstacles: convex polygons, each an (n, 2) array
    (shops, kiosks, pillars; interior walls are thin polygons). entrances, exits: (E, 2), (X, 2) door points just
    inside the walls (the same door may be in both). goals: (G, 2) intermediate goals (shop fronts, ...).
    door_width: width of the openings drawn in the occupancy image.
    """

    bounds: tuple[float, float, float, float]
    obstacles: tuple[np.ndarray, ...]
    entrances: np.ndarray
    exits: np.ndarray
    goals: np.ndarray
    door_width: float = 2.0
    name: str = "mall"


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _octagon(cx: float, cy: float, radius: float) -> np.ndarray:
    a = np.pi / 8 + np.arange(8) * np.pi / 4
    return np.stack([cx + radius * np.cos(a), cy + radius * np.sin(a)], axis=1)


def default_layout() -> FloorPlan:
    """The built-in mall: a 60 m x 30 m hall, x in [0, 60], y in [0, 30].

    Three shops along the north wall and three along the south wall (rectangles touching the wall), a central
    octagonal kiosk (radius 2.5 m) at (30, 14.5), two 1 m pillars at (11, 14.5) and (49, 14.5) and two 4 m x 2 m
    planters at (21, 14.5) and (40, 14.5), in an east-west concourse about 13 m wide between the shop rows.
    Four doors, each both entrance and exit: west (1, 15), east (59, 15), north (39.5, 29) between two north
    shops, south (20.5, 1) between two south shops. Six intermediate goals, 2 m in front of each shop.
    """
    obstacles = (
        _rect(4.0, 20.0, 21.0, 30.0),  # north-west shop
        _rect(25.0, 37.0, 21.0, 30.0),  # north-centre shop
        _rect(42.0, 56.0, 22.0, 30.0),  # north-east shop
        _rect(4.0, 17.0, 0.0, 8.0),  # south-west shop
        _rect(24.0, 40.0, 0.0, 7.0),  # south-centre shop
        _rect(47.0, 56.0, 0.0, 6.0),  # south-east shop
        _octagon(30.0, 14.5, 2.5),  # kiosk
        _rect(10.5, 11.5, 14.0, 15.0),  # pillar
        _rect(48.5, 49.5, 14.0, 15.0),  # pillar
        _rect(19.0, 23.0, 13.5, 15.5),  # planter
        _rect(38.0, 42.0, 13.5, 15.5),  # planter
    )
    doors = np.array([[1.0, 15.0], [59.0, 15.0], [39.5, 29.0], [20.5, 1.0]])
    goals = np.array([[12.0, 19.0], [31.0, 19.0], [49.0, 20.0], [10.5, 10.0], [32.0, 9.0], [51.5, 8.0]])
    return FloorPlan((0.0, 60.0, 0.0, 30.0), obstacles, doors, doors.copy(), goals)


# ----------------------------------------------------------------------------------------------------------------
# Settings and results


@dataclass(frozen=True)
class Settings:
    """Parameters of the simulator; ``simulate(n, key, **fields)`` overrides them (a ``[synthetic]`` config table).

    speed_*: preferred walking speed [m/s] ~ N(mean, std) clipped to [min, max]. speed_wobble: relative amplitude
    of each of two slow speed oscillations (periods 8..25 s). heading_noise_deg: std of the heading deviation
    from the route direction [deg]. sway_wavelength: range of the sway wavelengths [m]. goals_per_person:
    intermediate goals per person, drawn uniformly from these counts. max_turn_deg: at a goal, people go on only
    to destinations within this turn [deg] (to the gentlest turns when none is). arrival_rate: people entering
    per second (Poisson). clearance: distance routes keep from obstacles and walls [m]. turn_radius: largest
    radius of the rounded corners [m]. resolution, radius: ground-truth grid spacing and gathering radius [m]
    (radius defaults to resolution; as in :mod:`bayes_cliff.maps.cells`). pixel: occupancy image pixel size [m].
    """

    speed_mean: float = 1.25
    speed_std: float = 0.15
    speed_min: float = 0.8
    speed_max: float = 1.7
    speed_wobble: float = 0.03
    heading_noise_deg: float = 5.0
    sway_wavelength: tuple[float, float] = (4.0, 10.0)
    goals_per_person: tuple[int, ...] = (3, 4)
    max_turn_deg: float = 120.0
    arrival_rate: float = 0.25
    clearance: float = 1.0
    turn_radius: float = 1.5
    resolution: float = 1.0
    radius: float | None = None
    pixel: float = 0.1


class Scene(NamedTuple):
    """The result of :func:`simulate`.

    trajectories: ``Trajectories`` (person_id, t [s], x, y [m], speed [m/s], heading [rad, in [-pi, pi)]).
    background: ``Background(image, extent)`` occupancy image (see :func:`occupancy`).
    truth: ground-truth CLiFF table (see :func:`ground_truth`). layout: the ``FloorPlan``.
    """

    trajectories: Trajectories
    background: Any  # bayes_cliff.data.readers.Background
    truth: pd.DataFrame
    layout: FloorPlan


# ----------------------------------------------------------------------------------------------------------------
# Geometry


def _convex_ccw(poly: np.ndarray, i: int) -> np.ndarray:
    p = np.asarray(poly, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise SettingsError(f"obstacle {i}: expected an (n >= 3, 2) array of vertices, got shape {p.shape}")
    e = np.roll(p, -1, 0) - p
    cross = e[:, 0] * np.roll(e, -1, 0)[:, 1] - e[:, 1] * np.roll(e, -1, 0)[:, 0]
    if np.all(cross < 0):
        p, cross = p[::-1].copy(), -cross
    if not np.all(cross > 0):
        raise SettingsError(f"obstacle {i}: polygon must be convex with distinct vertices")
    return p


def _edge_normals(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals of a CCW polygon's edges (edge i runs p[i] -> p[i+1]) and their offsets n . p."""
    e = np.roll(p, -1, 0) - p
    n = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.linalg.norm(e, axis=1, keepdims=True)
    return n, np.einsum("ij,ij->i", n, p)


def _inflate(p: np.ndarray, m: float) -> np.ndarray:
    """Mitred outward offset of a convex CCW polygon by ``m`` (contains the round offset)."""
    n, _ = _edge_normals(p)
    n1 = np.roll(n, 1, 0)
    return p + m * (n1 + n) / (1.0 + np.einsum("ij,ij->i", n1, n))[:, None]


def _inside(points: np.ndarray, poly: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Points (N, 2) strictly inside the convex CCW polygon shrunk by ``tol``."""
    n, c = _edge_normals(poly)
    return np.all(points[:, :1] * n[:, 0] + points[:, 1:] * n[:, 1] < c - tol, axis=1)


def _segments_hit(a: np.ndarray, b: np.ndarray, poly: np.ndarray, tol: float = 1e-7) -> np.ndarray:
    """Segments a[i] -> b[i] that enter the open interior of a convex CCW polygon (separating-axis test)."""
    n, c = _edge_normals(poly)
    pa, pb = a @ n.T, b @ n.T  # (N, k)
    lo = (poly @ n.T).min(axis=0)
    sep = np.any((np.minimum(pa, pb) >= c - tol) | (np.maximum(pa, pb) <= lo + tol), axis=1)
    d = b - a
    ln = np.hypot(d[:, 0], d[:, 1])
    ns = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.where(ln > 0, ln, 1.0)[:, None]
    q = ns @ poly.T  # (N, n)
    s = np.einsum("ij,ij->i", ns, a)
    sep |= (ln > 0) & ((s <= q.min(axis=1) + tol) | (s >= q.max(axis=1) - tol))
    return ~sep


# ----------------------------------------------------------------------------------------------------------------
# Route network


def _special_points(layout: FloorPlan) -> np.ndarray:
    return np.concatenate([np.asarray(layout.entrances, float).reshape(-1, 2),
                           np.asarray(layout.exits, float).reshape(-1, 2),
                           np.asarray(layout.goals, float).reshape(-1, 2)])


def _sway_amplitude(s: Settings) -> tuple[float, float]:
    """Per-sinusoid sway amplitude a [m] and the sway slope's std (rad) for the heading noise setting."""
    lam1, lam2 = s.sway_wavelength
    if not 0 < lam1 <= lam2:
        raise SettingsError(f"sway_wavelength must be 0 < min <= max, got {s.sway_wavelength}")
    ek2 = TWO_PI**2 / (lam1 * lam2)  # E[k^2] for a wavelength uniform on [lam1, lam2]
    sigma = np.deg2rad(s.heading_noise_deg)
    return float(sigma / np.sqrt(_N_SWAY * ek2 / 2.0)), float(sigma)


def _check(layout: FloorPlan, s: Settings) -> tuple[np.ndarray, ...]:
    obstacles = tuple(_convex_ccw(p, i) for i, p in enumerate(layout.obstacles))
    xmin, xmax, ymin, ymax = map(float, layout.bounds)
    if not (xmax > xmin and ymax > ymin):
        raise SettingsError(f"layout bounds must be (xmin, xmax, ymin, ymax) with xmax > xmin, ymax > ymin: "
                            f"{layout.bounds}")
    if len(layout.entrances) == 0 or len(layout.exits) == 0 or len(layout.goals) == 0:
        raise SettingsError("layout needs at least one entrance, one exit and one goal")
    if max(s.goals_per_person) > 1 and len(layout.goals) < 2:
        raise SettingsError(f"goals_per_person={s.goals_per_person} needs at least two goals in the layout")
    a, _ = _sway_amplitude(s)
    if _N_SWAY * a > 0.4 * s.clearance or 3 * _N_SWAY * a > s.turn_radius:
        raise SettingsError(f"heading_noise_deg={s.heading_noise_deg} sways {_N_SWAY * a:.2f} m off the route: "
                            f"too much for clearance {s.clearance} m / turn_radius {s.turn_radius} m")
    pts = _special_points(layout)
    m = s.clearance
    inside = ((pts[:, 0] >= xmin + m - 1e-9) & (pts[:, 0] <= xmax - m + 1e-9)
              & (pts[:, 1] >= ymin + m - 1e-9) & (pts[:, 1] <= ymax - m + 1e-9))
    for p in obstacles:
        inside &= ~_inside(pts, _inflate(p, m), tol=1e-6)
    if not inside.all():
        bad = pts[~inside][0]
        raise SettingsError(f"door/goal point ({bad[0]:g}, {bad[1]:g}) is closer than clearance={m} m to a wall "
                            "or an obstacle")
    return obstacles


def _pieces(v: np.ndarray, caps: np.ndarray, r_max: float, r_safe: float,
            sharp_all: bool = False) -> tuple[list[np.ndarray], list[float]]:
    """Round the interior corners of polyline ``v`` (n, 2) with arcs of tangent length <= ``caps`` (n - 2,).

    Returns pieces (x0, y0, heading0, curvature, length) and the arclengths of corners too sharp to round
    (radius < ``r_safe``), where the sway is pinned to 0.
    """
    seg = np.diff(v, axis=0)
    ell = np.hypot(seg[:, 0], seg[:, 1])
    h = np.arctan2(seg[:, 1], seg[:, 0])
    turn = wrap_pi(h[1:] - h[:-1])
    a = np.abs(turn)
    tan_half = np.tan(np.minimum(a, np.pi - 1e-6) / 2.0)
    t = np.minimum(r_max * tan_half, caps)
    r = np.where(a > 1e-9, t / np.where(tan_half > 0, tan_half, 1.0), np.inf)
    sharp = (a > 1e-9) & ((r < r_safe) | sharp_all)
    t = np.where(sharp | (a <= 1e-9), 0.0, t)
    t_in, t_out = np.concatenate([[0.0], t]), np.concatenate([t, [0.0]])
    pieces, sharp_at, s = [], [], 0.0
    for i in range(len(seg)):
        start = v[i] + t_in[i] * seg[i] / ell[i]
        length = ell[i] - t_in[i] - t_out[i]
        pieces.append(np.array([start[0], start[1], h[i], 0.0, length]))
        s += length
        if i < len(seg) - 1:
            if t[i] > 0:
                arc0 = v[i + 1] - t[i] * seg[i] / ell[i]
                pieces.append(np.array([arc0[0], arc0[1], h[i], np.sign(turn[i]) / r[i], r[i] * a[i]]))
                s += r[i] * a[i]
            elif sharp[i]:
                sharp_at.append(s)
    return pieces, sharp_at


def _distance_to_walls(points: np.ndarray, obstacles: tuple[np.ndarray, ...],
                       bounds: tuple[float, ...]) -> np.ndarray:
    """Distance [m] from points (N, 2) to the nearest obstacle edge or outer wall (negative inside obstacles)."""
    xmin, xmax, ymin, ymax = bounds
    out = np.min([points[:, 0] - xmin, xmax - points[:, 0], points[:, 1] - ymin, ymax - points[:, 1]], axis=0)
    for p in obstacles:
        a, ab = p, np.roll(p, -1, 0) - p
        rel = points[:, None, :] - a[None]
        t = np.clip((rel * ab[None]).sum(-1) / (ab * ab).sum(-1)[None], 0.0, 1.0)
        dist = np.hypot(*(rel - t[..., None] * ab[None]).transpose(2, 0, 1)).min(axis=1)
        out = np.minimum(out, np.where(_inside(points, p), -dist, dist))
    return out


class _Network(NamedTuple):
    """Routes between special points (entrances, exits, goals, in this order), cut into *parts*.

    Part ``i * S + j`` is the core of leg i -> j (its shortest path with rounded corners, minus the ends that a
    goal's turn replaces); part ``S * S + (i * S + g) * S + j`` is the turn at goal g between legs i -> g and
    g -> j. All parts live on one global arclength axis, as a table of line/arc pieces.
    """

    n_entrances: int
    n_exits: int
    n_goals: int
    turn: np.ndarray  # (S, S, S): |turn| [rad] at the middle point between legs (inf where undefined)
    length: np.ndarray  # (n_parts,) [m]
    base: np.ndarray  # (n_parts,) offset on the global axis [m]
    piece_start: np.ndarray  # (Q,) global start of each piece [m]
    piece: np.ndarray  # (Q, 5): x0, y0, heading0, curvature, length
    pin_at: np.ndarray  # (n_parts, K) local arclengths of sharp corners (inf padded)
    pin_len: np.ndarray  # (n_parts, K) the length over which the sway returns around each one [m]

    @property
    def n_special(self) -> int:
        return self.n_entrances + self.n_exits + self.n_goals

    def core(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        return i * self.n_special + j

    def joint(self, i: np.ndarray, g: np.ndarray, j: np.ndarray) -> np.ndarray:
        s = self.n_special
        return s * s + (i * s + g) * s + j


_CACHE: dict[tuple, Any] = {}
_TRIM = 3.0  # [m] the longest stretch of a leg that a goal's turn may replace
_BODY = 0.2  # [m] clearance a person keeps from walls beyond the sway


def _remember(key: tuple, value: Any) -> None:
    """Cache a layout-derived value (route network, truth table, image); a few dozen layouts at most."""
    if len(_CACHE) >= 48:
        _CACHE.clear()
    _CACHE[key] = value


def _fingerprint(layout: FloorPlan, *values: Any) -> tuple:
    h = hashlib.sha256()
    h.update(np.asarray(layout.bounds, float).tobytes())
    for p in layout.obstacles:
        h.update(np.asarray(p, float).tobytes() + b"|")
    for arr in (layout.entrances, layout.exits, layout.goals):
        h.update(np.asarray(arr, float).tobytes() + b"#")
    return (h.hexdigest(), float(layout.door_width), *values)


def _shortest_paths(layout: FloorPlan, obstacles: tuple[np.ndarray, ...], m: float) -> list[list[np.ndarray | None]]:
    """Vertices of the shortest path between every ordered pair of special points (visibility graph)."""
    xmin, xmax, ymin, ymax = map(float, layout.bounds)
    inflated = [_inflate(p, m) for p in obstacles]
    corners = np.concatenate(inflated) if inflated else np.zeros((0, 2))
    ok = ((corners[:, 0] >= xmin + m - 1e-9) & (corners[:, 0] <= xmax - m + 1e-9)
          & (corners[:, 1] >= ymin + m - 1e-9) & (corners[:, 1] <= ymax - m + 1e-9))
    for q in inflated:
        ok &= ~_inside(corners, q, tol=1e-6)
    special = _special_points(layout)
    nodes = np.concatenate([special, corners[ok]])
    ii, jj = np.triu_indices(len(nodes), 1)
    visible = np.ones(len(ii), bool)
    for q in inflated:
        visible &= ~_segments_hit(nodes[ii], nodes[jj], q, tol=1e-6)
    graph = np.zeros((len(nodes), len(nodes)))
    w = np.hypot(*(nodes[jj] - nodes[ii]).T)
    graph[ii[visible], jj[visible]] = np.maximum(w[visible], 1e-12)
    n_s = len(special)
    dist, pred = shortest_path(graph, method="D", directed=False, return_predecessors=True, indices=np.arange(n_s))
    paths: list[list[np.ndarray | None]] = [[None] * n_s for _ in range(n_s)]
    for i in range(n_s):
        for j in range(n_s):
            if i == j or np.hypot(*(special[i] - special[j])) < 1e-9:
                continue
            if not np.isfinite(dist[i, j]):
                raise SettingsError(f"no path between ({special[i][0]:g}, {special[i][1]:g}) and "
                                    f"({special[j][0]:g}, {special[j][1]:g}) in the layout")
            path, k = [j], j
            while k != i:
                k = pred[i, k]
                path.append(k)
            v = nodes[path[::-1]]
            paths[i][j] = v[np.r_[True, np.hypot(*np.diff(v, axis=0).T) > 1e-9]]  # no zero-length hops
    return paths


def _network(layout: FloorPlan, s: Settings) -> _Network:
    """Route network of a layout: leg cores and goal turns as piece tables (cached per layout and settings)."""
    a, _ = _sway_amplitude(s)
    key = ("net", *_fingerprint(layout, s.clearance, s.turn_radius, a, s.max_turn_deg, s.goals_per_person))
    if key in _CACHE:
        return _CACHE[key]
    obstacles = _check(layout, s)
    bounds = tuple(map(float, layout.bounds))
    paths = _shortest_paths(layout, obstacles, s.clearance)
    n_e, n_x, n_g = len(layout.entrances), len(layout.exits), len(layout.goals)
    n_s = n_e + n_x + n_g
    is_goal = np.arange(n_s) >= n_e + n_x
    r_safe, margin = 3.0 * _N_SWAY * a, _N_SWAY * a + _BODY
    # leg ends: direction and the stretch a goal's turn takes over
    h_first, h_last = np.full((n_s, n_s), np.nan), np.full((n_s, n_s), np.nan)
    trim0, trim1 = np.zeros((n_s, n_s)), np.zeros((n_s, n_s))
    for i in range(n_s):
        for j in range(n_s):
            v = paths[i][j]
            if v is None:
                continue
            d0, d1 = v[1] - v[0], v[-1] - v[-2]
            h_first[i, j], h_last[i, j] = np.arctan2(d0[1], d0[0]), np.arctan2(d1[1], d1[0])
            trim0[i, j] = min(_TRIM, 0.45 * np.hypot(*d0)) if is_goal[i] else 0.0
            trim1[i, j] = min(_TRIM, 0.45 * np.hypot(*d1)) if is_goal[j] else 0.0
    turn = np.abs(wrap_pi(h_first[None, :, :] - h_last[:, :, None]))  # [i, g, j]
    turn = np.where(np.isnan(turn) | ~is_goal[None, :, None], np.inf, turn)

    n_parts = n_s * n_s + n_s**3
    empty = np.zeros(0)
    probe = _Network(n_e, n_x, n_g, turn, np.zeros(n_parts), empty, empty, empty, empty, empty)
    needed = np.flatnonzero(_part_rates(probe, s) > 0)  # the parts some route can use
    special = _special_points(layout)

    def build(pid: int, sharp_all: bool = False) -> tuple[list[np.ndarray], list[float]]:
        if pid < n_s * n_s:  # core of leg i -> j
            i, j = divmod(pid, n_s)
            v = paths[i][j]
            ell = np.hypot(*np.diff(v, axis=0).T)
            cut = v.copy()
            cut[0] += trim0[i, j] * (v[1] - v[0]) / ell[0]
            cut[-1] -= trim1[i, j] * (v[-1] - v[-2]) / ell[-1]
            return _pieces(cut, 0.45 * np.minimum(ell[:-1], ell[1:]), s.turn_radius, r_safe, sharp_all)
        i, rest = divmod(pid - n_s * n_s, n_s * n_s)  # turn at goal g between i -> g and g -> j
        g, j = divmod(rest, n_s)
        t_in, t_out = trim1[i, g], trim0[g, j]
        u1 = np.array([np.cos(h_last[i, g]), np.sin(h_last[i, g])])
        u2 = np.array([np.cos(h_first[g, j]), np.sin(h_first[g, j])])
        v = np.stack([special[g] - t_in * u1, special[g], special[g] + t_out * u2])
        return _pieces(v, np.array([min(t_in, t_out)]), s.turn_radius, r_safe, sharp_all)

    def clearance(built: dict[int, tuple[list[np.ndarray], list[float]]]) -> dict[int, float]:
        """Smallest distance [m] of each part's centre line to a wall or an obstacle (0.2 m samples)."""
        pids, tabs = zip(*[(pid, np.array(pc)) for pid, (pc, _) in built.items()], strict=True)
        n_tab = np.array([len(t) for t in tabs])
        tab = np.concatenate(tabs)
        n_pts = np.maximum(2, np.ceil(tab[:, 4] / 0.2).astype(np.int64) + 1)
        row = np.repeat(np.arange(len(tab)), n_pts)
        frac = (np.arange(n_pts.sum()) - np.repeat(np.cumsum(n_pts) - n_pts, n_pts)) / (n_pts[row] - 1)
        x0, y0, h0, kappa, length = tab[row].T
        sig = frac * length
        hh = h0 + kappa * sig
        safe_k = np.where(kappa == 0, 1.0, kappa)
        px = np.where(kappa == 0, x0 + sig * np.cos(h0), x0 + (np.sin(hh) - np.sin(h0)) / safe_k)
        py = np.where(kappa == 0, y0 + sig * np.sin(h0), y0 - (np.cos(hh) - np.cos(h0)) / safe_k)
        dist = _distance_to_walls(np.stack([px, py], 1), obstacles, bounds)
        owner = np.repeat(np.repeat(np.arange(len(pids)), n_tab), n_pts)
        low = np.full(len(pids), np.inf)
        np.minimum.at(low, owner, dist)
        return dict(zip(pids, low, strict=True))

    parts = {int(pid): build(int(pid)) for pid in needed}
    close = [pid for pid, c in clearance(parts).items() if c < margin - 1e-9]
    for pid in close:  # corners cut too close to an obstacle: turn on the spot there instead
        parts[pid] = build(pid, sharp_all=True)
    length, base = np.zeros(n_parts), np.zeros(n_parts)
    starts, rows, pins = [], [], {}
    offset = 0.0
    for pid in sorted(parts):
        pieces, sharp_at = parts[pid]
        base[pid] = offset
        for piece in pieces:
            starts.append(offset)
            rows.append(piece)
            offset += piece[4]
        length[pid] = offset - base[pid]
        offset += 1.0  # gap between parts
        if sharp_at:
            pins[pid] = sharp_at
    width = max([1] + [len(v) for v in pins.values()])
    pin_at, pin_len = np.full((n_parts, width), np.inf), np.ones((n_parts, width))
    for pid, at in pins.items():
        at = np.asarray(at)
        pin_at[pid, : len(at)] = at
        pin_len[pid, : len(at)] = np.maximum(np.minimum.reduce([np.full_like(at, _TAPER), at, length[pid] - at]), 1e-3)
    net = _Network(n_e, n_x, n_g, turn, length, base, np.array(starts), np.array(rows), pin_at, pin_len)
    _remember(key, net)
    return net


def _evaluate(net: _Network, part: np.ndarray, s_local: np.ndarray) -> tuple[np.ndarray, ...]:
    """Centre line at local arclength ``s_local`` [m] of parts ``part``: x, y, heading, curvature, pin w, dw/ds."""
    s_local = np.clip(s_local, 0.0, net.length[part])
    g = net.base[part] + s_local
    q = np.clip(np.searchsorted(net.piece_start, g, side="right") - 1, 0, len(net.piece_start) - 1)
    x0, y0, h0, kappa, length = net.piece[q].T
    sigma = np.clip(g - net.piece_start[q], 0.0, length)
    h = h0 + kappa * sigma
    safe = np.where(kappa == 0.0, 1.0, kappa)
    line = kappa == 0.0
    x = np.where(line, x0 + sigma * np.cos(h0), x0 + (np.sin(h) - np.sin(h0)) / safe)
    y = np.where(line, y0 + sigma * np.sin(h0), y0 - (np.cos(h) - np.cos(h0)) / safe)
    w, dw = np.ones_like(s_local), np.zeros_like(s_local)
    pinned = np.isfinite(net.pin_at[part, 0])
    if pinned.any():
        delta = s_local[pinned, None] - net.pin_at[part[pinned]]
        k = np.argmin(np.abs(delta), axis=1)[:, None]
        dk = np.take_along_axis(delta, k, axis=1)[:, 0]
        span = np.take_along_axis(net.pin_len[part[pinned]], k, axis=1)[:, 0]
        u = np.minimum(np.abs(dk) / span, 1.0)
        w[pinned] = u * u * (3.0 - 2.0 * u)
        dw[pinned] = np.sign(dk) * 6.0 * u * (1.0 - u) / span
    return x, y, h, kappa, w, dw


# ----------------------------------------------------------------------------------------------------------------
# Route choice


def _allowed(net: _Network, prev: np.ndarray, cur: np.ndarray, cands: np.ndarray, max_turn: float) -> np.ndarray:
    """(N, C) candidates the next leg may go to from (prev -> cur): turns <= max_turn, else the gentlest ones."""
    t = net.turn[prev[:, None], cur[:, None], cands[None, :]]
    ok = t <= max_turn
    gentlest = np.isfinite(t) & (t <= np.min(t, axis=1, keepdims=True) + 1e-9)
    return np.where(ok.any(axis=1, keepdims=True), ok, gentlest)


def _pick(mask: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Index of a uniformly chosen True entry per row of ``mask`` (N, C), using uniforms ``u`` (N,)."""
    k = np.minimum((u * mask.sum(axis=1)).astype(np.int64), mask.sum(axis=1) - 1)
    return np.argmax(np.cumsum(mask, axis=1) > k[:, None], axis=1)


def _part_rates(net: _Network, s: Settings) -> np.ndarray:
    """Expected traversals of every part per person, exactly (dynamic programming over (previous, current))."""
    n_e, n_x, n_g, n_s = net.n_entrances, net.n_exits, net.n_goals, net.n_special
    goals, exits = n_e + n_x + np.arange(n_g), n_e + np.arange(n_x)
    max_turn = np.deg2rad(s.max_turn_deg)
    prev = np.repeat(np.arange(n_s), n_g)
    cur = np.tile(goals, n_s)  # all (prev, cur) states, flattened prev-major
    to_goal = _allowed(net, prev, cur, goals, max_turn) & (goals[None, :] != cur[:, None])
    to_goal = to_goal / np.maximum(to_goal.sum(axis=1, keepdims=True), 1)
    to_exit = _allowed(net, prev, cur, exits, max_turn)
    to_exit = to_exit / np.maximum(to_exit.sum(axis=1, keepdims=True), 1)
    rates = np.zeros(n_s * n_s + n_s**3)
    for n in s.goals_per_person:
        p_n = 1.0 / len(s.goals_per_person)
        state = np.zeros((n_s, n_g))  # probability of being at goal `cur` having come from `prev`
        state[:n_e, :] = 1.0 / (n_e * n_g)
        np.add.at(rates, net.core(np.repeat(np.arange(n_e), n_g), np.tile(goals, n_e)), p_n * state[:n_e].ravel())
        for step in range(1, n + 1):
            trans, cands = (to_exit, exits) if step == n else (to_goal, goals)
            flow = state.ravel()[:, None] * trans  # (states, candidates)
            nxt = np.broadcast_to(cands[None, :], flow.shape)
            here = np.broadcast_to(cur[:, None], flow.shape)
            np.add.at(rates, net.joint(np.broadcast_to(prev[:, None], flow.shape), here, nxt).ravel(),
                      p_n * flow.ravel())
            np.add.at(rates, net.core(here, nxt).ravel(), p_n * flow.ravel())
            if step < n:
                state = np.zeros((n_s, n_g))
                np.add.at(state, (here.ravel(), np.broadcast_to(np.arange(n_g)[None, :], flow.shape).ravel()),
                          flow.ravel())
    return rates


# ----------------------------------------------------------------------------------------------------------------
# Draws and simulation

_BLOCK = 1024  # people per random block


@functools.partial(jax.jit, static_argnums=1)
def _uniform_block(key: jax.Array, cols: int, i: jax.Array) -> jax.Array:
    return jax.random.uniform(jax.random.fold_in(key, i), (_BLOCK, cols))


def _uniforms(key: jax.Array, n: int, cols: int) -> np.ndarray:
    """(n, cols) uniforms in (0, 1), float64; row p depends only on (key, p), so smaller scenes are prefixes."""
    cols = max(32, cols)  # one compiled shape for every scene size and the default layout
    blocks = [np.asarray(_uniform_block(key, cols, jnp.uint32(i))) for i in range(-(-n // _BLOCK))]
    return np.concatenate(blocks)[:n].astype(np.float64) + 2.0**-25  # strictly inside (0, 1)


def _draws(n: int, key: jax.Array, s: Settings) -> dict[str, np.ndarray]:
    """All per-person random numbers, from one compiled ``jax.random.uniform`` block, transformed in NumPy."""
    n_max = max(s.goals_per_person)
    u = _uniforms(key, n, 5 + (n_max + 1) + 2 * _N_SWAY + 2 * _N_WOBBLE)
    c = 5 + n_max + 1
    lam1, lam2 = s.sway_wavelength
    return {
        "entrance": u[:, 0],
        "n_goals": u[:, 1],
        "gap": -np.log1p(-u[:, 2]) / s.arrival_rate,  # exponential inter-arrival times [s]
        "speed": np.clip(s.speed_mean + s.speed_std * ndtri(u[:, 3]), s.speed_min, s.speed_max),
        "choice": u[:, 5:c],  # first goal, next goals..., exit
        "wavelength": lam1 + (lam2 - lam1) * u[:, c:c + _N_SWAY],
        "sway_phase": TWO_PI * u[:, c + _N_SWAY:c + 2 * _N_SWAY],
        "period": _WOBBLE_PERIOD[0] + (_WOBBLE_PERIOD[1] - _WOBBLE_PERIOD[0]) * u[:, c + 2 * _N_SWAY:c + 2 * _N_SWAY
                                                                                  + _N_WOBBLE],
        "wobble_phase": TWO_PI * u[:, c + 2 * _N_SWAY + _N_WOBBLE:c + 2 * _N_SWAY + 2 * _N_WOBBLE],
    }


def _routes(net: _Network, r: dict[str, np.ndarray], s: Settings) -> tuple[np.ndarray, np.ndarray]:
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
        to_goal = _allowed(net, prev, cur, goals, max_turn) & (goals[None, :] != cur[:, None])
        to_goal[~to_goal.any(axis=1)] = True  # rows past the exit (never used)
        nxt_goal = goals[_pick(to_goal, r["choice"][:, step])]
        nxt_exit = exits[_pick(_allowed(net, prev, cur, exits, max_turn) | (step > n_goals)[:, None],
                               r["choice"][:, step])]
        chain[:, step + 1] = np.where(step < n_goals, nxt_goal, np.where(step == n_goals, nxt_exit, cur))
    return chain, n_goals


def _settings(settings: Settings | None, overrides: dict[str, Any]) -> Settings:
    s = settings if settings is not None else Settings()
    known = {f.name for f in dataclasses.fields(Settings)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise SettingsError(f"unknown synthetic setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    s = dataclasses.replace(s, **overrides)
    if not (0 < s.speed_min <= s.speed_mean <= s.speed_max) or s.speed_std < 0:
        raise SettingsError(f"need 0 < speed_min <= speed_mean <= speed_max and speed_std >= 0: {s}")
    if not 0 <= s.speed_wobble < 0.25 or s.arrival_rate <= 0 or s.resolution <= 0 or s.pixel <= 0:
        raise SettingsError(f"need 0 <= speed_wobble < 0.25, arrival_rate, resolution, pixel > 0: {s}")
    if s.radius is not None and not s.radius > 0:
        raise SettingsError(f"radius must be > 0 m, got {s.radius}")
    if not s.goals_per_person or min(s.goals_per_person) < 1:
        raise SettingsError(f"goals_per_person must be counts >= 1, got {s.goals_per_person}")
    return s


def _simulate_frame(n_people: int, key: jax.Array, hz: float, layout: FloorPlan, s: Settings) -> pd.DataFrame:
    """The track table (person_id, t, x, y, speed, heading), sorted by (person_id, t)."""
    net = _network(layout, s)
    r = _draws(n_people, key, s)
    chain, _ = _routes(net, r, s)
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
    x, y, h, kappa, w, dw = _evaluate(net, parts[who, j], sg - part_start[who, j])
    # lateral sway d(s) and its slope dd/ds, pinned (w) at sharp corners
    a, _ = _sway_amplitude(s)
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


def occupancy(layout: FloorPlan | None = None, pixel: float = 0.1, wall: float = 0.3):
    """Occupancy image of the floor plan: ``Background(image, extent)``.

    image: uint8 (rows, cols), 255 = free, 0 = wall or obstacle, ``pixel`` m per pixel; row 0 is the *highest* y,
    as in every :class:`~bayes_cliff.data.readers.Background` (display with ``imshow(image, extent=extent,
    origin="upper")``). extent: (xmin, xmax, ymin, ymax) [m].
    Outer walls are ``wall`` m thick, with ``door_width`` openings at the doors.
    """
    layout = default_layout() if layout is None else layout
    key = ("occupancy", *_fingerprint(layout, float(pixel), float(wall)))
    if key not in _CACHE:
        _remember(key, _rasterise(layout, float(pixel), float(wall)))
    image, extent = _CACHE[key]
    image = np.flipud(image).copy()  # rasterised bottom-up; images are stored top row first
    try:
        from bayes_cliff.data.readers import Background
    except ImportError:
        return _Background(image, extent)
    return Background(image, extent)


def _rasterise(layout: FloorPlan, pixel: float, wall: float) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    xmin, xmax, ymin, ymax = map(float, layout.bounds)
    nx, ny = int(round((xmax - xmin) / pixel)), int(round((ymax - ymin) / pixel))
    px = xmin + (np.arange(nx) + 0.5) * (xmax - xmin) / nx
    py = ymin + (np.arange(ny) + 0.5) * (ymax - ymin) / ny
    gx, gy = np.meshgrid(px, py)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    occupied = np.zeros(len(pts), bool)
    for i, poly in enumerate(layout.obstacles):
        occupied |= _inside(pts, _convex_ccw(poly, i))
    side = np.stack([pts[:, 0] - xmin, xmax - pts[:, 0], pts[:, 1] - ymin, ymax - pts[:, 1]], axis=1)
    nearest = np.argmin(side, axis=1)
    wall_px = side[np.arange(len(pts)), nearest] < wall
    for door in np.concatenate([np.asarray(layout.entrances, float), np.asarray(layout.exits, float)]):
        dside = np.argmin([door[0] - xmin, xmax - door[0], door[1] - ymin, ymax - door[1]])
        along = np.abs(pts[:, 1] - door[1]) if dside < 2 else np.abs(pts[:, 0] - door[0])
        wall_px &= ~((nearest == dside) & (along < layout.door_width / 2))
    occupied |= wall_px
    return np.where(occupied.reshape(ny, nx), 0, 255).astype(np.uint8), (xmin, xmax, ymin, ymax)


class _Background(NamedTuple):
    """Stand-in for ``bayes_cliff.data.readers.Background`` (same fields) when the readers module is absent."""

    image: np.ndarray
    extent: tuple[float, float, float, float]


# ----------------------------------------------------------------------------------------------------------------
# Ground truth


def _sway_nodes(a: float, n: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature of the sway d = a * sum of 4 sines of uniform phases: ``n`` equal-width bins of its exact law.

    Returns nodes [m] (each bin's conditional mean) and their probabilities.
    """
    fine = 400
    one = np.histogram(np.sin(np.linspace(0.0, TWO_PI, 20_000, endpoint=False)), bins=fine, range=(-1, 1))[0]
    pmf = one / one.sum()
    for _ in range(_N_SWAY - 1):
        pmf = np.convolve(pmf, one / one.sum())
    value = np.linspace(-_N_SWAY, _N_SWAY, len(pmf))  # bin centres of the sum, in units of a
    group = np.minimum(((value + _N_SWAY) / (2 * _N_SWAY) * n).astype(np.int64), n - 1)
    prob = np.bincount(group, weights=pmf, minlength=n)
    node = np.bincount(group, weights=pmf * value, minlength=n) / np.maximum(prob, 1e-300)
    keep = prob > 0
    return a * node[keep], prob[keep] / prob[keep].sum()


def _speed_moments(s: Settings, sigma_s: float) -> tuple[float, float]:
    """Mean and variance of the observed speed [m/s] per sample, weighting by time spent (slow people linger).

    Observed speed u = v (1 + f) g with v the clipped-normal preferred speed, f the wobble, g = sqrt(1 + slope^2)
    the sway factor; samples per metre of route are proportional to 1 / (v (1 + f)).
    """
    z = np.linspace(-8.0, 8.0, 4001)
    v = np.clip(s.speed_mean + s.speed_std * z, s.speed_min, s.speed_max)
    pz = np.exp(-0.5 * z**2)
    pz /= pz.sum()
    ev, einv = float(np.sum(pz * v)), float(np.sum(pz / v))
    psi = np.linspace(0, TWO_PI, 256, endpoint=False)
    f = s.speed_wobble * (np.sin(psi)[:, None] + np.sin(psi)[None, :])
    einv_f = float(np.mean(1.0 / (1.0 + f)))
    xg, wg = np.polynomial.hermite_e.hermegauss(40)
    wg = wg / wg.sum()
    eg = float(np.sum(wg * np.sqrt(1.0 + (sigma_s * xg) ** 2)))
    eg2 = 1.0 + sigma_s**2
    mean = eg / (einv * einv_f)
    second = ev * eg2 / (einv * einv_f)
    return mean, max(second - mean**2, 1e-6)


def ground_truth(layout: FloorPlan | None = None, settings: Settings | None = None, **overrides: Any) -> pd.DataFrame:
    """The exact velocity field of the route model as a CLiFF table, on a ``resolution`` m grid.

    A location is a grid point (i, j) * resolution [m] (the :mod:`bayes_cliff.maps.cells` convention, origin (0, 0)) and
    describes the velocities of everyone within ``radius`` of it, as a fitted map's cell does. One row per
    mixture component, columns ``x, y`` [m], ``theta`` [rad, in [0, 2pi)], ``rho`` [m/s], ``c_tt, c_tr, c_rt,
    c_rr`` (covariance over (theta, rho), row-major), ``weight`` (sums to 1 per location), ``motion_ratio`` (1:
    nobody stands), ``observation_ratio`` (expected samples at the location / the busiest location's).

    Derived from the routes, not from samples: the centre line of every route part (leg cores and the turns at
    goals) is integrated (0.1 m steps, 3-point Gauss-Hermite over the lateral sway), weighted by its expected
    traversals per person (exact, by dynamic programming over the route choice); at each location the route
    directions are grouped into runs of 5-degree bins (at most 45 degrees wide), one component per run, whose
    heading mean/variance are those of the route directions plus the heading noise; the speed moments are those
    of the speed model weighted by time spent. Components below 0.1% weight are dropped (weights renormalised).
    """
    layout = default_layout() if layout is None else layout
    s = _settings(settings, overrides)
    key = ("truth", *_fingerprint(layout, *dataclasses.astuple(s)))
    if key in _CACHE:
        return _CACHE[key].copy()
    net = _network(layout, s)
    a, sigma_s = _sway_amplitude(s)
    sigma_d2 = _N_SWAY * a * a / 2.0  # variance of the sway [m^2]
    rates = _part_rates(net, s)
    used = np.flatnonzero((rates > 0) & (net.length > 0))
    step = 0.1
    n_pts = np.ceil(net.length[used] / step).astype(np.int64)
    part = np.repeat(used, n_pts)
    idx = np.arange(n_pts.sum()) - np.repeat(np.cumsum(n_pts) - n_pts, n_pts)
    ds = np.repeat(net.length[used] / n_pts, n_pts)
    sl = (idx + 0.5) * ds
    x, y, h, kappa, w, dw = _evaluate(net, part, sl)
    noise = w**2 * sigma_s**2 + dw**2 * sigma_d2
    noise = noise - 2.0 * noise**2  # E[atan(X)^2] for X ~ N(0, v), to second order
    zq, wq = _sway_nodes(a)
    xmin, xmax, ymin, ymax = map(float, layout.bounds)
    res = s.resolution
    radius = res if s.radius is None else s.radius
    m = int(np.floor(radius / res + 0.5))
    i0, j0 = int(np.floor(xmin / res)) - m - 1, int(np.floor(ymin / res)) - m - 1
    n_i, n_j = int(np.ceil(xmax / res)) + m + 2 - i0, int(np.ceil(ymax / res)) + m + 2 - j0
    offs = np.arange(-m, m + 1)
    di, dj = (o.ravel() for o in np.meshgrid(offs, offs, indexing="ij"))
    near = (np.maximum(np.abs(di) - 0.5, 0) ** 2 + np.maximum(np.abs(dj) - 0.5, 0) ** 2) * res**2 <= radius**2
    n_bins = 72
    width = TWO_PI / n_bins
    hb = wrap_positive(h)
    b = np.minimum((hb // width).astype(np.int64), n_bins - 1)
    delta = hb - (b + 0.5) * width
    cells, masses, which = [], [], []
    for zk, wk in zip(zq, wq, strict=True):
        d = w * zk
        px, py = x - d * np.sin(h), y + d * np.cos(h)
        bi, bj = np.floor(px / res + 0.5).astype(np.int64), np.floor(py / res + 0.5).astype(np.int64)
        for oi, oj in zip(di[near], dj[near], strict=True):  # every grid point within `radius` gathers the point
            ci, cj = bi + oi, bj + oj
            inside = np.flatnonzero((px - ci * res) ** 2 + (py - cj * res) ** 2 <= radius**2 * (1 + 1e-9))
            cells.append((((ci - i0) * n_j + (cj - j0)) * n_bins + b)[inside])
            masses.append(rates[part[inside]] * ds[inside] * wk)
            which.append(inside)
    cell, mass, pt = np.concatenate(cells), np.concatenate(masses), np.concatenate(which)
    acc = np.stack([np.bincount(cell, weights=val, minlength=n_i * n_j * n_bins)
                    for val in (mass, mass * delta[pt], mass * delta[pt] ** 2, mass * noise[pt])])
    acc = acc.reshape(4, n_i * n_j, n_bins)
    total = acc[0].sum(axis=1)
    rho_mean, rho_var = _speed_moments(s, sigma_s)
    rows = []
    busiest = total.max()
    for c in np.flatnonzero(total > busiest * 1e-6):
        ci, cj = divmod(int(c), n_j)
        for comp in _cell_components(acc[:, c, :], width, total[c] / busiest):
            rows.append({"x": (ci + i0) * res, "y": (cj + j0) * res, **comp})
    df = pd.DataFrame(rows)
    df["rho"] = rho_mean
    df["c_tr"] = 0.0
    df["c_rt"] = 0.0
    df["c_rr"] = rho_var
    df["motion_ratio"] = 1.0
    df = df[TRUTH_COLUMNS].astype(np.float64)
    _remember(key, df)
    return df.copy()


def _cell_components(acc: np.ndarray, width: float, obs_ratio: float) -> list[dict[str, float]]:
    """Components of one cell from its per-bin sums (mass, mass*delta, mass*delta^2, mass*noise var)."""
    mass = acc[0]
    n_bins = len(mass)
    occupied = mass > mass.sum() * 1e-4
    if occupied.all():
        runs = [np.arange(n_bins)]
    else:
        start = int(np.flatnonzero(~occupied)[0])
        order = np.roll(np.arange(n_bins), -start)  # begins on an empty bin: runs never straddle the seam
        runs, cur = [], []
        for bidx in order:
            if occupied[bidx]:
                cur.append(bidx)
            elif cur:
                runs.append(np.array(cur))
                cur = []
        if cur:
            runs.append(np.array(cur))
    max_bins = 9  # 45 degrees
    chunks = []
    for run in runs:
        n_chunks = int(np.ceil(len(run) / max_bins))
        chunks.extend(np.array_split(run, n_chunks))
    comps = []
    for ch in chunks:
        m = mass[ch]
        centre = (np.arange(len(ch)) + 0.5) * width  # unwrapped along the chunk
        wm = m.sum()
        mean = (np.sum(m * centre) + np.sum(acc[1, ch])) / wm
        dev = centre - mean
        var = (np.sum(m * dev**2) + 2 * np.sum(dev * acc[1, ch]) + np.sum(acc[2, ch])) / wm
        noise = np.sum(acc[3, ch]) / wm
        theta = wrap_positive(ch[0] * width + mean)
        comps.append({"theta": theta, "c_tt": max(var + noise, 1e-6), "weight": wm, "observation_ratio": obs_ratio})
    total = sum(c["weight"] for c in comps)
    comps = [c for c in comps if c["weight"] >= 1e-3 * total]
    total = sum(c["weight"] for c in comps)
    for c in comps:
        c["weight"] /= total
    return comps


# ----------------------------------------------------------------------------------------------------------------
# Public entry point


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
    s = _settings(settings, overrides)
    frame = _simulate_frame(int(n_people), key, float(hz), layout, s)
    from bayes_cliff.data.trajectories import Trajectories

    tracks = Trajectories(frame, name=f"synthetic-{layout.name}")
    return Scene(tracks, occupancy(layout, s.pixel), ground_truth(layout, s), layout)
