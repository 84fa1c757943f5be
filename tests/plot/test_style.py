"""The one palette, the heading colour map and the one (atomic) figure saver."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.colors import to_rgb

from bayes_cliff.plot import style
from tests.plot.conftest import has_colour, png_pixels


def test_palette_has_every_method_and_track_part():
    assert {"cliff", "lstm", "cvm", "observed", "truth"} <= set(style.COLORS)
    assert set(style.LABELS) == {"cliff", "lstm", "cvm"}
    colours = [to_rgb(style.COLORS[k]) for k in ("cliff", "lstm", "cvm", "observed", "truth")]
    assert len(set(colours)) == 5  # the methods and the track parts can be told apart


def test_heading_colormap_is_cyclic_and_never_white_or_black():
    cm = style.heading_colormap()
    rgb = cm(np.linspace(0, 1, 256))[:, :3]
    assert np.abs(cm(0.0)[:3] - np.asarray(cm(1.0 - 1e-9)[:3])).max() < 0.05  # 0 and 2π meet
    assert rgb.max(-1).min() > 0.5 and rgb.min(-1).max() < 0.5  # saturated: no white, no black
    assert style.colormap(None).name == style.colormap("heading").name == "heading"
    assert style.colormap("twilight").name == "twilight" and style.colormap(cm) is cm


def test_figure_axes_reuses_the_given_axes():
    fig, ax = plt.subplots()
    assert style.figure_axes(ax) == (fig, ax)
    fig2, ax2 = style.figure_axes(None, figsize=(3, 2))
    assert ax2 is not ax and tuple(fig2.get_size_inches()) == (3, 2)


def test_save_figure_writes_the_content_atomically_and_closes(tmp_path):
    fig, ax = plt.subplots(figsize=(2, 2))
    ax.add_patch(plt.Rectangle((0, 0), 1, 1, color=style.COLORS["lstm"]))
    ax.set_axis_off()
    path = tmp_path / "sub" / "square.png"
    style.save_figure(fig, path)
    assert not plt.fignum_exists(fig.number)
    assert [p.name for p in path.parent.iterdir()] == ["square.png"]  # no temporary left
    pixels = png_pixels(path)
    assert has_colour(pixels, style.COLORS["lstm"], tol=0.02)
    assert pixels[..., :3].std() > 0.05  # not blank


@pytest.mark.parametrize(("name", "magic"), [("f.pdf", b"%PDF"), ("f.svg", b"<?xml"), ("f", b"\x89PNG"),
                                             ("f.unknown", b"\x89PNG")])
def test_save_figure_format_from_the_suffix(tmp_path, name, magic):
    fig, _ = plt.subplots(figsize=(1, 1))
    style.save_figure(fig, tmp_path / name, close=False)
    assert plt.fignum_exists(fig.number)
    assert (tmp_path / name).read_bytes().startswith(magic)
