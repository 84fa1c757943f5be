"""Dask fits: the same map as the single-process streamed fit; a dying worker is retried or fails cleanly."""

from __future__ import annotations

import os
import sys
from functools import partial

import jax
import numpy as np
import pytest

import bayes_cliff as bc
from bayes_cliff.errors import SettingsError

distributed = pytest.importorskip("distributed")

from bayes_cliff.maps.distributed import WorkerError, dask_mapper, open_client  # noqa: E402
from bayes_cliff.maps.stream import fit_stream  # noqa: E402

pytestmark = pytest.mark.slow


def _die(marker: str, always: bool, fn, *args):
    """Kill this worker process the first time (or every time), else run ``fn``."""
    if always or not os.path.exists(marker):
        open(marker, "w").close()
        os._exit(1)
    return fn(*args)


@pytest.fixture(scope="module")
def tracks():
    return bc.synthetic.simulate(40, jax.random.key(7)).trajectories


@pytest.fixture(scope="module")
def client():
    import cloudpickle
    import dask

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers get _die by value
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}), open_client(workers=2) as c:
        yield c


def test_dask_equals_single_process(client, tracks):
    key = jax.random.key(2)
    serial = fit_stream(tracks, key=key, block_obs=3000, progress=False)  # several blocks
    on_dask = fit_stream(tracks, key=key, block_obs=3000, chunk_rows=4000, progress=False,
                         mapper=dask_mapper(client, progress=False))
    for a, b in ((serial, on_dask), (fit_stream(tracks, key=key, progress=False),
                                     bc.fit(tracks, key=key, client=client, return_stats=True, progress=False))):
        assert a.map.n_locations == b.map.n_locations
        np.testing.assert_array_equal(np.asarray(a.map.mask), np.asarray(b.map.mask))
        for f in ("weights", "means", "covs"):
            np.testing.assert_allclose(np.asarray(getattr(a.map, f)), np.asarray(getattr(b.map, f)), atol=1e-3)
        np.testing.assert_allclose(a.stats.n, b.stats.n, atol=1e-3)


def test_a_worker_that_dies_once_is_retried(client, tracks, tmp_path):
    run = dask_mapper(client, retries=2, progress=False)
    marker = str(tmp_path / "died")
    mapper = lambda fn, args, desc: run(partial(_die, marker, False, fn) if desc == "EM blocks" else fn, args, desc)  # noqa: E731
    out = fit_stream(tracks, key=jax.random.key(2), mapper=mapper, progress=False)
    assert os.path.exists(marker) and out.map.n_locations > 0


def test_a_worker_that_always_dies_fails_clearly(client, tracks, tmp_path):
    run = dask_mapper(client, retries=0, progress=False)
    mapper = lambda fn, args, desc: run(partial(_die, str(tmp_path / "x"), True, fn) if desc == "EM blocks"  # noqa: E731
                                        else fn, args, desc)
    with pytest.raises(WorkerError, match="worker died.*nothing was written"):
        fit_stream(tracks, key=jax.random.key(2), mapper=mapper, progress=False)


def test_bad_cluster_options():
    with pytest.raises(SettingsError, match="not both"), open_client(workers=1, scheduler="tcp://127.0.0.1:1"):
        pass
    with pytest.raises(WorkerError, match="cannot reach the Dask scheduler"), open_client(scheduler="tcp://127.0.0.1:1"):
        pass
