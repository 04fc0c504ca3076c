"""A fitted model driving a changing set of SUMO vehicles, all of them advanced together each step.

:class:`ModelDrivers` keeps, for every vehicle it has seen, the state the project's own simulation step
needs: the mean model's recurrent state (DeepAR's LSTM state, the MLP's delay window; the IDM has none),
the residual's window of the last ``H`` steps (inputs, residuals and the noise of each slot), the kernel's
scales and, for a posterior, the vehicle's own parameter draw. Each call of :meth:`ModelDrivers.step` takes
the vehicles SUMO has now, with their gap, closing speed and speed, and returns their speeds at the next
step: the mean at that context plus a residual drawn from the GP conditioned on the vehicle's own window
(the predictive computed from the window by one Cholesky factorisation per vehicle,
:func:`~bayes_cf.likelihoods.predict_next`, so vehicles may come and go between steps), bounded by the
physical limits (:class:`~bayes_cf.simulate.PhysicalLimits`), integrated as ``v + a dt`` and kept
non-negative, as :func:`~bayes_cf.simulate.rollout.advance` does for the rollouts and the platoon.

A vehicle's first step primes its mean on its first context held for the priming steps and starts its
residual from a window that carries no information (``conditioning="exact"``: a draw of the stationary
process) or from zeros observed with the nugget (``"paper"``), as :func:`~bayes_cf.simulate.simulate_platoon`
starts its followers. A vehicle without a leader, or with one farther than ``free_gap``, sees the free-road
context ``(free_gap, 0, v)``: by default the 1,000 m within which a run looks for a leader, and no closing
speed, so that a leader never looks farther away than no leader, and a leader within that distance is seen
at its real gap, as in the project's own platoon. (A network meets gaps beyond its training range there, as
it would behind a leader that far ahead; the run counts its free-road steps.) A new leader (after a lane change or a merge) is only a new
gap and closing speed: the vehicle's state carries on, as a driver's would.
"""

from __future__ import annotations

import numpy as np
import torch

from bayes_cf import settings
from bayes_cf.likelihoods import predict_next, unobserved_variance
from bayes_cf.means import MeanOutput, priming_steps
from bayes_cf.simulate.physics import PhysicalLimits, bound_acceleration
from bayes_cf.simulate.rollout import GAP_FLOOR, RESIDUAL_MODES, history_from_output

__all__ = ["FREE_GAP_DEFAULT", "ModelDrivers"]

#: The free-road gap (m): the look-ahead within which a vehicle sees its leader
#: (:data:`bayes_cf.sumo.run.LOOKAHEAD`), so that a leader never looks farther away than no leader.
FREE_GAP_DEFAULT = 1000.0
_IDM_KEYS = ("v0", "T", "s0", "a", "b")


def _gather(state, idx):
    if state is None:
        return None
    if isinstance(state, tuple):  # LSTM (h, c): (layers, n, hidden)
        return tuple(s[:, idx] for s in state)
    return state[idx]


def _scatter(store, idx, new):
    if store is None:
        return
    if isinstance(store, tuple):
        for s, n in zip(store, new):
            s[:, idx] = n
    else:
        store[idx] = new


def _append(store, new):
    if store is None:
        return new
    if isinstance(store, tuple):
        return tuple(torch.cat([s, n], 1) for s, n in zip(store, new))
    return torch.cat([store, new], 0)


class ModelDrivers:
    """The vehicles a fitted model drives, keyed by their SUMO id.

    Parameters
    ----------
    model : CarFollowingModel
        A fitted model (put in eval mode here).
    draws : dict, optional
        Posterior draws (``name -> (M,)`` arrays of IDM parameters, ``lengthscale``, ``sigma``, ``sigma_0``):
        the ``j``-th vehicle to enter gets draw ``j mod M``, so a population of drivers differs.
    seed : int
        Seeds the residual's standard normals (one stream; drawn for the vehicles present, in the order given).
    conditioning : {"exact", "paper"}
        How a vehicle's window treats its own simulated residuals (see :mod:`bayes_cf.likelihoods.conditioning`).
    residual : {"conditioned", "off"}
        ``"off"``: the mean model alone (deterministic), e.g. for the cross-check against SUMO's IDM.
    history : int, optional
        Residual window in steps (default: three of the kernel's typical lengthscales, 5 to 50 steps, 5 for
        white noise; fixed before the first vehicle enters, see :meth:`_history`).
    limits : PhysicalLimits, optional
        Bounds on the applied acceleration (default -9 and +5 m/s^2).
    free_gap : float, optional
        The gap a vehicle without a leader sees (default :data:`FREE_GAP_DEFAULT`, 1,000 m).
    """

    def __init__(self, model, draws: dict | None = None, seed: int = 0, conditioning: str = "exact",
                 residual: str = "conditioned", history: int | None = None, limits: PhysicalLimits | None = None,
                 free_gap: float | None = None):
        if residual not in RESIDUAL_MODES or residual == "unconditioned":
            raise ValueError(f"residual must be 'conditioned' or 'off', got {residual!r}")
        if conditioning not in ("exact", "paper"):
            raise ValueError(f"conditioning must be 'exact' or 'paper', got {conditioning!r}")
        self.model = model.eval()
        self.dt = float(model.dt)
        self.gp = settings.gp_dtype.value()
        self.draws = {k: np.asarray(v, float).reshape(-1) for k, v in (draws or {}).items()}
        self.conditioning, self.residual_mode = conditioning, residual
        self.limits = limits or PhysicalLimits()
        self.generator = torch.Generator().manual_seed(int(seed))
        q = getattr(model.mean.scaler, "quantiles", None)
        known = q is not None and bool(torch.isfinite(q).all())
        self.free_gap = float(FREE_GAP_DEFAULT if free_gap is None else free_gap)
        self.warm = priming_steps(model.mean, model.spec.segments.warmup)
        self.H = self._history(q if known else None) if history is None else int(history)
        self.jitter = settings.simulation_jitter.value()
        self.slot: dict[str, int] = {}
        self.entered = 0
        self.state = None
        self.params: dict[str, torch.Tensor] = {}
        self.kp: dict[str, torch.Tensor] = {}
        self.X = self.R = self.noise = self.nugget = None
        self.counts = {"steps": 0, "bound_hits": 0, "speed_clipped": 0, "free_road_steps": 0}

    def _history(self, quantiles) -> int:
        """The residual window, fixed before any vehicle enters (so that no vehicle's path depends on which
        others came first): as the rollouts size it from the kernel's or the draws' lengthscale, and where a
        network predicts the lengthscale, from its prediction at the median training context (or, for a
        model that does not know its training range, ``(30 m, 0, 15 m/s)``) held for the priming steps."""
        from bayes_cf.simulate.rollout import _own_history

        own = _own_history(self.model, self.draws)
        if own is not None:
            return int(own)
        x = quantiles[len(quantiles) // 2] if quantiles is not None else torch.tensor([30.0, 0.0, 15.0])
        with torch.no_grad():
            out, _ = self.model.mean.prime(x.float().reshape(1, 1, 3).expand(1, self.warm, 3).contiguous())
        return history_from_output(self.model, out)

    # ------------------------------------------------------------------ vehicles
    def __contains__(self, vid: str) -> bool:
        return vid in self.slot

    def __len__(self) -> int:
        return len(self.slot)

    def remove(self, ids) -> None:
        """Forget vehicles that left the network (their rows stay allocated; ids are not reused by SUMO)."""
        for vid in ids:
            self.slot.pop(vid, None)

    def _draw_values(self, n: int) -> dict:
        if not self.draws:
            return {}
        j = (self.entered + np.arange(n)) % len(next(iter(self.draws.values())))
        return {k: v[j] for k, v in self.draws.items()}

    def _enter(self, ids: list, x: torch.Tensor, t_now: float) -> None:
        """Prime the mean and start the residual window of vehicles seen for the first time."""
        model, gp, n = self.model, self.gp, len(ids)
        mean, residual = model.mean, model.residual
        given = self._draw_values(n)
        params = None
        if any(k in given for k in _IDM_KEYS):
            own = mean.params()
            params = {k: (torch.as_tensor(given[k], dtype=gp)[:, None] if k in given
                          else own[k].detach().to(gp).reshape(1, 1).expand(n, 1)) for k in own}
        ctx = x.to(torch.float32)[:, None, :].expand(n, self.warm, 3).contiguous()
        out_h, state = mean.prime(ctx, params=params) if params is not None else mean.prime(ctx)
        H = self.H
        t_hist = ((torch.arange(-H, 0, dtype=gp) + round(t_now / self.dt)) * self.dt)[None].expand(n, H)
        window = None
        if out_h.l is not None:
            window = MeanOutput(out_h.a[:, -1:].expand(n, H), out_h.l[:, -1:].to(gp).expand(n, H),
                                out_h.sigma[:, -1:].to(gp).expand(n, H))
        X = residual.inputs(t_hist, window).to(gp).expand(n, H, -1).clone()   # one row per vehicle, writable
        scales = {k: torch.as_tensor(given[k], dtype=gp) for k in ("lengthscale", "sigma") if k in given}
        if window is None and scales:
            scales = {k: scales.get(k, torch.full((n,), v, dtype=gp)) for k, v in residual.own_scales().items()}
        kp = residual.hyper(window, None if window is not None else scales)
        kp = {k: torch.as_tensor(v, dtype=gp).reshape(-1).expand(n).clone() for k, v in kp.items()}
        nugget = (torch.as_tensor(given["sigma_0"], dtype=gp) if "sigma_0" in given
                  else model.sigma_0.detach().to(gp).reshape(1).expand(n).clone())
        if self.conditioning == "exact":   # no recorded history: the initial slots carry no information
            noise = unobserved_variance(residual.forward(X, X, diag=True, **kp)).expand(n, H).clone()
        else:
            noise = (nugget ** 2)[:, None].expand(n, H).clone()
        first = len(self.X) if self.X is not None else 0
        self.state = _append(self.state, state)
        self.X = X if self.X is None else torch.cat([self.X, X], 0)
        self.R = torch.zeros(n, H, dtype=gp) if self.R is None else torch.cat([self.R, torch.zeros(n, H, dtype=gp)])
        self.noise = noise if self.noise is None else torch.cat([self.noise, noise], 0)
        self.nugget = nugget if self.nugget is None else torch.cat([self.nugget, nugget], 0)
        if params is not None:
            for k, v in params.items():
                self.params[k] = v if k not in self.params else torch.cat([self.params[k], v], 0)
        for k, v in kp.items():
            self.kp[k] = v if k not in self.kp else torch.cat([self.kp[k], v], 0)
        for i, vid in enumerate(ids):
            self.slot[vid] = first + i
        self.entered += n

    # ------------------------------------------------------------------ one step
    def step(self, ids: list, gap, closing_speed, speed, t_now: float, z: torch.Tensor | None = None) -> dict:
        """Advance the vehicles ``ids`` one step from their gap (m, NaN for no leader), closing speed
        ``v - v_leader`` and speed (m/s) at time ``t_now``.

        Returns arrays in the order of ``ids``: ``v`` (the speed to set for the next step), ``a`` (the
        applied acceleration), ``mean`` (the mean model's acceleration), ``residual``, ``bound_hit`` and
        ``speed_clipped``. ``z``: the residual's standard normals (default: from the seeded stream).
        """
        gp, dt = self.gp, self.dt
        n = len(ids)
        if n == 0:
            return {k: np.zeros(0) for k in ("v", "a", "mean", "residual", "bound_hit", "speed_clipped")}
        s = torch.as_tensor(np.asarray(gap, float), dtype=gp)
        dv = torch.as_tensor(np.asarray(closing_speed, float), dtype=gp)
        v = torch.as_tensor(np.asarray(speed, float), dtype=gp)
        free = ~torch.isfinite(s) | (s > self.free_gap)
        if bool(free.any()):
            s = torch.where(free, torch.full_like(s, self.free_gap), s)
            dv = torch.where(free, torch.zeros_like(dv), dv)
        x = torch.stack([s.clamp_min(GAP_FLOOR), dv, v], -1)
        with torch.no_grad():
            new = [i for i, vid in enumerate(ids) if vid not in self.slot]
            if new:
                self._enter([ids[i] for i in new], x[new], t_now)
            idx = torch.as_tensor([self.slot[vid] for vid in ids], dtype=torch.long)
            mean_kw = {"params": {k: p[idx] for k, p in self.params.items()}} if self.params else {}
            out, state = self.model.mean.step(x.to(torch.float32), _gather(self.state, idx), **mean_kw)
            _scatter(self.state, idx, state)
            a_mean = out.a.to(gp)
            delta = torch.zeros(n, dtype=gp)
            if self.residual_mode == "conditioned":
                delta = self._residual(idx, out, t_now, z)
            a, hit = bound_acceleration(a_mean + delta, self.limits)
            v_new = v + a * dt
            neg = v_new < 0
            if bool(neg.any()):
                v_new = torch.where(neg, torch.zeros_like(v_new), v_new)
                a = torch.where(neg, -v / dt, a)
        self.counts["steps"] += n
        self.counts["bound_hits"] += int(hit.sum())
        self.counts["speed_clipped"] += int(neg.sum())
        self.counts["free_road_steps"] += int(free.sum())
        return {"v": v_new.numpy(), "a": a.numpy(), "mean": a_mean.numpy(), "residual": delta.numpy(),
                "bound_hit": hit.numpy(), "speed_clipped": neg.numpy()}

    def _residual(self, idx, out: MeanOutput, t_now: float, z) -> torch.Tensor:
        """Draw each vehicle's next residual given its window, and push it into the window."""
        gp, residual = self.gp, self.model.residual
        n = idx.shape[0]
        col = None
        if residual.context_scales:
            col = MeanOutput(out.a[:, None], out.l[:, None].to(gp), out.sigma[:, None].to(gp))
        xn = residual.inputs(torch.full((n, 1), float(t_now), dtype=gp), col).to(gp)
        kp = {k: v[idx] for k, v in self.kp.items()}
        X, R, noise = self.X[idx], self.R[idx], self.noise[idx]
        mu, var = predict_next(residual, X, R, xn, noise_var=noise, **kp)
        if z is None:
            z = torch.randn(n, generator=self.generator, dtype=gp)
        delta = mu + var.sqrt() * torch.as_tensor(z, dtype=gp)
        if self.conditioning == "paper":
            n_new = self.nugget[idx] ** 2
        else:
            n_new = self.jitter * residual.forward(xn, xn, diag=True, **kp).reshape(n)
        self.X[idx] = torch.cat([X[:, 1:], xn], 1)
        self.R[idx] = torch.cat([R[:, 1:], delta[:, None]], 1)
        self.noise[idx] = torch.cat([noise[:, 1:], n_new[:, None]], 1)
        return delta
