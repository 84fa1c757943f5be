"""Per-cell sufficient statistics that travel with a map, so that it can be updated online (:mod:`.update`).

A :class:`MapStats` holds, for every location of a map (same order) and every component slot, the E-step
statistics of all the data the map has seen, taken under the map's own parameters and centred on its means
(:class:`~bayes_cliff.maps.em.SuffStats`: ``n``, ``s1``, ``s2``), plus the per-cell effective counts (decayed by
the updates' forgetting factor) and the grid the cells live on. An :class:`OnlineMap` is a map with its
statistics; :func:`bayes_cliff.maps.io.write` stores both in a NetCDF file, :func:`bayes_cliff.maps.io.read_online`
reads them back.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.cliffmap import CliffMap

#: NetCDF variable names of the statistics (dims ``cell``, ``component``, ``var``, ``var2``)
STAT_VARS = ("stat_n", "stat_s1", "stat_s2", "stat_count", "stat_samples")


class MapStats(NamedTuple):
    """Sufficient statistics of a map's data, per location ``c`` and component slot ``k``.

    n (C, K) responsibilities; s1 (C, K, 2) Σ r d; s2 (C, K, 2, 2) Σ r d dᵀ with d = (θ̃ − μθ, ρ − μρ) about the
    map's means [rad, m/s]; count (C,) effective moving observations; samples (C,) effective samples within the
    radius, moving or not (motion ratio = count / samples); origin (2,) a grid point [m]; updates: how many
    online updates the map has had. Effective counts are decayed by each update's forgetting factor.
    """

    n: np.ndarray
    s1: np.ndarray
    s2: np.ndarray
    count: np.ndarray
    samples: np.ndarray
    origin: tuple[float, float] = (0.0, 0.0)
    updates: int = 0

    @property
    def n_cells(self) -> int:
        return int(self.n.shape[0])

    def take(self, index) -> MapStats:
        idx = np.asarray(index, np.int64).reshape(-1)
        return self._replace(n=self.n[idx], s1=self.s1[idx], s2=self.s2[idx], count=self.count[idx],
                             samples=self.samples[idx])

    def scaled(self, factor: float) -> MapStats:
        """Every statistic and effective count times ``factor`` (the forgetting factor of an update)."""
        f = np.float64(factor)
        return self._replace(n=self.n * f, s1=self.s1 * f, s2=self.s2 * f, count=self.count * f,
                             samples=self.samples * f)

    @staticmethod
    def concat(parts: list[MapStats]) -> MapStats:
        if not parts:
            raise SettingsError("MapStats.concat needs at least one part")
        cat = {f: np.concatenate([getattr(p, f) for p in parts]) for f in ("n", "s1", "s2", "count", "samples")}
        return parts[0]._replace(**cat)


class OnlineMap(NamedTuple):
    """A point map and the statistics an online update needs (``stats`` row ``c`` belongs to location ``c``)."""

    map: CliffMap
    stats: MapStats

    def check(self) -> OnlineMap:
        """SettingsError if the statistics do not fit the map (cells, components)."""
        c, k = self.map.n_locations, self.map.n_components
        if self.map.is_posterior:
            raise SettingsError("online updates need a point map (EM), not a posterior map")
        if self.stats.n.shape != (c, k) or self.stats.count.shape != (c,):
            raise SettingsError(f"map statistics are for {self.stats.n.shape} (cells, components) but the map has "
                                f"({c}, {k})")
        return self


def to_variables(stats: MapStats) -> tuple[dict, dict]:
    """(data variables, attributes) of the statistics for an ``xarray.Dataset`` with dims cell, component, var."""
    comp = ("cell", "component")
    data = {
        "stat_n": (comp, np.asarray(stats.n, np.float64)),
        "stat_s1": ((*comp, "var"), np.asarray(stats.s1, np.float64)),
        "stat_s2": ((*comp, "var", "var2"), np.asarray(stats.s2, np.float64)),
        "stat_count": (("cell",), np.asarray(stats.count, np.float64)),
        "stat_samples": (("cell",), np.asarray(stats.samples, np.float64)),
    }
    attrs = {"origin_x": float(stats.origin[0]), "origin_y": float(stats.origin[1]), "updates": int(stats.updates)}
    return data, attrs


def from_dataset(ds) -> MapStats | None:
    """The statistics stored in a map Dataset, or None if it has none."""
    if not all(v in ds.variables for v in STAT_VARS):
        return None
    g = lambda v: np.asarray(ds[v].values, np.float64)  # noqa: E731
    return MapStats(n=g("stat_n"), s1=g("stat_s1"), s2=g("stat_s2"), count=g("stat_count"),
                    samples=g("stat_samples"),
                    origin=(float(ds.attrs.get("origin_x", 0.0)), float(ds.attrs.get("origin_y", 0.0))),
                    updates=int(ds.attrs.get("updates", 0)))
