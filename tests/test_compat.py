"""bayes_cliff.compat: the numpyro/arviz import repair, its version guard checked against the installed numpyro.

Each check runs in a fresh interpreter (the fault depends on import order): arviz first, then numpyro's
distributions, then ``numpyro.factor`` in a model.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from bayes_cliff import compat

FACTOR_AFTER_ARVIZ = """
import arviz  # noqa: F401  (first: arviz_base loads numpyro lazily)
from numpyro.distributions import Categorical  # noqa: F401
import numpyro
import numpyro.distributions as dist
{repair}
def model():
    x = numpyro.sample("x", dist.Normal(0.0, 1.0))
    numpyro.factor("f", -x * x)
try:
    numpyro.handlers.trace(numpyro.handlers.seed(model, 0)).get_trace()
    print("factor works")
except AttributeError as err:
    print("factor fails:", err)
"""


def _run(repair: str) -> str:
    out = subprocess.run([sys.executable, "-c", FACTOR_AFTER_ARVIZ.format(repair=repair)], capture_output=True,
                         text=True, timeout=300, check=True)
    return out.stdout.strip().splitlines()[-1]


def test_the_version_guard_matches_the_installed_numpyro():
    """Without the repair numpyro.factor fails after arviz exactly when the guard says the repair is needed:
    if this fails after an upgrade, move ``compat.NUMPYRO_FIXED_IN`` (or delete the repair)."""
    pytest.importorskip("arviz")
    got = _run(repair="")
    assert got.startswith("factor fails" if compat.numpyro_needs_repair() else "factor works"), got


def test_importing_the_model_repairs_numpyro_after_arviz():
    pytest.importorskip("arviz")
    assert _run(repair="import bayes_cliff.maps.model") == "factor works"


def test_guard_reads_release_numbers():
    assert compat.numpyro_needs_repair("0.22.0") and compat.numpyro_needs_repair("0.19.1")
    assert not compat.numpyro_needs_repair("0.23.0") and not compat.numpyro_needs_repair("1.0.0rc1")
    assert compat.numpyro_needs_repair("0.22.1.dev3+g1234")


def test_repair_is_idempotent():
    import bayes_cliff.maps.model  # noqa: F401  (has repaired whatever needed it)

    assert compat.repair_numpyro_submodules() == []
    assert compat.ensure_numpyro_submodules() == []
