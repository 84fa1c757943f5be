"""Stage 6, the command line: ``main.py`` (the ``bayes-cliff`` entry point, the only place that sets process-wide
state), ``common.py`` (the options every command shares) and one module per command."""
