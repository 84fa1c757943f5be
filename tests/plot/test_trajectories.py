"""The tracks figure: one line per drawn person, starts as dots, over the background."""

from __future__ import annotations

import importlib

import numpy as np
import pandas as pd

from bayes_cliff.data.trajectories import Trajectories

module = importlib.import_module("bayes_cliff.plot.trajectories")


def _tracks(n=6):
    rows = []
    for pid in range(n):
        t = np.arange(10.0)
        rows.append(pd.DataFrame({"person_id": pid, "t": t, "x": 0.3 * t + 0.1 * pid, "y": np.sin(t / 3 + pid),
                                  "speed": 1.0, "heading": 0.0}))
    return Trajectories(pd.concat(rows, ignore_index=True), name="toy")


def test_some_tracks_over_the_background(background):
    tr = _tracks()
    ax = module.trajectories(tr, background=background, max_tracks=4)
    assert "toy: 4 of 6 tracks" in ax.get_title()
    lines, starts = ax.collections
    segs = lines.get_segments()
    assert len(segs) == 4 and all(len(s) == 10 for s in segs)
    np.testing.assert_allclose(starts.get_offsets(), [s[0] for s in segs])
    assert len({tuple(c) for c in lines.get_colors()}) == 4  # one colour per person
    assert len(ax.images) == 1 and ax.images[0].get_extent() == list(background.extent)


def test_all_tracks_and_limits():
    tr = _tracks(3)
    ax = module.trajectories(tr, max_tracks=None, title="all")
    assert ax.get_title() == "all" and len(ax.collections[0].get_segments()) == 3
    xy = tr.frame[["x", "y"]].to_numpy()
    assert ax.get_xlim() == (xy[:, 0].min() - 1, xy[:, 0].max() + 1)
