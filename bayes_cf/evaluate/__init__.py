"""Evaluation: the scores (RMSE, CRPS, energy score) and the paper's protocol."""

from bayes_cf.evaluate.metrics import crps, crps_per_step, energy_score, rmse
from bayes_cf.evaluate.protocol import (METRICS, column_label, evaluate_model, evaluate_run, markdown_table,
                                        score_rollouts, summary_numbers, summary_table, write_scores)

__all__ = ["METRICS", "column_label", "crps", "crps_per_step", "energy_score", "evaluate_model", "evaluate_run",
           "markdown_table", "rmse", "score_rollouts", "summary_numbers", "summary_table", "write_scores"]
