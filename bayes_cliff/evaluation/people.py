"""The same people for several methods: who every prediction covers, and predictions restricted to them.

Methods are compared fairly only on the same people: under the paper's protocol a person drops out where a
method's rollouts stopped, and a CLiFF-LHMP prediction is empty for a person who starts off the map while CVM and
the LSTM predict everybody. :func:`common_people` gives the ids every prediction has a non-empty prediction for
(and, with ``horizon``, whose track reaches it); :func:`restrict` keeps those people of one prediction.
"""

from __future__ import annotations

import numpy as np


def nonempty_people(pred) -> np.ndarray:
    """(n,) int64 ids of the people of ``pred`` with at least one sample alive at step 0 (a non-empty prediction)."""
    ds = pred.ds
    return ds["person"].values[np.asarray(ds["alive"].values[:, :, 0]).any(1)].astype(np.int64)


def common_people(*preds, trajectories=None, horizon: float | None = None) -> np.ndarray:
    """Sorted ids of the people every one of ``preds`` has a non-empty prediction for; with ``trajectories`` and
    ``horizon`` [s], only those whose track reaches t_O + horizon (t_O: the prediction's start time, which must
    agree between the predictions, else ValueError)."""
    if not preds:
        raise ValueError("common_people: give at least one Predictions")
    ids = nonempty_people(preds[0])
    for p in preds[1:]:
        ids = np.intersect1d(ids, nonempty_people(p))
    if horizon is None:
        return np.sort(ids)
    if trajectories is None:
        raise ValueError("common_people: a horizon needs the trajectories")
    starts = []
    for p in preds:
        t0 = p.ds["t"].sel(person=ids).values[:, 0] if len(ids) else np.zeros(0)
        starts.append(t0)
    for other in starts[1:]:
        if not np.allclose(other, starts[0], atol=1e-3):
            raise ValueError("common_people: the predictions start at different times for the same people")
    t_last = np.array([trajectories.person(int(i))["t"].to_numpy()[-1] for i in ids])
    keep = t_last + 1e-3 >= starts[0] + float(horizon) if len(ids) else np.zeros(0, bool)
    return np.sort(ids[keep])


def restrict(pred, ids):
    """``pred`` with only the people ``ids`` (in ``pred``'s order); the per-person ``n_steps`` attribute follows."""
    from bayes_cliff.prediction.predictions import Predictions

    ds = pred.ds
    person = ds["person"].values
    keep = np.isin(person, np.asarray(ids, np.int64))
    sub = ds.isel(person=np.flatnonzero(keep))
    attrs = dict(ds.attrs)
    if isinstance(attrs.get("n_steps"), list | tuple | np.ndarray) and len(attrs["n_steps"]) == len(person):
        attrs["n_steps"] = np.asarray(attrs["n_steps"])[keep].tolist()
    sub.attrs.clear()
    sub.attrs.update(attrs)
    return Predictions(ds=sub, method=pred.method)
