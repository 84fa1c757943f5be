"""Probabilistic scores of a sample cloud against the truth: kernel-density NLL and the energy score.

Pure numpy on (P, S, 2) sample positions [m], a (P, S) mask of the samples that count and (P, 2) true positions.
"""

from __future__ import annotations

import numpy as np

#: smallest kernel bandwidth of the NLL [m]
BANDWIDTH_FLOOR = 0.1


def kde_nll(pts, q, truth, floor: float = BANDWIDTH_FLOOR) -> np.ndarray:
    """(P,) −log KDE density [nats, position in m] of ``truth`` (P, 2) under samples ``pts`` (P, S, 2) where ``q``
    (P, S) bool.

    Gaussian kernels with a diagonal bandwidth by Scott's rule, σ_d · n^(-1/6) per axis (σ_d the samples' standard
    deviation with n − 1), floored at ``floor`` [m]; NaN for a person with fewer than 2 samples: a single or
    deterministic forecast (CVM, the LSTM) has no spread to estimate a density from, and scoring it as a Gaussian of
    the floor's width would make its NLL depend on an arbitrary constant, not comparable with a sample cloud's
    (its energy score, which needs no bandwidth, is the comparable probabilistic score).
    """
    n = q.sum(1)
    w = q / np.maximum(n, 1)[:, None]
    mean = (w[..., None] * pts).sum(1)
    var = (w[..., None] * (pts - mean[:, None]) ** 2).sum(1) * (n / np.maximum(n - 1, 1))[:, None]
    h = np.maximum(np.sqrt(var) * np.maximum(n, 1)[:, None] ** (-1.0 / 6.0), floor)  # (P, 2)
    z = (truth[:, None, :] - pts) / h[:, None, :]
    logk = -0.5 * (z**2).sum(-1) - np.log(2 * np.pi) - np.log(h).sum(-1)[:, None]
    logk = np.where(q, logk, -np.inf)
    m = np.max(logk, axis=1)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        lse = m + np.log(np.exp(logk - m[:, None]).sum(1)) - np.log(np.maximum(n, 1))
    return np.where(n > 1, -lse, np.nan)


def energy_score(pts, q, truth) -> np.ndarray:
    """(P,) energy score [m] of ``truth`` (P, 2) under the samples ``pts`` (P, S, 2) where ``q`` (P, S):
    E‖X − y‖ − ½ E‖X − X'‖, the pairwise term the unbiased mean over the n(n − 1) ordered pairs of distinct
    samples (a U-statistic: the V-statistic's division by n² would reward small clouds); the error itself for one
    sample; NaN without one."""
    n = q.sum(1).astype(float)
    d_truth = np.where(q, np.hypot(*(pts - truth[:, None, :]).transpose(2, 0, 1)), 0.0).sum(1)
    diff = pts[:, :, None, :] - pts[:, None, :, :]
    pair = np.hypot(diff[..., 0], diff[..., 1]) * (q[:, :, None] & q[:, None, :])
    with np.errstate(invalid="ignore", divide="ignore"):
        pair_mean = np.where(n > 1, pair.sum((1, 2)) / np.maximum(n * (n - 1), 1), 0.0)
        return np.where(n > 0, d_truth / n - 0.5 * pair_mean, np.nan)
