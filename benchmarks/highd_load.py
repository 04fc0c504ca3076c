"""Loading a realistic HighD-format recording: cold, cached, and beside a bare read of its tracks file.

    taskset -c 0 python benchmarks/highd_load.py [--vehicles 1000] [--minutes 20]

Prints JSON lines: rows per second cold and cached, and the ratio to ``pandas.read_csv`` of the same
tracks file (the floor any CSV loader pays).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import pandas as pd

from bayes_cf.data import load_highd
from bayes_cf.data.highd_format import write_recording
from bayes_cf.dynamics.traffic import simulate_tracks


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", type=int, default=1000)
    ap.add_argument("--minutes", type=float, default=20.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        tracks = simulate_tracks(n_vehicles=args.vehicles, duration=60 * args.minutes, seed=0)
        paths = write_recording(tmp / "highd", 1, tracks)
        rows = len(pd.read_csv(paths["tracks"], usecols=["id"]))
        size_mb = paths["tracks"].stat().st_size / 1e6

        t0 = time.perf_counter()
        pd.read_csv(paths["tracks"])
        t_ref = time.perf_counter() - t0

        t0 = time.perf_counter()
        cold = load_highd(tmp / "highd", cache_dir=tmp / "cache")
        t_cold = time.perf_counter() - t0

        t0 = time.perf_counter()
        warm = load_highd(tmp / "highd", cache_dir=tmp / "cache")
        t_warm = time.perf_counter() - t0
        assert warm.info["highd_cache"] == ["hit"] and cold.frame.equals(warm.frame)

    common = {"vehicles": args.vehicles, "minutes": args.minutes, "rows": rows, "tracks_mb": round(size_mb, 1),
              "pairs": len(cold)}
    print(json.dumps({"bench": "highd_load_cold", **common, "seconds": round(t_cold, 3),
                      "rows_per_s": round(rows / t_cold), "reference_read_csv_s": round(t_ref, 3),
                      "ratio_to_read_csv": round(t_cold / t_ref, 2), "target_s": 10.0}))
    print(json.dumps({"bench": "highd_load_cached", **common, "seconds": round(t_warm, 3),
                      "rows_per_s": round(rows / t_warm), "ratio_to_read_csv": round(t_warm / t_ref, 2),
                      "target_s": 1.0}))


if __name__ == "__main__":
    main()
