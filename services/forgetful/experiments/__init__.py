"""Experiments on top of single runs: sweeps over grids of runs, and reports (tables, plots) of their results.

Nothing is imported here, so that ``forgetful.experiments.digits`` (the supervised exclusion experiment)
and the sweep machinery load independently.
"""
