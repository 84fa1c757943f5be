"""The exact velocity field of the synthetic scene's route model, as a per-cell semi-wrapped Gaussian mixture table.

Derived analytically from the routes (never fitted to simulated samples), so fitted maps can be scored against it.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from bayes_cliff.angles import TWO_PI, wrap_positive
from bayes_cliff.data.synthetic.layout import FloorPlan, LayoutKey, default_layout
from bayes_cliff.data.synthetic.routes import RouteNetwork, centre_line, part_rates, route_network
from bayes_cliff.data.synthetic.settings import N_SWAY, Settings, resolve_settings, sway_amplitude

__all__ = ["TRUTH_COLUMNS", "ground_truth"]

TRUTH_COLUMNS = ["x", "y", "theta", "rho", "c_tt", "c_tr", "c_rt", "c_rr", "weight", "motion_ratio",
                 "observation_ratio"]
_N_BINS = 72  # 5-degree heading bins
_MAX_RUN_BINS = 9  # 45 degrees: the widest run of bins that one component covers


class _Samples(NamedTuple):
    """Centre-line points of the used route parts, 0.1 m apart (all arrays of one length)."""

    part: np.ndarray  # the part each point lies on
    ds: np.ndarray  # its share of the part's length [m]
    x: np.ndarray  # [m]
    y: np.ndarray  # [m]
    h: np.ndarray  # heading [rad]
    w: np.ndarray  # sway pin factor (0 at a sharp corner, 1 away from it)
    noise: np.ndarray  # variance of the heading deviation [rad^2]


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

    Cached explicitly: ``functools.lru_cache`` on (:class:`~.layout.LayoutKey`, settings); every call returns a
    fresh copy of the table.
    """
    layout = default_layout() if layout is None else layout
    s = resolve_settings(settings, overrides)
    return _truth_table(LayoutKey.of(layout), s).copy()


@functools.lru_cache(maxsize=16)
def _truth_table(key: LayoutKey, s: Settings) -> pd.DataFrame:
    net = route_network(key.layout, s)
    a, sigma_s = sway_amplitude(s)
    rates = part_rates(net, s)
    samples = _centre_samples(net, rates, a, sigma_s)
    res = s.resolution
    radius = res if s.radius is None else s.radius
    acc, (i0, j0, n_j) = _bin_masses(samples, rates, a, tuple(map(float, key.layout.bounds)), res, radius)
    total = acc[0].sum(axis=1)
    rho_mean, rho_var = _speed_moments(s, sigma_s)
    rows = []
    busiest = total.max()
    width = TWO_PI / _N_BINS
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
    return df[TRUTH_COLUMNS].astype(np.float64)


def _centre_samples(net: RouteNetwork, rates: np.ndarray, a: float, sigma_s: float) -> _Samples:
    """Points 0.1 m apart along every part some route uses, with the heading noise variance at each."""
    sigma_d2 = N_SWAY * a * a / 2.0  # variance of the sway [m^2]
    used = np.flatnonzero((rates > 0) & (net.length > 0))
    step = 0.1
    n_pts = np.ceil(net.length[used] / step).astype(np.int64)
    part = np.repeat(used, n_pts)
    idx = np.arange(n_pts.sum()) - np.repeat(np.cumsum(n_pts) - n_pts, n_pts)
    ds = np.repeat(net.length[used] / n_pts, n_pts)
    sl = (idx + 0.5) * ds
    x, y, h, _, w, dw = centre_line(net, part, sl)
    noise = w**2 * sigma_s**2 + dw**2 * sigma_d2
    noise = noise - 2.0 * noise**2  # E[atan(X)^2] for X ~ N(0, v), to second order
    return _Samples(part, ds, x, y, h, w, noise)


def _bin_masses(p: _Samples, rates: np.ndarray, a: float, bounds: tuple[float, ...], res: float,
                radius: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Per (grid point, heading bin) sums of mass, mass*delta, mass*delta^2, mass*noise (delta: offset from the
    bin centre [rad]) over the sway quadrature, each point gathered by every grid point within ``radius``.

    Returns the sums (4, n_i * n_j, _N_BINS) and the grid's (i0, j0, n_j): flat index (i - i0) * n_j + (j - j0).
    """
    xmin, xmax, ymin, ymax = bounds
    m = int(np.floor(radius / res + 0.5))
    i0, j0 = int(np.floor(xmin / res)) - m - 1, int(np.floor(ymin / res)) - m - 1
    n_i, n_j = int(np.ceil(xmax / res)) + m + 2 - i0, int(np.ceil(ymax / res)) + m + 2 - j0
    offs = np.arange(-m, m + 1)
    di, dj = (o.ravel() for o in np.meshgrid(offs, offs, indexing="ij"))
    near = (np.maximum(np.abs(di) - 0.5, 0) ** 2 + np.maximum(np.abs(dj) - 0.5, 0) ** 2) * res**2 <= radius**2
    width = TWO_PI / _N_BINS
    hb = wrap_positive(p.h)
    b = np.minimum((hb // width).astype(np.int64), _N_BINS - 1)
    delta = hb - (b + 0.5) * width
    cells, masses, which = [], [], []
    for zk, wk in zip(*_sway_nodes(a), strict=True):
        d = p.w * zk
        px, py = p.x - d * np.sin(p.h), p.y + d * np.cos(p.h)
        bi, bj = np.floor(px / res + 0.5).astype(np.int64), np.floor(py / res + 0.5).astype(np.int64)
        for oi, oj in zip(di[near], dj[near], strict=True):  # every grid point within `radius` gathers the point
            ci, cj = bi + oi, bj + oj
            inside = np.flatnonzero((px - ci * res) ** 2 + (py - cj * res) ** 2 <= radius**2 * (1 + 1e-9))
            cells.append((((ci - i0) * n_j + (cj - j0)) * _N_BINS + b)[inside])
            masses.append(rates[p.part[inside]] * p.ds[inside] * wk)
            which.append(inside)
    cell, mass, pt = np.concatenate(cells), np.concatenate(masses), np.concatenate(which)
    acc = np.stack([np.bincount(cell, weights=val, minlength=n_i * n_j * _N_BINS)
                    for val in (mass, mass * delta[pt], mass * delta[pt] ** 2, mass * p.noise[pt])])
    return acc.reshape(4, n_i * n_j, _N_BINS), (i0, j0, n_j)


def _sway_nodes(a: float, n: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature of the sway d = a * sum of 4 sines of uniform phases: ``n`` equal-width bins of its exact law.

    Returns nodes [m] (each bin's conditional mean) and their probabilities.
    """
    fine = 400
    one = np.histogram(np.sin(np.linspace(0.0, TWO_PI, 20_000, endpoint=False)), bins=fine, range=(-1, 1))[0]
    pmf = one / one.sum()
    for _ in range(N_SWAY - 1):
        pmf = np.convolve(pmf, one / one.sum())
    value = np.linspace(-N_SWAY, N_SWAY, len(pmf))  # bin centres of the sum, in units of a
    group = np.minimum(((value + N_SWAY) / (2 * N_SWAY) * n).astype(np.int64), n - 1)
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


def _cell_components(acc: np.ndarray, width: float, obs_ratio: float) -> list[dict[str, float]]:
    """Components of one cell from its per-bin sums (mass, mass*delta, mass*delta^2, mass*noise var)."""
    mass = acc[0]
    comps = []
    for ch in _chunks(mass > mass.sum() * 1e-4):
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


def _chunks(occupied: np.ndarray) -> list[np.ndarray]:
    """Runs of consecutive occupied heading bins (circularly), each cut into chunks of <= ``_MAX_RUN_BINS``."""
    n_bins = len(occupied)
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
    chunks = []
    for run in runs:
        n_chunks = int(np.ceil(len(run) / _MAX_RUN_BINS))
        chunks.extend(np.array_split(run, n_chunks))
    return chunks
