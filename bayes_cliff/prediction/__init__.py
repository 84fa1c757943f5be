"""Stage 3, prediction: settings and presets, person selection, observed velocity, the neighbour index, the
CLiFF-LHMP rollout, CVM, the LSTM baseline and ``Predictions``. The entry point is :func:`bayes_cliff.predict`
(:func:`bayes_cliff.prediction.methods.predict`). Importing the package imports no JAX.
"""
