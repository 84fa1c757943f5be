"""Predicted trajectories: an xarray Dataset over (person, sample, step), stored as Parquet.

Step 0 is the start state (the first point after the observation window); step k is k·Δt later.
``alive`` is False from the step a rollout ended (left the map) onwards; x, y there repeat the last
alive position so that no NaN is ever stored.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from bayes_cliff.atomic import atomic_path
from bayes_cliff.errors import InputError

#: columns of the Parquet file, in order
COLUMNS = ("method", "person", "sample", "step", "t", "x", "y", "alive")


@dataclass(frozen=True)
class Predictions:
    """Predicted positions of people, ``S`` samples each, over ``T`` steps.

    ``ds`` variables: ``x``, ``y`` [m] (person, sample, step) float32; ``alive`` (person, sample, step)
    bool; ``t`` [s, dataset clock] (person, step) float64. Coordinates ``person`` (int64 ids), ``sample``,
    ``step``. ``ds.attrs`` holds the settings (dt, horizon, mode, ...).
    """

    ds: object  # xarray.Dataset
    method: str

    @classmethod
    def from_arrays(cls, person_ids, t, x, y, alive, method: str, attrs: dict | None = None) -> Predictions:
        """Wrap arrays shaped (P,), (P, T), (P, S, T), (P, S, T), (P, S, T)."""
        import xarray as xr

        x = np.asarray(x, np.float32)
        p, s, n = x.shape
        ds = xr.Dataset(
            {
                "x": (("person", "sample", "step"), x),
                "y": (("person", "sample", "step"), np.asarray(y, np.float32)),
                "alive": (("person", "sample", "step"), np.asarray(alive, bool)),
                "t": (("person", "step"), np.asarray(t, np.float64)),
            },
            coords={"person": np.asarray(person_ids, np.int64), "sample": np.arange(s), "step": np.arange(n)},
            attrs={"method": method, **(attrs or {})},
        )
        return cls(ds=ds, method=method)

    @property
    def n_people(self) -> int:
        return int(self.ds.sizes["person"])

    @property
    def n_samples(self) -> int:
        return int(self.ds.sizes["sample"])

    @property
    def n_steps(self) -> int:
        return int(self.ds.sizes["step"])

    def to_frame(self) -> pd.DataFrame:
        """Long table: one row per (person, sample, step), columns :data:`COLUMNS`."""
        ds = self.ds
        p, s, n = ds["x"].shape
        person = np.repeat(ds["person"].values, s * n)
        t = np.broadcast_to(ds["t"].values[:, None, :], (p, s, n)).reshape(-1)
        return pd.DataFrame(
            {
                "method": pd.Series([self.method] * (p * s * n), dtype="string"),
                "person": person,
                "sample": np.tile(np.repeat(np.arange(s), n), p),
                "step": np.tile(np.arange(n), p * s),
                "t": t,
                "x": ds["x"].values.reshape(-1),
                "y": ds["y"].values.reshape(-1),
                "alive": ds["alive"].values.reshape(-1),
            },
            columns=list(COLUMNS),
        )

    def to_parquet(self, path: str | Path) -> None:
        """Write the long table to Parquet (atomically); settings go into the file's metadata."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(self.to_frame(), preserve_index=False)
        meta = dict(table.schema.metadata or {})
        meta[b"bayes_cliff"] = json.dumps(_jsonable(self.ds.attrs)).encode()
        table = table.replace_schema_metadata(meta)
        with atomic_path(path) as tmp:
            pq.write_table(table, tmp)

    @classmethod
    def read_parquet(cls, path: str | Path) -> Predictions:
        """Read a file written by :meth:`to_parquet` (one method per file)."""
        import pyarrow.parquet as pq

        path = Path(path)
        if not path.is_file():
            raise InputError(str(path), "predictions file not found")
        try:
            table = pq.read_table(path)
        except Exception as err:  # pyarrow raises several types for a non-Parquet file
            raise InputError(str(path), f"not a Parquet predictions file ({type(err).__name__})") from None
        missing = [c for c in COLUMNS if c not in table.column_names]
        if missing:
            raise InputError(str(path), f"predictions file lacks column(s) {', '.join(missing)}")
        attrs = json.loads((table.schema.metadata or {}).get(b"bayes_cliff", b"{}"))
        df = table.to_pandas()
        methods = df["method"].unique()
        if len(methods) != 1:
            raise InputError(str(path), f"expected one method per file, found {list(methods)}")
        for c in ("t", "x", "y"):
            try:
                v = df[c].to_numpy(np.float64)
            except (TypeError, ValueError):
                raise InputError(str(path), f"column {c} is not numeric ({df[c].dtype})", column=c) from None
            bad = ~np.isfinite(v)
            if bad.any():  # row: 1-based row of the stored table
                i = int(np.argmax(bad))
                raise InputError(str(path), f"{c} is {v[i]}: predicted times and positions must be finite "
                                 f"({int(bad.sum())} such rows)", row=i + 1, column=c)
        if df["alive"].dtype != bool:
            raise InputError(str(path), f"column alive must be boolean, not {df['alive'].dtype}", column="alive")
        df = df.sort_values(["person", "sample", "step"], kind="stable")
        people = df["person"].unique()
        p, s, n = len(people), int(df["sample"].max()) + 1, int(df["step"].max()) + 1
        if len(df) != p * s * n:
            raise InputError(str(path), f"{len(df)} rows do not form a full person × sample × step grid")
        shape = (p, s, n)
        t = df["t"].to_numpy().reshape(shape)[:, 0, :]
        return cls.from_arrays(
            people,
            t,
            df["x"].to_numpy().reshape(shape),
            df["y"].to_numpy().reshape(shape),
            df["alive"].to_numpy().reshape(shape),
            method=str(methods[0]),
            attrs={k: v for k, v in attrs.items() if k != "method"},
        )


def _jsonable(attrs: dict) -> dict:
    out = {}
    for k, v in attrs.items():
        if isinstance(v, np.generic):
            v = v.item()
        elif isinstance(v, np.ndarray):
            v = v.tolist()
        out[str(k)] = v
    return out
