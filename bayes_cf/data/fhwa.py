"""The bundled FHWA human-driven car-following pairs.

Source: FHWA (Office of Operations R&D) project "Modeling HV interactions with inconspicuous
ACC-equipped vehicles", ``calibration code/Data/{HV,CAV}/*.csv``, Apache License 2.0 (see ``NOTICE``
and ``LICENSE.Apache-2.0.txt`` in ``bayes_cf/data/bundled``). Real field trajectories at 10 Hz, cut into
leader-follower pairs; every follower is human-driven.

Two named sets:

- ``fhwa-hv``: human follower behind a human-driven leader (139 pairs, the source's ``HV``);
- ``fhwa-acc``: human follower behind an ACC-equipped leader (49 pairs, the source's ``CAV``).

The gap. The source's ``spacing`` is ``xLeader - xFollower - 5.0``: its positions are front bumpers and a
constant 5 m stands in for the leader's length, which the source does not record. bayes_cf recomputes
the gap from the positions as ``s = p_leader - leader_length - p`` with ``leader_length`` a loader argument
whose default is that same 5.0 m (a typical passenger car's length; no better figure is available per
vehicle), so the default reproduces the source's ``spacing`` exactly and a user who knows better can
change it. ``dv`` is recomputed as ``v - v_leader`` (the source's ``speed_difference`` has that sign).
The source's ``*_next`` columns repeat the next row and are not kept.

The bundled copy (``fhwa_tgsim.csv.gz``) keeps, for every pair, the columns needed at full precision;
:func:`convert_source` rebuilds it from the source's files and a test checks that it is unchanged.
"""

from __future__ import annotations

import gzip
import io
import re
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd

from bayes_cf.data.table import PairTable, validate_frame
from bayes_cf.errors import DataError

__all__ = ["SETS", "DEFAULT_LEADER_LENGTH", "convert_source", "load_fhwa"]

#: Named sets -> (the source's folder, leader class).
SETS = {"fhwa-hv": ("HV", "human"), "fhwa-acc": ("CAV", "acc")}
#: Leader length (m) assumed by the source's ``spacing``.
DEFAULT_LEADER_LENGTH = 5.0
BUNDLED = "fhwa_tgsim.csv.gz"
_NAME = re.compile(r"run-(\d+)-veh-(\d+)-pair-(\d+)\.csv$")
_KEEP = {"timestamp": "t", "xLeaderReal": "x_leader", "vLeaderReal": "v_leader", "aLeaderReal": "a_leader",
         "xFollowerReal": "x_follower", "vFollowerReal": "v_follower", "aFollowerReal": "a_follower",
         "follower_id": "follower_id", "leader_id": "leader_id", "run_no": "run"}


def convert_source(src_dir, out_file) -> Path:
    """Rebuild the bundled compact copy from the source folder (with ``HV/`` and ``CAV/``)."""
    src_dir, out_file = Path(src_dir), Path(out_file)
    parts = []
    for set_name, (folder, _) in SETS.items():
        files = sorted((src_dir / folder).glob("*.csv"),
                       key=lambda f: tuple(int(x) for x in _NAME.search(f.name).groups()))
        for f in files:
            run, fol, pair = _NAME.search(f.name).groups()
            d = pd.read_csv(f)
            missing = [c for c in _KEEP if c not in d.columns]
            if missing:
                raise DataError(f, "required column is missing", column=missing[0])
            d = d[list(_KEEP)].rename(columns=_KEEP)
            d.insert(0, "pair", int(pair))
            d.insert(0, "set", set_name)
            parts.append(d)
    table = pd.concat(parts, ignore_index=True)
    buf = io.StringIO()
    table.to_csv(buf, index=False, float_format="%.10g", lineterminator="\n")
    from bayes_cf.runfolder import atomic_file

    with atomic_file(out_file) as raw, gzip.GzipFile(filename="", fileobj=raw, mode="wb", mtime=0,
                                                     compresslevel=9) as fh:  # no name, no time: reproducible
        fh.write(buf.getvalue().encode())
    return out_file


def _read_bundled() -> pd.DataFrame:
    with resources.files("bayes_cf.data").joinpath("bundled", BUNDLED).open("rb") as fh:
        return pd.read_csv(io.BytesIO(gzip.decompress(fh.read())))


def load_fhwa(name: str = "fhwa-hv", leader_length: float = DEFAULT_LEADER_LENGTH) -> PairTable:
    """Load a bundled FHWA set at its native 10 Hz.

    Parameters
    ----------
    name : {"fhwa-hv", "fhwa-acc"}
    leader_length : float
        The leader's length in metres used to compute the gap (default 5.0, the source's own choice).
    """
    if name not in SETS:
        raise DataError(name, f"unknown bundled set (one of {', '.join(SETS)})")
    if not leader_length >= 0:
        raise DataError(name, f"leader_length must be non-negative, got {leader_length}")
    raw = _read_bundled()
    raw = raw[raw["set"] == name].reset_index(drop=True)
    prefix = "hv" if name == "fhwa-hv" else "acc"
    pair_id = prefix + "-" + raw["pair"].astype(str)
    frame = pd.DataFrame({
        "pair_id": pair_id,
        "t": raw["t"].to_numpy(np.float64),
        "s": (raw["x_leader"] - raw["x_follower"] - leader_length).to_numpy(np.float64),
        "dv": (raw["v_follower"] - raw["v_leader"]).to_numpy(np.float64),
        "v": raw["v_follower"].to_numpy(np.float64),
        "a": raw["a_follower"].to_numpy(np.float64),
        "p": raw["x_follower"].to_numpy(np.float64),
        "p_leader": raw["x_leader"].to_numpy(np.float64),
        "v_leader": raw["v_leader"].to_numpy(np.float64),
        "a_leader": raw["a_leader"].to_numpy(np.float64),
        "leader_length": float(leader_length),
    })
    dt = validate_frame(frame, f"{name} (bundled)")
    first = raw.assign(pair_id=pair_id).groupby("pair_id", sort=False).first()
    meta = pd.DataFrame({
        "source": name,
        "recording": "run-" + first["run"].astype(str),
        "follower_id": first["follower_id"].astype(str),
        "leader_id": first["leader_id"].astype(str),
        "vehicle_class": "unknown",
        "leader_class": SETS[name][1],
    }, index=first.index)
    return PairTable(frame, meta, round(dt, 6), name=name,
                     info={"native_dt": round(dt, 6), "leader_length_m": float(leader_length),
                           "licence": "Apache-2.0", "provenance": "FHWA field data (bundled)"})
