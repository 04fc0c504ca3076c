"""Evaluation: the scores (RMSE, CRPS, energy score), calibration (PIT, coverage, spread-skill) and the
paper's protocol."""

from bayes_cf.evaluation.metrics import (crps, crps_per_step, energy_score, interval_coverage, pit, rmse, spread_skill,
                                       spread_skill_ratio)
from bayes_cf.evaluation.protocol import (METRICS, calibration_frame, calibration_summary, column_label,
                                        decomposition_table, evaluate_model, evaluate_run, markdown_table,
                                        score_rollouts, summary_numbers, summary_table, write_scores)

__all__ = ["METRICS", "calibration_frame", "calibration_summary", "column_label", "crps", "crps_per_step",
           "decomposition_table", "energy_score", "evaluate_model", "evaluate_run", "interval_coverage",
           "markdown_table", "pit", "rmse", "score_rollouts", "spread_skill", "spread_skill_ratio", "summary_numbers",
           "summary_table", "write_scores"]
