"""Stage 4, evaluation: ADE/FDE per horizon (``metrics``), probabilistic scores (``density``), calibration.
The entry point is :func:`bayes_cliff.evaluate` (:func:`bayes_cliff.evaluation.metrics.evaluate`).
"""
