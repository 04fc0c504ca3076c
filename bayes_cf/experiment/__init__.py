"""Experiments: the demo study (ablation grids on Dask arrive with the workbench-front issue)."""

from bayes_cf.experiment.demo import run_demo

__all__ = ["run_demo"]
