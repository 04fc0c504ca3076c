"""Named synthetic sources: seeded, cached truths that every command takes as ``--data``.

``load("synthetic:idm-se")`` (or ``--data synthetic:idm-se`` on the command line) gives ten hours of
followers driving a known IDM plus a known residual, behind the bundled ``fhwa-hv`` leaders (recorded,
0.8 h) and generated leaders (300 s each, with stop-and-go: 0.5 episodes per minute down to 0-3 m/s).
Options follow a ``?``: ``synthetic:idm-gibbs?hours=2&seed=3`` (parsed, never evaluated); ``sigma_v`` and
``sigma_p`` (default 0) give the records the multi-state likelihood's observation noise of speed (m/s) and
position (m) (:func:`~bayes_cf.dynamics.simulate_truth`), without which the positions are the exact integral
of the speeds and that likelihood's noise terms have no lower bound; ``glitch_rate`` (default 0) and
``glitch_size`` (0.2) plant jumps of ``+-glitch_size`` m/s and m in that share of the speed and position
updates (the heavy tail of real records; see :func:`~bayes_cf.dynamics.simulate_truth`). The table
carries its truth in ``info["truth"]`` (the IDM, the residual, the nugget, the seed) and per-step columns
``a_mean``, ``residual``, ``true_l`` and ``true_sigma``; the truth's model is the *oracle* of
:func:`bayes_cf.fitting.fit_oracle`.

The truths:

- ``idm-se``: IDM (v0 30 m/s, T 1.2 s, s0 2 m, a 1 m/s^2, b 1.5 m/s^2), SE residual with lengthscale 1 s
  and scale 0.3 m/s^2, nugget 0.1 m/s^2.
- ``idm-gibbs``: the same IDM, a Gibbs residual with the lengthscale and scale of :data:`GIBBS_FUNCTIONS`
  (short and large when close and closing in, long and small when far), nugget 0.1 m/s^2.

A table is simulated once per (name, hours, seed, generator version, and
:data:`~bayes_cf.settings.simulation_jitter` where it is not the default) and kept as parquet under
``$BAYES_CF_CACHE/synthetic`` (default ``~/.cache/bayes_cf``), written to a temporary folder and renamed
into place; a later load reads it (``info["synthetic_cache"]`` says ``hit`` or ``miss``).
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from bayes_cf import settings
from bayes_cf.data.registry import register_source
from bayes_cf.data.table import PairTable
from bayes_cf.dynamics.idm import IDMParams
from bayes_cf.dynamics.synthetic import Residual, simulate_truth
from bayes_cf.errors import DataError
from bayes_cf.provenance import publish_cache_folder

__all__ = ["GIBBS_FUNCTIONS", "TRUTHS", "load_synthetic", "parse_source", "truth_scales"]

#: Bumped whenever the generator changes, so that stale cache entries are not read.
VERSION = 1
PREFIX = "synthetic:"
GENERATED_SECONDS = 300.0
STOP_AND_GO = 0.5


def _xp(x):
    import torch

    return torch if isinstance(x, torch.Tensor) else np


def gibbs_lengthscale(s, dv, v):
    """Lengthscale (s): 0.6 s at small gaps, 1.2 s at 40 m, rising to 1.8 s beyond about 70 m."""
    xp = _xp(s)
    return 0.6 + 1.2 / (1.0 + xp.exp(-(s - 40.0) / 10.0))


def gibbs_sigma(s, dv, v):
    """Scale (m/s^2): 0.15 when the closing speed is nil, up to 0.45 when closing in or falling back fast."""
    xp = _xp(s)
    return 0.15 + 0.3 * xp.tanh(xp.sqrt(dv * dv + 0.01) / 2.0)


#: The named lengthscale and scale functions of a Gibbs truth (they work on NumPy arrays and torch tensors).
GIBBS_FUNCTIONS = {"idm-gibbs": (gibbs_lengthscale, gibbs_sigma)}

#: The named truths: the IDM, the residual process and the nugget standard deviation (m/s^2).
TRUTHS = {
    "idm-se": {"idm": IDMParams(), "residual": Residual("se", lengthscale=1.0, sigma=0.3), "nugget": 0.1},
    "idm-gibbs": {"idm": IDMParams(), "residual": Residual("gibbs", lengthscale_fn=gibbs_lengthscale,
                                                           sigma_fn=gibbs_sigma), "nugget": 0.1},
}
OPTIONS = {"hours": 10.0, "seed": 0, "sigma_v": 0.0, "sigma_p": 0.0, "glitch_rate": 0.0, "glitch_size": 0.2}
#: Options that are left out of a source's label and cache key at their default: a table's name states only
#: the observation noise it adds.
_QUIET_DEFAULTS = ("sigma_v", "sigma_p", "glitch_rate", "glitch_size")


def truth_scales(name: str):
    """The ``(lengthscale_fn, sigma_fn)`` of a named Gibbs truth."""
    if name not in GIBBS_FUNCTIONS:
        raise KeyError(f"no Gibbs truth named {name!r} (known: {', '.join(GIBBS_FUNCTIONS)})")
    return GIBBS_FUNCTIONS[name]


def parse_source(source: str) -> tuple[str, dict]:
    """``"synthetic:idm-se?hours=2&seed=1"`` -> ``("idm-se", {"hours": 2.0, "seed": 1, "sigma_v": 0.0,
    "sigma_p": 0.0})`` (defaults filled)."""
    body = source[len(PREFIX):] if source.startswith(PREFIX) else source
    name, _, query = body.partition("?")
    if name not in TRUTHS:
        raise DataError(source, f"unknown synthetic source {name!r} (known: {', '.join(TRUTHS)})")
    opts = dict(OPTIONS)
    for item in filter(None, query.split("&")):
        key, eq, value = item.partition("=")
        if key not in OPTIONS or not eq:
            raise DataError(source, f"unknown synthetic option {item!r} (known: {', '.join(OPTIONS)}, as key=value)")
        opts[key] = _option(source, key, value)
    return name, opts


def _option(source, key, value):
    try:
        x = int(value) if key == "seed" else float(value)
    except ValueError:
        raise DataError(source, f"option {key} must be a number, got {value!r}") from None
    if key == "hours" and not (math.isfinite(x) and 0 < x <= 1000):
        raise DataError(source, f"option hours must be in (0, 1000], got {value}")
    if key == "seed" and not 0 <= x < 2 ** 32:
        raise DataError(source, f"option seed must be in [0, 2^32), got {value}")
    if key in ("sigma_v", "sigma_p") and not (math.isfinite(x) and 0 <= x < 1):
        raise DataError(source, f"option {key} (observation noise, m/s or m) must be in [0, 1), got {value}")
    if key == "glitch_rate" and not (math.isfinite(x) and 0 <= x < 1):
        raise DataError(source, f"option glitch_rate (share of steps) must be in [0, 1), got {value}")
    if key == "glitch_size" and not (math.isfinite(x) and 0 < x <= 100):
        raise DataError(source, f"option glitch_size (m/s and m) must be in (0, 100], got {value}")
    return x


def load_synthetic(source: str, hours: float | None = None, seed: int | None = None, cache: bool = True,
                   cache_dir=None) -> PairTable:
    """The named synthetic table (see the module's text); ``hours`` and ``seed`` override the source's."""
    name, opts = parse_source(source)
    if hours is not None:
        opts["hours"] = _option(source, "hours", hours)
    if seed is not None:
        opts["seed"] = _option(source, "seed", seed)
    named = {k: v for k, v in opts.items() if not (k in _QUIET_DEFAULTS and v == OPTIONS[k])}
    label = f"{PREFIX}{name}?" + "&".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                                          for k, v in named.items())
    keyed = dict(named)
    jitter = settings.simulation_jitter.value()
    if jitter != settings.simulation_jitter.initial:   # the truth's draws depend on it
        keyed["simulation_jitter"] = jitter
    key = hashlib.sha256(json.dumps({"name": name, **keyed, "version": VERSION}, sort_keys=True).encode()).hexdigest()
    if cache:
        from bayes_cf.data.highd import default_cache_dir

        entry = Path(cache_dir or default_cache_dir()) / "synthetic" / f"{name}-{key[:16]}"
        if (entry / "done.json").exists():
            info = json.loads((entry / "done.json").read_text())
            frame, meta = pd.read_parquet(entry / "frame.parquet"), pd.read_parquet(entry / "meta.parquet")
            return PairTable(frame, meta, info["dt"], name=label, info={**info["info"], "synthetic_cache": "hit"})
    table = _simulate(name, opts, label)
    if cache:
        _store(entry, table)
        table.info["synthetic_cache"] = "miss"
    return table


def _simulate(name: str, opts: dict, label: str) -> PairTable:
    from bayes_cf.data.fhwa import load_fhwa
    from bayes_cf.data.resample import downsample

    truth = {**TRUTHS[name], "speed_noise": opts["sigma_v"], "position_noise": opts["sigma_p"],
             "glitch_rate": opts["glitch_rate"], "glitch_size": opts["glitch_size"]}
    seed = int(opts["seed"])
    leaders = downsample(load_fhwa("fhwa-hv"), 0.2, "take")
    total = opts["hours"] * 3600.0
    recorded_s = float(leaders.durations().sum())
    parts = []
    if total < recorded_s:  # a few hours' worth of the recorded leaders, chosen with the seed
        rng = np.random.default_rng([seed, 0x5EED])
        ids = list(leaders.meta.index)
        order = rng.permutation(len(ids))
        dur = leaders.durations()
        keep, acc = [], 0.0
        for i in order:
            if acc >= total:
                break
            keep.append(ids[i])
            acc += float(dur[ids[i]])
        parts.append(("rec", simulate_truth(leaders=leaders.subset(keep), seed=seed, **truth)))
    else:
        parts.append(("rec", simulate_truth(leaders=leaders, seed=seed, **truth)))
        n_gen = int(math.ceil((total - recorded_s) / GENERATED_SECONDS - 1e-9))
        if n_gen > 0:
            parts.append(("gen", simulate_truth(n_pairs=n_gen, duration=GENERATED_SECONDS, seed=seed + 1,
                                                stop_and_go=STOP_AND_GO, **truth)))
    frames, metas = [], []
    for prefix, t in parts:
        f = t.frame.copy()
        f["pair_id"] = prefix + "-" + f["pair_id"].astype(str)
        m = t.meta.copy()
        m.index = pd.Index([f"{prefix}-{i}" for i in m.index], name="pair_id")
        frames.append(f)
        metas.append(m)
    info = {"truth": {**parts[0][1].info["truth"], "source": name, "hours": float(opts["hours"]), "seed": seed,
                      "leaders": "fhwa-hv recorded, then generated with stop-and-go",
                      "collisions": sum(t.info["truth"]["collisions"] for _, t in parts)}}
    if opts["glitch_rate"] > 0:
        info["truth"]["glitches"] = {"rate": opts["glitch_rate"], "size": opts["glitch_size"],
                                     **{k: sum(t.info["truth"]["glitches"][k] for _, t in parts)
                                        for k in ("speed", "position")}}
    return PairTable(pd.concat(frames, ignore_index=True), pd.concat(metas), 0.2, name=label, info=info)


def _store(entry: Path, table: PairTable) -> None:
    def write(tmp: Path) -> None:
        table.frame.to_parquet(tmp / "frame.parquet", index=False)
        table.meta.to_parquet(tmp / "meta.parquet")
        (tmp / "done.json").write_text(json.dumps({"dt": table.dt, "info": table.info}))

    publish_cache_folder(entry, write)  # an unwritable cache is not an error; the next load simulates again


register_source("synthetic", load_synthetic, ("hours", "seed", "cache", "cache_dir"))
