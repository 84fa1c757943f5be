"""bayes-cliff: CLiFF maps of dynamics as NumPyro models, CLiFF-LHMP prediction, analysis in ArviZ/xarray."""

__version__ = "0.1.0"
