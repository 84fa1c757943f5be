"""Per-cell sufficient statistics that travel with a map, so that it can be updated online (:mod:`.update`).

A :class:`MapStats` holds, for every location of a map (same order) and every component slot, the E-step
statistics of all the data the map has seen, taken under the map's own parameters and centred on its means
(:class:`~bayes_cliff.maps.em.SuffStats`: ``n``, ``s1``, ``s2``), plus the per-cell effective counts (decayed by
the updates' forgetting factor) and the grid the cells live on. An :class:`OnlineMap` is a map with its
statistics; :func:`bayes_cliff.maps.io.write` stores both in a NetCDF file, :func:`bayes_cliff.maps.io.read_online`
reads them back.

Cells seen little (at most ``[fit] keep_samples`` moving samples) also keep those samples themselves
(``kept`` (C, W, 2) [rad, m/s], padded; ``n_kept`` (C,), −1 for a cell that keeps none): an update fits such a
cell on its kept and new samples together (stepwise EM and births with no old statistics) instead of on its
statistics, so all of its data choose its components again. The update's ``kept_decay`` (default 1: none)
thins them (each kept sample survives an update with that probability); a kept cell's effective count is its
number of kept samples.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bayes_cliff.errors import SettingsError
from bayes_cliff.maps.cells import _ranges
from bayes_cliff.maps.cliffmap import CliffMap

#: NetCDF variable names of the statistics (dims ``cell``, ``component``, ``var``, ``var2``)
STAT_VARS = ("stat_n", "stat_s1", "stat_s2", "stat_count", "stat_samples")
#: NetCDF variables of the kept samples: per cell the count (−1: none kept), and the samples, flat (dim ``kept``)
KEPT_VARS = ("kept_count", "kept_values")


class MapStats(NamedTuple):
    """Sufficient statistics of a map's data, per location ``c`` and component slot ``k``.

    n (C, K) responsibilities; s1 (C, K, 2) Σ r d; s2 (C, K, 2, 2) Σ r d dᵀ with d = (θ̃ − μθ, ρ − μρ) about the
    map's means [rad, m/s]; count (C,) effective moving observations; samples (C,) effective samples within the
    radius, moving or not (motion ratio = count / samples); origin (2,) a grid point [m]; updates: how many
    online updates the map has had. Effective counts are decayed by each update's forgetting factor. ``kept``
    (C, W, 2) float32 and ``n_kept`` (C,) int64: the moving samples of the cells that keep them (module
    docstring; ``n_kept`` −1: statistics only; both None: no cell keeps any).
    """

    n: np.ndarray
    s1: np.ndarray
    s2: np.ndarray
    count: np.ndarray
    samples: np.ndarray
    origin: tuple[float, float] = (0.0, 0.0)
    updates: int = 0
    kept: np.ndarray | None = None
    n_kept: np.ndarray | None = None

    @property
    def n_cells(self) -> int:
        return int(self.n.shape[0])

    @property
    def keeps(self) -> np.ndarray:
        """(C,) bool: the cells that keep their samples (an update fits them on all their samples)."""
        return np.zeros(self.n_cells, bool) if self.n_kept is None else np.asarray(self.n_kept) >= 0

    def with_kept(self) -> MapStats:
        """The same statistics with ``kept``/``n_kept`` arrays (none kept where they were None)."""
        if self.n_kept is not None:
            return self
        return self._replace(kept=np.zeros((self.n_cells, 0, 2), np.float32), n_kept=np.full(self.n_cells, -1))

    def kept_values(self, index) -> tuple[np.ndarray, np.ndarray]:
        """The kept samples of the cells at ``index``, flat ((M, 2) float32) with their counts ((len(index),))."""
        idx = np.asarray(index, np.int64).reshape(-1)
        st = self.with_kept()
        counts = np.maximum(np.asarray(st.n_kept)[idx], 0)
        kept = np.asarray(st.kept, np.float32)
        return kept.reshape(-1, 2)[_ranges(idx * kept.shape[1], counts)], counts

    def put_kept(self, index, values, counts) -> MapStats:
        """These statistics with cells ``index`` keeping ``values`` (flat, cell by cell, ``counts`` each; a count of
        −1: that cell keeps none)."""
        idx = np.asarray(index, np.int64).reshape(-1)
        counts = np.asarray(counts, np.int64).reshape(-1)
        st = self.with_kept()
        width = max(st.kept.shape[1], int(counts.max(initial=0)))
        kept = np.zeros((self.n_cells, width, 2), np.float32)
        kept[:, : st.kept.shape[1]] = st.kept
        kept[idx] = 0.0
        n_kept = np.asarray(st.n_kept, np.int64).copy()
        n_kept[idx] = counts
        kept.reshape(-1, 2)[_ranges(idx * width, np.maximum(counts, 0))] = np.asarray(values, np.float32).reshape(-1, 2)
        return st._replace(kept=_trim(kept, n_kept), n_kept=n_kept)

    def take(self, index) -> MapStats:
        idx = np.asarray(index, np.int64).reshape(-1)
        out = self._replace(n=self.n[idx], s1=self.s1[idx], s2=self.s2[idx], count=self.count[idx],
                            samples=self.samples[idx])
        if self.n_kept is None:
            return out
        n_kept = np.asarray(self.n_kept)[idx]
        return out._replace(kept=_trim(np.asarray(self.kept)[idx], n_kept), n_kept=n_kept)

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
        if all(p.n_kept is None for p in parts):
            return parts[0]._replace(**cat)
        parts = [p.with_kept() for p in parts]
        width = max(p.kept.shape[1] for p in parts)
        kept = np.concatenate([np.pad(np.asarray(p.kept, np.float32), ((0, 0), (0, width - p.kept.shape[1]), (0, 0)))
                               for p in parts])
        return parts[0]._replace(**cat, kept=kept, n_kept=np.concatenate([np.asarray(p.n_kept, np.int64)
                                                                          for p in parts]))


def _trim(kept: np.ndarray, n_kept: np.ndarray) -> np.ndarray:
    """``kept`` cut to the widest cell's count."""
    return kept[:, : max(int(np.max(n_kept, initial=0)), 0)]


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
        if self.stats.n_kept is not None and (np.shape(self.stats.n_kept) != (c,) or np.shape(self.stats.kept)[:1]
                                              != (c,) or np.max(self.stats.n_kept, initial=0)
                                              > np.shape(self.stats.kept)[1]):
            raise SettingsError(f"the kept samples are for {np.shape(self.stats.n_kept)} cells with room for "
                                f"{np.shape(self.stats.kept)[1:2]} samples, not for the map's {c} cells")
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
    if stats.n_kept is not None:
        values, counts = stats.kept_values(np.arange(stats.n_cells))
        data["kept_count"] = (("cell",), np.asarray(stats.n_kept, np.int64))
        data["kept_values"] = (("kept", "var"), values)
    attrs = {"origin_x": float(stats.origin[0]), "origin_y": float(stats.origin[1]), "updates": int(stats.updates)}
    return data, attrs


def from_dataset(ds) -> MapStats | None:
    """The statistics stored in a map Dataset, or None if it has none."""
    if not all(v in ds.variables for v in STAT_VARS):
        return None
    g = lambda v: np.asarray(ds[v].values, np.float64)  # noqa: E731
    stats = MapStats(n=g("stat_n"), s1=g("stat_s1"), s2=g("stat_s2"), count=g("stat_count"),
                     samples=g("stat_samples"),
                     origin=(float(ds.attrs.get("origin_x", 0.0)), float(ds.attrs.get("origin_y", 0.0))),
                     updates=int(ds.attrs.get("updates", 0)))
    if not all(v in ds.variables for v in KEPT_VARS):  # a map file from before the kept samples: statistics only
        return stats
    counts = np.asarray(ds["kept_count"].values, np.int64)
    values = np.asarray(ds["kept_values"].values, np.float32).reshape(-1, 2)
    if counts.shape != (stats.n_cells,) or np.maximum(counts, 0).sum() != len(values):
        raise SettingsError(f"kept_count says {np.maximum(counts, 0).sum()} kept samples for {counts.shape} cells, "
                            f"kept_values holds {len(values)}")
    return stats.put_kept(np.arange(stats.n_cells), values, counts)
