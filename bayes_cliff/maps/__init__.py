"""Stage 2, maps: the semi-wrapped distributions, priors, the NumPyro cell model, gathering observations into cells,
EM / SVI / NUTS fits, ``CliffMap`` and its files, scoring and KL divergence between maps."""
