"""What a record looks like before a model is fitted to it: kinematic consistency, jerk, frozen values, range.

Per pair and over the table, the share of steps (each check's denominator is the steps it can judge) where

- ``speed_step``: the speed's Euler step from the recorded acceleration misses the next recorded speed by
  more than ``speed_tol`` m/s (``|v[t+1] - v[t] - a[t] dt|``);
- ``position_step``: the position's trapezoid step from the recorded speeds misses the next recorded position
  by more than ``position_tol`` m (``|p[t+1] - p[t] - (v[t] + v[t+1]) dt / 2|``);
- ``jerk``: the acceleration changes faster than ``jerk_max`` m/s^3;
- ``frozen``: the speed repeats exactly for at least ``frozen_steps`` steps while the vehicle moves (faster
  than 0.5 m/s: a stopped vehicle's zero speed is not frozen);
- ``acceleration``: ``|a|`` exceeds ``a_max`` m/s^2;
- ``range``: the speed exceeds ``v_max`` m/s or the gap ``s_max`` m (negative gaps and speeds are refused
  when the table is loaded).

The defaults are stated in :data:`THRESHOLDS`. These are the defects that make a Gaussian observation noise
misspecified (a glitch of 0.2 m/s costs hundreds of nats once ``sigma_v`` is 0.005); the check only reports,
it changes nothing.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from bayes_cf.data.table import PairTable

__all__ = ["CHECKS", "THRESHOLDS", "check_records"]

#: The thresholds of the checks (units: m/s, m, m/s^3, steps, m/s^2, m/s, m).
THRESHOLDS = {"speed_tol": 0.1, "position_tol": 0.1, "jerk_max": 15.0, "frozen_steps": 5, "a_max": 8.0,
              "v_max": 60.0, "s_max": 250.0}
#: The checks, in the order they are reported.
CHECKS = ("speed_step", "position_step", "jerk", "frozen", "acceleration", "range")


def _frozen(v: np.ndarray, run: int) -> np.ndarray:
    """Steps inside runs of at least ``run`` exactly repeated speeds above 0.5 m/s."""
    if len(v) == 0:
        return np.zeros(0, bool)
    run_of = np.cumsum(np.r_[True, v[1:] != v[:-1]]) - 1  # each step's run of equal speeds
    return (np.bincount(run_of)[run_of] >= run) & (v > 0.5)


def _pair(g: pd.DataFrame, dt: float, th: dict) -> dict:
    a, v, p, s = (g[c].to_numpy(float) for c in ("a", "v", "p", "s"))
    flags = {
        "speed_step": np.abs(v[1:] - v[:-1] - a[:-1] * dt) > th["speed_tol"],
        "position_step": np.abs(p[1:] - p[:-1] - (v[:-1] + v[1:]) * dt / 2) > th["position_tol"],
        "jerk": np.abs(np.diff(a)) / dt > th["jerk_max"],
        "frozen": _frozen(v, int(th["frozen_steps"])),
        "acceleration": np.abs(a) > th["a_max"],
        "range": (v > th["v_max"]) | (s > th["s_max"]),
    }
    row = {"steps": len(g)}
    for name in CHECKS:
        f = flags[name]
        row[name] = float(f.mean()) if len(f) else 0.0
        row[f"{name}_steps"] = int(f.sum())
    if len(v) > 1:
        row["speed_step_max"] = float(np.abs(v[1:] - v[:-1] - a[:-1] * dt).max())
        row["position_step_max"] = float(np.abs(p[1:] - p[:-1] - (v[:-1] + v[1:]) * dt / 2).max())
    return row


def check_records(table: PairTable, **thresholds) -> tuple[pd.DataFrame, dict]:
    """``(per_pair, summary)``: per pair the share and count of flagged steps of every check (and the largest
    speed and position step misses), and over the table the shares of all steps, the number of pairs each
    check flags and the thresholds used. Unknown threshold names are :class:`ValueError`."""
    unknown = set(thresholds) - set(THRESHOLDS)
    if unknown:
        raise ValueError(f"unknown thresholds: {', '.join(sorted(unknown))} (known: {', '.join(THRESHOLDS)})")
    th = {**THRESHOLDS, **thresholds}
    rows = [{"pair_id": str(pid), **_pair(g, table.dt, th)} for pid, g in table.groups()]
    per_pair = pd.DataFrame(rows)
    summary = {"data": table.name, "pairs": len(per_pair), "steps": int(per_pair["steps"].sum()) if rows else 0,
               "dt": table.dt, "thresholds": th, "checks": {}}
    for name in CHECKS:
        flagged = per_pair[f"{name}_steps"] if rows else pd.Series(dtype=int)
        judged = (per_pair["steps"] - (0 if name in ("frozen", "acceleration", "range") else 1)) if rows else 0
        total = int(np.sum(judged)) if rows else 0
        summary["checks"][name] = {"share_of_steps": float(flagged.sum() / total) if total else 0.0,
                                   "steps": int(flagged.sum()), "pairs_flagged": int((flagged > 0).sum()),
                                   "worst_pairs": per_pair.sort_values(name, ascending=False, kind="stable")
                                   .loc[lambda d: d[name] > 0, "pair_id"].head(5).tolist() if rows else []}
    return per_pair, summary
