"""Shared fixtures: small tables made here, written as files the loaders read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "fhwa-tgsim"


def canonical_frame(n_pairs: int = 2, steps: int = 60, dt: float = 0.1, seed: int = 0) -> pd.DataFrame:
    """A consistent canonical frame: leader and follower kinematics integrated exactly (``seed`` shifts
    the phase of the accelerations)."""
    rows = []
    for i in range(n_pairs):
        i = i + seed
        t = np.arange(steps) * dt + 3.0
        al = 0.3 * np.sin(t / 2.0 + i)
        vl = 15.0 + np.cumsum(al) * dt
        pl = 100.0 + np.cumsum(vl) * dt
        a = 0.3 * np.sin(t / 2.0 + i + 0.4)
        v = 15.5 + np.cumsum(a) * dt
        p = pl[0] - 4.5 - 20.0 + np.cumsum(v) * dt - v[0] * dt
        p = p - (p[0] - (pl[0] - 4.5 - 20.0))
        s = pl - 4.5 - p
        rows.append(pd.DataFrame({"pair_id": f"P{i - seed}", "t": t, "s": s, "dv": v - vl, "v": v, "a": a, "p": p,
                                  "p_leader": pl, "v_leader": vl, "a_leader": al, "leader_length": 4.5}))
    return pd.concat(rows, ignore_index=True)


@pytest.fixture
def frame():
    return canonical_frame()


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("BAYES_CF_CACHE", str(d))
    return d


@pytest.fixture(scope="session")
def quick_demo(tmp_path_factory):
    """The quick demo study, run once per session: ``(out_dir, summary)``."""
    from bayes_cf.demo import run_demo

    out = tmp_path_factory.mktemp("quick-demo") / "demo"
    return out, run_demo(out=out, quick=True, seed=0, quiet=True)


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's ``--dist loadgroup`` every test of the session's quick demo runs on one worker, so
    the demo is built once; the other tests are spread one by one."""
    for item in items:
        if "quick_demo" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("quick_demo"))


@pytest.fixture(scope="session", autouse=True)
def _one_torch_thread_per_worker():
    """Two pytest-xdist workers on two cores: one torch thread each, not two (oversubscribed, each would spin)."""
    import os

    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch

        torch.set_num_threads(1)
    yield
