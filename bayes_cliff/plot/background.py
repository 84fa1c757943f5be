"""The one background drawer: a dataset's floor plan, in grey, under a figure.

A :class:`~bayes_cliff.data.readers.Background` holds an image whose row 0 is the top and its extent
(xmin, xmax, ymin, ymax) [m]. Colour images are drawn as their luma (grey) so that the colours of a figure
belong to its data only.
"""

from __future__ import annotations

import numpy as np

#: opacity of the floor plan under every figure
ALPHA = 0.55

#: weights of R, G, B in the grey (luma, ITU-R BT.601)
LUMA = np.array([0.299, 0.587, 0.114])


def grey(image) -> np.ndarray:
    """A 2-D grey image from a grey, RGB or RGBA image (same value range)."""
    image = np.asarray(image)
    if image.ndim == 3:
        return image[..., :3].astype(np.float64) @ LUMA
    return image


def draw_background(ax, background, *, alpha: float = ALPHA, fit: bool = False):
    """Draw ``background`` (a ``Background`` or an ``(image, extent)`` pair) under everything on ``ax``, in grey.

    ``fit``: also set the limits to its extent, equal aspect and no grid. Returns the AxesImage (None without a
    background).
    """
    if background is None:
        return None
    image, extent = background
    extent = tuple(float(e) for e in extent)
    artist = ax.imshow(grey(image), extent=extent, origin="upper", cmap="gray", alpha=alpha, zorder=0,
                       interpolation="antialiased")
    if fit:
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect("equal")
        ax.grid(False)
    return artist
