"""The route network: the refused layouts, the explicit cache, and route choice against its exact rates."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from bayes_cliff.data import synthetic as sy
from bayes_cliff.data.synthetic import layout, routes
from bayes_cliff.data.synthetic.simulate import choose_routes, draws
from bayes_cliff.errors import SettingsError


def test_route_choice_matches_the_truths_traffic_model():
    """The truth weights traffic by exact expected traversals of each route part; the sampler must agree."""
    settings = sy.Settings()
    net = routes.route_network(sy.default_layout(), settings)
    n = 20_000
    chain, _ = choose_routes(net, draws(n, jax.random.key(11), settings), settings)
    parts = np.concatenate([net.core(chain[:, :-1], chain[:, 1:]).ravel(),
                            net.joint(chain[:, :-2], chain[:, 1:-1], chain[:, 2:]).ravel()])
    parts = parts[net.length[parts] > 0]
    empirical = np.bincount(parts, minlength=len(net.length)) / n
    rates = routes.part_rates(net, settings)
    assert np.array_equal(empirical > 0, rates > 0)
    used = rates > 0
    z = (empirical[used] - rates[used]) / np.sqrt(rates[used] / n)
    assert np.mean(z**2) < 1.5 and np.abs(z).max() < 5


def test_centre_lines_are_continuous_and_keep_clear(hall):
    s = sy.Settings()
    net = routes.route_network(hall, s)
    used = np.flatnonzero((routes.part_rates(net, s) > 0) & (net.length > 0))
    part = np.repeat(used, 200)
    sl = np.tile(np.linspace(0.0, 1.0, 200), len(used)) * net.length[part]
    x, y, h, _, w, _ = routes.centre_line(net, part, sl)
    step = np.hypot(np.diff(x), np.diff(y))[np.diff(part) == 0]
    assert step.max() < 1.01 * (net.length[used] / 199).max()  # no jump along a part
    assert np.isfinite(h).all() and ((w >= 0) & (w <= 1)).all()
    obstacles = tuple(layout.convex_ccw(p, i) for i, p in enumerate(hall.obstacles))
    clear = layout.distance_to_walls(np.stack([x, y], 1), obstacles, hall.bounds)
    assert clear.min() > s.clearance * 0.9


def test_route_network_is_cached_per_geometry_and_settings(hall):
    s = sy.Settings()
    a = routes.route_network(hall, s)
    info = routes._route_network.cache_info()
    b = routes.route_network(hall._replace(name="same hall", goals=hall.goals.copy()), s)
    assert b is a and routes._route_network.cache_info().hits == info.hits + 1
    c = routes.route_network(hall, sy.Settings(max_turn_deg=90.0))
    assert c is not a and routes._route_network.cache_info().misses == info.misses + 1


def test_bad_layouts_are_refused(hall):
    with pytest.raises(SettingsError, match="closer than clearance"):
        sy.simulate(5, jax.random.key(0), layout=hall._replace(goals=np.array([[12.0, 6.0], [6.0, 10.0]])))
    with pytest.raises(SettingsError, match="convex"):
        sy.simulate(5, jax.random.key(0), layout=hall._replace(
            obstacles=(np.array([[10.0, 4.0], [14.0, 4.0], [12.0, 5.0], [14.0, 8.0], [10.0, 8.0]]),)))
    with pytest.raises(SettingsError, match="at least two goals"):
        routes.check_layout(hall._replace(goals=hall.goals[:1]), sy.Settings())
    with pytest.raises(SettingsError, match="sways"):
        routes.check_layout(hall, sy.Settings(heading_noise_deg=20.0))
