"""Car-following pairs from HighD recordings (``XX_tracks.csv``, ``XX_tracksMeta.csv``, ``XX_recordingMeta.csv``).

HighD conventions handled here:

- ``x, y`` are the upper-left corner of the vehicle's box and ``width`` is its length along the road.
  Vehicles with ``drivingDirection == 1`` drive towards negative ``x``: their coordinates are flipped
  (``p = -x``, front bumper at ``x``), so every vehicle drives towards positive ``p``; for direction 2 the
  front bumper is at ``x + width``.
- ``precedingId`` (and every neighbour id) is 0 where there is no such vehicle; so is ``dhw``.
- The gap is computed from the boxes, ``s = p_front(leader) - length(leader) - p_front(follower)``, and
  cross-checked against ``dhw``; whether a recording's ``dhw`` is the bumper-to-bumper gap or the
  front-to-front headway (gap + leader length) is decided from the data and recorded in ``info``.
- A pair is a stretch of consecutive frames in which the follower keeps one leader and one lane and
  the leader is in that lane; a lane change or a leader switch ends the stretch. Stretches shorter than
  ``min_duration`` (default 30 s, the paper's filter) are dropped and counted.
- The follower's acceleration is HighD's ``xAcceleration`` (flipped), or the central difference of the
  speed with ``acceleration="differentiate"``.

Parsed recordings are cached as parquet, keyed on the SHA-256 of the three files' bytes and the loader's
options, so a second load of the same files reads the cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np
import pandas as pd

from bayes_cf.data.sniff import sniff
from bayes_cf.data.table import COLUMNS, META_COLUMNS, PairTable, validate_frame
from bayes_cf.provenance import publish_cache_folder
from bayes_cf.errors import DataError

__all__ = ["load_highd", "find_recordings", "default_cache_dir"]

#: Bumped whenever extraction changes, so that stale cache entries are not read.
LOADER_VERSION = "1"
TRACKS_COLS = ("frame", "id", "x", "width", "xVelocity", "xAcceleration", "dhw", "precedingId", "laneId")
META_COLS = ("id", "width", "class", "drivingDirection")
REC_COLS = ("frameRate",)
_FILES = ("tracks", "tracksMeta", "recordingMeta")
_REC = re.compile(r"^(\d+)_tracks\.csv$")


def default_cache_dir() -> Path:
    """``$BAYES_CF_CACHE`` if set, else ``~/.cache/bayes_cf``."""
    env = os.environ.get("BAYES_CF_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "bayes_cf"


def find_recordings(directory) -> list[str]:
    """Recording ids (``"01"``, ``"02"``, ...) that have a tracks file in ``directory``."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DataError(directory, "not a directory of HighD recordings")
    ids = sorted(m.group(1) for f in directory.iterdir() if (m := _REC.match(f.name)))
    if not ids:
        raise DataError(directory, "no HighD recording (XX_tracks.csv) in this directory")
    return ids


def _files(directory: Path, rid: str) -> dict[str, Path]:
    files = {k: directory / f"{rid}_{k}.csv" for k in _FILES}
    for k, f in files.items():
        if not f.exists():
            raise DataError(f, f"missing: HighD recording {rid} needs {rid}_tracks.csv, "
                            f"{rid}_tracksMeta.csv and {rid}_recordingMeta.csv")
    return files


def _read(path: Path, cols) -> pd.DataFrame:
    if path.stat().st_size == 0:
        raise DataError(path, "the file is empty")
    opts = sniff(path, "csv")   # binary junk is refused before pandas reads it
    try:
        head = pd.read_csv(path, nrows=0, **opts)
    except pd.errors.EmptyDataError:
        raise DataError(path, "the file is empty") from None
    missing = [c for c in cols if c not in head.columns]
    if missing:
        raise DataError(path, "required column is missing", column=missing[0])
    df = pd.read_csv(path, usecols=list(cols), engine="c", **opts)
    if len(df) == 0:
        raise DataError(path, "no data rows (the file has a header only)")
    for c in cols:
        if c == "class":
            continue
        vals = pd.to_numeric(df[c], errors="coerce").to_numpy(np.float64)
        bad = ~np.isfinite(vals)
        if bad.any():
            pos = int(np.flatnonzero(bad)[0])
            raise DataError(path, f"not a finite number: {df[c].iloc[pos]!r}", column=c, row=pos + 2)
    return df


def _key(files: dict[str, Path], options: dict) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"v": LOADER_VERSION, **options}, sort_keys=True).encode())
    for k in _FILES:
        with open(files[k], "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 22), b""):
                h.update(chunk)
    return h.hexdigest()


def _extract(files: dict[str, Path], rid: str, min_duration: float, acceleration: str):
    """Parse one recording; return (frame, meta, dropped, info) at its native step."""
    dt = _frame_step(files)
    tm = _read(files["tracksMeta"], META_COLS).set_index("id")
    k = _Tracks(files, tm)
    rows, episode, dropped, info = _episodes(k, dt, min_duration)
    if rows.size == 0:
        return None, None, dropped, info
    info.update(_check_gaps(files, k, rows))
    lrows = k.li[rows]
    ep_k = episode[rows]
    first = np.r_[True, ep_k[1:] != ep_k[:-1]]
    pid_first = np.array([f"highd-{rid}-{f}-{l}-{fr}" for f, l, fr in
                          zip(k.vid[rows][first], k.lead[rows][first], k.frame_no[rows][first])], dtype=object)
    frame = pd.DataFrame({
        "pair_id": pid_first[np.cumsum(first) - 1], "t": k.frame_no[rows] * dt, "s": k.gap[rows],
        "dv": k.vel[rows] - k.vel[lrows], "v": k.vel[rows], "a": _follower_acceleration(k, rows, first, dt,
                                                                                      acceleration),
        "p": k.front[rows], "p_leader": k.front[lrows], "v_leader": k.vel[lrows], "a_leader": k.acc[lrows],
        "leader_length": k.length[lrows],
    })
    frame["_line"] = k.line[rows]
    cls = tm["class"].astype(str).str.lower()
    meta = pd.DataFrame({
        "source": "highd", "recording": rid,
        "follower_id": k.vid[rows][first].astype(str), "leader_id": k.lead[rows][first].astype(str),
        "vehicle_class": cls.reindex(k.vid[rows][first]).to_numpy(),
        "leader_class": cls.reindex(k.lead[rows][first]).to_numpy(),
    }, index=pd.Index(pid_first, name="pair_id"))
    validate_frame(frame, str(files["tracks"]))
    return frame.drop(columns="_line"), meta, dropped, info


def _frame_step(files) -> float:
    rec = _read(files["recordingMeta"], REC_COLS)
    fps = float(rec["frameRate"].iloc[0])
    if fps <= 0:
        raise DataError(files["recordingMeta"], f"frame rate must be positive, got {fps:g}", column="frameRate",
                        row=2)
    return 1.0 / fps


class _Tracks:
    """A recording's tracks as arrays along the driving direction (one row per vehicle and frame, sorted),
    with each row's leader row ``li`` (-1 where there is none in the same lane) and the gap to it."""

    def __init__(self, files, tm: pd.DataFrame):
        tr = _read(files["tracks"], TRACKS_COLS).sort_values(["id", "frame"], kind="stable").reset_index()
        self.line = tr.pop("index").to_numpy() + 2
        self.vid = vid = tr["id"].to_numpy(np.int64)
        unknown = ~np.isin(vid, tm.index.to_numpy())
        if unknown.any():
            pos = int(np.flatnonzero(unknown)[0])
            raise DataError(files["tracks"], f"vehicle {vid[pos]} is not in {files['tracksMeta'].name}",
                            column="id", row=int(self.line[pos]))
        direction = tm["drivingDirection"].reindex(vid).to_numpy()
        bad = ~np.isin(direction, (1, 2))
        if bad.any():
            raise DataError(files["tracksMeta"], f"drivingDirection must be 1 or 2, got {direction[bad][0]}",
                            column="drivingDirection")
        self.frame_no = frame_no = tr["frame"].to_numpy(np.int64)
        x = tr["x"].to_numpy(np.float64)
        self.length = length = tr["width"].to_numpy(np.float64)
        sign = np.where(direction == 1, -1.0, 1.0)
        self.front = front = np.where(direction == 1, -x, x + length)
        self.vel = sign * tr["xVelocity"].to_numpy(np.float64)
        self.acc = sign * tr["xAcceleration"].to_numpy(np.float64)
        self.lane = lane = tr["laneId"].to_numpy(np.int64)
        self.lead = lead = tr["precedingId"].to_numpy(np.int64)
        self.dhw = tr["dhw"].to_numpy(np.float64)
        big = int(frame_no.max()) + 1
        index = pd.Index(vid * big + frame_no)
        if not index.is_unique:
            pos = int(np.flatnonzero(index.duplicated())[0])
            raise DataError(files["tracks"], f"vehicle {vid[pos]} has frame {frame_no[pos]} twice", column="frame",
                            row=int(self.line[pos]))
        self.li = li = np.where(lead > 0, index.get_indexer(lead * big + frame_no), -1)
        valid = li >= 0
        lsafe = np.where(valid, li, 0)
        self.valid = valid & (lane[lsafe] == lane)
        self.gap = front[lsafe] - length[lsafe] - front


def _episodes(k: _Tracks, dt: float, min_duration: float):
    """Car-following episodes: consecutive frames behind one leader in one lane (a lane change or a new
    leader starts another); the rows of those lasting ``min_duration``, each row's episode, what was dropped."""
    vid, frame_no, lane, lead, valid = k.vid, k.frame_no, k.lane, k.lead, k.valid
    prev = np.r_[False, (vid[1:] == vid[:-1]) & (frame_no[1:] == frame_no[:-1] + 1)]
    both = prev & valid & np.r_[False, valid[:-1]]
    lane_change = both & (lane != np.r_[0, lane[:-1]])
    switch = both & ~lane_change & (lead != np.r_[0, lead[:-1]])  # a new leader in the same lane
    cont = both & ~switch & ~lane_change
    episode = np.cumsum(valid & ~cont) - 1
    ep = episode[valid]
    dur = (np.bincount(ep) - 1) * dt
    keep_ep = dur >= min_duration - 1e-9
    rows = np.flatnonzero(valid)[keep_ep[ep]]
    dropped = {}
    n_short = int((~keep_ep).sum())
    if n_short:
        dropped[f"shorter than {min_duration:g} s"] = n_short
    info = {"highd_lane_changes": int(lane_change.sum()), "highd_leader_switches": int(switch.sum()),
            "native_dt": dt}
    return rows, episode, dropped, info


def _check_gaps(files, k: _Tracks, rows: np.ndarray) -> dict:
    """Gaps positive, and ``dhw`` agreeing with them as bumper-to-bumper or front-to-front (which, recorded)."""
    s = k.gap[rows]
    if (s <= 0).any():
        pos = int(rows[np.flatnonzero(s <= 0)[0]])
        raise DataError(files["tracks"], f"vehicle {k.vid[pos]} overlaps its leader {k.lead[pos]} in frame "
                        f"{k.frame_no[pos]} (gap {k.gap[pos]:.2f} m)", column="x", row=int(k.line[pos]))
    d, lead_len = k.dhw[rows], k.length[k.li[rows]]
    err_gap = np.median(np.abs(d - s))
    err_head = np.median(np.abs(d - (s + lead_len)))
    convention = "gap" if err_gap <= err_head else "headway"
    err = min(err_gap, err_head)
    if err > 0.5:
        raise DataError(files["tracks"], f"dhw disagrees with the gap computed from x and width by a median "
                        f"of {err:.2f} m (neither bumper-to-bumper nor front-to-front)", column="dhw",
                        row=int(k.line[int(rows[0])]))
    ref = s if convention == "gap" else s + lead_len
    return {"highd_dhw_convention": convention, "highd_dhw_max_abs_dev_m": round(float(np.abs(d - ref).max()), 4)}


def _follower_acceleration(k: _Tracks, rows, first, dt: float, acceleration: str) -> np.ndarray:
    """The recorded acceleration, or (``"differentiate"``) the speed's gradient within each episode."""
    if acceleration != "differentiate":
        return k.acc[rows]
    a = np.empty(rows.size)
    starts = np.r_[np.flatnonzero(first), rows.size]
    v_rows = k.vel[rows]
    for i0, i1 in zip(starts[:-1], starts[1:]):
        a[i0:i1] = np.gradient(v_rows[i0:i1], dt)
    return a


def _load_cached(files, rid, options, cache_dir):
    key = _key(files, options)
    entry = cache_dir / "highd" / key
    if (entry / "done.json").exists():
        info = json.loads((entry / "done.json").read_text())
        frame = pd.read_parquet(entry / "frame.parquet") if info["pairs"] else None
        meta = pd.read_parquet(entry / "meta.parquet") if info["pairs"] else None
        return frame, meta, info["dropped"], {**info["info"], "highd_cache": "hit"}
    frame, meta, dropped, info = _extract(files, rid, **options)

    def write(tmp: Path) -> None:
        if frame is not None:
            frame.to_parquet(tmp / "frame.parquet", index=False)
            meta.to_parquet(tmp / "meta.parquet")
        (tmp / "done.json").write_text(json.dumps({"pairs": 0 if frame is None else len(meta),
                                                   "dropped": dropped, "info": info}))

    publish_cache_folder(entry, write)  # an unwritable cache is not an error; the next load parses again
    return frame, meta, dropped, {**info, "highd_cache": "miss"}


def load_highd(directory, recordings=None, min_duration: float = 30.0, acceleration: str = "recorded",
               cache: bool = True, cache_dir=None) -> PairTable:
    """Extract car-following pairs from HighD recordings at their native step (25 Hz).

    Parameters
    ----------
    directory : str or Path
        Folder with ``XX_tracks.csv``, ``XX_tracksMeta.csv`` and ``XX_recordingMeta.csv``.
    recordings : list of int or str, optional
        Recording ids to load (all in the folder by default).
    min_duration : float
        Shortest pair kept, in seconds (default 30 s).
    acceleration : {"recorded", "differentiate"}
        HighD's ``xAcceleration``, or the central difference of the speed.
    cache : bool
        Read and write the parquet cache.
    cache_dir : str or Path, optional
        Cache folder (default :func:`default_cache_dir`).
    """
    directory = Path(directory)
    if acceleration not in ("recorded", "differentiate"):
        raise DataError(directory, f"unknown acceleration option {acceleration!r} (recorded or differentiate)")
    if recordings is None:
        rids = find_recordings(directory)
    else:
        if not directory.is_dir():
            raise DataError(directory, "not a directory of HighD recordings")
        rids = [f"{int(r):02d}" for r in recordings]
    options = {"min_duration": float(min_duration), "acceleration": acceleration}
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    frames, metas, dropped, infos = [], [], {}, []
    for rid in rids:
        files = _files(directory, rid)
        if cache:
            f, m, d, info = _load_cached(files, rid, options, cache_dir)
        else:
            f, m, d, info = _extract(files, rid, **options)
        for k, v in d.items():
            dropped[k] = dropped.get(k, 0) + v
        infos.append(info)
        if f is not None:
            frames.append(f)
            metas.append(m)
    dts = {round(i["native_dt"], 9) for i in infos}
    if len(dts) > 1:
        raise DataError(directory, f"recordings have different frame rates ({sorted(dts)} s steps)",
                        column="frameRate")
    if not frames:
        raise DataError(directory, f"no usable pair: every car-following stretch is shorter than "
                        f"{min_duration:g} s or none keeps one leader and lane")
    frame = pd.concat(frames, ignore_index=True)
    meta = pd.concat(metas)
    info = {"native_dt": infos[0]["native_dt"], "recordings": rids, "acceleration": acceleration,
            "highd_lane_changes": sum(i["highd_lane_changes"] for i in infos),
            "highd_leader_switches": sum(i["highd_leader_switches"] for i in infos),
            "highd_dhw_convention": sorted({i.get("highd_dhw_convention") for i in infos} - {None}),
            "highd_cache": sorted({i.get("highd_cache", "off") for i in infos})}
    return PairTable(frame[list(COLUMNS)], meta[list(META_COLUMNS)], infos[0]["native_dt"],
                     name=str(directory), dropped=dropped, info=info)
