"""Stage 4, evaluation: ADE/FDE per horizon under the paper's or the complete protocol (``metrics``), probabilistic
scores (``density``), coverage and calibration (``calibration``), the same people for several methods (``people``).
The entry point is :func:`bayes_cliff.evaluate` (:func:`bayes_cliff.evaluation.metrics.evaluate`).
"""

from bayes_cliff.evaluation.people import common_people, restrict

__all__ = ["common_people", "restrict"]
