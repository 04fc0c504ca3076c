"""Pairs from any CSV or parquet file in the canonical schema, or mapped onto it.

Required columns: ``pair_id, t, s, dv, v, a, p_leader, v_leader`` (see :mod:`bayes_cf.data.table`).
The others are derived when absent and checked when present:

- ``leader_length``: from ``p`` when given (``p_leader - p - s``, the median per pair), otherwise 0,
  which reads ``p_leader`` as the leader's rear bumper;
- ``p``: ``p_leader - leader_length - s``;
- ``a_leader``: the central difference of ``v_leader`` (one-sided at a pair's ends).

A column map renames the file's columns onto the canonical names (``{"s": "Space_Headway", ...}``);
``units="ft"`` converts lengths, speeds and accelerations from feet (NGSIM style) to metres. The step is
inferred from the clock.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bayes_cf.data.sniff import sniff
from bayes_cf.data.table import COLUMNS, PairTable, check_number_kind, check_pair_ids, validate_frame
from bayes_cf.errors import DataError

__all__ = ["REQUIRED", "FT", "load_table", "read_frame"]

REQUIRED = ("pair_id", "t", "s", "dv", "v", "a", "p_leader", "v_leader")
OPTIONAL = ("p", "a_leader", "leader_length")
LENGTHS = ("s", "dv", "v", "a", "p", "p_leader", "v_leader", "a_leader", "leader_length")
META_OPTIONAL = ("source", "recording", "follower_id", "leader_id", "vehicle_class", "leader_class")
#: One foot in metres.
FT = 0.3048
UNITS = {"si": 1.0, "ft": FT}


def read_frame(path: Path, fmt: str | None = None) -> pd.DataFrame:
    """Read a CSV (plain or compressed) or parquet file, with a clear error for an empty or unreadable one, or
    one that is something else (:func:`bayes_cf.data.sniff.sniff`)."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "no such file")
    fmt = fmt or ("parquet" if path.suffix.lower() in (".parquet", ".pq") else "csv")
    if fmt not in ("csv", "parquet"):
        raise DataError(path, f"unknown format {fmt!r} (csv or parquet)")
    try:
        if path.is_file() and path.stat().st_size == 0:
            raise DataError(path, "the file is empty")
        opts = sniff(path, fmt)   # binary junk, or another format than fmt, is refused before pandas reads it
        if fmt == "parquet":
            return pd.read_parquet(path)
        # pandas renames a repeated column 'x' to 'x.1' and reads on: read the header as it is written
        names = [str(c) for c in pd.read_csv(path, nrows=1, header=None, **opts).iloc[0].tolist()]
        dup = [c for c in dict.fromkeys(names) if names.count(c) > 1]
        if dup:
            raise DataError(path, f"the header names this column {names.count(dup[0])} times: keep one",
                            column=dup[0])
        return pd.read_csv(path, dtype={"pair_id": str}, **opts)
    except DataError:
        raise
    except pd.errors.EmptyDataError:
        raise DataError(path, "the file is empty") from None
    except Exception as exc:  # parser errors from pandas / pyarrow
        raise DataError(path, f"cannot be read as {fmt}: {str(exc).splitlines()[0]}") from None


def load_table(path, fmt: str | None = None, units: str = "si", columns: dict | None = None,
               name: str | None = None) -> PairTable:
    """Load pairs from a canonical CSV or parquet file at its native step.

    Parameters
    ----------
    path : str or Path
    fmt : {"csv", "parquet"}, optional
        Inferred from the suffix when not given.
    units : {"si", "ft"}
        Units of lengths in the file (time is always seconds).
    columns : dict, optional
        Canonical name -> the file's column name.
    name : str, optional
        Name recorded in the table (defaults to the path).
    """
    path = Path(path)
    origin = str(path)
    if units not in UNITS:
        raise DataError(origin, f"unknown units {units!r} (si or ft)")
    raw = read_frame(path, fmt)
    if columns:
        unknown = [k for k in columns if k not in COLUMNS and k not in META_OPTIONAL]
        if unknown:
            raise DataError(origin, f"unknown canonical column {unknown[0]!r} in the column map "
                            f"(canonical: {', '.join(COLUMNS)})")
        for canon, theirs in columns.items():
            if theirs not in raw.columns:
                raise DataError(origin, f"mapped column {theirs!r} (for {canon!r}) is not in the file",
                                column=theirs)
        raw = raw.rename(columns={theirs: canon for canon, theirs in columns.items()})
    missing = [c for c in REQUIRED if c not in raw.columns]
    if missing:
        raise DataError(origin, "required column is missing" + (" (the file has a header only)"
                        if len(raw) == 0 and len(raw.columns) else ""), column=missing[0])
    if len(raw) == 0:
        raise DataError(origin, "no data rows (the file has a header only)")
    frame = raw.copy()
    first_line = 1 if (fmt or "") == "parquet" or path.suffix.lower() in (".parquet", ".pq") else 2
    frame["_line"] = np.arange(len(frame)) + first_line
    check_pair_ids(frame, origin)
    frame["pair_id"] = frame["pair_id"].astype(str)
    for c in REQUIRED[1:] + OPTIONAL:
        if c in frame.columns:
            _check_finite(frame, c, origin)
    for c in LENGTHS:
        if c in frame.columns:
            frame[c] = frame[c].astype(np.float64) * UNITS[units]
    _derive(frame)
    dt = validate_frame(frame, origin, check_positions=True)
    meta = _meta(frame, raw, path.stem)
    dt = round(dt, 6)
    return PairTable(frame[list(COLUMNS)], meta, dt, name=name or origin,
                     info={"native_dt": dt, "units": units})


def _check_finite(frame: pd.DataFrame, c: str, origin: str) -> None:
    """A column must hold finite numbers (the row of the first that is not is named)."""
    check_number_kind(frame, c, origin)
    vals = pd.to_numeric(frame[c], errors="coerce").to_numpy(np.float64)
    bad = ~np.isfinite(vals)
    if bad.any():
        pos = int(np.flatnonzero(bad)[0])
        raw_val = frame[c].iloc[pos]
        if pd.isna(raw_val) or str(raw_val).strip().lower() == "nan":
            what = "a missing value (NaN)"
        elif np.isnan(vals[pos]):
            what = f"not a number: {raw_val!r}"
        else:
            what = f"not finite: {raw_val}"
        raise DataError(origin, f"{what}", column=c, row=int(frame["_line"].iloc[pos]))
    frame[c] = vals


def _derive(frame: pd.DataFrame) -> None:
    """Fill ``leader_length``, ``p`` and ``a_leader`` where the file did not give them."""
    g = frame.groupby("pair_id", sort=False)
    if "leader_length" not in frame.columns:
        if "p" in frame.columns:
            est = (frame["p_leader"] - frame["p"] - frame["s"]).groupby(frame["pair_id"], sort=False)
            frame["leader_length"] = est.transform("median").clip(lower=0.0)
        else:
            frame["leader_length"] = 0.0
    if "p" not in frame.columns:
        frame["p"] = frame["p_leader"] - frame["leader_length"] - frame["s"]
    if "a_leader" not in frame.columns:
        t = frame["t"].to_numpy(np.float64)
        vl = frame["v_leader"].to_numpy(np.float64)
        out = np.empty_like(vl)
        for idx in g.indices.values():
            out[idx] = np.gradient(vl[idx], t[idx]) if len(idx) > 1 else 0.0
        frame["a_leader"] = out


def _meta(frame: pd.DataFrame, raw: pd.DataFrame, source: str) -> pd.DataFrame:
    ids = list(pd.unique(frame["pair_id"]))
    meta = pd.DataFrame(index=pd.Index(ids, name="pair_id"))
    first = raw.assign(pair_id=raw["pair_id"].astype(str)).groupby("pair_id", sort=False).first()
    for c in META_OPTIONAL:
        meta[c] = first[c].astype(str).reindex(ids).to_numpy() if c in first.columns else "unknown"
    if "source" not in first.columns:
        meta["source"] = source
    return meta
