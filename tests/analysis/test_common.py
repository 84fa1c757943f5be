"""analysis.common: the figures use bayes_cliff.plot's palette, drawer and saver; DataWarnings get through."""

from __future__ import annotations

import ast
import types
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

import bayes_cliff as bc
from analysis import common
from bayes_cliff.data.background import Background
from bayes_cliff.errors import DataWarning
from bayes_cliff.plot import style

ANALYSIS = Path(common.__file__).parent
OURS = ("common.py", "data_efficiency.py", "horizons.py", "map_kl.py", "qualitative.py")


def test_one_palette():
    assert common.COLORS is style.COLORS and common.LABELS is style.LABELS


def test_background_is_the_one_drawer_grey_and_fitted():
    image = np.stack([np.full((4, 6), 200), np.zeros((4, 6)), np.zeros((4, 6))], -1).astype(np.uint8)
    _, ax = plt.subplots()
    assert common.draw_background(ax, Background(image, (0.0, 6.0, 0.0, 4.0)), alpha=0.4) is ax
    shown = ax.images[0]
    assert shown.get_cmap().name == "gray" and shown.get_alpha() == 0.4 and np.asarray(shown.get_array()).ndim == 2
    assert ax.get_xlim() == (0.0, 6.0) and ax.get_ylim() == (0.0, 4.0)
    plt.close("all")


def test_save_figure_writes_png_and_pdf(tmp_path):
    ctx = types.SimpleNamespace(figures=tmp_path / "figures")
    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1], color=common.COLORS["cliff"], lw=4)
    assert common.save_figure(fig, ctx, "line") == "figures/line.png"
    assert sorted(p.name for p in ctx.figures.iterdir()) == ["line.pdf", "line.png"]
    assert (ctx.figures / "line.pdf").read_bytes().startswith(b"%PDF")
    assert not plt.fignum_exists(fig.number)


def _silencers(path: Path) -> list[int]:
    """Lines of ``warnings.simplefilter/filterwarnings("ignore")`` without a category (silence everything)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr in ("simplefilter", "filterwarnings") and node.args
                and isinstance(node.args[0], ast.Constant) and node.args[0].value == "ignore"
                and len(node.args) < 2 and not {k.arg for k in node.keywords} & {"category"}):
            out.append(node.lineno)
    return out


@pytest.mark.parametrize("name", OURS)
def test_analysis_does_not_silence_warnings(name):
    assert _silencers(ANALYSIS / name) == []


def test_a_data_warning_of_the_library_reaches_the_caller(monkeypatch):
    def warn_and_predict(*args, **kwargs):
        warnings.warn("predict: skipped 2 standing track(s)", DataWarning, stacklevel=2)
        return "predictions"

    monkeypatch.setattr(bc, "predict", warn_and_predict)
    monkeypatch.setattr(common, "predict_kwargs", lambda ctx: {})  # the protocol is not what this test is about
    settings = types.SimpleNamespace(seed=0)
    ctx = types.SimpleNamespace(settings=settings, data=types.SimpleNamespace(test=None))
    with pytest.warns(DataWarning, match="standing"):
        assert common.predict_cliff(ctx, None, 0, 10) == "predictions"
