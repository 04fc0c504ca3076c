"""How often does a fitted model's platoon collide? The grid's platoon, repeated over platoon seeds.

A grid cell drives one 100-vehicle, 1,000 s platoon (its seed is the cell's): one draw of the residual for
every follower. Its contact count is one sample of a rare event, so "no contact" in one platoon says little
about the next. This script loads the fitted model of each cell of a grid folder (``cells/*/run``) and
drives the same platoon (the cell's protocol: followers, duration, conditioning, acceleration bounds;
the default leader inside the model's training speeds) with ``--seeds`` residual seeds, the oracle's
cell beside the fitted ones when the grid has one (a synthetic truth). One JSON line per cell: the
platoons with a contact, the contacts and followers in contact per seed, the smallest gap and the last
follower's speed amplification over the seeds::

    cd benchmarks && ../.venv/bin/python platoon_seeds.py ../runs/synthetic-idm-gibbs --seeds 10
    ../.venv/bin/python platoon_seeds.py ../reports/demo --cells closed-loop idm-se-map --seeds 10

Seed ``k`` of a cell is the platoon ``cell seed + k`` (seed 0 is the grid's own platoon, reproduced).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from common import emit


def _cells(folder: Path, patterns: list[str]) -> list[Path]:
    """The cell folders under ``folder`` (a grid's output or a single cell) whose name holds one of
    ``patterns`` (all when none), the oracle's first."""
    cells = [folder] if (folder / "cell.json").exists() else [p.parent for p in folder.glob("cells/*/cell.json")]
    cells = [c for c in cells if not patterns or any(p in c.name for p in patterns)]
    return sorted(cells, key=lambda c: (not c.name.startswith("oracle"), c.name))


def one(cell: Path, seeds: int) -> dict:
    from bayes_cf.fitting import load_fitted
    from bayes_cf.simulate import PhysicalLimits, simulate_platoon

    rec = json.loads((cell / "cell.json").read_text())
    if rec.get("status") != "done":
        return {"cell": cell.name, "status": rec.get("status")}
    proto = rec["protocol"]
    model = load_fitted(cell / "run")
    limits = PhysicalLimits(a_min=proto.get("a_min", -9.0), a_max=proto.get("a_max", 5.0))
    t0 = time.perf_counter()
    contacts, followers, min_gap, amp = [], [], [], []
    for k in range(seeds):
        pl = simulate_platoon(model, n_vehicles=proto["platoon_vehicles"], duration=proto["platoon_duration"],
                              seed=rec["seed"] + k, conditioning=proto.get("conditioning", "exact"), limits=limits)
        contacts.append(int(pl.info["collisions"]))
        followers.append(int(pl.info["vehicles_collided"]))
        min_gap.append(float(pl.info["min_gap"]))
        amp.append(float(pl.string_stability()["amplification"].iloc[-1]))
    grid_platoon = rec.get("platoon") or {}
    return {"cell": cell.name, "model": rec.get("model"), "seed": rec["seed"], "platoons": seeds,
            "platoons_with_contact": sum(c > 0 for c in contacts), "contacts": sum(contacts),
            "contacts_by_seed": contacts, "followers_in_contact_by_seed": followers,
            "min_gap": round(min(min_gap), 3), "amplification_mean": round(sum(amp) / seeds, 3),
            "amplification_range": [round(min(amp), 3), round(max(amp), 3)],
            "reproduces_grid": contacts[0] == grid_platoon.get("collisions"),
            "seconds_per_platoon": round((time.perf_counter() - t0) / seeds, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path, help="grid output folders (or cell folders)")
    ap.add_argument("--seeds", type=int, default=10, help="platoons per cell (default 10)")
    ap.add_argument("--cells", nargs="*", default=[], help="only cells whose folder name holds one of these")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    for folder in args.folders:
        cells = _cells(folder, args.cells)
        if not cells:
            raise SystemExit(f"{folder}: no grid cell here (cells/*/cell.json)")
        for cell in cells:
            emit(bench="platoon_seeds", folder=folder.name, **one(cell, args.seeds))


if __name__ == "__main__":
    main()
