"""Stochastic rolling simulation (the paper's Algorithm 1), all rollouts as one batched program.

From a start step ``k0`` of a recorded pair, with the recorded history before it, every rollout at every
step of the horizon

1. runs the mean model on the simulated follower state against the recorded leader (the gap recomputed
   from the leader's recorded position, ``s = p_leader - leader_length - p``; DeepAR carries its hidden
   state, the MLP its delay window);
2. conditions the residual GP on that rollout's last ``H`` residuals (observed ``a - a_mean`` before the
   start, simulated after) and draws the next residual from ``N(mu, sigma^2)`` with
   ``mu = k*^T (K + N)^-1 r`` and ``sigma^2 = k** - k*^T (K + N)^-1 k*`` (the nugget is not added to
   the draw). ``N`` is diagonal per slot: ``sigma_0^2`` for a residual computed from the record, a jitter for
   one the simulation drew (``conditioning="exact"``, the default), or ``sigma_0^2`` for every slot
   (``conditioning="paper"``, the paper's Algorithm 1 taken literally, which under-disperses the draws:
   see :mod:`bayes_cf.likelihoods.conditioning`);
3. integrates ``v += a dt``, ``p += (v_old + v_new) dt / 2``.

The simulated states are latent; the record they are scored against carries the model's own observation
noise. By default (``observed="record"``) each rollout's states get a draw of the fitted observation noise
as the likelihood has it (:func:`observe`: the nugget on ``a``; under the multi-state likelihood the speed
and position noise of each step, accumulated along the path), so that the rollouts are draws of the
posterior predictive of the record; ``observed="latent"`` returns the latent states.

``residual="unconditioned"`` draws the residual with no history (the window's recorded slots carry no
information) and ``residual="off"`` drops it (the mean model alone, deterministic given the parameters):
with the default ``"conditioned"`` they decompose a score into what the mean, the residual's marginal
and its conditioning on the record contribute.

All rollouts of all starts of all pairs advance together; the conditioning is the sliding-window update
of :class:`~bayes_cf.likelihoods.SlidingConditioner` (per rollout for Gibbs, one shared matrix for a
stationary kernel with its own parameters). A stationary kernel fed by a network uses, for each rollout,
the means of the network's ``l`` and ``sigma`` over the conditioning window at the start, held for the
horizon (the batch-mean rule of training, applied to the window the rollout conditions on).

Physical outcomes are reported, not hidden (:mod:`bayes_cf.simulate.physics`): the applied acceleration
is bounded (default -9 to +5 m/s^2) and each clipped step counted; a rollout that would reach its recorded
leader stops at a zero gap behind it and the contact is recorded as a collision with its step and closing
speed (its mean model then sees the gap clamped at 0.1 m); a speed that would turn negative is clipped at
0 (the applied acceleration is then ``-v / dt``) and counted; and the steps whose context lies outside the
training data's 1st-99th percentiles are counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch

from bayes_cf import settings
from bayes_cf.data.table import PairTable
from bayes_cf.errors import DataError
from bayes_cf.likelihoods import CONDITIONING_RULES, SlidingConditioner, unobserved_variance
from bayes_cf.means import MeanOutput
from bayes_cf.simulate.physics import PhysicalLimits, bound_acceleration, outside_training, stop_behind

__all__ = ["FIRST_START", "OBSERVED", "RESIDUAL_MODES", "Rollouts", "default_history", "forecast_starts", "observe",
           "observation_noise", "simulate_rollouts", "STATES"]

STATES = ("a", "v", "s")
GAP_FLOOR = 0.1
#: What the rollouts do with the residual: condition it on the record (the protocol), draw it with no
#: history, or leave it out (the mean model alone).
RESIDUAL_MODES = ("conditioned", "unconditioned", "off")


def default_history(lengthscale: float, dt: float) -> int:
    """Steps of residual history: three lengthscales (where correlation has fallen below 1 %), 5..50."""
    if not math.isfinite(lengthscale):
        return 5
    return int(min(max(math.ceil(3.0 * lengthscale / dt), 5), 50))


@dataclass
class Rollouts:
    """Simulated trajectories and the truth, per forecast start.

    Attributes
    ----------
    starts : pandas.DataFrame
        One row per start: ``pair_id``, ``k0`` (step within the pair), ``t0`` (s).
    sim : dict of numpy.ndarray
        ``"a"``, ``"v"``, ``"s"``: ``(n_starts, samples, steps)``. ``a`` is the applied acceleration at
        steps ``k0 .. k0 + steps - 1``; ``v`` and ``s`` are the states one step later.
    truth : dict of numpy.ndarray
        The recorded ``a``, ``v``, ``s`` at the same steps, ``(n_starts, steps)``.
    scales : dict of numpy.ndarray
        The mean model's ``l`` and ``sigma`` along each rollout (when it predicts them).
    collided : numpy.ndarray
        ``(n_starts, samples)``: the rollout reached its leader (and was stopped behind it).
    speed_clipped : numpy.ndarray
        ``(n_starts, samples)``: steps at which the speed was clipped at 0.
    history, dt, seed : int, float, int
    events : dict of numpy.ndarray
        ``(n_starts, samples)`` each: ``bound_hits`` (steps whose acceleration was clipped to the limits),
        ``outside`` (steps whose context lay outside the training data's 1st-99th percentiles),
        ``contact_step`` (the first step of contact with the leader, -1 for none) and ``contact_speed``
        (the closing speed at that contact, m/s).
    """

    starts: pd.DataFrame
    sim: dict
    truth: dict
    scales: dict
    collided: np.ndarray
    speed_clipped: np.ndarray
    history: int
    dt: float
    seed: int
    events: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    @property
    def n_rollouts(self) -> int:
        return int(self.collided.size)

    def summary(self) -> dict:
        steps = int(self.sim["a"].shape[-1])
        ev = self.events
        speeds = ev["contact_speed"][ev["contact_step"] >= 0] if ev else np.array([])
        return {"starts": len(self.starts), "rollouts": self.n_rollouts, "steps": steps,
                "history": self.history, "collisions": int(self.collided.sum()),
                "collision_closing_speed_max": float(speeds.max()) if speeds.size else None,
                "speed_clipped_steps": int(self.speed_clipped.sum()),
                "bound_hits": int(ev["bound_hits"].sum()) if ev else 0,
                "outside_training_share": (float(ev["outside"].sum() / (self.n_rollouts * steps))
                                           if ev and self.info.get("training_range_known", True) else None),
                "seed": self.seed, "limits": self.info.get("limits"),
                "conditioning": self.info.get("conditioning", "exact"),
                "residual": self.info.get("residual", "conditioned"),
                "observed": self.info.get("observed", "latent"),
                "observation_noise": self.info.get("observation_noise")}


def forecast_starts(table: PairTable, first: int, every: float = 5.0, horizon: float = 10.0) -> pd.DataFrame:
    """Start steps every ``every`` seconds along each pair, from step ``first``, leaving a full horizon."""
    S = int(round(horizon / table.dt))
    E = max(int(round(every / table.dt)), 1)
    rows = []
    for pid, g in table.groups():
        n = len(g)
        for k0 in range(first, n - S, E):
            rows.append((pid, k0, float(g["t"].iloc[k0])))
    return pd.DataFrame(rows, columns=["pair_id", "k0", "t0"])


def _gather(table: PairTable, starts: pd.DataFrame, W: int, S: int):
    """Arrays of history, leader and truth for every start."""
    cols = {c: [] for c in ("ctx", "a_hist", "v0", "p0", "pl", "vl", "L", "ta", "tv", "ts")}
    groups = {pid: g for pid, g in table.groups()}
    for pid, k0 in zip(starts["pair_id"], starts["k0"]):
        g = groups[pid]
        ctx = g[["s", "dv", "v"]].to_numpy(np.float64)
        a, v, s, p = (g[c].to_numpy(np.float64) for c in ("a", "v", "s", "p"))
        pl, vl = g["p_leader"].to_numpy(np.float64), g["v_leader"].to_numpy(np.float64)
        cols["ctx"].append(ctx[k0 - W:k0])
        cols["a_hist"].append(a[k0 - W:k0])
        cols["v0"].append(v[k0])
        cols["p0"].append(p[k0])
        cols["pl"].append(pl[k0:k0 + S + 1])
        cols["vl"].append(vl[k0:k0 + S + 1])
        cols["L"].append(float(g["leader_length"].iloc[0]))
        cols["ta"].append(a[k0:k0 + S])
        cols["tv"].append(v[k0 + 1:k0 + S + 1])
        cols["ts"].append(s[k0 + 1:k0 + S + 1])
    return {k: np.asarray(v) for k, v in cols.items()}


def _expand_state(state, M: int):
    if state is None:
        return None
    if isinstance(state, tuple):  # LSTM (h, c): (layers, n, hidden)
        return tuple(x.repeat_interleave(M, dim=1) for x in state)
    return state.repeat_interleave(M, dim=0)


def _per_rollout(values, n0: int, M: int, dtype):
    """Draws ``(M,)`` -> one per rollout (rollout ``i * M + m`` uses draw ``m``)."""
    return torch.as_tensor(values, dtype=dtype).reshape(M).repeat(n0)


#: Seconds into each pair before the first start: room for up to 50 steps of history and a 10-step
#: warm-up at 5 Hz, so that every model is scored on the same starts.
FIRST_START = 12.0


def simulate_rollouts(model, table: PairTable, samples: int = 200, horizon: float = 10.0, every: float = 5.0,
                      history: int | None = None, seed: int = 0, starts: pd.DataFrame | None = None,
                      draws: dict | None = None, keep_scales: bool = True, first_start: float = FIRST_START,
                      chunk: int = 16384, workers: int | None = None, conditioning: str = "exact",
                      residual: str = "conditioned", limits: PhysicalLimits | None = None,
                      observed: str = "record") -> Rollouts:
    """Roll a fitted model forward from many starts, ``samples`` rollouts each.

    Parameters
    ----------
    model : CarFollowingModel
        A fitted model (put in eval mode here).
    table : PairTable
        The pairs to simulate (recorded leaders and the truth), at the model's step.
    samples : int
        Rollouts per start (the protocol: 200).
    horizon, every : float
        Seconds simulated from each start, and seconds between starts.
    history : int, optional
        Residual history ``H`` in steps (default :func:`default_history` of the kernel's lengthscale,
        or of the network's mean lengthscale over the conditioning windows).
    seed : int
        Seeds the residual draws; the same seed gives the same rollouts.
    starts : pandas.DataFrame, optional
        Explicit starts (``pair_id``, ``k0``) instead of every ``every`` seconds from ``first_start``
        seconds into each pair (the same starts for every model).
    draws : dict, optional
        ``samples`` posterior draws per name (IDM parameters ``v0, T, s0, a, b``; ``lengthscale``,
        ``sigma``, ``sigma_0``): rollout ``m`` of every start uses draw ``m``.
    keep_scales : bool
        Record the mean model's ``l`` and ``sigma`` along the rollouts.
    chunk : int
        Rollouts advanced together at most; they are independent and all random numbers are drawn up
        front, so the result depends on it only through the rounding of float32 operations over batches of
        another shape (a few 1e-5 after 10 s); chunks that fit the allocator's and the caches' sizes run
        faster than one huge batch.
    workers : int, optional
        Threads advancing chunks at the same time (the many small tensor operations of a step do not
        use several cores on their own); default two where torch has two or more threads. Like ``chunk``,
        it changes the result only through the rounding of float32 operations (each chunk then runs on one
        thread instead of torch's team).
    conditioning : {"exact", "paper"}
        The noise of the window's simulated slots: a jitter (``exact``: every draw is a draw of the fitted
        process given the noisy record) or the nugget (``paper``, Algorithm 1 as printed).
    residual : {"conditioned", "unconditioned", "off"}
        Condition the residual on the recorded history (the protocol), draw it with no history, or
        simulate the mean model alone.
    limits : PhysicalLimits, optional
        Bounds on the applied acceleration (default -9 and +5 m/s^2); hits are counted. A follower that
        would reach its recorded leader stops at a zero gap behind it (:mod:`bayes_cf.simulate.physics`).
    observed : {"record", "latent"}
        What the returned ``sim`` arrays are: draws of the record (the default: the simulated states plus a
        draw of the fitted observation noise, :func:`observe`), comparable with the recorded ``truth``, or
        the simulated latent states themselves. The simulation itself is the same either way. With
        ``residual="off"`` the rollouts are the mean model alone, deterministic, either way.
    """
    limits = limits or PhysicalLimits()
    _check_options(model, table, conditioning, residual)
    if observed not in OBSERVED:
        raise DataError("rollouts", f"observed must be one of {', '.join(OBSERVED)}, got {observed!r}")
    model.eval()
    dt, M = model.dt, int(samples)
    S = int(round(horizon / dt))
    draws = {k: np.asarray(v, dtype=float).reshape(M) for k, v in (draws or {}).items()}
    with torch.no_grad():
        history = _own_history(model, draws) if history is None else history
        W = max(model.spec.segments.warmup, model.mean.min_warmup) + (history or 50)
        if starts is None:
            starts = forecast_starts(table, max(int(round(first_start / dt)), W), every, horizon)
        _check_starts(table, starts, W, horizon)
        arr = _gather(table, starts, W, S)
        n0 = len(starts)
        ctx = torch.as_tensor(arr["ctx"], dtype=torch.float32)  # the networks' dtype, as in training
        if history is None:  # from the network's lengthscale over the conditioning windows
            out_h, _ = model.mean.prime(ctx)
            history = default_history(float(out_h.l[:, -50:].mean()), dt)
        H = int(history)
        z = torch.randn(n0 * M, S, generator=torch.Generator().manual_seed(int(seed)), dtype=settings.gp_dtype.value())
        out = _RolloutArrays(n0, M, S, keep_scales and model.mean.uses_scales)
        per = max(int(chunk) // M, 1)
        spans = [(i0, min(i0 + per, n0)) for i0 in range(0, n0, per)]

        def work(span, one_thread=False):
            i0, i1 = span
            if one_thread:  # several chunks at once: one core each, not a team of threads each
                torch.set_num_threads(1)
            with torch.no_grad():  # grad mode is per thread
                part = {k: v[i0:i1] for k, v in arr.items()}
                res = _simulate_chunk(model, ctx[i0:i1], part, draws, M, S, H, W, z[i0 * M:i1 * M], out.keep,
                                      conditioning, residual, limits)
            out.store(i0, i1, res)

        _run_chunks(work, spans, workers)
    info = {"model": model.spec.name, "samples": M, "conditioning": conditioning, "residual": residual,
            "limits": limits.to_dict(), "training_range_known": bool(torch.isfinite(model.mean.scaler.quantiles).all()),
            "observed": observed}
    ro = out.rollouts(starts, arr, H, dt, int(seed), info)
    if residual == "off":  # the mean model alone, deterministic: nothing observed added
        ro.info["observed"] = "latent"
    elif observed == "record":
        nu = model.spec.noise.nu if model.spec.noise_family == "student_t" else None
        ro.info["observation_noise"] = observe(ro.sim, observation_noise(model, draws, M), seed, dt, nu=nu)
        ro.info["observation_noise_family"] = model.spec.noise_family
    return ro


#: What rollouts return: draws of the record (the latent state plus the fitted observation noise) or the
#: latent state.
OBSERVED = ("record", "latent")


def observation_noise(model, draws: dict | None, M: int) -> dict:
    """The fitted observation noise of each state, per rollout (``(M,)`` arrays; posterior draws where given):
    ``a`` the nugget ``sigma_0``, and under the multi-state likelihood ``v`` its ``sigma_v`` and ``p`` its
    ``sigma_p``. The acceleration-only likelihood takes speeds and positions as exact."""
    draws = draws or {}
    multistate = model.spec.likelihood == "multistate"
    sd = (model.noise_std if multistate else model.sigma_0.reshape(1)).detach().double().numpy()
    out = {}
    for state, name, i in (("a", "sigma_0", 0), ("v", "sigma_v", 1), ("p", "sigma_p", 2)):
        if state != "a" and not multistate:
            continue
        value = draws.get(name, sd[i])
        out[state] = np.broadcast_to(np.asarray(value, dtype=float), (M,)).copy()
    return out


def observe(sim: dict, noise: dict, seed: int, dt: float, nu: float | None = None) -> dict:
    """Turn simulated latent states into draws of the record, in place, as the likelihood has the noise.

    The recorded acceleration is the latent one plus i.i.d. ``N(0, sigma_0^2)`` (the nugget). Under the
    multi-state likelihood each recorded step is the kinematic update of the previous recorded one (``v[t+1]
    = v[t] + a dt``, ``p[t+1] = p[t] + v[t] dt + a dt^2 / 2``) plus ``N(0, sigma_v^2)`` on the speed and
    ``N(0, sigma_p^2)`` on the position, so the record departs from the latent path by accumulated noise:
    ``D_v[k] = D_v[k-1] + e_v[k]`` on the speed and ``D_p[k] = D_p[k-1] + D_v[k-1] dt + e_p[k]`` on the
    follower's position, which the gap loses (the leader's record is the rollouts' input, so its noise is in
    the simulated gap already). The noise is added to the path after the
    simulation (the mean model drives on the latent states; to first order the same), from a stream of its
    own seeded by ``seed``, so the latent paths are those of ``observed="latent"``. ``noise[state]`` is the
    standard deviation per rollout (:func:`observation_noise`), or with ``nu`` (Student-t noise, ``noise_family
    = "student_t"``) the scale of a Student-t of ``nu`` degrees of freedom: each draw divided by the square
    root of its own ``Gamma(nu/2, rate nu/2)`` weight, from a third stream. Returns the mean of each.
    """
    rng = np.random.default_rng([int(seed), 0x0B5E])
    wrng = np.random.default_rng([int(seed), 0x0B5F]) if nu is not None else None
    shape = sim["a"].shape

    def draw():
        e = rng.standard_normal(shape)
        return e if wrng is None else e / np.sqrt(wrng.gamma(nu / 2.0, 2.0 / nu, shape))

    sim["a"] += draw() * noise["a"][None, :, None]
    if "v" in noise:
        e_v = np.cumsum(draw() * noise["v"][None, :, None], -1)
        before = np.concatenate([np.zeros_like(e_v[..., :1]), e_v[..., :-1]], -1)
        e_p = np.cumsum(draw() * noise["p"][None, :, None] + before * dt, -1)
        sim["v"] += e_v
        sim["s"] -= e_p
    return {k: float(np.mean(v)) for k, v in noise.items()}


def _check_options(model, table: PairTable, conditioning: str, residual: str) -> None:
    if conditioning not in CONDITIONING_RULES:
        raise ValueError(f"conditioning must be one of {', '.join(CONDITIONING_RULES)}, got {conditioning!r}")
    if residual not in RESIDUAL_MODES:
        raise ValueError(f"residual must be one of {', '.join(RESIDUAL_MODES)}, got {residual!r}")
    if abs(table.dt - model.dt) > 1e-9:
        raise DataError(table.name, f"the table's step {table.dt} s is not the model's {model.dt} s", column="t")


def history_from_output(model, out) -> int:
    """The residual history in steps from the mean's output ``out`` over a window (its ``l`` where a network
    predicts it, else the kernel's own lengthscale): :func:`default_history`, 5 for a residual without one."""
    ell = model.residual.typical_lengthscale(out)
    return 5 if ell is None else default_history(ell, model.dt)


def _own_history(model, draws: dict) -> int | None:
    """The residual history in steps when the model alone decides it: a short window for white noise, the
    kernel's (or the draws') lengthscale; ``None`` where a network predicts the lengthscale."""
    if model.residual.diagonal:
        return 5
    if not model.mean.uses_scales:
        return default_history(model.residual.typical_lengthscale(given=draws), model.dt)
    return None


def _check_starts(table: PairTable, starts: pd.DataFrame, W: int, horizon: float) -> None:
    if len(starts) == 0:
        raise DataError(table.name, f"no pair is long enough for {W} steps of history and a {horizon:g} s horizon")
    if int(starts["k0"].min()) < W:
        raise DataError(table.name, f"a start at step {int(starts['k0'].min())} leaves less than the {W} steps "
                        "of history this model needs")


class _RolloutArrays:
    """The outputs of ``n0`` starts x ``M`` rollouts x ``S`` steps, filled chunk by chunk (disjoint slices:
    safe from several threads)."""

    def __init__(self, n0: int, M: int, S: int, keep: bool):
        self.M, self.S, self.keep = M, S, keep
        self.sim = {k: np.empty((n0, M, S)) for k in STATES}
        self.scales = {k: np.empty((n0, M, S), dtype=np.float32) for k in ("l", "sigma")} if keep else {}
        self.collided = np.zeros((n0, M), bool)
        self.clipped = np.zeros((n0, M), np.int32)
        self.events = {"bound_hits": np.zeros((n0, M), np.int32), "outside": np.zeros((n0, M), np.int32),
                       "contact_step": np.full((n0, M), -1, np.int32), "contact_speed": np.full((n0, M), np.nan)}

    def store(self, i0: int, i1: int, res: dict) -> None:
        n, M, S = i1 - i0, self.M, self.S
        for k in STATES:
            self.sim[k][i0:i1] = res[k].reshape(n, M, S)
        for k in self.scales:
            self.scales[k][i0:i1] = res[k].reshape(n, M, S)
        self.collided[i0:i1] = res["collided"].reshape(n, M)
        self.clipped[i0:i1] = res["clipped"].reshape(n, M)
        for k in self.events:
            self.events[k][i0:i1] = res[k].reshape(n, M)

    def rollouts(self, starts, arr, H: int, dt: float, seed: int, info: dict) -> Rollouts:
        truth = {"a": arr["ta"], "v": arr["tv"], "s": arr["ts"]}
        return Rollouts(starts=starts.reset_index(drop=True), sim=self.sim, truth=truth, scales=self.scales,
                        collided=self.collided, speed_clipped=self.clipped, history=H, dt=dt, seed=seed,
                        events=self.events, info=info)


def _run_chunks(work, spans: list, workers: int | None) -> None:
    """``work(span)`` for every chunk, on ``workers`` threads (default two where torch has two or more); chunks
    are independent and their random numbers drawn up front, so the threads change the result only
    through the rounding of float32 operations. Each chunk runs in a copy of the caller's context, so
    :mod:`bayes_cf.settings` blocks hold in the pool's threads."""
    if workers is None:
        workers = 2 if torch.get_num_threads() >= 2 else 1
    n_workers = max(1, min(int(workers), len(spans)))
    if n_workers == 1:
        for span in spans:
            work(span)
        return
    import contextvars
    from concurrent.futures import ThreadPoolExecutor

    threads = torch.get_num_threads()
    try:
        with ThreadPoolExecutor(n_workers) as pool:
            # one copy per chunk: a context can be entered by one thread at a time
            futures = [pool.submit(contextvars.copy_context().run, work, span, one_thread=True) for span in spans]
            for f in futures:
                f.result()
    finally:
        torch.set_num_threads(threads)


def _column(out: MeanOutput) -> MeanOutput:
    """One step's mean output ``(n,)`` as a window of one step ``(n, 1)``."""
    return MeanOutput(out.a[:, None], out.l[:, None], out.sigma[:, None])


def advance(model, cond: SlidingConditioner | None, state, x: torch.Tensor, t_now: float, z: torch.Tensor,
            p: torch.Tensor, v: torch.Tensor, mean_kw: dict | None = None, limits: PhysicalLimits | None = None):
    """One step of Algorithm 1 for a batch of vehicles.

    The mean model at context ``x`` ``(n, 3)``, the residual drawn from the GP conditioned on each
    vehicle's window (with standard normals ``z``) and pushed into it, the sum bounded by ``limits``
    (:class:`~bayes_cf.simulate.physics.PhysicalLimits`), then ``v += a dt`` and
    ``p += (v_old + v_new) dt / 2``, a speed that would turn negative clipped at 0 (the applied
    acceleration is then ``-v / dt``). With ``cond=None`` there is no residual (the mean alone).
    Returns ``(a, p, v, clipped, state, mean_output, bound_hit)``; the caller stops a vehicle behind its
    leader (:func:`~bayes_cf.simulate.physics.stop_behind`).
    """
    gp = p.dtype
    dt = model.dt
    out, state = model.mean.step(x.to(torch.float32), state, **(mean_kw or {}))
    a = out.a.to(gp)
    if cond is not None:
        tk = torch.full((1, 1), t_now, dtype=gp)
        xn = model.residual.inputs(tk, _column(out) if model.residual.context_scales else None)  # (n or 1, 1, d)
        mu, var = cond.predict(xn)
        delta = mu + var.sqrt() * z
        cond.push(xn, delta)
        a = a + delta
    a, hit = bound_acceleration(a, limits or PhysicalLimits())
    v_new = v + a * dt
    neg = v_new < 0
    if bool(neg.any()):
        v_new = torch.where(neg, torch.zeros_like(v_new), v_new)
        a = torch.where(neg, -v / dt, a)
    return a, p + 0.5 * (v + v_new) * dt, v_new, neg, state, out, hit


def _per_draw_mean(model, draws: dict, n0: int, M: int) -> dict:
    """``{"params": ...}`` with the IDM parameters of each rollout's posterior draw ``(R, 1)``, or ``{}``."""
    if not any(k in draws for k in ("v0", "T", "s0", "a", "b")):
        return {}
    gp = settings.gp_dtype.value()
    own = model.mean.params()
    return {"params": {k: (_per_rollout(draws[k], n0, M, gp)[:, None] if k in draws else own[k])
                       for k in own}}  # (R, 1): broadcasts against (R, steps) contexts


def _chunk_start(model, ctx, arr, draws, M, H, W, conditioning, residual):
    """The mean's state after the history, and the residual's conditioner on the recorded residuals of the
    last ``H`` steps (the history minus the mean of each rollout's draw), at the draws' or the network's
    scales; ``None`` when the residual is off."""
    gp = settings.gp_dtype.value()
    mean, gp_residual = model.mean, model.residual
    n0 = ctx.shape[0]
    R = n0 * M
    mean_kw = _per_draw_mean(model, draws, n0, M)
    out_h, state = mean.prime(ctx)
    n_out = out_h.a.shape[1]
    a_hist = torch.as_tensor(arr["a_hist"][:, W - H:], dtype=gp).repeat_interleave(M, 0)
    if mean_kw:  # the IDM mean of the history differs per draw
        r_hist = a_hist - mean.forward(ctx[:, W - H:].repeat_interleave(M, 0), 0, params=mean_kw["params"]).a
    else:
        r_hist = a_hist - out_h.a[:, n_out - H:].to(gp).repeat_interleave(M, 0)
    state = _expand_state(state, M)
    if residual == "off":
        return mean_kw, state, None
    t_hist = (torch.arange(-H, 0, dtype=gp) * model.dt)[None]  # (1, H): one grid for every rollout
    window = None
    if out_h.l is not None:  # the network's scales over the window, one row per rollout
        window = MeanOutput(out_h.a[:, n_out - H:], out_h.l[:, n_out - H:].to(gp).repeat_interleave(M, 0),
                            out_h.sigma[:, n_out - H:].to(gp).repeat_interleave(M, 0))
    X = gp_residual.inputs(t_hist, window)
    given = {k: _per_rollout(draws[k], n0, M, gp) for k in ("lengthscale", "sigma") if k in draws}
    if window is None and given:  # posterior draws of the scales; a scale not drawn stays at the fit's value
        given = {k: given.get(k, torch.full((R,), v, dtype=gp)) for k, v in gp_residual.own_scales().items()}
    kp = gp_residual.hyper(window, None if window is not None else given)
    nugget = _per_rollout(draws["sigma_0"], n0, M, gp) if "sigma_0" in draws else model.sigma_0.to(gp)
    hist_var = None
    if residual == "unconditioned":  # the window's recorded slots carry no information
        hist_var = unobserved_variance(gp_residual.forward(X, X, diag=True, **kp))  # a shared window stays shared
    return mean_kw, state, SlidingConditioner(gp_residual, X, r_hist, nugget, conditioning=conditioning,
                                              history_var=hist_var, **kp)


def _simulate_chunk(model, ctx, arr, draws, M, S, H, W, z, keep, conditioning="exact", residual="conditioned",
                    limits=None):
    """Advance the rollouts of some starts (``M`` each) over ``S`` steps; arrays of ``(n * M, S)``."""
    gp = settings.gp_dtype.value()
    dt, mean = model.dt, model.mean
    R = ctx.shape[0] * M
    mean_kw, state, cond = _chunk_start(model, ctx, arr, draws, M, H, W, conditioning, residual)

    rep = lambda x: torch.as_tensor(x, dtype=gp).repeat_interleave(M, 0)  # noqa: E731
    p, v = rep(arr["p0"]), rep(arr["v0"])
    pl, vl, L = rep(arr["pl"]), rep(arr["vl"]), rep(arr["L"])
    out_a, out_v, out_s = (torch.empty(S, R, dtype=gp) for _ in range(3))  # rows: contiguous writes
    out_l = torch.empty(S, R, dtype=torch.float32) if keep else None
    out_sig = torch.empty(S, R, dtype=torch.float32) if keep else None
    z = z.T.contiguous()
    collided = torch.zeros(R, dtype=torch.bool)
    clipped = torch.zeros(R, dtype=torch.int32)
    bound_hits = torch.zeros(R, dtype=torch.int32)
    contact_step = torch.full((R,), -1, dtype=torch.int32)
    contact_speed = torch.full((R,), float("nan"), dtype=gp)
    v_start, s_start = v, pl[:, 0] - L - p
    for j in range(S):
        s_now = pl[:, j] - L - p
        x = torch.stack([s_now.clamp_min(GAP_FLOOR), v - vl[:, j], v], -1)
        v_old = v
        a, p, v, neg, state, out, hit = advance(model, cond, state, x, j * dt, z[j], p, v, mean_kw, limits)
        p, v, contact, closing = stop_behind(p, v, pl[:, j + 1] - L, vl[:, j + 1])
        if closing is not None:  # stopped behind the leader: the applied acceleration is what it took
            a = torch.where(contact, (v - v_old) / dt, a)
            first = contact & (contact_step < 0)
            contact_step = torch.where(first, torch.full_like(contact_step, j), contact_step)
            contact_speed = torch.where(first, closing, contact_speed)
            collided |= contact
        clipped += neg
        bound_hits += hit
        out_a[j], out_v[j], out_s[j] = a, v, pl[:, j + 1] - L - p
        if keep:
            out_l[j], out_sig[j] = out.l, out.sigma
    outside = _outside_counts(mean, s_start, v_start, out_s, out_v, vl)
    res = {"a": out_a.T.numpy(), "v": out_v.T.numpy(), "s": out_s.T.numpy(), "collided": collided.numpy(),
           "clipped": clipped.numpy(), "bound_hits": bound_hits.numpy(), "outside": outside.numpy(),
           "contact_step": contact_step.numpy(), "contact_speed": contact_speed.numpy()}
    if keep:
        res.update(l=out_l.T.numpy(), sigma=out_sig.T.numpy())
    return res


def _outside_counts(mean, s_start, v_start, out_s, out_v, vl) -> torch.Tensor:
    """Per rollout, the steps whose context (all steps at once, ``(S, R)``) lay outside the training range."""
    S, R = out_s.shape
    q = getattr(mean.scaler, "quantiles", None)
    if q is None or not bool(torch.isfinite(q).all()):
        return torch.zeros(R, dtype=torch.int32)
    s_seen = torch.cat([s_start[None], out_s[:-1]]).clamp_min(GAP_FLOOR)
    v_seen = torch.cat([v_start[None], out_v[:-1]])
    x_seen = torch.stack([s_seen, v_seen - vl[:, :S].T, v_seen], -1)
    return outside_training(x_seen.reshape(-1, 3), q).reshape(S, R).sum(0, dtype=torch.int32)
