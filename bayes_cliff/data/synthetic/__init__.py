"""The built-in synthetic scene: people walking in a mall-like floor plan, with its exact velocity field.

``simulate(n_people, key)`` walks people from an entrance through a few intermediate goals (shop fronts) to an
exit, around convex obstacles (shops, a kiosk, pillars), at realistic speeds with a smooth heading perturbation.
It returns the tracks as :class:`~bayes_cliff.data.trajectories.Trajectories`, an occupancy image of the floor plan
and the *ground-truth* CLiFF table: per grid cell, the semi-wrapped Gaussian mixture over (heading, speed) that
the route model implies, derived analytically from the routes (never fitted to the simulated samples), so fitted
maps can be scored against it.

Modules (each imports only those above it):

* :mod:`.settings`: :class:`Settings` (the simulator's parameters) and their validation;
* :mod:`.layout`: :class:`FloorPlan`, :func:`default_layout`, convex-polygon helpers, :func:`occupancy`;
* :mod:`.routes`: the visibility-graph route network (shortest paths, rounded corners) and route-choice rates;
* :mod:`.truth`: :func:`ground_truth`, the analytic per-cell mixture table (:data:`TRUTH_COLUMNS`);
* :mod:`.simulate`: random draws, route choice per person, the closed-form motion: :func:`simulate`, :class:`Scene`.

Caching (no hidden state): what depends only on the floor plan and the settings (the route network, the truth
table, the occupancy raster) is cached by ``functools.lru_cache`` (16 entries each) on a hashable key, a
:class:`~.layout.LayoutKey` (sha256 of the plan's geometry) plus the frozen :class:`Settings` (or pixel and wall
width); the public functions return copies, and ``routes._route_network``, ``truth._truth_table`` and
``layout._rasterise`` expose ``cache_info()``/``cache_clear()``.
"""

from __future__ import annotations

from bayes_cliff.data.synthetic.layout import FloorPlan, default_layout, occupancy
from bayes_cliff.data.synthetic.settings import Settings
from bayes_cliff.data.synthetic.simulate import Scene, simulate
from bayes_cliff.data.synthetic.truth import TRUTH_COLUMNS, ground_truth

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
