"""Background images to draw under a map: ROS map_server yamls, images beside one, and the shipped datasets' images.

:func:`read_background` returns a :class:`Background` ``(image, extent)``; row 0 of the image is the *highest* y
(display with ``imshow(image, extent=extent, origin="upper")``), extent is (xmin, xmax, ymin, ymax) [m].
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from bayes_cliff.errors import InputError

__all__ = ["Background", "KNOWN_BACKGROUNDS", "read_background"]


class Background(NamedTuple):
    """An image to draw under a map: ``imshow(image, extent=extent, origin="upper")`` (row 0 is the top)."""

    image: np.ndarray  # (H, W) grey or (H, W, C) colour, as stored
    extent: tuple[float, float, float, float]  # (xmin, xmax, ymin, ymax) [m]


#: background images of the shipped datasets with no sidecar: file name -> extent (xmin, xmax, ymin, ymax) [m]
KNOWN_BACKGROUNDS: dict[str, tuple[float, float, float, float]] = {
    "atc-map.jpg": (-60.0, 80.0, -40.0, 20.0),
    "thor1.png": (-11.0, 12.0, -10.0, 13.5),
}

_IMAGE_SUFFIXES = (".png", ".pgm", ".jpg", ".jpeg")


def read_background(path: str | os.PathLike) -> Background:
    """A background image and its extent [m].

    ``path`` is a ROS map_server ``.yaml`` (``image``, ``resolution`` [m/pixel], ``origin`` [m]; if its image is
    missing, the image of the same name beside the yaml is used), or an image that has such a yaml beside it, is
    one of :data:`KNOWN_BACKGROUNDS`, or carries the ATC JPEG comment ``xmin X ymin Y xres R yres R`` [mm].
    """
    path = Path(os.path.expanduser(str(path)))
    if not path.is_file():
        raise InputError(str(path), "file not found")
    if path.suffix.lower() in (".yaml", ".yml"):
        return _read_map_yaml(path)
    image, info = _load_image(path)
    h, w = image.shape[:2]
    if path.name in KNOWN_BACKGROUNDS:
        return Background(image, KNOWN_BACKGROUNDS[path.name])
    for suffix in (".yaml", ".yml"):
        if path.with_suffix(suffix).is_file():
            return Background(image, _read_map_yaml(path.with_suffix(suffix), size=(h, w))[1])
    m = re.search(rb"xmin\s+(\S+)\s+ymin\s+(\S+)\s+xres\s+(\S+)\s+yres\s+(\S+)", _as_bytes(info.get("comment")))
    if m:
        xmin, ymin, xres, yres = (float(v) / 1000.0 for v in m.groups())
        return Background(image, (xmin, xmin + w * xres, ymin, ymin + h * yres))
    raise InputError(str(path), "unknown extent: put a map_server .yaml (resolution, origin) beside the image")


def _as_bytes(v) -> bytes:
    return v if isinstance(v, bytes) else str(v or "").encode()


def _load_image(path: Path) -> tuple[np.ndarray, dict]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im), dict(im.info)
    except (UnidentifiedImageError, OSError) as err:
        raise InputError(str(path), f"not an image ({err})") from None


def _read_map_yaml(path: Path, size: tuple[int, int] | None = None) -> Background:
    """The flat ``key: value`` map_server yaml (no YAML library needed)."""
    values: dict[str, tuple[str, int]] = {}
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        m = re.match(r"\s*([A-Za-z_]+)\s*:\s*(.*?)\s*(#.*)?$", line)
        if m:
            values[m.group(1)] = (m.group(2).strip("'\""), n)
    for key in ("resolution", "origin"):
        if key not in values:
            raise InputError(str(path), f"no {key!r} key (a map_server yaml needs image, resolution, origin)")

    def number_list(key: str) -> list[float]:
        text, n = values[key]
        try:
            return [float(v) for v in text.strip("[]").split(",")]
        except ValueError:
            raise InputError(str(path), f"{key} must be numbers, got {text!r}", row=n, column=key) from None

    (res,), origin = number_list("resolution"), number_list("origin")
    if not res > 0 or len(origin) < 2:
        raise InputError(str(path), "resolution must be > 0 and origin [x, y, yaw]", row=values["origin"][1])
    image = None
    if size is None:
        candidates = [path.parent / values["image"][0]] if "image" in values else []
        candidates += [path.with_suffix(s) for s in _IMAGE_SUFFIXES]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise InputError(str(path), f"image {values.get('image', ('?',))[0]!r} not found (nor an image named "
                             f"{path.stem}.png beside the yaml)")
        image = _load_image(found)[0]
        size = image.shape[:2]
    h, w = size
    x0, y0 = origin[0], origin[1]
    return Background(image, (x0, x0 + w * res, y0, y0 + h * res))
