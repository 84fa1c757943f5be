"""Plain-loop reference versions of the fast, vectorised code, one module per topic, used only by tests and
benchmarks: slow and obvious (float64 where it matters), checked to give the same numbers as the code they
mirror. Library code never imports from here. ``loops.em``: MAP-EM one cell at a time (for ``maps.em.fit_em``).
"""
