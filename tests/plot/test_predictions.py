"""The predictions figure: line colours by method (the one palette), the background, the limits."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_hex

from bayes_cliff.data.trajectories import Trajectories
from bayes_cliff.plot import COLORS, save_figure
from bayes_cliff.plot.predictions import find_background, plot_predictions
from bayes_cliff.prediction.predictions import Predictions
from tests.plot.conftest import has_colour, png_pixels


@pytest.fixture(scope="module")
def scene():
    """Two people walking +x; 3 CLiFF-like samples, one CVM line each (observe 3, 5 steps of 1 s)."""
    rows = [pd.DataFrame({"person_id": p, "t": np.arange(10.0), "x": np.arange(10.0), "y": np.full(10, 2.0 * p),
                          "speed": 1.0, "heading": 0.0}) for p in (1, 2)]
    tr = Trajectories(pd.concat(rows, ignore_index=True), "two")
    t = np.tile(3.0 + np.arange(5), (2, 1))
    ids = np.array([1, 2])

    def preds(samples, method, spread):
        x = np.broadcast_to(3.0 + np.arange(5), (2, samples, 5)).copy()
        y = np.asarray([0.0, 2.0])[:, None, None] + spread * np.arange(samples)[None, :, None] * np.arange(5) / 4
        p = Predictions.from_arrays(ids, t, x, y, np.ones((2, samples, 5), bool), method)
        p.ds.attrs.update(observe=3, dt=1.0, horizon=4.0, mode="default")
        return p

    return tr, preds(3, "cliff", 0.5), preds(1, "cvm", 0.0)


def test_lines_are_coloured_by_method(scene, background):
    tr, cliff, cvm = scene
    fig = plot_predictions(tr, cliff, cvm=cvm, background=background)
    ax = fig.axes[0]
    by_colour = {}
    for line in ax.lines:
        by_colour.setdefault(to_hex(line.get_color()), []).append(line)
    assert len(by_colour[to_hex(COLORS["cliff"])]) == 2 * 3  # every sample of both people
    assert len(by_colour[to_hex(COLORS["cvm"])]) == 2 and all(ln.get_linestyle() == "--"
                                                              for ln in by_colour[to_hex(COLORS["cvm"])])
    assert len(by_colour[to_hex(COLORS["observed"])]) == 2 and len(by_colour[to_hex(COLORS["truth"])]) == 2
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["observed", "ground truth", "CLiFF-LHMP samples",
                                                                   "CVM"]
    assert len(ax.images) == 1 and ax.images[0].get_cmap().name == "gray"
    assert "2 people, default mode, dt 1 s, horizon 4 s" == ax.get_title()


def test_the_saved_figure_shows_the_palette(scene, tmp_path):
    tr, cliff, cvm = scene
    path = tmp_path / "pred.png"
    save_figure(plot_predictions(tr, lstm=cliff, people=[1], title="one"), path, dpi=80)
    pixels = png_pixels(path)
    assert has_colour(pixels, COLORS["lstm"]) and has_colour(pixels, COLORS["observed"])
    assert not has_colour(pixels, COLORS["cliff"], tol=0.02)  # no CLiFF samples given


def test_needs_a_method_and_finds_a_background_beside_the_data(scene, tmp_path):
    tr, _, _ = scene
    with pytest.raises(ValueError, match="at least one"):
        plot_predictions(tr)
    assert find_background(None, None) is None
    assert find_background(None, str(tmp_path / "tracks-*.csv")) is None
