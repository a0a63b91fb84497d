"""Experiments on top of single runs: sweeps over grids of runs, and reports (tables, plots) of their results.

Nothing is imported here, so that the sweep machinery and the report load independently.
"""
