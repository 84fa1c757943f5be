"""The named model configurations (``*.toml``), shipped as ``bayes_cliff.models``; see :mod:`bayes_cliff.config`."""
