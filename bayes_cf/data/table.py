"""The car-following pair table: one schema for every source.

A :class:`PairTable` holds consecutive time steps of leader-follower pairs in SI units at one fixed step
``dt``. Its frame has one row per pair and step, with the columns of :data:`COLUMNS`:

============== ======= ==========================================================================
column         unit    meaning
============== ======= ==========================================================================
pair_id        --      identifier of the pair (string); rows of one pair are consecutive steps
t              s       time on the source's clock
s              m       gap, bumper to bumper (leader's rear minus follower's front)
dv             m/s     closing speed ``v - v_leader`` (positive when approaching, as in the IDM)
v              m/s     follower speed
a              m/s^2   follower acceleration
p              m       follower front-bumper position along the direction of travel
p_leader       m       leader front-bumper position, so that ``s = p_leader - leader_length - p``
v_leader       m/s     leader speed
a_leader       m/s^2   leader acceleration
leader_length  m       leader length (constant within a pair)
============== ======= ==========================================================================

The pair metadata (one row per pair, indexed by ``pair_id``) has the columns of :data:`META_COLUMNS`:
``source`` (e.g. ``highd``, ``fhwa-hv``), ``recording``, ``follower_id``, ``leader_id``,
``vehicle_class`` (the follower's) and ``leader_class``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from bayes_cf.errors import DataError

__all__ = ["COLUMNS", "META_COLUMNS", "PairTable", "validate_frame"]

COLUMNS = ("pair_id", "t", "s", "dv", "v", "a", "p", "p_leader", "v_leader", "a_leader", "leader_length")
META_COLUMNS = ("source", "recording", "follower_id", "leader_id", "vehicle_class", "leader_class")
NUMERIC = COLUMNS[1:]

#: Speeds above this (m/s, 252 km/h) are taken as a unit error (km/h or ft/s read as m/s).
MAX_SPEED = 70.0
#: Accelerations above this in magnitude (m/s^2) are taken as a unit error.
MAX_ACCEL = 30.0
#: Gaps above this (m) are no car-following interaction (drone and radar ranges end near 400 m).
MAX_GAP = 1000.0
#: Relative tolerance on the step inside and across pairs.
DT_RTOL = 0.01
#: Accelerations are compared with the change of speed over windows of about this many seconds.
ACCEL_WINDOW = 1.0
#: The accelerations' scale against the speeds' rate of change is accepted between these factors ...
ACCEL_FACTOR = (0.5, 2.0)
#: ... and only judged where the two agree in shape (correlation at least this, in magnitude) and the speeds
#: change (root mean square change over a window at least this, m/s).
ACCEL_MIN_CORRELATION = 0.5
ACCEL_MIN_CHANGE = 0.05
#: Factors of unit mistakes: what a recorded acceleration is in, if it is this many times m/s^2.
ACCEL_UNITS = (
    (1.0 / 9.80665, "recorded in g (standard gravities): multiply it by 9.81"),
    (1.0 / 0.3048, "recorded in ft/s^2: convert it to m/s^2 (or pass units='ft', --units ft, if every length of "
                   "the file is in feet)"),
    (3.6, "recorded in km/h per second: divide it by 3.6"),
    (0.3048, "in m/s^2 while the file was read as feet (units='ft' converted it): give every column in one unit"),
    (-1.0, "recorded with the opposite sign (braking positive): flip its sign"),
)


@dataclass
class PairTable:
    """Leader-follower pairs at one fixed time step, in SI units.

    Parameters
    ----------
    frame : pandas.DataFrame
        One row per pair and step with the columns of :data:`COLUMNS`, rows of a pair consecutive and in
        time order.
    meta : pandas.DataFrame
        One row per pair, indexed by ``pair_id``, with the columns of :data:`META_COLUMNS`.
    dt : float
        The time step in seconds.
    name : str
        Where the table came from (a bundled name or a path).
    dropped : dict
        Pairs left out by a filter, keyed by the reason, so that nothing is dropped silently.
    info : dict
        Loader facts worth reporting (native step, conventions chosen).

    Examples
    --------
    >>> from bayes_cf.data import load
    >>> table = load("fhwa-hv")            # doctest: +SKIP
    >>> table.summary()["pairs"]           # doctest: +SKIP
    139
    """

    frame: pd.DataFrame
    meta: pd.DataFrame
    dt: float
    name: str = "table"
    dropped: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        missing = [c for c in COLUMNS if c not in self.frame.columns]
        if missing:
            raise DataError(self.name, "missing from the pair table", column=missing[0])
        extra = [c for c in self.frame.columns if c not in COLUMNS]
        self.frame = self.frame[list(COLUMNS) + extra].reset_index(drop=True)
        meta = self.meta.copy()
        for c in META_COLUMNS:
            if c not in meta.columns:
                meta[c] = "unknown"
        self.meta = meta[list(META_COLUMNS)]
        self.dt = float(self.dt)

    # ------------------------------------------------------------------ access
    @property
    def pair_ids(self) -> list[str]:
        """Pair identifiers in table order."""
        return list(pd.unique(self.frame["pair_id"]))

    def __len__(self) -> int:
        return int(self.frame["pair_id"].nunique())

    def pair(self, pair_id: str) -> pd.DataFrame:
        """The rows of one pair."""
        rows = self.frame[self.frame["pair_id"] == pair_id]
        if rows.empty:
            raise KeyError(pair_id)
        return rows.reset_index(drop=True)

    def groups(self):
        """Iterate ``(pair_id, rows)`` in table order."""
        yield from self.frame.groupby("pair_id", sort=False)

    def durations(self) -> pd.Series:
        """Duration of each pair in seconds, ``(steps - 1) * dt``."""
        n = self.frame.groupby("pair_id", sort=False).size()
        return (n - 1) * self.dt

    def subset(self, pair_ids, name: str | None = None) -> "PairTable":
        """A table with only the given pairs (in table order)."""
        keep = set(pair_ids)
        frame = self.frame[self.frame["pair_id"].isin(keep)]
        return PairTable(frame, self.meta.loc[[p for p in self.meta.index if p in keep]], self.dt,
                         name=name or self.name, info=dict(self.info))

    def content_hash(self) -> str:
        """SHA-256 of the table's numbers, step and pair ids (the data hash reports record)."""
        h = hashlib.sha256()
        h.update(repr(self.dt).encode())
        h.update("\0".join(map(str, self.frame["pair_id"])).encode())
        h.update(np.ascontiguousarray(self.frame[list(NUMERIC)].to_numpy(np.float64)).tobytes())
        return h.hexdigest()

    def summary(self) -> dict:
        """A JSON-ready summary: pairs, steps, duration, step, sources and what was dropped."""
        dur = self.durations()
        out = {
            "name": self.name,
            "pairs": len(self),
            "steps": int(len(self.frame)),
            "duration_s": round(float(dur.sum()), 3),
            "dt": self.dt,
            "pair_duration_s": {
                "min": round(float(dur.min()), 3),
                "median": round(float(dur.median()), 3),
                "max": round(float(dur.max()), 3),
            },
            "sources": {str(k): int(v) for k, v in self.meta["source"].value_counts().sort_index().items()},
            "vehicle_classes": {str(k): int(v) for k, v in
                                self.meta["vehicle_class"].value_counts().sort_index().items()},
            "dropped": {str(k): int(v) for k, v in self.dropped.items()},
            "data_hash": self.content_hash()[:16],
        }
        out.update({k: v for k, v in self.info.items() if k not in out})
        return out

    def to_json(self) -> str:
        return json.dumps(self.summary(), indent=2, sort_keys=False)


# ---------------------------------------------------------------------- validation
def _line(frame: pd.DataFrame, pos: int) -> int:
    """The source line of positional row ``pos`` (``_line`` column if the loader kept one)."""
    if "_line" in frame.columns:
        return int(frame["_line"].iloc[pos])
    return int(pos) + 1


def check_pair_ids(frame: pd.DataFrame, origin: str) -> None:
    """Every row names its pair: an empty or NA ``pair_id`` is bad input (before ids are made strings)."""
    pair = frame["pair_id"]
    blank = pair.isna() | (pair.astype(str).str.strip() == "")
    if blank.any():
        pos = int(np.flatnonzero(blank.to_numpy())[0])
        raise DataError(origin, "a missing pair id (empty or NA): every row needs the id of its pair",
                        column="pair_id", row=_line(frame, pos))


def check_number_kind(frame: pd.DataFrame, c: str, origin: str) -> None:
    """A numeric column must not hold booleans, dates or durations (which would convert silently)."""
    col = frame[c]
    if pd.api.types.is_bool_dtype(col):
        raise DataError(origin, "holds true/false values where numbers belong", column=c, row=_line(frame, 0))
    if pd.api.types.is_datetime64_any_dtype(col) or pd.api.types.is_timedelta64_dtype(col):
        raise DataError(origin, f"holds dates or durations ({col.dtype}) where "
                                f"{'seconds' if c == 't' else 'numbers'} belong: convert it to seconds first",
                        column=c, row=_line(frame, 0))


def validate_frame(frame: pd.DataFrame, origin: str, *, check_positions: bool = True) -> float:
    """Check a frame in the canonical schema and return its time step.

    Raises :class:`~bayes_cf.errors.DataError` naming the file, column and row of the first problem:
    NaN or inf, duplicated or decreasing time within a pair, a pair of one row, mixed steps within or
    across pairs, a gap that is not positive, negative speed, ``dv`` that is not ``v - v_leader``,
    implausible magnitudes (a unit error), positions that disagree with the gap, speeds that disagree with
    position differences (a unit error), and accelerations that disagree in scale or sign with the change
    of the speeds (a unit error, e.g. recorded in g).

    Parameters
    ----------
    frame : pandas.DataFrame
        Columns of :data:`COLUMNS` (plus an optional ``_line`` column with source line numbers).
    origin : str
        The file name used in messages.
    check_positions : bool
        Whether to check ``p``, ``p_leader`` against speeds and the gap.
    """
    _check_columns(frame, origin)
    pid = frame["pair_id"].astype(str).to_numpy()
    starts, same = _check_pairs(frame, origin, pid)
    dt = _check_clock(frame, origin, pid, same)
    _check_magnitudes(frame, origin, pid)
    _check_closing_speed(frame, origin)
    if check_positions:
        _check_positions(frame, origin)
        _check_speed_units(frame, origin, pid, starts, same, np.diff(frame["t"].to_numpy(np.float64)))
    _check_acceleration_units(frame, origin, starts, dt)   # against speeds that agree with the positions
    return dt


def _first(mask) -> int:
    return int(np.flatnonzero(mask)[0])


def _check_columns(frame: pd.DataFrame, origin: str) -> None:
    """Rows, one column of each name, pair ids, and finite numbers in every numeric column."""
    if len(frame) == 0:
        raise DataError(origin, "no data rows")
    if frame.columns.duplicated().any():
        dup = frame.columns[frame.columns.duplicated()][0]
        raise DataError(origin, "the column appears more than once: keep one", column=str(dup))
    check_pair_ids(frame, origin)
    for c in NUMERIC:
        col = frame[c]
        check_number_kind(frame, c, origin)
        if not pd.api.types.is_numeric_dtype(col):
            bad = pd.to_numeric(col, errors="coerce").isna() & col.notna()
            pos = _first(bad.to_numpy()) if bad.any() else 0
            raise DataError(origin, f"not a number: {col.iloc[pos]!r}", column=c, row=_line(frame, pos))
        vals = col.to_numpy(np.float64)
        bad = ~np.isfinite(vals)
        if bad.any():
            pos = _first(bad)
            raise DataError(origin, f"{vals[pos]} is not a finite number", column=c, row=_line(frame, pos))


def _check_pairs(frame: pd.DataFrame, origin: str, pid: np.ndarray):
    """A pair's rows are contiguous and at least two; returns each pair's first row and the mask of rows that
    continue the pair of the row before."""
    same = pid[1:] == pid[:-1]
    starts = np.r_[0, np.flatnonzero(~same) + 1]
    dup = pd.Series(pid[starts]).duplicated()
    if dup.any():
        pos = int(starts[_first(dup.to_numpy())])
        raise DataError(origin, f"rows of pair {pid[pos]!r} are not contiguous", column="pair_id",
                        row=_line(frame, pos))
    sizes = np.diff(np.r_[starts, len(frame)])
    if (sizes < 2).any():
        k = _first(sizes < 2)
        raise DataError(origin, f"pair {pid[starts[k]]!r} has a single row (shorter than one step)",
                        column="pair_id", row=_line(frame, int(starts[k])))
    return starts, same


def _check_clock(frame: pd.DataFrame, origin: str, pid: np.ndarray, same: np.ndarray) -> float:
    """Time rises by one step within every pair, the same step everywhere; returns the step."""
    t = frame["t"].to_numpy(np.float64)
    dts = np.diff(t)[same]
    where = np.flatnonzero(same)
    if (dts == 0).any():
        pos = int(where[_first(dts == 0)]) + 1
        raise DataError(origin, f"duplicated time {t[pos]:g} in pair {pid[pos]!r}", column="t",
                        row=_line(frame, pos))
    if (dts < 0).any():
        pos = int(where[_first(dts < 0)]) + 1
        raise DataError(origin, f"time goes backwards ({t[pos]:g} after {t[pos - 1]:g}) in pair {pid[pos]!r}",
                        column="t", row=_line(frame, pos))
    dt = float(np.median(dts))
    off = np.abs(dts - dt) > DT_RTOL * dt
    if off.any():
        pos = int(where[_first(off)]) + 1
        raise DataError(origin, f"mixed sampling steps: {dts[_first(off)]:.4g} s here, "
                        f"{dt:.4g} s elsewhere (pair {pid[pos]!r})", column="t", row=_line(frame, pos))
    return dt


def _check_magnitudes(frame: pd.DataFrame, origin: str, pid: np.ndarray) -> None:
    """Gaps positive and car-following, speeds not negative, magnitudes that rule out a unit error."""
    s = frame["s"].to_numpy(np.float64)
    if (s <= 0).any():
        pos = _first(s <= 0)
        raise DataError(origin, f"gap must be positive, got {s[pos]:g} m (pair {pid[pos]!r})", column="s",
                        row=_line(frame, pos))
    if (s > MAX_GAP).any():
        pos = _first(s > MAX_GAP)
        raise DataError(origin, f"gap {s[pos]:g} m exceeds {MAX_GAP:g} m: not a car following another (or a unit "
                                "error)", column="s", row=_line(frame, pos))
    for c in ("v", "v_leader"):
        v = frame[c].to_numpy(np.float64)
        if (v < -0.5).any():
            pos = _first(v < -0.5)
            raise DataError(origin, f"negative speed {v[pos]:g} m/s", column=c, row=_line(frame, pos))
        if np.abs(v).max() > MAX_SPEED:
            pos = int(np.argmax(np.abs(v)))
            raise DataError(origin, f"speed {v[pos]:g} exceeds {MAX_SPEED:g} m/s: wrong unit "
                            "(km/h or ft/s read as m/s)? Convert, or pass units='ft' for feet",
                            column=c, row=_line(frame, pos))
    for c in ("a", "a_leader"):
        a = frame[c].to_numpy(np.float64)
        if np.abs(a).max() > MAX_ACCEL:
            pos = int(np.argmax(np.abs(a)))
            raise DataError(origin, f"acceleration {a[pos]:g} exceeds {MAX_ACCEL:g} m/s^2: wrong unit?",
                            column=c, row=_line(frame, pos))


def _check_closing_speed(frame: pd.DataFrame, origin: str) -> None:
    """``dv`` is ``v - v_leader`` (positive when closing in)."""
    v, vl, dv = (frame[c].to_numpy(np.float64) for c in ("v", "v_leader", "dv"))
    bad = np.abs(dv - (v - vl)) > 1e-3 + 1e-3 * np.abs(v)
    if bad.any():
        pos = _first(bad)
        flipped = abs(dv[pos] + (v[pos] - vl[pos])) <= 1e-3 + 1e-3 * abs(v[pos])
        hint = " (it has the opposite sign: dv is v - v_leader, positive when closing in)" if flipped else ""
        raise DataError(origin, f"dv = {dv[pos]:g} is not v - v_leader = {v[pos] - vl[pos]:g}{hint}",
                        column="dv", row=_line(frame, pos))


def _check_positions(frame: pd.DataFrame, origin: str) -> None:
    """Leader lengths not negative, and positions that give the recorded gap."""
    L = frame["leader_length"].to_numpy(np.float64)
    if (L < 0).any():
        pos = _first(L < 0)
        raise DataError(origin, f"leader length {L[pos]:g} m is negative", column="leader_length",
                        row=_line(frame, pos))
    s = frame["s"].to_numpy(np.float64)
    p, pl = frame["p"].to_numpy(np.float64), frame["p_leader"].to_numpy(np.float64)
    gap = pl - L - p
    bad = np.abs(gap - s) > 0.05 + 1e-3 * s
    if bad.any():
        pos = _first(bad)
        raise DataError(origin, f"positions give a gap of {gap[pos]:.3f} m but s = {s[pos]:.3f} m",
                        column="p", row=_line(frame, pos))


def _check_speed_units(frame, origin, pid, starts, same, dt_all):
    """Speeds must agree with the differences of positions, per pair, to within 20 %."""
    for pcol, vcol in (("p", "v"), ("p_leader", "v_leader")):
        pos_ = frame[pcol].to_numpy(np.float64)
        vel = frame[vcol].to_numpy(np.float64)
        dpdt = np.full(len(frame), np.nan)
        dpdt[1:][same] = np.diff(pos_)[same] / dt_all[same]
        vmid = np.full(len(frame), np.nan)
        vmid[1:][same] = 0.5 * (vel[1:] + vel[:-1])[same]
        # robust per-pair ratio of speed to dp/dt, over steps that move
        df = pd.DataFrame({"pid": pid, "num": np.abs(vmid), "den": np.abs(dpdt)})
        df = df[(df["den"] > 0.5) & df["num"].notna()]
        if df.empty:
            continue
        med = df.groupby("pid", sort=False)[["num", "den"]].median()
        ratio = med["num"] / med["den"]
        bad = ratio[(ratio < 0.8) | (ratio > 1.25)]
        if len(bad):
            p0 = bad.index[0]
            r = float(bad.iloc[0])
            pos = int(starts[np.flatnonzero(pid[starts] == p0)[0]])
            guess = ""
            if abs(r - 3.28) < 0.15:
                guess = " (ft/s read as m/s?)"
            elif abs(r - 3.6) < 0.15:
                guess = " (km/h read as m/s?)"
            raise DataError(origin, f"speed is {r:.2f} x the rate of change of {pcol} in pair {p0!r}: "
                            f"wrong unit{guess}", column=vcol, row=_line(frame, pos))


def acceleration_factor(frame: pd.DataFrame, starts: np.ndarray, dt: float, acol: str = "a",
                        vcol: str = "v") -> dict | None:
    """How ``acol`` scales against the rate of change of ``vcol``: the least-squares factor ``f`` of
    ``integral of a over a window ~ f * (change of v over the window)`` over every window of about
    :data:`ACCEL_WINDOW` seconds within a pair (refitted without the 1 % largest residuals), the windows'
    correlation, their number and length; ``None`` where the speeds hardly change or nothing is left to
    compare. Integrating over a window rather than differencing one step keeps the speeds' measurement noise
    from biasing the factor."""
    n = len(frame)
    sizes = np.diff(np.r_[starts, n])
    m = max(1, int(round(ACCEL_WINDOW / dt)))
    k = m if (sizes > m).any() else 1
    group = np.repeat(np.arange(len(starts)), sizes)
    t = frame["t"].to_numpy(np.float64)
    a = frame[acol].to_numpy(np.float64)
    v = frame[vcol].to_numpy(np.float64)
    inc = 0.5 * (a[1:] + a[:-1]) * np.diff(t)
    inc[group[1:] != group[:-1]] = 0.0
    cum = np.r_[0.0, np.cumsum(inc)]
    i = np.flatnonzero(group[:-k] == group[k:]) if n > k else np.array([], dtype=int)
    if len(i) < 10:
        return None
    A, D = cum[i + k] - cum[i], v[i + k] - v[i]
    if np.sqrt(np.mean(D ** 2)) < ACCEL_MIN_CHANGE or np.std(A) == 0.0:
        return None
    r = float(np.corrcoef(A, D)[0, 1])
    f = float(A @ D / (D @ D))
    res = np.abs(A - f * D)
    keep = res <= np.quantile(res, 0.99)
    if keep.sum() >= 10 and D[keep] @ D[keep] > 0:
        f = float(A[keep] @ D[keep] / (D[keep] @ D[keep]))
    return {"factor": f, "correlation": r, "windows": int(len(i)), "window_s": k * dt}


def _check_acceleration_units(frame: pd.DataFrame, origin: str, starts: np.ndarray, dt: float) -> None:
    """Accelerations agree with the speeds' rate of change in scale and sign (see :func:`acceleration_factor`):
    a factor outside :data:`ACCEL_FACTOR` where the two agree in shape is a unit error, named if known."""
    for acol, vcol in (("a", "v"), ("a_leader", "v_leader")):
        found = acceleration_factor(frame, starts, dt, acol, vcol)
        if found is None or abs(found["correlation"]) < ACCEL_MIN_CORRELATION:
            continue
        f = found["factor"]
        lo, hi = ACCEL_FACTOR
        if lo <= f <= hi:
            continue
        hint = "in no unit bayes_cf recognises: check how the column was made"
        best = min(ACCEL_UNITS, key=lambda u: abs(np.log(abs(f) / abs(u[0]))) if f * u[0] > 0 else np.inf)
        if f * best[0] > 0 and abs(np.log(abs(f) / abs(best[0]))) < np.log(1.15):
            hint = best[1]
        elif f < 0:
            hint = "of the opposite sign (braking positive) and of another scale: check how the column was made"
        raise DataError(origin, f"the accelerations are {f:.3g} x the rate of change of {vcol} (least squares "
                                f"over {found['windows']} windows of {found['window_s']:g} s, correlation "
                                f"{found['correlation']:.2f}): {hint}", column=acol)
