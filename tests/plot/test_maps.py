"""Figures: maps (point and posterior) over a background, one cell as a heat image and on the cylinder, tracks."""

from __future__ import annotations

import warnings

import jax.numpy as jnp
import matplotlib
import numpy as np
import pandas as pd
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from bayes_cliff.data.readers import Background  # noqa: E402
from bayes_cliff.data.trajectories import Trajectories  # noqa: E402
from bayes_cliff.maps.cliffmap import CliffMap  # noqa: E402
from bayes_cliff.plot import maps as plot
from tests.conftest import need  # noqa: E402

TWO_PI = 2 * np.pi


@pytest.fixture(scope="module")
def small_map():
    """A 4 × 3 grid, two components per location (one across the 0/2π seam), and a 5-draw posterior of it."""
    xs, ys = np.meshgrid(np.arange(4.0), np.arange(3.0))
    centres = np.stack([xs.ravel(), ys.ravel()], -1)
    n = len(centres)
    weights = np.tile([0.7, 0.3], (n, 1))
    theta = np.stack([np.linspace(0, TWO_PI, n, endpoint=False), np.full(n, 0.05)], -1)
    means = np.stack([theta, np.tile([1.2, 0.8], (n, 1))], -1)
    covs = np.tile(np.diag([0.1, 0.02]), (n, 2, 1, 1))
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    cmap = CliffMap(centres=f32(centres), weights=f32(weights), means=f32(means), covs=f32(covs),
                    mask=jnp.ones((n, 2), bool), observation_ratio=jnp.ones(n), motion_ratio=jnp.ones(n),
                    counts=jnp.full(n, 50, jnp.int32))
    d = 5
    shift = jnp.linspace(-0.05, 0.05, d)[:, None, None]
    post = CliffMap(centres=cmap.centres, weights=jnp.tile(cmap.weights, (d, 1, 1)),
                    means=jnp.tile(cmap.means, (d, 1, 1, 1)).at[..., 1].add(shift),
                    covs=jnp.tile(cmap.covs, (d, 1, 1, 1, 1)), mask=jnp.ones((d, n, 2), bool),
                    observation_ratio=cmap.observation_ratio, motion_ratio=cmap.motion_ratio, counts=cmap.counts)
    return cmap, post


@pytest.fixture(scope="module")
def background():
    yy, xx = np.mgrid[0:60, 0:80]
    image = ((xx // 10 + yy // 10) % 2 * 80 + 150).astype(np.uint8)
    return Background(image, (-1.0, 4.0, -1.0, 3.0))


def _saved(fig, path):
    fig.savefig(path, dpi=60)
    plt.close(fig)
    assert path.stat().st_size > 1000
    return path


def test_map_point_and_posterior(small_map, background, tmp_path):
    cmap, post = small_map
    ax = plot.map(cmap, background=background)
    assert isinstance(ax, matplotlib.axes.Axes)
    assert len(ax.collections) >= 1 and len(ax.images) == 1  # arrows over the background
    quiver = ax.collections[0]
    assert len(quiver.get_offsets()) == 24  # 12 locations × 2 components
    _saved(ax.figure, tmp_path / "map.png")
    ax = plot.map(post, min_weight=0.5, key=False, title="posterior")
    assert len(ax.collections[0].get_offsets()) == 12 and ax.get_title() == "posterior"
    _saved(ax.figure, tmp_path / "posterior_map.png")


def test_map_on_given_axes_and_extent(small_map):
    cmap, _ = small_map
    fig, axes = plt.subplots(1, 2)
    ax = plot.map(cmap, ax=axes[1], extent=(0, 2, 0, 1), colormap="twilight")
    assert ax is axes[1] and ax.get_xlim() == (0, 2)
    plt.close(fig)


@pytest.mark.parametrize("kind", ["heat", "cylinder"])
def test_cell_with_data(small_map, tmp_path, kind):
    cmap, post = small_map
    rng = np.random.default_rng(0)
    data = np.stack([np.mod(rng.normal(0.05, 0.3, 200), TWO_PI), rng.normal(0.8, 0.15, 200)], -1)
    ax = plot.cell(cmap, 3, data=data, kind=kind, resolution=(61, 41))
    assert "location 3" in ax.get_title()
    _saved(ax.figure, tmp_path / f"cell_{kind}.png")
    ax = plot.cell(post, 3, kind=kind, resolution=(61, 41))  # posterior predictive density, no data
    _saved(ax.figure, tmp_path / f"cell_{kind}_posterior.png")


def test_cell_density_integrates_to_one(small_map):
    cmap, post = small_map
    theta = np.linspace(0, TWO_PI, 241, endpoint=False) + np.pi / 241
    rho = np.linspace(-1.0, 3.5, 301)
    tt, rr = np.meshgrid(theta, rho)
    for m in (cmap, post):
        dens = plot.cell_density(m, 5, tt, rr)
        assert dens.sum() * (theta[1] - theta[0]) * (rho[1] - rho[0]) == pytest.approx(1.0, abs=0.01)


def test_cell_rejects_unknown_kind(small_map):
    with pytest.raises(ValueError, match="kind"):
        plot.cell(small_map[0], 0, kind="polar")


def test_trajectories(background, tmp_path):
    rows = []
    for pid in range(6):
        t = np.arange(10.0)
        rows.append(pd.DataFrame({"person_id": pid, "t": t, "x": 0.3 * t + 0.1 * pid, "y": np.sin(t / 3 + pid),
                                  "speed": 1.0, "heading": 0.0}))
    tr = Trajectories(pd.concat(rows, ignore_index=True), name="toy")
    ax = plot.trajectories(tr, background=background, max_tracks=4)
    assert "4 of 6 tracks" in ax.get_title()
    assert len(ax.collections[0].get_segments()) == 4
    _saved(ax.figure, tmp_path / "tracks.png")


@pytest.mark.realdata
def test_published_atc_map_over_its_background(data_dir, tmp_path):
    from bayes_cliff.data.readers import read_background
    from bayes_cliff.maps.cliffmap import read_csv

    path = need(data_dir / "atc" / "atc-20121024-cliff.csv")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cmap = read_csv(path)
    bg = read_background(need(data_dir / "atc" / "atc-map.jpg"))
    ax = plot.map(cmap, background=bg)
    assert len(ax.collections[0].get_offsets()) > 2000
    _saved(ax.figure, tmp_path / "atc_map.png")
