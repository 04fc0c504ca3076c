"""Running NUTS and SVI on the model with its priors: chains, guides, progress, failures kept per chain.

Both take the one Pyro model, ``CarFollowingModel.model(batch, obs, priors=...)``. NUTS runs either on the
closed-form potential of that model (``sampler = "lean"``, :mod:`bayes_cf.fitting.potentials`, for a
residual with a closed form under either likelihood) or on the traced model itself
(``sampler = "pyro"``). Each returns ``(draws, sample_stats, chain_errors)`` with draws of the latent sites as
NumPy arrays ``(chain, draw, ...)``.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pyro
import torch
from pyro.infer import MCMC

from bayes_cf import settings
from bayes_cf.fitting.nuts import RecordingNUTS, nuts_chain
from bayes_cf.fitting.potentials import potential_for, supports
from bayes_cf.linalg import quiet_jitter
from bayes_cf.model import CarFollowingModel, ModelBatch
from bayes_cf.model.priors import HIERARCHY_SITES, Priors

__all__ = ["bayes_model", "is_latent", "lean", "run_nuts", "run_svi"]


def bayes_model(model: CarFollowingModel, priors: Priors, learn_network: bool = False):
    """The model with its priors as a Pyro callable ``f(batch, obs=True)`` (scoring the batch's observations
    unless told otherwise); with ``learn_network`` the Gibbs residual's context network is a Pyro parameter
    (a point mass that SVI learns with the rest)."""
    network = learn_network and model.mean.uses_scales

    def with_priors(batch, obs=True):
        if network:
            pyro.module("context", model.mean.context)
            pyro.module("heads", model.mean.heads)
        return model.model(batch, obs, priors=priors)

    return with_priors


def is_latent(site: str) -> bool:
    """Whether a site is one of the priors' (``z_<name>`` or the hierarchy's)."""
    return site.startswith("z_") or site in HIERARCHY_SITES


def lean(model: CarFollowingModel, ns) -> bool:
    """Whether NUTS runs on the closed-form potential."""
    return ns.sampler == "lean" and supports(model)


def _tty() -> bool:
    return sys.stderr.isatty()


def run_nuts(model: CarFollowingModel, priors: Priors, batch: ModelBatch, ns, seed: int, quiet: bool):
    """``ns.chains`` chains of NUTS, each seeded (``seed * 1009 + chain``): one after another, or on the lean path
    ``ns.workers`` at a time in worker processes (the same draws)."""
    if lean(model, ns):
        from threadpoolctl import threadpool_limits

        # BLAS on one thread: the matrices are one segment long (T x T), where a second thread only adds
        # synchronisation, and on a busy machine several times the work
        threads = torch.get_num_threads()
        torch.set_num_threads(1)      # the same for torch's batched factorisations (Student-t noise)
        try:
            with threadpool_limits(limits=1, user_api="blas"):
                return _lean_chains(model, priors, batch, ns, seed, quiet)
        finally:
            torch.set_num_threads(threads)
    return _traced_chains(model, priors, batch, ns, seed, quiet)


def _start(pot, rng) -> np.ndarray:
    """A starting point in the support: Pyro's init_to_uniform radius, in the standardised space."""
    q0 = rng.uniform(-2.0, 2.0, pot.dim)
    for _ in range(100):
        if math.isfinite(pot(q0)[0]):
            break
        q0 = rng.uniform(-2.0, 2.0, pot.dim)
    return q0


def _lean_chain(pot, ns, seed: int, chain: int, progress: bool):
    """One chain on the closed-form potential: ``(sites, stats)``, or ``None`` and the error. Under Student-t
    noise the chain has its own precision weights, drawn by Gibbs steps after every transition
    (:mod:`bayes_cf.fitting.student_t_gibbs`)."""
    from functools import partial

    from bayes_cf.fitting.student_t_gibbs import augmented, chain_copy, gibbs_update

    between = None
    if augmented(pot):
        pot = chain_copy(pot)
        between = partial(gibbs_update, pot)
    q0 = _start(pot, np.random.default_rng(seed * 1009 + chain))
    try:
        draws, st, _ = nuts_chain(pot, q0, ns.warmup, ns.draws, seed=seed * 1009 + chain,
                                  target_accept=ns.target_accept, max_tree_depth=ns.max_tree_depth,
                                  dense_mass=ns.dense_mass, progress=progress, between=between)
    except Exception as exc:  # one failing chain does not lose the others' draws
        return None, {"chain": chain, "error": f"{type(exc).__name__}: {exc}"}
    return (pot.draws_to_sites(draws), st), None


def _chain_task(args):
    """A chain in a worker process (BLAS on one thread there too), under the caller's
    :func:`bayes_cf.settings.snapshot`."""
    from threadpoolctl import threadpool_limits

    pot, ns, seed, chain, snap = args
    torch.set_num_threads(1)
    with threadpool_limits(limits=1, user_api="blas"), settings.applied(snap):
        return _lean_chain(pot, ns, seed, chain, False)


def _parallel_ok(ns) -> bool:
    """Chains in worker processes: asked for, and possible (a daemonic process, such as a Dask worker, cannot
    start processes of its own: there the chains run one after another, with the same draws)."""
    import multiprocessing

    return ns.workers > 1 and ns.chains > 1 and not multiprocessing.current_process().daemon


def _lean_chains(model, priors, batch, ns, seed, quiet):
    return _potential_chains(potential_for(model, priors, batch), ns, seed, quiet)


def _potential_chains(pot, ns, seed, quiet):
    """The chains on a closed-form potential ``pot``, in worker processes where :func:`_parallel_ok`:
    ``(draws, stats, errors)``."""
    if _parallel_ok(ns):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(ns.workers, ns.chains), mp_context=multiprocessing.get_context("spawn")) as ex:
            snap = settings.snapshot()
            results = list(ex.map(_chain_task, [(pot, ns, seed, c, snap) for c in range(ns.chains)]))
    else:
        results = [_lean_chain(pot, ns, seed, c, not quiet and _tty()) for c in range(ns.chains)]
    chains = [r for r, _ in results if r is not None]
    errors = [e for _, e in results if e is not None]
    if not chains:
        raise RuntimeError(f"every NUTS chain failed: {errors}")
    post = {k: np.stack([ch[k] for ch, _ in chains]) for k in chains[0][0]}
    return post, {k: np.stack([st[k] for _, st in chains]) for k in chains[0][1]}, errors


def _traced_chains(model, priors, batch, ns, seed, quiet):
    fn = bayes_model(model, priors)
    chains, stats, errors = [], [], []
    for c in range(ns.chains):
        pyro.set_rng_seed(seed * 1009 + c)
        kernel = RecordingNUTS(fn, target_accept_prob=ns.target_accept, max_tree_depth=ns.max_tree_depth,
                               jit_compile=ns.jit, ignore_jit_warnings=True)
        mcmc = MCMC(kernel, num_samples=ns.draws, warmup_steps=ns.warmup, num_chains=1,
                    disable_progbar=quiet or not _tty())
        try:
            with quiet_jitter():  # jitter on extreme warm-up proposals is expected
                mcmc.run(batch)
        except Exception as exc:  # one failing chain does not lose the others' draws
            errors.append({"chain": c, "error": f"{type(exc).__name__}: {exc}"})
            continue
        chains.append({k: v.detach().numpy() for k, v in mcmc.get_samples().items()})
        stats.append(kernel.stats[-ns.draws:])
    if not chains:
        raise RuntimeError(f"every NUTS chain failed: {errors}")
    post = {k: np.stack([ch[k] for ch in chains]) for k in chains[0]}
    return post, {k: np.array([[s[k] for s in st] for st in stats]) for k in stats[0][0]}, errors


GUIDES = {"normal": "AutoNormal", "lowrank": "AutoLowRankMultivariateNormal",
          "multivariate_normal": "AutoMultivariateNormal", "delta": "AutoDelta"}


def run_svi(model: CarFollowingModel, priors: Priors, batch: ModelBatch, ss, seed: int, quiet: bool):
    """SVI with the spec's autoguide; the Gibbs context network is learned jointly (a point mass).

    Returns draws of the fitted guide as one "chain" (one draw for the point-mass guide) and the loss per step.
    """
    from pyro.infer import SVI, Trace_ELBO, autoguide

    pyro.clear_param_store()
    pyro.set_rng_seed(seed)
    fn = bayes_model(model, priors, learn_network=True)
    guide = getattr(autoguide, GUIDES[ss.guide])(pyro.poutine.block(fn, hide=[model.site]))
    svi = SVI(fn, guide, pyro.optim.ClippedAdam({"lr": ss.lr}), Trace_ELBO())
    losses = []
    bar = None
    if not quiet and _tty():
        from tqdm import tqdm
        bar = tqdm(total=ss.steps, desc=f"svi ({ss.guide})", unit="step", leave=False)
    for i in range(ss.steps):
        losses.append(float(svi.step(batch)))
        if bar is not None:
            bar.update(1)
            if i % 50 == 0:
                bar.set_postfix(elbo=f"{-losses[-1]:.1f}")
    if bar is not None:
        bar.close()
    n = 1 if ss.guide == "delta" else ss.draws
    # Predictive runs the model forward at each guide draw, observation site included: a jitter of 1e-10 on a
    # smooth kernel there is expected (as in the chains and in the scoring of the draws), not the user's business
    with torch.no_grad(), quiet_jitter():
        samples = pyro.infer.Predictive(fn, guide=guide, num_samples=n, return_sites=None)(batch, obs=None)
    post = {k: v.detach().numpy()[None] for k, v in samples.items() if is_latent(k)}
    return post, {"elbo": np.array(losses)}, []
