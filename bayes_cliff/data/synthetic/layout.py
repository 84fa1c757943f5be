"""The floor plan of the synthetic scene: :class:`FloorPlan`, the built-in mall, convex-polygon helpers, occupancy.

All lengths in m. Polygons are convex, counter-clockwise (CCW) after :func:`convex_ccw`, as (n, 2) float64 arrays.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from bayes_cliff.data.background import Background
from bayes_cliff.errors import SettingsError

__all__ = [
    "FloorPlan",
    "LayoutKey",
    "convex_ccw",
    "default_layout",
    "distance_to_walls",
    "inflate",
    "inside",
    "occupancy",
    "segments_hit",
    "special_points",
]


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


def special_points(layout: FloorPlan) -> np.ndarray:
    """Entrances, exits and goals, in this order, as one (E + X + G, 2) float64 array [m]."""
    return np.concatenate([np.asarray(layout.entrances, float).reshape(-1, 2),
                           np.asarray(layout.exits, float).reshape(-1, 2),
                           np.asarray(layout.goals, float).reshape(-1, 2)])


@dataclass(frozen=True)
class LayoutKey:
    """A :class:`FloorPlan` hashed and compared by its geometry: the key of the ``functools.lru_cache`` s below.

    digest: sha256 of the float64 bytes of bounds, obstacles, entrances, exits and goals, and the door width
    (the name is not part of it). layout: the plan itself (not compared), for the cached function to use.
    """

    digest: tuple[str, float]
    layout: FloorPlan = field(compare=False, repr=False)

    @classmethod
    def of(cls, layout: FloorPlan) -> LayoutKey:
        h = hashlib.sha256()
        h.update(np.asarray(layout.bounds, float).tobytes())
        for p in layout.obstacles:
            h.update(np.asarray(p, float).tobytes() + b"|")
        for arr in (layout.entrances, layout.exits, layout.goals):
            h.update(np.asarray(arr, float).tobytes() + b"#")
        return cls((h.hexdigest(), float(layout.door_width)), layout)


# ----------------------------------------------------------------------------------------------------------------
# Convex polygons


def convex_ccw(poly: np.ndarray, i: int) -> np.ndarray:
    """Obstacle ``i`` as a convex CCW (n, 2) float64 polygon (SettingsError if it is not convex)."""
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


def inflate(p: np.ndarray, m: float) -> np.ndarray:
    """Mitred outward offset of a convex CCW polygon by ``m`` (contains the round offset)."""
    n, _ = _edge_normals(p)
    n1 = np.roll(n, 1, 0)
    return p + m * (n1 + n) / (1.0 + np.einsum("ij,ij->i", n1, n))[:, None]


def inside(points: np.ndarray, poly: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Points (N, 2) strictly inside the convex CCW polygon shrunk by ``tol``."""
    n, c = _edge_normals(poly)
    return np.all(points[:, :1] * n[:, 0] + points[:, 1:] * n[:, 1] < c - tol, axis=1)


def segments_hit(a: np.ndarray, b: np.ndarray, poly: np.ndarray, tol: float = 1e-7) -> np.ndarray:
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


def distance_to_walls(points: np.ndarray, obstacles: tuple[np.ndarray, ...],
                      bounds: tuple[float, ...]) -> np.ndarray:
    """Distance [m] from points (N, 2) to the nearest obstacle edge or outer wall (negative inside obstacles)."""
    xmin, xmax, ymin, ymax = bounds
    out = np.min([points[:, 0] - xmin, xmax - points[:, 0], points[:, 1] - ymin, ymax - points[:, 1]], axis=0)
    for p in obstacles:
        a, ab = p, np.roll(p, -1, 0) - p
        rel = points[:, None, :] - a[None]
        t = np.clip((rel * ab[None]).sum(-1) / (ab * ab).sum(-1)[None], 0.0, 1.0)
        dist = np.hypot(*(rel - t[..., None] * ab[None]).transpose(2, 0, 1)).min(axis=1)
        out = np.minimum(out, np.where(inside(points, p), -dist, dist))
    return out


# ----------------------------------------------------------------------------------------------------------------
# Occupancy image


def occupancy(layout: FloorPlan | None = None, pixel: float = 0.1, wall: float = 0.3) -> Background:
    """Occupancy image of the floor plan: ``Background(image, extent)``.

    image: uint8 (rows, cols), 255 = free, 0 = wall or obstacle, ``pixel`` m per pixel; row 0 is the *highest* y,
    as in every :class:`~bayes_cliff.data.background.Background` (display with ``imshow(image, extent=extent,
    origin="upper")``). extent: (xmin, xmax, ymin, ymax) [m].
    Outer walls are ``wall`` m thick, with ``door_width`` openings at the doors. The raster is cached per
    (geometry, pixel, wall) in a ``functools.lru_cache``; every call returns a fresh, writable copy.
    """
    layout = default_layout() if layout is None else layout
    image, extent = _rasterise(LayoutKey.of(layout), float(pixel), float(wall))
    return Background(np.flipud(image).copy(), extent)  # rasterised bottom-up; images are stored top row first


@functools.lru_cache(maxsize=16)
def _rasterise(key: LayoutKey, pixel: float, wall: float) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Bottom-up (row 0 = lowest y) occupancy raster of ``key.layout``; read-only (it is shared by the cache)."""
    layout = key.layout
    xmin, xmax, ymin, ymax = map(float, layout.bounds)
    nx, ny = int(round((xmax - xmin) / pixel)), int(round((ymax - ymin) / pixel))
    px = xmin + (np.arange(nx) + 0.5) * (xmax - xmin) / nx
    py = ymin + (np.arange(ny) + 0.5) * (ymax - ymin) / ny
    gx, gy = np.meshgrid(px, py)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    occupied = np.zeros(len(pts), bool)
    for i, poly in enumerate(layout.obstacles):
        occupied |= inside(pts, convex_ccw(poly, i))
    side = np.stack([pts[:, 0] - xmin, xmax - pts[:, 0], pts[:, 1] - ymin, ymax - pts[:, 1]], axis=1)
    nearest = np.argmin(side, axis=1)
    wall_px = side[np.arange(len(pts)), nearest] < wall
    for door in np.concatenate([np.asarray(layout.entrances, float), np.asarray(layout.exits, float)]):
        dside = np.argmin([door[0] - xmin, xmax - door[0], door[1] - ymin, ymax - door[1]])
        along = np.abs(pts[:, 1] - door[1]) if dside < 2 else np.abs(pts[:, 0] - door[0])
        wall_px &= ~((nearest == dside) & (along < layout.door_width / 2))
    occupied |= wall_px
    image = np.where(occupied.reshape(ny, nx), 0, 255).astype(np.uint8)
    image.setflags(write=False)
    return image, (xmin, xmax, ymin, ymax)
