"""Changing the time step of a pair table (25 or 10 Hz to the library's 5 Hz)."""

from __future__ import annotations


from bayes_cf.data.table import NUMERIC, PairTable
from bayes_cf.errors import DataError

__all__ = ["downsample", "step_ratio"]


def step_ratio(dt_from: float, dt_to: float, origin: str = "table") -> int:
    """The integer ``k`` with ``dt_to = k * dt_from``; a :class:`DataError` if there is none."""
    k = dt_to / dt_from
    kr = int(round(k))
    if kr < 1 or abs(k - kr) > 1e-6 * max(k, 1.0):
        raise DataError(origin, f"cannot resample from a step of {dt_from:g} s to {dt_to:g} s: "
                        f"the ratio {k:.6g} is not a whole number", column="t")
    return kr


def downsample(table: PairTable, dt: float = 0.2, method: str = "take") -> PairTable:
    """Resample every pair to the step ``dt``.

    Parameters
    ----------
    table : PairTable
        The table at its native step.
    dt : float
        The new step in seconds; it must be a whole multiple of ``table.dt``.
    method : {"take", "mean"}
        ``"take"`` keeps every k-th frame starting with each pair's first (the paper's choice);
        ``"mean"`` averages blocks of k frames (an incomplete last block is dropped) and stamps each
        block with its mean time.

    Returns
    -------
    PairTable
        A new table at step ``dt``; ``info["native_dt"]`` records the original step.
    """
    if method not in ("take", "mean"):
        raise DataError(table.name, f"unknown downsampling method {method!r} (take or mean)")
    k = step_ratio(table.dt, dt, table.name)
    info = dict(table.info)
    info.setdefault("native_dt", table.dt)
    info["downsampling"] = method if k > 1 else "none"
    if k == 1:
        return PairTable(table.frame.copy(), table.meta.copy(), table.dt, table.name, dict(table.dropped), info)
    frame = table.frame
    idx = frame.groupby("pair_id", sort=False).cumcount().to_numpy()
    if method == "take":
        out = frame[idx % k == 0]
    else:
        n = frame.groupby("pair_id", sort=False)["t"].transform("size").to_numpy()
        full = (idx // k + 1) * k <= n
        sub = frame[full].copy()
        sub["_block"] = idx[full] // k
        cols = [c for c in NUMERIC if c in sub.columns]
        out = sub.groupby(["pair_id", "_block"], sort=False)[cols].mean().reset_index()
        out = out.drop(columns="_block")
    out = out.reset_index(drop=True)
    # pairs that became a single row are no pair at all: drop and count them
    n_rows = out.groupby("pair_id", sort=False)["t"].transform("size")
    short = out.loc[n_rows < 2, "pair_id"].unique()
    dropped = dict(table.dropped)
    if len(short):
        dropped["shorter than one step after downsampling"] = dropped.get(
            "shorter than one step after downsampling", 0) + len(short)
        out = out[n_rows >= 2].reset_index(drop=True)
    present = set(out["pair_id"].unique())
    keep = [p for p in table.meta.index if p in present]
    return PairTable(out, table.meta.loc[keep], dt, table.name, dropped, info)
