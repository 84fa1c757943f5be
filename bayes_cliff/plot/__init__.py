"""Every figure of bayes-cliff (matplotlib; each function returns the Figure or Axes it drew on).

One palette and one saver (:mod:`~bayes_cliff.plot.style`), one background drawer
(:mod:`~bayes_cliff.plot.background`), one module per figure: :mod:`~bayes_cliff.plot.maps` (map arrows),
:mod:`~bayes_cliff.plot.cells` (one cell's density), :mod:`~bayes_cliff.plot.trajectories` (tracks),
:mod:`~bayes_cliff.plot.predictions` (predictions of a few people), :mod:`~bayes_cliff.plot.kl` (KL per cell).

``bayes_cliff.plot.trajectories`` is the function; the module is ``importlib.import_module(
"bayes_cliff.plot.trajectories")`` (or ``from bayes_cliff.plot.trajectories import ...``).
"""

from bayes_cliff.plot.background import draw_background
from bayes_cliff.plot.cells import cell, cell_density
from bayes_cliff.plot.kl import cell_squares, heatmap
from bayes_cliff.plot.maps import heading_key, map
from bayes_cliff.plot.predictions import find_background, plot_predictions
from bayes_cliff.plot.style import COLORS, LABELS, heading_colormap, save_figure
from bayes_cliff.plot.trajectories import trajectories

__all__ = ["COLORS", "LABELS", "cell", "cell_density", "cell_squares", "draw_background", "find_background",
           "heading_colormap", "heading_key", "heatmap", "map", "plot_predictions", "save_figure", "trajectories"]
