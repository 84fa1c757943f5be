"""The paper's figures (data efficiency, horizons, map KL): lines and bars in the palette's colours per method."""

from __future__ import annotations

import types

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_hex

from analysis import common, data_efficiency, horizons, map_kl


@pytest.fixture
def captured(monkeypatch, tmp_path):
    """Figures handed to common.save_figure, kept open for inspection (nothing written)."""
    figs = {}

    def keep(fig, ctx, name):
        figs[name] = fig
        return f"figures/{name}.png"

    monkeypatch.setattr(common, "save_figure", keep)
    return figs


def _summary(by: str, values) -> pd.DataFrame:
    rows = []
    for m in ("cliff", "lstm", "cvm"):
        for i, v in enumerate(values):
            rows.append({"method": m, by: v, "n_train": 100 * (i + 1) if by != "n_train" else v,
                         "ade_mean": 1.0 + i, "ade_mean_std": 0.1, "fde_mean": 2.0 + i, "fde_mean_std": 0.2,
                         "repetitions": 2})
    return pd.DataFrame(rows)


def _colours(ax) -> dict[str, int]:
    out = {}
    for line in ax.lines:
        out[to_hex(line.get_color())] = out.get(to_hex(line.get_color()), 0) + 1
    return out


def test_data_efficiency_lines_by_method(captured):
    path = data_efficiency.figure(_summary("n_train", [100, 200, 300]), types.SimpleNamespace(), 60.0)
    assert path == "figures/data_efficiency.png"
    ade, fde = captured["data_efficiency"].axes
    for ax in (ade, fde):
        colours = _colours(ax)
        assert colours[to_hex(common.COLORS["cliff"])] == 1 and colours[to_hex(common.COLORS["lstm"])] == 1
        cvm = [ln for ln in ax.lines if to_hex(ln.get_color()) == to_hex(common.COLORS["cvm"])]
        assert len(cvm) == 1 and cvm[0].get_linestyle() == "--"
    cliff = next(ln for ln in ade.lines if to_hex(ln.get_color()) == to_hex(common.COLORS["cliff"]))
    np.testing.assert_array_equal(cliff.get_xdata(), [100, 200, 300])
    assert [t.get_text() for t in ade.get_legend().get_texts()] == ["LSTM", "CLiFF-LHMP", "CVM (no training)"]


def test_horizons_one_blue_line_per_size(captured):
    rows = []
    for n in (200, 600):
        for h in (10.0, 20.0):
            rows.append({"method": "cliff", "n_train": n, "horizon_s": h, "ade_mean": h / 10, "ade_mean_std": 0.1,
                         "fde_mean": h / 5, "fde_mean_std": 0.1})
    rows += [{"method": "cvm", "n_train": 0, "horizon_s": h, "ade_mean": h / 8, "ade_mean_std": 0.0,
              "fde_mean": h / 4, "fde_mean_std": 0.0} for h in (10.0, 20.0)]
    horizons.figure(pd.DataFrame(rows), types.SimpleNamespace())
    ax = captured["horizons"].axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["CVM", "CLiFF-LHMP, N = 200", "CLiFF-LHMP, N = 600"]
    assert to_hex(ax.lines[0].get_color()) == to_hex(common.COLORS["cvm"])
    blues = [ln.get_color() for ln in ax.lines[1:]]
    assert all(c[2] > c[0] for c in blues)  # shades of blue, darker for more data
    assert blues[1][2] < blues[0][2] or blues[1][0] < blues[0][0]


def test_map_kl_bars_in_the_cliff_colour(captured):
    draws = pd.DataFrame({"pair": ["200 vs 100"] * 2 + ["1000 vs 900"] * 2, "kl_pq": [0.5, 0.7, 0.1, 0.2]})
    map_kl.bar_figure(draws, types.SimpleNamespace())
    ax = captured["map_kl_means"].axes[0]
    assert len(ax.patches) == 2 and {to_hex(p.get_facecolor()) for p in ax.patches} == {
        to_hex(common.COLORS["cliff"])}
    np.testing.assert_allclose([p.get_height() for p in ax.patches], [0.6, 0.15])
    assert [t.get_text() for t in ax.get_xticklabels()] == ["200 vs 100", "1000 vs 900"]
