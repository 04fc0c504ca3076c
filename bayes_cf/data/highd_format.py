"""Writing HighD-format recordings, for tests, benchmarks and users checking their own pipelines.

HighD itself is licensed and never shipped; these files have its layout (the same three files and
columns) but trajectories made here. :func:`write_recording` takes trajectories in driving coordinates
and derives everything HighD derives (box corner ``x``, signed velocities, ``precedingId``,
``followingId``, ``dhw``, ``thw``); :func:`bayes_cf.dynamics.traffic.simulate_tracks` makes realistic
congested traffic for it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["write_recording"]

TRACKS_COLUMNS = ["frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration",
                  "yAcceleration", "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc",
                  "precedingXVelocity", "precedingId", "followingId", "leftPrecedingId", "leftAlongsideId",
                  "leftFollowingId", "rightPrecedingId", "rightAlongsideId", "rightFollowingId", "laneId"]


def write_recording(directory, rid: int, tracks: pd.DataFrame, frame_rate: float = 25.0,
                    dhw: str = "gap", section: tuple = (0.0, 420.0)) -> dict:
    """Write ``{rid:02d}_tracks.csv``, ``_tracksMeta.csv`` and ``_recordingMeta.csv``.

    Parameters
    ----------
    directory : path
    rid : int
        Recording id.
    tracks : pandas.DataFrame
        One row per vehicle and frame with ``id, frame, p`` (front bumper along the direction of travel,
        m), ``v`` (m/s, >= 0), ``a`` (m/s^2), ``lane`` and the per-vehicle constants ``length`` (m),
        ``direction`` (1 towards negative x, 2 towards positive x) and ``cls`` ("Car" or "Truck").
        For direction 1, ``x = -p``; rows whose box leaves ``section`` are not written.
    dhw : {"gap", "headway"}
        Write ``dhw`` as the bumper-to-bumper gap or as the front-to-front distance.

    Returns
    -------
    dict
        The three paths.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    d = _tracks_rows(tracks, section, dhw)
    out = d[TRACKS_COLUMNS].copy()
    for c in ("x", "xVelocity", "xAcceleration", "width"):
        out[c] = out[c].round(4)
    paths = {k: directory / f"{rid:02d}_{k}.csv" for k in ("tracks", "tracksMeta", "recordingMeta")}
    out.to_csv(paths["tracks"], index=False)
    meta = _tracks_meta(d)
    meta.to_csv(paths["tracksMeta"], index=False)
    n_frames = int(d["frame"].max()) + 1
    pd.DataFrame([{
        "id": rid, "frameRate": frame_rate, "locationId": 1, "speedLimit": -1, "month": "01.2018",
        "weekDay": "Tue", "startTime": "10:00", "duration": round(n_frames / frame_rate, 2),
        "totalDrivenDistance": 0.0, "upperLaneMarkings": "8.5;12.3;16.0", "lowerLaneMarkings": "20.0;24.0;28.0",
        "numVehicles": int(meta.shape[0]), "numCars": int((meta["class"] == "Car").sum()),
        "numTrucks": int((meta["class"] == "Truck").sum()),
    }]).to_csv(paths["recordingMeta"], index=False)
    return paths


def _tracks_rows(tracks: pd.DataFrame, section: tuple, dhw: str) -> pd.DataFrame:
    """Every column of ``tracks.csv``, for the rows inside ``section``, sorted by vehicle and frame."""
    d = tracks.copy()
    d1 = d["direction"].to_numpy() == 1
    d["x"] = np.where(d1, -d["p"], d["p"] - d["length"])
    lo, hi = section
    d = d[(d["x"] >= lo) & (d["x"] + d["length"] <= hi)].copy()
    d = d.sort_values(["frame", "lane", "p"], kind="stable").reset_index(drop=True)
    d1 = d["direction"].to_numpy() == 1
    # preceding vehicle: next one ahead in the same frame, lane (and so direction)
    same = (d["frame"].to_numpy()[1:] == d["frame"].to_numpy()[:-1]) & \
           (d["lane"].to_numpy()[1:] == d["lane"].to_numpy()[:-1])
    ahead = np.r_[same, False]
    behind = np.r_[False, same]
    ids = d["id"].to_numpy()
    d["precedingId"] = np.where(ahead, np.r_[ids[1:], 0], 0)
    d["followingId"] = np.where(behind, np.r_[0, ids[:-1]], 0)
    p, L, v = d["p"].to_numpy(), d["length"].to_numpy(), d["v"].to_numpy()
    gap = np.where(ahead, np.r_[p[1:] - L[1:], 0.0] - p, 0.0)
    head = np.where(ahead, np.r_[p[1:], 0.0] - p, 0.0)
    d["dhw"] = np.round(gap if dhw == "gap" else head, 2)
    d["thw"] = np.where(ahead & (v > 0), d["dhw"] / np.maximum(v, 1e-9), 0.0).round(2)
    d["ttc"] = 0.0
    sign = np.where(d["direction"] == 1, -1.0, 1.0)
    d["xVelocity"] = sign * d["v"]
    d["xAcceleration"] = sign * d["a"]
    d["precedingXVelocity"] = np.where(ahead, np.r_[d["xVelocity"].to_numpy()[1:], 0.0], 0.0)
    d["width"] = d["length"]
    d["height"] = np.where(d["cls"] == "Truck", 2.5, 1.8)
    d["y"] = d["lane"] * 3.75
    for c in ("yVelocity", "yAcceleration", "leftPrecedingId", "leftAlongsideId", "leftFollowingId",
              "rightPrecedingId", "rightAlongsideId", "rightFollowingId"):
        d[c] = 0
    d["frontSightDistance"] = np.where(d1, d["x"] - lo, hi - d["x"] - d["length"]).round(2)
    d["backSightDistance"] = np.where(d1, hi - d["x"] - d["length"], d["x"] - lo).round(2)
    d["laneId"] = d["lane"]
    return d.sort_values(["id", "frame"], kind="stable")


def _tracks_meta(d: pd.DataFrame) -> pd.DataFrame:
    """``tracksMeta.csv``: one row per vehicle."""
    g = d.groupby("id", sort=True)
    return pd.DataFrame({
        "id": g["id"].first(), "width": g["length"].first(), "height": g["height"].first(),
        "initialFrame": g["frame"].min(), "finalFrame": g["frame"].max(), "numFrames": g.size(),
        "class": g["cls"].first(), "drivingDirection": g["direction"].first(),
        "traveledDistance": (g["p"].max() - g["p"].min()).round(2), "minXVelocity": g["v"].min().round(2),
        "maxXVelocity": g["v"].max().round(2), "meanXVelocity": g["v"].mean().round(2), "minDHW": -1,
        "minTHW": -1, "minTTC": -1, "numLaneChanges": g["lane"].nunique() - 1,
    })
