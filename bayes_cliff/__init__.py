"""bayes-cliff: CLiFF maps of dynamics as NumPyro models, CLiFF-LHMP prediction, analysis in ArviZ/xarray.

The flat API (imported lazily so that the command line starts fast)::

    import jax, bayes_cliff as bc
    train = bc.read("atc-1024-*_train.csv", format="atc-1hz")           # Trajectories
    cmap = bc.fit(train, resolution=1.0, engine="em", key=jax.random.key(0))  # CliffMap
    pred = bc.predict(cmap, test, preset="atc-paper", key=jax.random.key(1))  # Predictions
    table = bc.evaluate(pred, test)                                       # pandas DataFrame
    kl = bc.kl_divergence(cmap_a, cmap_b, key=jax.random.key(2))          # xarray Dataset over cells
    bc.plot.map(cmap, background=bc.read_background("atc-occupancy.yaml"))
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> (module, attribute or None for the module itself)
_EXPORTS = {
    "read": ("data.readers", "read"),
    "RepairPolicy": ("data.readers", "RepairPolicy"),
    "read_background": ("data.background", "read_background"),
    "Trajectories": ("data.trajectories", "Trajectories"),
    "CliffMap": ("maps.cliffmap", "CliffMap"),
    "read_map": ("maps.io", "read"),
    "write_map": ("maps.io", "write"),
    "fit": ("maps.fit", "fit"),
    "update": ("maps.update", "update"),
    "predict": ("prediction.methods", "predict"),
    "evaluate": ("evaluation.metrics", "evaluate"),
    "Predictions": ("prediction.predictions", "Predictions"),
    "kl_divergence": ("maps.kl", "kl_divergence"),
    "Priors": ("maps.priors", "Priors"),
    "SemiWrappedNormal": ("maps.distributions", "SemiWrappedNormal"),
    "plot": ("plot", None),
    "synthetic": ("data.synthetic", None),
    "lstm": ("prediction.lstm", None),
    "evaluation": ("evaluation", None),
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'bayes_cliff' has no attribute {name!r}")
    module_name, attr = _EXPORTS[name]
    module = importlib.import_module(f".{module_name}", __name__)
    value = module if attr is None else getattr(module, attr)
    globals()[name] = value
    return value


def __dir__():
    return __all__
