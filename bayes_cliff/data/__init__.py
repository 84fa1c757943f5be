"""Stage 1, data: dataset readers, the ``Trajectories`` container, background images and the synthetic scene."""
