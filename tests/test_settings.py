"""The numerical knobs hold wherever the library runs the work of a call: in the calling thread, in the
rollouts' thread pool, in the NUTS chains' worker processes and on Dask workers."""

import contextvars
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from bayes_cf import settings


def test_snapshot_is_plain_and_applied_restores_it():
    import pickle

    with settings.simulation_jitter(1e-3), settings.gp_dtype(torch.float32):
        snap = settings.snapshot()
    assert snap == {"gp_dtype": "float32", "cholesky_jitter": 1e-10, "cholesky_max_tries": 6,
                    "simulation_jitter": 1e-3}
    assert pickle.loads(pickle.dumps(snap)) == snap
    assert settings.simulation_jitter.value() == 1e-6
    with settings.applied(snap):
        assert settings.gp_dtype.value() is torch.float32 and settings.simulation_jitter.value() == 1e-3
    assert settings.gp_dtype.value() is torch.float64 and settings.simulation_jitter.value() == 1e-6


def test_applied_refuses_unknown_and_invalid_values():
    with pytest.raises(ValueError, match="unknown settings nugget"):
        with settings.applied({"nugget": 1.0}):
            pass
    with pytest.raises(ValueError, match="must be positive"):
        with settings.applied({"simulation_jitter": -1.0}):
            pass


def test_a_block_holds_in_a_copied_context_and_not_beyond_it():
    with settings.cholesky_jitter(1e-4):
        ctx = contextvars.copy_context()
    assert settings.cholesky_jitter.value() == 1e-10
    assert ctx.run(settings.cholesky_jitter.value) == 1e-4


# ---------------------------------------------------------------- the rollouts' thread pool

def test_a_knob_holds_in_the_rollout_pool_threads():
    from bayes_cf.simulate.rollout import _run_chunks

    seen = {}

    def work(span, one_thread=False):
        seen[span] = (settings.simulation_jitter.value(), one_thread)

    with settings.simulation_jitter(1e-3):
        _run_chunks(work, [(0, 1), (1, 2), (2, 3)], workers=2)
    assert seen == {s: (1e-3, True) for s in [(0, 1), (1, 2), (2, 3)]}


@pytest.fixture(scope="module")
def idm_se():
    from bayes_cf.data import load
    from bayes_cf.fitting import fit_map
    from bayes_cf.specs import MODELS_DIR, InferenceSpec, load_model_spec

    data = load("fhwa-hv")
    inf = InferenceSpec.from_dict({"method": "map", "map": {"max_epochs": 2}, "split": {"n_test": 5}})
    r = fit_map(load_model_spec(MODELS_DIR / "idm-se.toml"), inf, data, quiet=True)
    return r.model, data.subset(r.split["test"][:2])


def test_simulation_jitter_reaches_every_chunk_of_a_rollout(idm_se):
    """Chunks on two threads give what the same chunks in the calling thread give under the same knob (to the
    last bit) and what one chunk gives (to rounding), and the knob changes the rollouts (so the threads did
    use it)."""
    from bayes_cf.simulate import simulate_rollouts

    model, test = idm_se
    kw = dict(samples=6, horizon=4.0, every=10.0, seed=3)
    base = simulate_rollouts(model, test, chunk=6, workers=1, **kw)
    with settings.simulation_jitter(0.5):
        one = simulate_rollouts(model, test, chunk=10 ** 6, workers=1, **kw)
        here = simulate_rollouts(model, test, chunk=6, workers=1, **kw)
        pool = simulate_rollouts(model, test, chunk=6, workers=2, **kw)
    assert len(one.starts) >= 2  # so chunk=6 (one start's rollouts) makes two chunks or more
    assert not np.allclose(here.sim["a"], base.sim["a"], atol=1e-6)
    for k in ("a", "v", "s"):
        assert np.array_equal(here.sim[k], pool.sim[k]), k
        np.testing.assert_allclose(pool.sim[k], one.sim[k], rtol=0, atol=1e-9, err_msg=k)


# ---------------------------------------------------------------- NUTS chains in spawned processes

class KnobProbe:
    """A standard normal potential in one dimension whose sites report the knobs the chain ran under."""

    dim = 1

    def __call__(self, q):
        q = np.asarray(q, dtype=float)
        return 0.5 * float(q @ q), q

    def draws_to_sites(self, draws):
        snap = settings.snapshot()
        n = len(draws)
        return {"q": np.asarray(draws)[:, 0], "simulation_jitter": np.full(n, snap["simulation_jitter"]),
                "gp_dtype_is_32": np.full(n, snap["gp_dtype"] == "float32")}


@pytest.mark.parametrize("workers", [1, 2], ids=["in-process", "spawned"])
def test_a_knob_holds_in_the_nuts_chain_processes(workers):
    from bayes_cf.fitting.samplers import _parallel_ok, _potential_chains

    ns = SimpleNamespace(chains=2, workers=workers, warmup=10, draws=4, target_accept=0.8, max_tree_depth=3,
                         dense_mass=False)
    assert _parallel_ok(ns) == (workers > 1)
    with settings.simulation_jitter(1e-3), settings.gp_dtype(torch.float32):
        post, _, errors = _potential_chains(KnobProbe(), ns, seed=0, quiet=True)
    assert not errors
    assert post["simulation_jitter"].shape == (2, 4)
    assert (post["simulation_jitter"] == 1e-3).all() and post["gp_dtype_is_32"].all()


# ---------------------------------------------------------------- Dask workers

def test_a_knob_holds_on_a_dask_worker_process():
    distributed = pytest.importorskip("distributed")

    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        with settings.simulation_jitter(1e-3):
            plain = client.submit(settings.snapshot, pure=False).result()
            carried = client.submit(settings.carried(settings.snapshot), pure=False).result()
    assert plain["simulation_jitter"] == 1e-6  # a worker does not share the caller's context
    assert carried == {"gp_dtype": "float64", "cholesky_jitter": 1e-10, "cholesky_max_tries": 6,
                       "simulation_jitter": 1e-3}


def test_a_knob_holds_in_the_cells_of_a_grid_on_dask(tmp_path):
    """The grid's workers compute (and record) each cell under the caller's knobs."""
    from bayes_cf.data import load
    from bayes_cf.experiment import Protocol, grid_cells, run_grid
    from bayes_cf.specs import INFERENCE_DIR, MODELS_DIR, load_model_spec

    cells, _ = grid_cells([load_model_spec(MODELS_DIR / "idm-se.toml")], [INFERENCE_DIR / "map.toml"], seeds=[0],
                          max_epochs=1)
    tiny = Protocol(samples=4, platoon_vehicles=2, platoon_duration=60.0, example_rollouts=2)
    with settings.cholesky_jitter(1e-9):
        res = run_grid(cells, load("fhwa-hv"), tmp_path / "grid", tiny, workers=1, quiet=True)
    [rec] = res.records
    assert rec["status"] == "done", rec.get("error")
    assert rec["depends_on"]["settings"]["cholesky_jitter"] == 1e-9
