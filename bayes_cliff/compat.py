"""Repairs for known faults of third-party releases, each behind a version guard (the releases it was checked on).

NumPyro and ArviZ: ``arviz_base`` imports numpyro through ``lazy_loader``. When ``arviz`` is imported before
``numpyro``, the submodules of ``numpyro.distributions`` (``distribution``, ``continuous``, ...) are loaded
without being set as attributes of their package, and ``numpyro.factor`` (which reads
``numpyro.distributions.distribution.Unit``) raises ``AttributeError`` — in every NumPyro model with a factor
site, and in NUTS/SVI initialisation. Checked on numpyro 0.22.0 with arviz 1.3.0 / arviz-base 1.3.1: still
needed. :data:`NUMPYRO_FIXED_IN` is the first numpyro release assumed not to need it; ``tests/test_compat.py``
checks that assumption against the installed numpyro, so an upgrade tells whether to move the guard or delete
the repair.
"""

from __future__ import annotations

import re
import sys
from importlib import metadata

#: first numpyro release on which :func:`repair_numpyro_submodules` is not applied (not yet released when checked)
NUMPYRO_FIXED_IN = (0, 23)


def _release(version: str) -> tuple[int, ...]:
    """``"0.22.0"`` -> (0, 22, 0); pre-release and local suffixes are ignored."""
    return tuple(int(p) for p in re.findall(r"\d+", version.split("+")[0])[:3])


def numpyro_needs_repair(version: str | None = None) -> bool:
    """Whether numpyro ``version`` (default: the installed one; False if none is installed) needs the repair."""
    if version is None:
        try:
            version = metadata.version("numpyro")
        except metadata.PackageNotFoundError:
            return False
    return _release(version) < NUMPYRO_FIXED_IN


def repair_numpyro_submodules() -> list[str]:
    """Set every loaded ``numpyro.*`` submodule as an attribute of its package where it is missing.

    Returns the names repaired (idempotent: a second call returns ``[]``).
    """
    repaired = []
    for name, module in list(sys.modules.items()):
        if name.startswith("numpyro.") and module is not None:
            parent, _, child = name.rpartition(".")
            package = sys.modules.get(parent)
            if package is not None and not hasattr(package, child):
                setattr(package, child, module)
                repaired.append(name)
    return repaired


def ensure_numpyro_submodules() -> list[str]:
    """:func:`repair_numpyro_submodules` on the numpyro releases that need it (:func:`numpyro_needs_repair`)."""
    return repair_numpyro_submodules() if numpyro_needs_repair() else []
