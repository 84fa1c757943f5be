"""Analysis scripts of bayes-cliff: data efficiency, horizons, map KL, uncertainty, qualitative.

`bayes-cliff paper` runs them through the Python API; each also runs alone: `python -m analysis.map_kl --quick`.
"""
