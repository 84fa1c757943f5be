"""``evaluate``: ADE/FDE per horizon (mean over samples and best-of-k), probabilistic scores, coverage, alive share.

Two protocols (``protocol=``; ``bayes-cliff evaluate --protocol``):

``paper`` (the default, the reference protocol; ``reference`` mode also rounds as the published code does):

- the ground truth is linearly interpolated at each predicted time; step 0 (point O, the start) is not scored;
- a rollout is scored at steps 1, 2, ... while it is alive, within the person's predicted steps, and not past
  the end of the track (scoring stops at the first time beyond it); errors [m] are Euclidean distances;
- at horizon k·Δt, a person's rollouts with at least k errors count: ADE = mean of each one's first k errors,
  FDE = its k-th; the person's ``*_mean`` is the mean over those rollouts, ``*_min<k>`` the minimum over those
  among the first k samples (best-of-k); people without such a rollout have no value at that horizon;
- across people: mean of the per-person values over the people that have one (``n_people``);
- ``reference`` mode rounds every error and every per-person value to 3 decimals (the published code).

So a stopped rollout drops out of the average, and the people counted at a long horizon are those whose rollouts
lasted: methods are then not compared on the same people.

``complete``: every person with a prediction (at least one sample alive at step 0; a person who starts off the map
has an empty prediction and is counted in ``n_empty``) whose track reaches t_O + k·Δt counts at horizon k·Δt, with
every sample; a rollout that stopped (``alive`` False, e.g. it left the map or the person's predicted steps ended) is
held at its last live position (step 0's position if it was never alive). Errors are never rounded. ADE, FDE and
best-of-k as above over all samples. ``shared/tools/complete_protocol.py`` is an independent implementation.

Extra columns (after the contract's): ``alive_share`` (share of the rollouts alive at that step, over the
people counted there: paper, those whose track and predicted steps reach it; complete, those of ``n_people``),
``nll`` (negative log-likelihood [nats] of the true position under a Gaussian kernel density of the person's
counted samples at that step: diagonal bandwidth by Scott's rule σ_d · n^(-1/6) per axis, floored at
``bandwidth_floor`` [m]; NaN for a single or deterministic sample, see
:func:`bayes_cliff.evaluation.density.kde_nll`), ``energy`` (energy score [m], E‖X − y‖ − ½ E‖X − X'‖ over the same
samples, the pairwise mean over the n(n − 1) pairs; proper and free of a bandwidth; equals the error for a
deterministic forecast), ``cover50``, ``cover90`` (share of people whose truth lies within the 50 % / 90 % radius of
their counted samples around the samples' centroid, :func:`bayes_cliff.evaluation.calibration.radius_cover`; NaN for
one sample), ``n_rollouts`` (mean counted rollouts per person), ``n_empty`` (people with an empty prediction).
The protocol is recorded in the table's ``attrs["protocol"]`` (no text column, so tables average as numbers).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd

from bayes_cliff.errors import DataWarning, SettingsError
from bayes_cliff.evaluation.calibration import radius_cover
from bayes_cliff.evaluation.density import BANDWIDTH_FLOOR, energy_score, kde_nll

#: contract columns of METRICS.csv, in order (after method, horizon_s)
COLUMNS = ("n_people", "ade_mean", "fde_mean", "ade_min5", "fde_min5", "ade_min20", "fde_min20", "alive_share")
EXTRA = ("nll", "energy", "cover50", "cover90", "n_rollouts", "n_empty")
#: scoring protocols of :func:`evaluate`
PROTOCOLS = ("paper", "complete")
#: slack [s] when asking whether a track reaches a predicted time (complete protocol)
T_SLACK = 1e-3


def default_horizons(dt: float, n_steps: int) -> list[float]:
    """Every whole second that is a multiple of ``dt`` up to step ``n_steps - 1`` (every step if none)."""
    ks = [k for k in range(1, n_steps) if abs(k * dt - round(k * dt)) < 1e-6]
    return [round(k * dt, 6) for k in (ks or range(1, n_steps))]


def _steps_of(horizons, dt: float) -> list[int]:
    steps = []
    for h in horizons:
        h = float(h)
        k = int(round(h / dt))
        if not (math.isfinite(h) and h > 0) or k < 1 or abs(k * dt - h) > 1e-6 * max(1.0, h):
            raise SettingsError(f"evaluate: horizon {h:g} s is not a positive multiple of the step dt = {dt:g} s")
        steps.append(k)
    return steps


def truth_at(pred, trajectories) -> tuple[np.ndarray, np.ndarray]:
    """True positions at the predicted times, (P, T, 2) [m] (``np.interp``: exact at the recorded times, held at
    the track's ends), and each person's last recorded time (P,) [s]."""
    ds = pred.ds
    t = ds["t"].values
    p, n_t = t.shape
    truth, t_last = np.empty((p, n_t, 2)), np.empty(p)
    for i, pid in enumerate(ds["person"].values):
        f = trajectories.person(int(pid))
        tt = f["t"].to_numpy()
        truth[i, :, 0] = np.interp(t[i], tt, f["x"].to_numpy())
        truth[i, :, 1] = np.interp(t[i], tt, f["y"].to_numpy())
        t_last[i] = tt[-1]
    return truth, t_last


def predicted_steps(pred) -> np.ndarray:
    """(P,) recorded states per person (the ``n_steps`` attribute; every step when it is absent or malformed)."""
    ds = pred.ds
    p, n_t = ds["t"].values.shape
    n_steps = np.asarray(ds.attrs.get("n_steps", [n_t] * p), np.int64)
    return n_steps if len(n_steps) == p else np.full(p, n_t, np.int64)


def evaluate(pred, trajectories, *, horizons=None, mode: str | None = None, ks=(5, 20),
             bandwidth_floor: float = BANDWIDTH_FLOOR, protocol: str = "paper") -> pd.DataFrame:
    """Score ``pred`` (:class:`~bayes_cliff.prediction.predictions.Predictions`) against ``trajectories``.

    Args:
        horizons: report horizons [s] (multiples of the step Δt); default: ``pred``'s ``report_horizons``
            (set by a preset) or every whole second (:func:`default_horizons`).
        mode: ``"reference"`` rounds as the published code; default: ``pred``'s mode.
        ks: best-of-k sizes (the first k samples); columns ``ade_min<k>``, ``fde_min<k>``.
        protocol: ``"paper"`` or ``"complete"`` (:data:`PROTOCOLS`, see the module's docstring).
    Returns one row per horizon: ``method, horizon_s`` then :data:`COLUMNS`, then :data:`EXTRA`.
    """
    if protocol not in PROTOCOLS:
        raise SettingsError(f"evaluate: unknown protocol {protocol!r}; choose from {', '.join(PROTOCOLS)}")
    ds = pred.ds
    dt = float(ds.attrs.get("dt", np.nan))
    t = ds["t"].values
    n_t = t.shape[1]
    if not math.isfinite(dt) or dt <= 0:
        dt = float(np.median(np.diff(t, axis=1))) if n_t > 1 else 1.0
    mode = mode or str(ds.attrs.get("mode", "default"))
    rounding = mode == "reference" and protocol == "paper"
    if horizons is None:
        horizons = ds.attrs.get("report_horizons") or default_horizons(dt, n_t)
    steps = _steps_of(horizons, dt)
    ids = ds["person"].values
    known = np.isin(ids, trajectories.person_ids)
    if not known.all():
        raise SettingsError(f"evaluate: {int((~known).sum())} predicted person id(s) are not in "
                            f"{trajectories.name or 'the data'} (e.g. {ids[~known][0]})")
    sc = _scored(pred, trajectories, rounding) if protocol == "paper" else _scored_complete(pred, trajectories)
    rnd = (lambda a: np.round(a, 3)) if rounding else (lambda a: a)  # noqa: E731
    rows = []
    for k in steps:
        row = {"method": pred.method, "horizon_s": round(k * dt, 6)}
        if k >= n_t:
            rows.append({**row, "n_people": 0, **{c: np.nan for c in COLUMNS[1:] + EXTRA}, "n_empty": sc["n_empty"]})
        else:
            rows.append({**row, **_horizon_row(sc, k, ks, rnd, bandwidth_floor)})
    cols = ["method", "horizon_s", *COLUMNS[:3]]
    for kk in ks:
        cols += [f"ade_min{kk}", f"fde_min{kk}"]
    cols += ["alive_share", *EXTRA]
    table = pd.DataFrame(rows)
    for c in cols:
        if c not in table:
            table[c] = np.nan
    if (table["n_people"] == 0).any():
        warnings.warn(f"evaluate: no person has a value at horizon(s) "
                      f"{', '.join(f'{h:g}' for h in table.loc[table.n_people == 0, 'horizon_s'])} s", DataWarning,
                      stacklevel=2)
    table = table[cols]
    table.attrs["protocol"] = protocol
    return table


def _scored(pred, trajectories, rounding: bool) -> dict:
    """Positions, truth, which (person, sample, step) errors count, the errors [m] and their cumulative sums."""
    ds = pred.ds
    t = ds["t"].values
    n_t = t.shape[1]
    x, y = ds["x"].values.astype(np.float64), ds["y"].values.astype(np.float64)
    alive = ds["alive"].values
    truth, t_last = truth_at(pred, trajectories)
    gx, gy = truth[..., 0], truth[..., 1]
    step = np.arange(n_t)
    reach = (t <= t_last[:, None]) & (step[None, :] < predicted_steps(pred)[:, None])  # (P, T): track, prediction
    reach = np.logical_and.accumulate(reach, axis=1)
    scored = alive & reach[:, None, :] & (step > 0)[None, None, :]
    scored = np.logical_and.accumulate(scored | (step == 0)[None, None, :], axis=2) & (step > 0)
    err = np.hypot(x - gx[:, None, :], y - gy[:, None, :])
    if rounding:
        err = round_like_python(err)
    err = np.where(scored, err, 0.0)
    return dict(x=x, y=y, gx=gx, gy=gy, alive=alive, reach=reach, err=err, n_err=scored.sum(-1),
                csum=np.cumsum(err, axis=-1), n_empty=int((~alive[:, :, 0].any(1)).sum()))


def hold_last(x, y, alive) -> tuple[np.ndarray, np.ndarray]:
    """Positions (P, S, T) with every step from a rollout's first stopped one on held at its last live position
    (its step-0 position if it was never alive): the complete protocol's rule for stopped rollouts."""
    x, y, alive = np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(alive, bool)
    live = np.logical_and.accumulate(alive, axis=-1)
    n_t = x.shape[-1]
    last = np.maximum(live.sum(-1) - 1, 0)  # index of the last live step (0 if none)
    idx = np.where(live, np.arange(n_t), last[..., None])
    return np.take_along_axis(x, idx, -1), np.take_along_axis(y, idx, -1)


def _scored_complete(pred, trajectories) -> dict:
    """The complete protocol's counterpart of :func:`_scored`: every sample counts at every step the track
    reaches, stopped rollouts held at their last live position; people with an empty prediction never count."""
    ds = pred.ds
    t = ds["t"].values
    n_t = t.shape[1]
    alive = ds["alive"].values.astype(bool)
    x, y = hold_last(ds["x"].values, ds["y"].values, alive)
    truth, t_last = truth_at(pred, trajectories)
    gx, gy = truth[..., 0], truth[..., 1]
    step = np.arange(n_t)
    nonempty = alive[:, :, 0].any(1)
    reach = np.logical_and.accumulate(t <= t_last[:, None] + T_SLACK, axis=1) & nonempty[:, None]
    err = np.hypot(x - gx[:, None, :], y - gy[:, None, :])
    err = np.where((step > 0)[None, None, :], err, 0.0)
    n_err = np.where(nonempty[:, None], reach.sum(-1)[:, None] - 1, 0) * np.ones(alive.shape[:2], np.int64)
    return dict(x=x, y=y, gx=gx, gy=gy, alive=alive, reach=reach, err=err, n_err=n_err,
                csum=np.cumsum(err, axis=-1), n_empty=int((~nonempty).sum()))


def _horizon_row(sc: dict, k: int, ks, rnd, bandwidth_floor: float) -> dict:
    """The metrics at step ``k`` (every column after ``method, horizon_s``)."""
    err, alive, reach = sc["err"], sc["alive"], sc["reach"]
    q = sc["n_err"] >= k  # (P, S) rollouts with at least k errors
    has = q.any(1)
    ade = sc["csum"][:, :, k] / k
    fde = err[:, :, k]
    with np.errstate(invalid="ignore", divide="ignore"):
        cnt = q.sum(1)
        ade_mean = rnd(np.where(q, ade, 0).sum(1) / cnt)
        fde_mean = rnd(np.where(q, fde, 0).sum(1) / cnt)
    row = dict(n_people=int(has.sum()), ade_mean=_mean(ade_mean[has]), fde_mean=_mean(fde_mean[has]))
    for kk in ks:
        qk = q[:, :kk]
        ok = qk.any(1)
        row[f"ade_min{kk}"] = _mean(rnd(np.where(qk, ade[:, :kk], np.inf).min(1))[ok])
        row[f"fde_min{kk}"] = _mean(rnd(np.where(qk, fde[:, :kk], np.inf).min(1))[ok])
    cover = reach[:, k]
    row["alive_share"] = float(alive[cover, :, k].mean()) if cover.any() else np.nan
    pts = np.stack([sc["x"][:, :, k], sc["y"][:, :, k]], -1)
    truth = np.stack([sc["gx"][:, k], sc["gy"][:, k]], -1)
    nll, energy = kde_nll(pts, q, truth, bandwidth_floor), energy_score(pts, q, truth)
    c50, c90 = radius_cover(pts[has], q[has], truth[has], 0.5), radius_cover(pts[has], q[has], truth[has], 0.9)
    row.update(nll=_mean(nll[has]), energy=_mean(energy[has]), cover50=_mean(c50), cover90=_mean(c90),
               n_rollouts=_mean(cnt[has].astype(float)), n_empty=sc["n_empty"])
    return row


def round_like_python(a, digits: int = 3) -> np.ndarray:
    """``round(v, digits)`` of Python floats, elementwise (correctly rounded, unlike ``np.round`` at halves).

    The reference rounds each error (a Python float) with ``round`` and each per-person mean (a numpy float) with
    numpy's rounding; this is the former.
    """
    a = np.asarray(a, np.float64)
    out = np.round(a, digits)
    scaled = a * 10.0**digits
    near_half = np.abs(scaled - np.floor(scaled) - 0.5) < 1e-6
    if near_half.any():
        out[near_half] = [round(float(v), digits) for v in a[near_half]]
    return out


def _mean(a) -> float:
    """Mean of the finite values (NaN if none: e.g. the NLL or coverage of a one-sample forecast)."""
    a = np.asarray(a, np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else np.nan
