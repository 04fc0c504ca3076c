"""Experiments: ablation grids (model spec x inference spec x seed) on Dask, and the demo study."""

from bayes_cf.experiment.grid import Cell, GridResult, Protocol, collect, grid_cells, run_cell, run_grid

__all__ = ["Cell", "GridResult", "Protocol", "collect", "grid_cells", "run_cell", "run_demo", "run_grid"]


def run_demo(*args, **kwargs):
    """The demo study; see :func:`bayes_cf.experiment.demo.run_demo`."""
    from bayes_cf.experiment.demo import run_demo as _run

    return _run(*args, **kwargs)
