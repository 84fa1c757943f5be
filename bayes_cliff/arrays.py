"""Host (NumPy) arrays onto the JAX device without compiling anything.

In JAX 0.12 ``jnp.asarray(numpy_array)`` runs a small jitted ``stage`` program (and a dtype change a
``convert_element_type`` one), compiled once per shape and dtype: ~5-30 ms each, which adds up to seconds in a
fresh process that moves many differently shaped arrays (an online update). ``jax.device_put`` of a NumPy array
compiles nothing, and a jitted function takes NumPy arguments as they are.
"""

from __future__ import annotations

import jax
import numpy as np


def to_device(a, dtype=None) -> jax.Array:
    """``a`` (array-like) as a JAX array of ``dtype`` (default: its own), converted on the host."""
    return jax.device_put(np.asarray(a, dtype))


def f32(a) -> jax.Array:
    """``a`` as a float32 JAX array (:func:`to_device`)."""
    return to_device(a, np.float32)
