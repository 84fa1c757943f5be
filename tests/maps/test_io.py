"""Map files: the reference 11-column CSV (parsing, bad cells, round trip) and NetCDF (point and posterior maps)."""

from __future__ import annotations

import dataclasses
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from bayes_cliff.errors import DataWarning, InputError
from bayes_cliff.maps import io
from bayes_cliff.maps.cliffmap import COV_FLOOR
from tests.conftest import FIXTURES, need

MAPS = FIXTURES / "maps"


def test_two_locations_table_parsed_by_hand():
    m = io.read_csv(MAPS / "two_locations.csv")
    assert m.n_locations == 2 and m.n_components == 2 and m.n_active_components() == 3
    assert not m.is_posterior
    np.testing.assert_allclose(np.asarray(m.centres), [[0, 0], [1, 0]])
    np.testing.assert_allclose(np.asarray(m.weights), [[0.6, 0.4], [1.0, 0.0]], atol=1e-7)
    np.testing.assert_array_equal(np.asarray(m.mask), [[True, True], [True, False]])
    np.testing.assert_allclose(np.asarray(m.means[0, 1]), [3.2, 1.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.covs[0, 1]), [[0.05, 0.01], [0.01, 0.02]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.observation_ratio), [1.0, 0.5])
    assert m.resolution == 1.0 and m.radius == 1.0


def test_csv_round_trip_exact_to_printed_precision(tmp_path):
    m = io.read_csv(MAPS / "two_locations.csv")
    io.write(m, tmp_path / "m.csv")
    again = io.read_csv(tmp_path / "m.csv")
    for f in ("centres", "weights", "means", "covs", "mask", "observation_ratio", "motion_ratio"):
        np.testing.assert_array_equal(np.asarray(getattr(m, f)), np.asarray(getattr(again, f)), err_msg=f)
    assert not list(tmp_path.glob(".*part")), "temporary file left behind"


def _posterior(m, d=3):
    means = jnp.stack([m.means + 0.01 * (i - 1) for i in range(d)])
    return dataclasses.replace(m, weights=jnp.stack([m.weights] * d), means=means, covs=jnp.stack([m.covs] * d),
                               mask=jnp.stack([m.mask] * d), n_draws=d)


def test_netcdf_round_trip_point_and_posterior(tmp_path):
    m = io.read_csv(MAPS / "two_locations.csv")
    io.write(m, tmp_path / "m.nc")
    again = io.read(tmp_path / "m.nc")
    np.testing.assert_array_equal(np.asarray(again.covs), np.asarray(m.covs))
    assert again.n_draws is None and not again.is_posterior
    post = _posterior(m)
    assert post.n_draws == 3 and post.is_posterior
    ds = io.to_dataset(post)
    assert set(ds["theta"].dims) == {"chain", "draw", "cell", "component"}
    assert set(io.to_dataset(m)["theta"].dims) == {"cell", "component"}
    io.write(post, tmp_path / "p.nc")
    back = io.read(tmp_path / "p.nc")
    assert back.n_draws == 3 and back.weights.shape == (3, 2, 2)
    np.testing.assert_allclose(np.asarray(back.posterior_mean().means), np.asarray(m.means), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(back.draw(1).means), np.asarray(post.means[1]))


def test_a_posterior_map_is_written_to_csv_as_its_mean(tmp_path):
    m = io.read_csv(MAPS / "two_locations.csv")
    io.write(_posterior(m), tmp_path / "p.csv")
    back = io.read_csv(tmp_path / "p.csv")
    assert not back.is_posterior
    np.testing.assert_allclose(np.asarray(back.means), np.asarray(m.means), atol=1e-6)


def test_non_psd_and_singular_covariances_repaired_and_counted():
    with pytest.warns(DataWarning) as rec:
        m = io.read_csv(MAPS / "non_psd.csv")
    text = " ".join(str(w.message) for w in rec)
    assert "2 covariance matrix(es) were not positive definite" in text and "2 near-singular" in text
    eig = np.linalg.eigvalsh(np.asarray(m.covs[0], np.float64))
    assert (eig >= COV_FLOOR * 0.99).all()


def test_zero_weight_location_gets_equal_weights():
    with pytest.warns(DataWarning, match="summing to 0"):
        m = io.read_csv(MAPS / "zero_weights.csv")
    np.testing.assert_allclose(np.asarray(m.weights), [[0.5, 0.5]])


@pytest.mark.parametrize(
    ("name", "row", "column"),
    [("short_row.csv", 2, None), ("text_cell.csv", 2, "theta (3)"), ("nan_cell.csv", 2, "rho (4)")],
)
def test_bad_map_files_name_file_row_column(name, row, column):
    with pytest.raises(InputError) as info:
        io.read_csv(MAPS / name)
    err = info.value
    assert err.row == row and err.column == column
    msg = str(err)
    assert name in msg and f"row {row}" in msg and "\n" not in msg


def test_empty_and_missing_map_files_and_unknown_suffix(tmp_path):
    with pytest.raises(InputError, match="empty"):
        io.read_csv(MAPS / "empty.csv")
    with pytest.raises(InputError, match="not found"):
        io.read(MAPS / "nope.nc")
    with pytest.raises(InputError, match=r"\.csv .* or \.nc"):
        io.write(io.read_csv(MAPS / "two_locations.csv"), tmp_path / "m.json")


def test_published_maps_load_with_counted_repairs(data_dir):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        atc = io.read_csv(need(data_dir / "atc" / "atc-20121024-cliff.csv"))
        thor = io.read_csv(need(data_dir / "thor1" / "thor1_cliff.csv"))
    assert (atc.n_locations, atc.n_active_components()) == (1368, 2423)
    assert (thor.n_locations, thor.n_active_components()) == (309, 527)
    assert atc.resolution == 1.0 and thor.resolution == 0.5
    assert any("thor1_cliff.csv" in str(w.message) and "positive definite" in str(w.message) for w in caught)
    for m in (atc, thor):
        np.testing.assert_allclose(np.asarray(m.weights).sum(1), 1.0, rtol=1e-5)
        assert (np.linalg.eigvalsh(np.asarray(m.covs, np.float64)[np.asarray(m.mask)]) > 0).all()


# -------------------------------------------------------------------- the online CLiFF-map layout (10 columns)
def test_online_layout_read_by_hand_with_sigma_reordered():
    with pytest.warns(DataWarning, match="read as the online CLiFF-map layout") as rec:
        m = io.read_csv(MAPS / "online_two_locations.csv")
    assert sum("online CLiFF-map layout" in str(w.message) for w in rec) == 1
    assert m.n_locations == 2 and m.n_active_components() == 3 and m.resolution == 1.0
    np.testing.assert_allclose(np.asarray(m.centres), [[0, 0], [1, 0]])
    # file columns x, y, ρ, θ: means are stored as (θ, ρ)
    np.testing.assert_allclose(np.asarray(m.means[0, 0]), [0.1, 1.2], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.means[0, 1]), [3.2, 1.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.means[1, 0]), [6.0, 0.8], rtol=1e-6)
    # file Σ over (ρ, θ) = [[Σρρ, Σρθ], [Σθρ, Σθθ]]: stored over (θ, ρ) = [[Σθθ, Σθρ], [Σρθ, Σρρ]]
    np.testing.assert_array_equal(np.asarray(m.covs[0, 0]), np.float32([[0.05, 0.01], [0.01, 0.02]]))
    np.testing.assert_array_equal(np.asarray(m.covs[0, 1]), np.float32([[0.2, -0.004], [-0.004, 0.03]]))
    np.testing.assert_array_equal(np.asarray(m.covs[1, 0]), np.float32([[0.09, 0.0], [0.0, 0.01]]))
    np.testing.assert_allclose(np.asarray(m.weights), [[0.6, 0.4], [1.0, 0.0]], atol=1e-7)
    # the last column is the location's observation count; ratios derived from it
    np.testing.assert_array_equal(np.asarray(m.counts), [40, 10])
    np.testing.assert_allclose(np.asarray(m.observation_ratio), [1.0, 0.25])
    np.testing.assert_allclose(np.asarray(m.motion_ratio), [1.0, 1.0])


def test_online_layout_density_is_the_reference_layouts(tmp_path):
    """The same mixture written by hand in the two layouts gives the same map and density (Σ reordered right)."""
    ref_rows = ["0,0,0.1,1.2,0.05,0.01,0.01,0.02,0.6,1,1", "0,0,3.2,1.0,0.2,-0.004,-0.004,0.03,0.4,1,1",
                "1,0,6.0,0.8,0.09,0,0,0.01,1.0,1,0.25"]
    (tmp_path / "ref.csv").write_text("\n".join(ref_rows) + "\n")
    ref = io.read(tmp_path / "ref.csv")
    online = io.read(MAPS / "online_two_locations.csv", map_format="online")
    for f in ("centres", "weights", "means", "covs", "mask", "observation_ratio", "motion_ratio"):
        np.testing.assert_array_equal(np.asarray(getattr(online, f)), np.asarray(getattr(ref, f)), err_msg=f)
    theta, rho, loc = np.array([0.1, 0.3, 3.0, 6.1]), np.array([1.2, 1.0, 0.9, 0.8]), np.array([0, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(online.log_prob(theta, rho, loc)),
                                  np.asarray(ref.log_prob(theta, rho, loc)))
    table = io.read_table(MAPS / "online_two_locations.csv", map_format="online")
    assert list(table.columns) == [*io.TABLE_COLUMNS, "count"]
    row = table.loc[1, ["theta", "rho", "c_tt", "c_tr", "c_rt", "c_rr"]].tolist()
    assert row == [3.2, 1.0, 0.2, -0.004, -0.004, 0.03]


def test_map_format_is_explicit_or_detected(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)  # explicit: no layout message
        m = io.read(MAPS / "online_two_locations.csv", map_format="online")
    assert m.n_active_components() == 3
    with pytest.raises(InputError, match="expected 11 columns") as info:
        io.read(MAPS / "online_two_locations.csv", map_format="reference")
    assert info.value.row == 1
    with pytest.raises(InputError, match="expected 10 columns .*online"):
        io.read(MAPS / "two_locations.csv", map_format="online")
    (tmp_path / "nine.csv").write_text("0,0,1,1,0.1,0,0,0.1,1\n")
    with pytest.raises(InputError, match="11 columns .* or 10") as info:
        io.read(tmp_path / "nine.csv")
    assert "\n" not in str(info.value)
    (tmp_path / "count.csv").write_text("0,0,1.2,0.1,0.02,0.01,0.01,0.05,1,2.5\n")
    with pytest.raises(InputError, match="count") as info:
        io.read(tmp_path / "count.csv", map_format="online")
    assert info.value.column == "count (10)"


def test_online_layout_round_trip(tmp_path):
    with pytest.warns(DataWarning):
        m = io.read_csv(MAPS / "online_two_locations.csv")
    io.write(m, tmp_path / "o.csv", map_format="online")
    assert (tmp_path / "o.csv").read_text().splitlines()[0].split(",")[:4] == ["0", "0", "1.20000005", "0.100000001"]
    with pytest.warns(DataWarning, match="online"):
        again = io.read(tmp_path / "o.csv")
    for f in ("centres", "weights", "means", "covs", "mask", "observation_ratio", "counts"):
        np.testing.assert_array_equal(np.asarray(getattr(m, f)), np.asarray(getattr(again, f)), err_msg=f)


def test_degenerate_covariances_are_widened_to_the_floor():
    with pytest.warns(DataWarning, match="1 near-singular covariance") as rec:
        m = io.read(MAPS / "online_degenerate.csv", map_format="online")
    assert not any("online CLiFF-map layout" in str(w.message) for w in rec)
    assert any("1 covariance matrix(es) were not positive definite" in str(w.message) for w in rec)
    covs = np.asarray(m.covs, np.float64)
    # location 0: Σ = [[0.01, 0.01], [0.01, 0.01]] has eigenvalues (0, 0.02) along (1, -1) and (1, 1)
    eig, vec = np.linalg.eigh(covs[0, 0])
    np.testing.assert_allclose(eig, [io.SPREAD_FLOOR, 0.02], rtol=1e-5)
    np.testing.assert_allclose(np.abs(vec[:, 1]), [2**-0.5, 2**-0.5], rtol=1e-5)  # orientation kept
    np.testing.assert_array_equal(covs[1, 0], np.float32([[0.05, 0.03], [0.03, 0.04]]))  # well-posed: untouched
    # an observation 1 rad / 1 m/s across the thin axis: about -0.5 * 2 / 1e-4 = -1e4 nats, not -1e6 or -inf
    lp = float(m.log_prob(np.array([2.0]), np.array([0.0]), np.array([0]))[0])
    assert -2e4 < lp < -5e3


def test_maps_fitted_here_are_not_widened():
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        m = io.read_csv(MAPS / "two_locations.csv")
        assert io.repair_spread(m) is m
    # a wide heading beside a narrow speed (rad² vs (m/s)²) is a real component, not a degenerate one
    wide = dataclasses.replace(m, covs=m.covs.at[0, 0].set(jnp.array([[6.0, 0.02], [0.02, 0.004]])))
    assert io.repair_spread(wide) is wide
    with pytest.warns(DataWarning, match=r"1 near-singular .* at least max\(0.0001, 0.001 x the largest\)"):
        io.repair_spread(wide, rel=1e-3)


def test_published_online_map_reads_and_scores_above_the_floor(data_dir):
    from bayes_cliff.data.readers import read
    from bayes_cliff.maps.score import score

    path = need(data_dir / "atc" / "online-cliff-1024-9_10.csv")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = io.read(path)
    text = [str(w.message) for w in caught]
    assert any("online CLiFF-map layout" in t for t in text) and any("near-singular" in t for t in text)
    assert (m.n_locations, m.n_active_components()) == (858, 1398)
    assert int(np.asarray(m.counts).max()) == 336 and float(np.asarray(m.observation_ratio).max()) == 1.0
    test = read(str(need(data_dir / "atc" / "atc-1024-10_test.csv")), "atc-1hz")
    res = score(m, test)
    assert res["covered_share"] > 0.9 and res["loglik_mean"] > -100
    obs = test.observations()
    moving = obs["speed"] >= 0.1
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(np.asarray(m.centres)).query(np.stack([obs["x"], obs["y"]], -1)[moving],
                                                     distance_upper_bound=m.radius)
    ok = np.isfinite(dist)
    lp = np.asarray(m.log_prob(obs["heading"][moving][ok], obs["speed"][moving][ok], idx[ok]))
    assert lp.min() > -1e5  # no held-out observation is ruled out by a degenerate Σ
