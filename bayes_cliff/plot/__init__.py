"""Every figure of bayes-cliff (matplotlib; each function returns the Figure or Axes it drew on)."""

from bayes_cliff.plot.maps import cell, cell_density, draw_background, heading_colormap, heading_key, map, trajectories

__all__ = ["cell", "cell_density", "draw_background", "heading_colormap", "heading_key", "map", "trajectories"]
