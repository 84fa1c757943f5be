"""bayes_cliff.arrays: host arrays onto the device, converted on the host, with no compiled staging program."""

import logging

import jax
import numpy as np

from bayes_cliff.arrays import f32, to_device


def test_to_device_keeps_values_and_converts_dtype():
    a = np.arange(12, dtype=np.float64).reshape(3, 4) / 7
    out = f32(a)
    assert isinstance(out, jax.Array) and out.dtype == np.float32 and out.shape == (3, 4)
    np.testing.assert_array_equal(np.asarray(out), a.astype(np.float32))
    b = to_device(np.array([True, False]))
    assert b.dtype == np.bool_ and np.asarray(b).tolist() == [True, False]
    assert to_device([1, 2, 3], np.int32).dtype == np.int32


def test_to_device_compiles_nothing(caplog):
    """jnp.asarray of a NumPy array compiles a per-shape ``stage`` program in JAX 0.12; to_device must not."""
    shape = (3, 5, 7, 11)  # a shape no other test stages
    with jax.log_compiles(True), caplog.at_level(logging.WARNING, logger="jax"):
        f32(np.ones(shape))
        to_device(np.zeros(shape, bool))
    assert not [r for r in caplog.records if "Compiling" in r.getMessage()]
