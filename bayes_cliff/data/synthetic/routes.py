"""The route network of a floor plan: visibility-graph shortest paths, rounded corners, route-choice rates.

Every leg (door -> goal, goal -> goal, goal -> exit) is the shortest path around the obstacles inflated by
``clearance`` (a visibility graph over their corners), its corners rounded with circular arcs of radius <=
``turn_radius``; the turn at each goal is a part of its own (it depends on the legs before and after it). Corners
too sharp to round, or rounded too close to an obstacle, are turned on the spot, and the sway is pinned to 0
there. The network is cached per (layout geometry, settings) in a ``functools.lru_cache`` (:func:`route_network`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
from scipy.sparse.csgraph import shortest_path

from bayes_cliff.angles import wrap_pi
from bayes_cliff.data.synthetic.layout import (
    FloorPlan,
    LayoutKey,
    convex_ccw,
    distance_to_walls,
    inflate,
    inside,
    segments_hit,
    special_points,
)
from bayes_cliff.data.synthetic.settings import N_SWAY, Settings, sway_amplitude
from bayes_cliff.errors import SettingsError

__all__ = ["RouteNetwork", "allowed", "centre_line", "check_layout", "part_rates", "pick", "route_network"]

_TRIM = 3.0  # [m] the longest stretch of a leg that a goal's turn may replace
_BODY = 0.2  # [m] clearance a person keeps from walls beyond the sway
_TAPER = 2.0  # [m] the sway fades to 0 over (at most) this length around a corner too sharp to round


class RouteNetwork(NamedTuple):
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


class _Legs(NamedTuple):
    """Shortest paths between special points and what their ends look like (all (S, S) but ``paths``, ``special``)."""

    paths: list[list[np.ndarray | None]]  # vertices of leg i -> j (None: no such leg)
    special: np.ndarray  # (S, 2) entrances, exits, goals [m]
    h_first: np.ndarray  # heading of the first segment [rad] (nan: no leg)
    h_last: np.ndarray  # heading of the last segment [rad]
    trim0: np.ndarray  # stretch of the leg's start that the turn at a goal takes over [m]
    trim1: np.ndarray  # ... of its end


# ----------------------------------------------------------------------------------------------------------------
# Checks and geometry


def check_layout(layout: FloorPlan, s: Settings) -> tuple[np.ndarray, ...]:
    """The obstacles as convex CCW polygons, after checking the plan against the settings (SettingsError)."""
    obstacles = tuple(convex_ccw(p, i) for i, p in enumerate(layout.obstacles))
    xmin, xmax, ymin, ymax = map(float, layout.bounds)
    if not (xmax > xmin and ymax > ymin):
        raise SettingsError(f"layout bounds must be (xmin, xmax, ymin, ymax) with xmax > xmin, ymax > ymin: "
                            f"{layout.bounds}")
    if len(layout.entrances) == 0 or len(layout.exits) == 0 or len(layout.goals) == 0:
        raise SettingsError("layout needs at least one entrance, one exit and one goal")
    if max(s.goals_per_person) > 1 and len(layout.goals) < 2:
        raise SettingsError(f"goals_per_person={s.goals_per_person} needs at least two goals in the layout")
    a, _ = sway_amplitude(s)
    if N_SWAY * a > 0.4 * s.clearance or 3 * N_SWAY * a > s.turn_radius:
        raise SettingsError(f"heading_noise_deg={s.heading_noise_deg} sways {N_SWAY * a:.2f} m off the route: "
                            f"too much for clearance {s.clearance} m / turn_radius {s.turn_radius} m")
    pts = special_points(layout)
    m = s.clearance
    ok = ((pts[:, 0] >= xmin + m - 1e-9) & (pts[:, 0] <= xmax - m + 1e-9)
          & (pts[:, 1] >= ymin + m - 1e-9) & (pts[:, 1] <= ymax - m + 1e-9))
    for p in obstacles:
        ok &= ~inside(pts, inflate(p, m), tol=1e-6)
    if not ok.all():
        bad = pts[~ok][0]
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


def _shortest_paths(layout: FloorPlan, obstacles: tuple[np.ndarray, ...], m: float) -> list[list[np.ndarray | None]]:
    """Vertices of the shortest path between every ordered pair of special points (visibility graph)."""
    xmin, xmax, ymin, ymax = map(float, layout.bounds)
    inflated = [inflate(p, m) for p in obstacles]
    corners = np.concatenate(inflated) if inflated else np.zeros((0, 2))
    ok = ((corners[:, 0] >= xmin + m - 1e-9) & (corners[:, 0] <= xmax - m + 1e-9)
          & (corners[:, 1] >= ymin + m - 1e-9) & (corners[:, 1] <= ymax - m + 1e-9))
    for q in inflated:
        ok &= ~inside(corners, q, tol=1e-6)
    special = special_points(layout)
    nodes = np.concatenate([special, corners[ok]])
    ii, jj = np.triu_indices(len(nodes), 1)
    visible = np.ones(len(ii), bool)
    for q in inflated:
        visible &= ~segments_hit(nodes[ii], nodes[jj], q, tol=1e-6)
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


# ----------------------------------------------------------------------------------------------------------------
# Building the network


def route_network(layout: FloorPlan, s: Settings) -> RouteNetwork:
    """Route network of a layout: leg cores and goal turns as piece tables.

    Cached explicitly: ``functools.lru_cache`` on (:class:`LayoutKey` of the layout, ``s``) (``s`` is a frozen,
    hashable :class:`Settings`); the cached network is shared, so do not write into its arrays.
    """
    return _route_network(LayoutKey.of(layout), s)


@functools.lru_cache(maxsize=16)
def _route_network(key: LayoutKey, s: Settings) -> RouteNetwork:
    layout = key.layout
    a, _ = sway_amplitude(s)
    obstacles = check_layout(layout, s)
    n_e, n_x, n_g = len(layout.entrances), len(layout.exits), len(layout.goals)
    n_s = n_e + n_x + n_g
    is_goal = np.arange(n_s) >= n_e + n_x
    r_safe, margin = 3.0 * N_SWAY * a, N_SWAY * a + _BODY
    legs = _legs(_shortest_paths(layout, obstacles, s.clearance), special_points(layout), is_goal)
    turn = np.abs(wrap_pi(legs.h_first[None, :, :] - legs.h_last[:, :, None]))  # [i, g, j]
    turn = np.where(np.isnan(turn) | ~is_goal[None, :, None], np.inf, turn)

    n_parts = n_s * n_s + n_s**3
    empty = np.zeros(0)
    probe = RouteNetwork(n_e, n_x, n_g, turn, np.zeros(n_parts), empty, empty, empty, empty, empty)
    needed = np.flatnonzero(part_rates(probe, s) > 0)  # the parts some route can use
    parts = {int(pid): _build_part(int(pid), legs, s.turn_radius, r_safe) for pid in needed}
    low = _lowest_clearance(parts, obstacles, tuple(map(float, layout.bounds)))
    for pid in [pid for pid, c in low.items() if c < margin - 1e-9]:
        parts[pid] = _build_part(pid, legs, s.turn_radius, r_safe, sharp_all=True)  # too close: turn on the spot
    return _assemble(parts, probe)


def _legs(paths: list[list[np.ndarray | None]], special: np.ndarray, is_goal: np.ndarray) -> _Legs:
    """Leg ends: direction, and the stretch a goal's turn takes over (at most ``_TRIM``, 45% of the segment)."""
    n_s = len(special)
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
    return _Legs(paths, special, h_first, h_last, trim0, trim1)


def _build_part(pid: int, legs: _Legs, r_max: float, r_safe: float,
                sharp_all: bool = False) -> tuple[list[np.ndarray], list[float]]:
    """Pieces and sharp corners (see :func:`_pieces`) of part ``pid``: a leg's core or the turn at a goal."""
    n_s = len(legs.special)
    if pid < n_s * n_s:  # core of leg i -> j
        i, j = divmod(pid, n_s)
        v = legs.paths[i][j]
        ell = np.hypot(*np.diff(v, axis=0).T)
        cut = v.copy()
        cut[0] += legs.trim0[i, j] * (v[1] - v[0]) / ell[0]
        cut[-1] -= legs.trim1[i, j] * (v[-1] - v[-2]) / ell[-1]
        return _pieces(cut, 0.45 * np.minimum(ell[:-1], ell[1:]), r_max, r_safe, sharp_all)
    i, rest = divmod(pid - n_s * n_s, n_s * n_s)  # turn at goal g between i -> g and g -> j
    g, j = divmod(rest, n_s)
    t_in, t_out = legs.trim1[i, g], legs.trim0[g, j]
    u1 = np.array([np.cos(legs.h_last[i, g]), np.sin(legs.h_last[i, g])])
    u2 = np.array([np.cos(legs.h_first[g, j]), np.sin(legs.h_first[g, j])])
    v = np.stack([legs.special[g] - t_in * u1, legs.special[g], legs.special[g] + t_out * u2])
    return _pieces(v, np.array([min(t_in, t_out)]), r_max, r_safe, sharp_all)


def _lowest_clearance(built: dict[int, tuple[list[np.ndarray], list[float]]], obstacles: tuple[np.ndarray, ...],
                      bounds: tuple[float, ...]) -> dict[int, float]:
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
    dist = distance_to_walls(np.stack([px, py], 1), obstacles, bounds)
    owner = np.repeat(np.repeat(np.arange(len(pids)), n_tab), n_pts)
    low = np.full(len(pids), np.inf)
    np.minimum.at(low, owner, dist)
    return dict(zip(pids, low, strict=True))


def _assemble(parts: dict[int, tuple[list[np.ndarray], list[float]]], net: RouteNetwork) -> RouteNetwork:
    """Lay the parts on one arclength axis (1 m apart): ``net`` with its length, piece and pin tables filled in."""
    n_parts = net.n_special**2 + net.n_special**3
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
    return net._replace(length=length, base=base, piece_start=np.array(starts), piece=np.array(rows), pin_at=pin_at,
                        pin_len=pin_len)


def centre_line(net: RouteNetwork, part: np.ndarray, s_local: np.ndarray) -> tuple[np.ndarray, ...]:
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


def allowed(net: RouteNetwork, prev: np.ndarray, cur: np.ndarray, cands: np.ndarray, max_turn: float) -> np.ndarray:
    """(N, C) candidates the next leg may go to from (prev -> cur): turns <= max_turn, else the gentlest ones."""
    t = net.turn[prev[:, None], cur[:, None], cands[None, :]]
    ok = t <= max_turn
    gentlest = np.isfinite(t) & (t <= np.min(t, axis=1, keepdims=True) + 1e-9)
    return np.where(ok.any(axis=1, keepdims=True), ok, gentlest)


def pick(mask: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Index of a uniformly chosen True entry per row of ``mask`` (N, C), using uniforms ``u`` (N,)."""
    k = np.minimum((u * mask.sum(axis=1)).astype(np.int64), mask.sum(axis=1) - 1)
    return np.argmax(np.cumsum(mask, axis=1) > k[:, None], axis=1)


def part_rates(net: RouteNetwork, s: Settings) -> np.ndarray:
    """Expected traversals of every part per person, exactly (dynamic programming over (previous, current))."""
    n_e, n_x, n_g, n_s = net.n_entrances, net.n_exits, net.n_goals, net.n_special
    goals, exits = n_e + n_x + np.arange(n_g), n_e + np.arange(n_x)
    max_turn = np.deg2rad(s.max_turn_deg)
    prev = np.repeat(np.arange(n_s), n_g)
    cur = np.tile(goals, n_s)  # all (prev, cur) states, flattened prev-major
    to_goal = allowed(net, prev, cur, goals, max_turn) & (goals[None, :] != cur[:, None])
    to_goal = to_goal / np.maximum(to_goal.sum(axis=1, keepdims=True), 1)
    to_exit = allowed(net, prev, cur, exits, max_turn)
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
