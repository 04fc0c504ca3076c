r"""A Rauch-Tung-Striebel smoother of each vehicle's position, speed and acceleration (``bayes-cf data check
--clean``).

The state of a vehicle at step ``t`` is ``x = (p, v, a)``, driven by white jerk (the constant-acceleration
model of trajectory reconstruction, a Wiener process on the acceleration): with step ``dt`` and jerk spectral
density ``q`` (m^2/s^5),

.. math::

    x_{t+1} = F x_t + w_t,\quad F = \begin{bmatrix}1 & dt & dt^2/2\\ 0 & 1 & dt\\ 0 & 0 & 1\end{bmatrix},\quad
    w_t \sim \mathcal N\!\left(0,\ q\begin{bmatrix}dt^5/20 & dt^4/8 & dt^3/6\\ dt^4/8 & dt^3/3 & dt^2/2\\
    dt^3/6 & dt^2/2 & dt\end{bmatrix}\right),

and the record observes all three with independent noise of standard deviations ``(sigma_p, sigma_v,
sigma_a)``. A Kalman filter forward and the Rauch-Tung-Striebel pass backward give the posterior mean of every
state given the whole record of the vehicle: the least-squares reconstruction that is consistent with the
kinematics up to the jerk the model allows. It is applied to the follower and to the leader of each pair;
the gap and the closing speed are then moved by the changes of the two vehicles' positions and speeds (so a
gap's offset, the leader's length, is kept), and speeds are floored at zero.

The defaults (:data:`SMOOTHER`) are stated noise levels of drone and loop-detector trajectories, not
estimates: ``sigma_p`` 0.05 m, ``sigma_v`` 0.05 m/s, ``sigma_a`` 0.2 m/s^2 and ``q`` 1 m^2/s^5. The smoother
is Gaussian, so a glitch is spread over its neighbours rather than removed; what it changed is reported
(:func:`smooth_table`), and a fit on the cleaned table fits the smoother's output, not the record.
"""

from __future__ import annotations

import numpy as np

from bayes_cf.data.table import PairTable, validate_frame

__all__ = ["SMOOTHER", "rts_smooth", "smooth_table", "transition"]

#: The smoother's defaults: observation noise of position (m), speed (m/s), acceleration (m/s^2), and the
#: jerk's spectral density (m^2/s^5).
SMOOTHER = {"sigma_p": 0.05, "sigma_v": 0.05, "sigma_a": 0.2, "q": 1.0}


def transition(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """``(F, Q)`` of the white-jerk model over one step ``dt`` (the module's text)."""
    F = np.array([[1.0, dt, dt * dt / 2.0], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    Q = q * np.array([[dt ** 5 / 20.0, dt ** 4 / 8.0, dt ** 3 / 6.0],
                      [dt ** 4 / 8.0, dt ** 3 / 3.0, dt ** 2 / 2.0],
                      [dt ** 3 / 6.0, dt ** 2 / 2.0, dt]])
    return F, Q


def rts_smooth(y: np.ndarray, dt: float, sigma_p: float, sigma_v: float, sigma_a: float, q: float) -> np.ndarray:
    """The smoothed ``(p, v, a)`` ``(n, 3)`` of one vehicle's record ``y`` ``(n, 3)`` (columns p, v, a).

    The first state is the first record with the observation noise as its covariance (a flat prior conditioned
    on it); the filter conditions on every later record.
    """
    y = np.asarray(y, dtype=float)
    n = len(y)
    F, Q = transition(dt, q)
    R = np.diag([sigma_p ** 2, sigma_v ** 2, sigma_a ** 2])
    m_f = np.empty((n, 3))
    P_f = np.empty((n, 3, 3))
    m_p = np.empty((n, 3))
    P_p = np.empty((n, 3, 3))
    m, P = y[0], R.copy()
    m_p[0], P_p[0], m_f[0], P_f[0] = m, P, m, P
    for t in range(1, n):
        m, P = F @ m, F @ P @ F.T + Q
        m_p[t], P_p[t] = m, P
        K = np.linalg.solve(P + R, P).T            # P (P + R)^-1, both symmetric
        m = m + K @ (y[t] - m)
        P = P - K @ P
        P = 0.5 * (P + P.T)
        m_f[t], P_f[t] = m, P
    out = np.empty((n, 3))
    out[-1] = m_f[-1]
    for t in range(n - 2, -1, -1):
        C = np.linalg.solve(P_p[t + 1], F @ P_f[t]).T   # P_f F^T (P_p[t+1])^-1
        out[t] = m_f[t] + C @ (out[t + 1] - m_p[t + 1])
    return out


def smooth_table(table: PairTable, **settings) -> tuple[PairTable, dict]:
    """``(cleaned, changes)``: every pair's follower and leader smoothed (:func:`rts_smooth` with
    :data:`SMOOTHER`, or ``settings`` replacing them), gap and closing speed moved with them; ``changes`` says
    per column how much moved (root mean square, largest, and the share of steps that moved by more than 0.1).
    Unknown setting names are :class:`ValueError`."""
    unknown = set(settings) - set(SMOOTHER)
    if unknown:
        raise ValueError(f"unknown smoother settings: {', '.join(sorted(unknown))} (known: {', '.join(SMOOTHER)})")
    st = {**SMOOTHER, **settings}
    frame = table.frame.copy()
    dt = table.dt
    for _, idx in frame.groupby("pair_id", sort=False).indices.items():
        g = frame.iloc[idx]
        fol = rts_smooth(g[["p", "v", "a"]].to_numpy(), dt, **st)
        lead = rts_smooth(g[["p_leader", "v_leader", "a_leader"]].to_numpy(), dt, **st)
        fol[:, 1] = np.maximum(fol[:, 1], 0.0)
        lead[:, 1] = np.maximum(lead[:, 1], 0.0)
        ds = (lead[:, 0] - g["p_leader"].to_numpy()) - (fol[:, 0] - g["p"].to_numpy())
        cols = frame.columns
        frame.iloc[idx, cols.get_loc("s")] = g["s"].to_numpy() + ds
        frame.iloc[idx, cols.get_loc("p")] = fol[:, 0]
        frame.iloc[idx, cols.get_loc("v")] = fol[:, 1]
        frame.iloc[idx, cols.get_loc("a")] = fol[:, 2]
        frame.iloc[idx, cols.get_loc("p_leader")] = lead[:, 0]
        frame.iloc[idx, cols.get_loc("v_leader")] = lead[:, 1]
        frame.iloc[idx, cols.get_loc("a_leader")] = lead[:, 2]
        frame.iloc[idx, cols.get_loc("dv")] = fol[:, 1] - lead[:, 1]
    changes = {}
    for c in ("p", "v", "a", "s", "dv", "p_leader", "v_leader", "a_leader"):
        d = (frame[c] - table.frame[c]).to_numpy(dtype=float)
        changes[c] = {"rms": float(np.sqrt(np.mean(d * d))), "largest": float(np.abs(d).max()),
                      "share_above_0.1": float(np.mean(np.abs(d) > 0.1))}
    validate_frame(frame, f"{table.name} smoothed")
    cleaned = PairTable(frame, table.meta.copy(), dt, name=f"{table.name}[smoothed]",
                        info={**table.info, "smoothed": {"method": "Rauch-Tung-Striebel, white-jerk model",
                                                         "settings": st}})
    return cleaned, {"settings": st, "changes": changes}

