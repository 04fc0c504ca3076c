"""Experiments: ablation grids (model spec x inference spec x seed) on Dask (the demo study, which also
builds a report, is :mod:`bayes_cf.demo`, above the report layer)."""

from bayes_cf.experiment.grid import Cell, GridResult, Protocol, collect, grid_cells, run_cell, run_grid

__all__ = ["Cell", "GridResult", "Protocol", "collect", "grid_cells", "run_cell", "run_grid"]
