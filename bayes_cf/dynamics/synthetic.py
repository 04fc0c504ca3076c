"""Synthetic truth: followers simulated with a known IDM and a known residual process.

Each follower drives ``a_t = a_IDM(s_t, dv_t, v_t) + delta_t`` behind a recorded or generated leader,
where ``delta`` is a zero-mean Gaussian process over time with a squared-exponential, Matérn-5/2,
white-noise or Gibbs covariance (lengthscale and scale given functions of the context for Gibbs). The
recorded acceleration adds i.i.d. nugget noise ``eps_t ~ N(0, nugget^2)``, as in the paper's model
``a_t = f(x_t) + delta(t) + eps_t``. Speeds follow :func:`~bayes_cf.dynamics.integrate_step`.

Because a Gibbs lengthscale depends on the context, which depends on past residuals, residuals are
drawn step by step: ``delta_t`` given the last ``history`` residuals of that follower, exactly (the
textbook Gaussian conditional), with every follower advancing together. The drawn residuals are latent
values, so the history's covariance gets only a jitter of :data:`bayes_cf.settings.simulation_jitter`
times each step's prior variance (the rollouts' rule for a slot the simulation drew). With ``history``
covering many lengthscales (the default 50 steps is 10 s at 5 Hz) the truncation changes nothing
measurable.

The covariances (:func:`truth_covariance`) are NumPy: the stationary forms of :mod:`bayes_cf.covariances`,
white noise, and the Gibbs form written out here; they are the truth against which the GPyTorch kernels of
:mod:`bayes_cf.kernels` are tested.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd

from bayes_cf import settings
from bayes_cf.covariances import STATIONARY
from bayes_cf.data.table import PairTable, validate_frame
from bayes_cf.dynamics.idm import IDMParams, equilibrium_gap, idm_acceleration
from bayes_cf.dynamics.state import integrate_step
from bayes_cf.errors import DataError

__all__ = ["Residual", "simulate_truth", "truth_covariance"]

KINDS = ("se", "matern52", "white", "gibbs")


@dataclass
class Residual:
    """A residual process for synthetic truth.

    Parameters
    ----------
    kind : {"se", "matern52", "white", "gibbs"}
    lengthscale : float
        Lengthscale in seconds (stationary kinds).
    sigma : float
        Marginal standard deviation in m/s^2 (stationary kinds and white noise).
    lengthscale_fn, sigma_fn : callable, optional
        For ``"gibbs"``: functions of arrays ``(s, dv, v)`` returning the lengthscale (s) and standard
        deviation (m/s^2) at each step.
    """

    kind: str = "se"
    lengthscale: float = 1.5
    sigma: float = 0.3
    lengthscale_fn: Callable | None = field(default=None, repr=False)
    sigma_fn: Callable | None = field(default=None, repr=False)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown residual kind {self.kind!r} (one of {', '.join(KINDS)})")
        if self.kind == "gibbs" and (self.lengthscale_fn is None or self.sigma_fn is None):
            raise ValueError("a Gibbs residual needs lengthscale_fn and sigma_fn")

    def params(self, s, dv, v):
        """Lengthscale and standard deviation at contexts ``(s, dv, v)`` (arrays of one shape)."""
        if self.kind == "gibbs":
            return (np.asarray(self.lengthscale_fn(s, dv, v), float),
                    np.asarray(self.sigma_fn(s, dv, v), float))
        shape = np.shape(s)
        return np.full(shape, float(self.lengthscale)), np.full(shape, float(self.sigma))

    def describe(self) -> dict:
        out = {"kind": self.kind}
        if self.kind == "gibbs":
            out.update(lengthscale_fn=getattr(self.lengthscale_fn, "__name__", repr(self.lengthscale_fn)),
                       sigma_fn=getattr(self.sigma_fn, "__name__", repr(self.sigma_fn)))
            from bayes_cf.dynamics.sources import GIBBS_FUNCTIONS

            # the name of the registered pair these functions are, so that a model can use them (the oracle)
            named = [k for k, (lf, sf) in GIBBS_FUNCTIONS.items() if lf is self.lengthscale_fn and sf is self.sigma_fn]
            if named:
                out["scales"] = named[0]
        else:
            out.update(lengthscale=float(self.lengthscale), sigma=float(self.sigma))
        return out


def truth_covariance(kind: str, t1, t2, l1, l2, s1, s2):
    """Covariance between times ``t1`` and ``t2`` (broadcast) with per-point lengthscales and scales.

    For the stationary kinds ``l1 == l2`` and ``s1 == s2`` are expected; the Gibbs form reduces to the
    squared exponential when they are.
    """
    d = np.abs(np.asarray(t1, float) - np.asarray(t2, float))
    if kind == "white":
        return np.where(d < 1e-12, s1 * s2, 0.0)
    if kind in STATIONARY:
        return STATIONARY[kind](d, l1, s1, l2, s2)
    if kind == "gibbs":
        q = l1 ** 2 + l2 ** 2
        return s1 * s2 * np.sqrt(2.0 * l1 * l2 / q) * np.exp(-d ** 2 / q)
    raise ValueError(kind)


def _generated_leaders(n, steps, dt, rng, stop_and_go: float = 0.0):
    """Smooth random leader speed profiles with slow-downs, starting between 8 and 25 m/s.

    ``stop_and_go`` episodes per minute (Poisson) bring a leader down to 0-3 m/s at 1-2.5 m/s^2, hold it
    there for 2-10 s, and let it return at 0.7-1.5 m/s^2.
    """
    width = max(int(round(3.0 / dt)), 1)
    kern = np.exp(-0.5 * (np.arange(-3 * width, 3 * width + 1) / width) ** 2)
    kern /= np.sqrt((kern ** 2).sum())
    noise = rng.standard_normal((n, steps + kern.size - 1))
    acc = np.stack([np.convolve(row, kern, mode="valid") for row in noise]) * 0.45
    # occasional braking episodes of 3 s at up to -2 m/s^2
    for i in range(n):
        for _ in range(rng.poisson(steps * dt / 60.0)):
            k0 = rng.integers(0, max(steps - int(3 / dt), 1))
            acc[i, k0:k0 + int(3 / dt)] -= rng.uniform(0.5, 2.0)
    v_base = rng.uniform(8.0, 25.0, n)
    cap = np.full((n, steps), np.inf)   # stop-and-go: the speed a leader may not exceed at each step
    t = np.arange(steps) * dt
    for i in range(n if stop_and_go > 0 else 0):
        for _ in range(rng.poisson(stop_and_go * steps * dt / 60.0)):
            t0, low = rng.uniform(0, steps * dt), rng.uniform(0.0, 3.0)
            down, up, hold = rng.uniform(1.0, 2.5), rng.uniform(0.7, 1.5), rng.uniform(2.0, 10.0)
            t_low = t0 + (v_base[i] + 8.0 - low) / down
            profile = np.where(t < t_low, v_base[i] + 8.0 - down * (t - t0),
                               np.where(t < t_low + hold, low, low + up * (t - t_low - hold)))
            cap[i] = np.minimum(cap[i], np.where(t < t0, np.inf, np.maximum(profile, low)))
    v = np.empty((n, steps))
    v[:, 0] = np.minimum(v_base, cap[:, 0])
    for k in range(1, steps):  # mean-reverting towards the initial speed over about 30 s
        pull = -(v[:, k - 1] - v_base) / 30.0
        v_free = v[:, k - 1] + (acc[:, k - 1] + pull) * dt
        # under a stop-and-go cap the leader follows it (within -3 m/s^2)
        v[:, k] = np.clip(np.minimum(v_free, np.maximum(cap[:, k], v[:, k - 1] - 3.0 * dt)), 0.0, 33.0)
    a = np.diff(v, axis=1, append=v[:, -1:]) / dt
    p = np.zeros((n, steps))
    p[:, 1:] = np.cumsum(0.5 * (v[:, 1:] + v[:, :-1]) * dt, axis=1)
    p += 200.0
    return p, v, a, np.full(n, 4.5)


def simulate_truth(n_pairs: int = 20, duration: float = 120.0, dt: float = 0.2,
                   idm: IDMParams | None = None, residual: Residual | None = None, nugget: float = 0.05,
                   leaders: PairTable | None = None, history: int = 50, seed: int = 0,
                   stop_and_go: float = 0.0, speed_noise: float = 0.0, position_noise: float = 0.0,
                   glitch_rate: float = 0.0, glitch_size: float = 0.2) -> PairTable:
    """Simulate followers with a known IDM and residual; return them as a pair table with the truth.

    Parameters
    ----------
    n_pairs : int
        Number of followers (ignored when ``leaders`` is given: one follower per leader).
    duration : float
        Seconds per pair for generated leaders.
    dt : float
        Step in seconds (taken from ``leaders`` when given).
    idm : IDMParams
        The true IDM (delta 4).
    residual : Residual
        The true residual process.
    nugget : float
        Standard deviation of the i.i.d. noise added to the recorded acceleration (m/s^2).
    leaders : PairTable, optional
        Recorded leaders to follow (their positions, speeds, accelerations and lengths are used).
    history : int
        Steps of residual history each draw is conditioned on.
    seed : int
    stop_and_go : float
        Stop-and-go episodes per minute of each generated leader (none by default).
    speed_noise, position_noise : float
        The multi-state likelihood's observation noise of speed (m/s) and position (m), as that likelihood
        has it: each step's speed and position are the kinematic update from the previous ones plus
        independent ``N(0, speed_noise^2)`` and ``N(0, position_noise^2)``, so that the truth contains the
        model. Zero by default: then positions are the exact integral of speeds, and the multi-state
        likelihood has no lower bound for its noise on them (see :mod:`bayes_cf.fitting.data_checks`).
        Drawn from their own stream, so a table without them is unchanged.
    glitch_rate, glitch_size : float
        Planted glitches, the heavy tail of real records' speed and position: at each step, with probability
        ``glitch_rate`` the speed update gets an extra jump of ``+-glitch_size`` m/s, and independently with the
        same probability the position update one of ``+-glitch_size`` m (random signs; the follower drives on
        from the jumped state, as it does from the observation noise above). None by default; drawn from their
        own stream. Counted in ``info["truth"]["glitches"]``.

    Returns
    -------
    PairTable
        With extra columns ``a_mean`` (the true IDM acceleration), ``residual`` (delta), ``true_l`` and
        ``true_sigma``, and ``info["truth"]`` recording everything used.
    """
    idm = idm or IDMParams()
    residual = residual or Residual()
    rng = np.random.default_rng(seed)
    if leaders is not None:
        dt = leaders.dt
        lead = _recorded_leaders(leaders)
    else:
        steps = int(round(duration / dt)) + 1
        n = int(n_pairs)
        pl, vl, al, L = _generated_leaders(n, steps, dt, rng, stop_and_go)
        lead = _Leaders(pl, vl, al, L, np.full(n, steps), [f"gen-{i}" for i in range(n)])
    if not 0 <= glitch_rate < 1:
        raise ValueError(f"glitch_rate must be in [0, 1), got {glitch_rate}")
    kicks = None
    if speed_noise > 0 or position_noise > 0 or glitch_rate > 0:
        krng = np.random.default_rng([seed, 0x0B5E])
        grng = np.random.default_rng([seed, 0x611C]) if glitch_rate > 0 else None
        kicks = (float(speed_noise), float(position_noise), krng, float(glitch_rate), float(glitch_size), grng)
    jitter = float(settings.simulation_jitter.value())
    run = _drive(lead, idm, residual, dt, int(history), rng, kicks, jitter)
    a_obs = run["a"] + rng.normal(0.0, nugget, run["a"].shape)
    frame, ids = _truth_frame(lead, run, a_obs, dt)
    meta = pd.DataFrame({"source": "synthetic", "recording": f"seed-{seed}",
                         "follower_id": ids, "leader_id": [lead.ids[int(i.split('-')[1])] for i in ids],
                         "vehicle_class": "car", "leader_class": "recorded" if leaders is not None else "generated"},
                        index=pd.Index(ids, name="pair_id"))
    truth = {"idm": idm.as_dict(), "delta": 4.0, "residual": residual.describe(), "nugget": float(nugget),
             "seed": int(seed), "history": int(history), "dt": float(dt), "collisions": run["collisions"],
             "speed_clipped_steps": run["clipped"], "jitter": jitter}
    if kicks is not None:
        truth["observation_noise"] = {"sigma_v": float(speed_noise), "sigma_p": float(position_noise)}
    if glitch_rate > 0:
        truth["glitches"] = {"rate": float(glitch_rate), "size": float(glitch_size), "speed": run["glitches"][0],
                             "position": run["glitches"][1]}
    return PairTable(frame, meta, dt, name=f"synthetic(seed={seed})", info={"truth": truth})


@dataclass
class _Leaders:
    """Leaders' trajectories ``(n, steps)`` (NaN after a leader's end), lengths, steps per pair and ids."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    length: np.ndarray
    steps: np.ndarray
    ids: list


def _recorded_leaders(leaders: PairTable) -> _Leaders:
    groups = [g for _, g in leaders.groups()]
    steps = max(len(g) for g in groups)
    n = len(groups)
    pl = np.full((n, steps), np.nan)
    vl, al = pl.copy(), pl.copy()
    L = np.zeros(n)
    for i, g in enumerate(groups):
        pl[i, :len(g)], vl[i, :len(g)], al[i, :len(g)] = g["p_leader"], g["v_leader"], g["a_leader"]
        L[i] = g["leader_length"].iloc[0]
    return _Leaders(pl, vl, al, L, np.array([len(g) for g in groups]), [str(g["pair_id"].iloc[0]) for g in groups])


def _drive(lead: _Leaders, idm: IDMParams, residual: Residual, dt: float, H: int, rng, kicks,
           jitter: float) -> dict:
    """Every follower behind its leader, step by step: the true IDM plus the residual drawn given its last
    ``H`` values; a follower that reaches its leader ends there (counted), a speed below zero is clipped.
    ``kicks``: ``(sigma_v, sigma_p, rng, glitch_rate, glitch_size, glitch_rng)``, noise and planted jumps added
    to each step's speed and position update;
    ``jitter``: the history's relative jitter (:func:`_draw_residual`)."""
    pl, vl, L, lengths = lead.p, lead.v, lead.length, lead.steps
    n, steps = pl.shape
    prm = idm.as_dict()
    v = np.empty((n, steps)); p = np.empty((n, steps)); a = np.empty((n, steps))
    a_mean = np.empty((n, steps)); delta = np.zeros((n, steps))
    ell = np.empty((n, steps)); sig = np.empty((n, steps))
    v[:, 0] = np.clip(np.nan_to_num(vl[:, 0]) + rng.normal(0, 0.5, n), 0.5, idm.v0 * 0.95)
    gap0 = np.minimum(equilibrium_gap(v[:, 0], idm.v0, idm.T, idm.s0), 120.0)
    p[:, 0] = pl[:, 0] - L - gap0
    t = np.arange(steps) * dt
    alive = np.ones(n, bool)
    collisions = clipped = 0
    glitches = [0, 0]
    for k in range(steps):
        s_k = pl[:, k] - L - p[:, k]
        dv_k = v[:, k] - vl[:, k]
        crashed = alive & (k < lengths) & ~(s_k > 0)
        if crashed.any():
            collisions += int(crashed.sum())
            lengths[crashed] = k
            alive &= ~crashed
        safe_s = np.where(alive & (k < lengths), s_k, 1.0)
        a_mean[:, k] = idm_acceleration(safe_s, np.nan_to_num(dv_k), v[:, k], **prm)
        ell[:, k], sig[:, k] = residual.params(safe_s, np.nan_to_num(dv_k), v[:, k])
        delta[:, k] = _draw_residual(residual.kind, k, t, delta, ell, sig, H, rng, jitter)
        a_k = a_mean[:, k] + delta[:, k]
        if k + 1 < steps:
            p_new, v_new = integrate_step(p[:, k], v[:, k], a_k, dt)
            if kicks is not None:  # p_new = p + v dt + a dt^2 / 2 + e_p, v_new = v + a dt + e_v
                sv, sp, krng, rate, size, grng = kicks
                v_new = v_new + sv * krng.standard_normal(n)
                p_new = p_new + sp * krng.standard_normal(n)
                if grng is not None:
                    jv, jp = grng.random(n) < rate, grng.random(n) < rate
                    sign = np.where(grng.random((2, n)) < 0.5, -1.0, 1.0)
                    v_new = v_new + jv * sign[0] * size
                    p_new = p_new + jp * sign[1] * size
                    live = alive & (k + 1 < lengths)
                    glitches[0] += int((jv & live).sum())
                    glitches[1] += int((jp & live).sum())
            neg = v_new < 0
            if neg.any():  # a stopped vehicle does not reverse: clip the speed, record what was applied
                clipped += int((neg & (k + 1 < lengths)).sum())
                v_new = np.where(neg, 0.0, v_new)
                a_k = np.where(neg, -v[:, k] / dt, a_k)
                p_new = np.where(neg, p[:, k] + 0.5 * v[:, k] * dt, p_new)
            p[:, k + 1], v[:, k + 1] = p_new, v_new
        a[:, k] = a_k
    return {"p": p, "v": v, "a": a, "a_mean": a_mean, "delta": delta, "ell": ell, "sig": sig, "t": t,
            "collisions": collisions, "clipped": clipped, "glitches": glitches}


def _truth_frame(lead: _Leaders, run: dict, a_obs: np.ndarray, dt: float):
    """The followers as rows of the canonical schema plus the truth's columns (validated), and their ids."""
    pl, vl, al, L = lead.p, lead.v, lead.a, lead.length
    p, v, t = run["p"], run["v"], run["t"]
    rows = []
    for i in range(len(L)):
        m = int(lead.steps[i])
        if m < 2:
            continue
        rows.append(pd.DataFrame({
            "pair_id": f"syn-{i}", "t": t[:m], "s": (pl[i] - L[i] - p[i])[:m], "dv": (v[i] - vl[i])[:m],
            "v": v[i, :m], "a": a_obs[i, :m], "p": p[i, :m], "p_leader": pl[i, :m], "v_leader": vl[i, :m],
            "a_leader": al[i, :m], "leader_length": L[i], "a_mean": run["a_mean"][i, :m],
            "residual": run["delta"][i, :m], "true_l": run["ell"][i, :m], "true_sigma": run["sig"][i, :m],
        }))
    if not rows:
        raise DataError("synthetic truth", "every simulated follower collided at once")
    frame = pd.concat(rows, ignore_index=True)
    validate_frame(frame, "synthetic truth")
    return frame, list(pd.unique(frame["pair_id"]))


def _draw_residual(kind, k, t, delta, ell, sig, H, rng, jitter: float):
    """Draw delta_k for every follower given its last ``H`` residuals (latent values: their covariance gets
    ``jitter`` times the step's prior variance on its diagonal)."""
    n = delta.shape[0]
    z = rng.standard_normal(n)
    if kind == "white" or k == 0 or H == 0:
        return sig[:, k] * z
    j0 = max(0, k - H)
    th, lh, sh = t[j0:k], ell[:, j0:k], sig[:, j0:k]
    Khh = truth_covariance(kind, th[None, :, None], th[None, None, :], lh[:, :, None], lh[:, None, :],
                           sh[:, :, None], sh[:, None, :])
    kst = truth_covariance(kind, t[k], th[None, :], ell[:, k:k + 1], lh, sig[:, k:k + 1], sh)
    nugget = jitter * np.maximum(sig[:, k] ** 2, 1e-12)
    Khh = Khh + nugget[:, None, None] * np.eye(k - j0)
    sol = np.linalg.solve(Khh, kst[..., None])[..., 0]                    # K^-1 k*
    mu = (sol * delta[:, j0:k]).sum(-1)
    var = np.maximum(sig[:, k] ** 2 - (sol * kst).sum(-1), 1e-12 * sig[:, k] ** 2)
    return mu + np.sqrt(var) * z
