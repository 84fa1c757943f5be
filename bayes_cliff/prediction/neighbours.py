"""Neighbour lookup for rollouts: map locations within a radius of many query points, without a dense matrix.

The map locations are binned into a uniform grid of square cells of side ``cell`` ≥ the query radius. Every
location within ``cell`` of a point lies in the point's bin or one of its 8 neighbours, so each bin stores the
padded, sorted list of the locations in its 3×3 block (built once on the host), less those farther than the
radius from every point of the bin (about a third fewer candidates on a lattice map). A query is one gather of that
list (``M`` candidates, the largest block count) and ``M`` distances: memory and work are O(queries × M),
independent of the number of locations. Padding slots hold the sentinel index ``L`` (one past the last
location); points outside the grid get only sentinels.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

#: the grid never has more bins than this (the cell grows instead)
MAX_BINS = 4_000_000


def bucket(n: int, minimum: int = 1) -> int:
    """``n`` rounded up to a power of two (at least ``minimum``): padded shapes that recur, so compilations do."""
    return max(int(minimum), 1 << max(int(n) - 1, 0).bit_length())


@dataclasses.dataclass(frozen=True)
class GridIndex:
    """Uniform-grid index of ``n_locations`` points.

    Every field is an array (none is static), so indices padded to the same table shape share compilations.

    Attributes:
        neighbours: (B, M) int32, per bin the sorted indices of the locations in its 3×3 block of bins, padded
            with ``n_locations``; bin (i, j) is row ``i * ny + j`` (rows past nx · ny are padding).
        origin: (2,) float32 [m], lower-left corner of bin (0, 0).
        cell: () float32, bin side [m], ≥ the radius the index was built for.
        shape: (2,) int32, (nx, ny) bins along x and y.
        n_locations: () int32, L, also the sentinel index.
    """

    neighbours: jax.Array
    origin: jax.Array
    cell: jax.Array
    shape: jax.Array
    n_locations: jax.Array

    @property
    def max_candidates(self) -> int:
        """M, candidates examined per query."""
        return int(self.neighbours.shape[1])

    @classmethod
    def build(cls, centres, radius: float, *, pad: bool = False) -> GridIndex:
        """Index the (L, 2) ``centres`` [m] for queries within ``radius`` [m] (> 0).

        ``pad``: round the table's rows up to a power of two (at least 1024) and its columns up to a multiple of
        4 (at least 8), so that maps of similar size give the same shapes (one compilation for a sweep over maps).
        """
        centres = np.asarray(centres, np.float64).reshape(-1, 2)
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"GridIndex radius must be a positive number of metres, got {radius}")
        n = len(centres)
        # a hair above the radius so that float rounding at bin edges cannot lose a neighbour
        cell = float(radius) * (1.0 + 1e-6) + 1e-9
        if n == 0:
            table, origin, nx, ny = np.zeros((1, 1), np.int32), np.zeros(2), 1, 1
        else:
            lo, hi = centres.min(0), centres.max(0)
            span = np.maximum(hi - lo, 0.0)
            while np.prod(np.floor(span / cell) + 3) > MAX_BINS:
                cell *= 2.0
            origin = lo - cell
            nx, ny = (np.floor((hi - origin) / cell).astype(np.int64) + 2).tolist()
            bins = np.floor((centres - origin) / cell).astype(np.int64)
            # every location goes into the lists of the 9 bins around its own
            off = np.array([(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)])
            bi = (bins[:, None, 0] + off[None, :, 0]).reshape(-1)
            bj = (bins[:, None, 1] + off[None, :, 1]).reshape(-1)
            loc = np.repeat(np.arange(n), len(off))
            ok = (bi >= 0) & (bi < nx) & (bj >= 0) & (bj < ny)
            # ... unless it is farther than the radius from every point of that bin (it can never be a neighbour)
            lo = origin + np.stack([bi, bj], 1) * cell
            gap = np.maximum(0.0, np.maximum(lo - centres[loc], centres[loc] - (lo + cell)))
            ok &= (gap**2).sum(1) < radius * radius * (1.0 + 1e-6)
            b, loc = bi[ok] * ny + bj[ok], loc[ok]
            order = np.lexsort((loc, b))
            b, loc = b[order], loc[order]
            counts = np.bincount(b, minlength=nx * ny)
            start = np.r_[0, np.cumsum(counts)[:-1]]
            table = np.full((nx * ny, int(counts.max())), n, np.int32)
            table[b, np.arange(len(b)) - start[b]] = loc
        if pad:
            rows, cols = bucket(table.shape[0], 1024), max(8, -(-table.shape[1] // 4) * 4)
            table = np.pad(table, ((0, rows - table.shape[0]), (0, cols - table.shape[1])), constant_values=n)
        return cls(jnp.asarray(table, jnp.int32), jnp.asarray(origin, jnp.float32), jnp.float32(cell),
                   jnp.asarray([nx, ny], jnp.int32), jnp.int32(n))

    def candidates(self, xy: jax.Array) -> jax.Array:
        """(..., M) int32 candidate location indices for points ``xy`` (..., 2) [m]; sentinel ``L`` pads."""
        ij = jnp.floor((xy - self.origin) / self.cell).astype(jnp.int32)
        nx, ny = self.shape[0], self.shape[1]
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)
        b = jnp.clip(ij[..., 0], 0, nx - 1) * ny + jnp.clip(ij[..., 1], 0, ny - 1)
        cand = self.neighbours[b]
        return jnp.where(inside[..., None], cand, self.n_locations)

    def query(self, centres: jax.Array, xy: jax.Array, radius_sq):
        """Candidates of ``xy`` (..., 2) and which are neighbours: squared distance < ``radius_sq`` [m²].

        ``centres`` (≥ L, 2) [m] are the indexed locations (rows from L on are ignored padding; there must be at
        least one row). Returns ``(cand (..., M) int32, valid (..., M) bool, d2 (..., M) [m²])``;
        ``radius_sq`` must not exceed ``cell²``.
        """
        # optimization barriers keep XLA from copying the gathers into every consumer's fusion (3-4x slower on CPU)
        cand = jax.lax.optimization_barrier(self.candidates(xy))
        safe = jnp.minimum(cand, centres.shape[0] - 1)
        # two 1-D gathers: on CPU, XLA is ~15x faster at these than at one gather of (x, y) rows
        cx, cy = centres[:, 0], centres[:, 1]
        d2 = (cx[safe] - xy[..., None, 0]) ** 2 + (cy[safe] - xy[..., None, 1]) ** 2
        valid = (cand < self.n_locations) & (d2 < radius_sq)
        return jax.lax.optimization_barrier((cand, valid, d2))


jax.tree_util.register_dataclass(
    GridIndex, data_fields=["neighbours", "origin", "cell", "shape", "n_locations"], meta_fields=[]
)
