"""Multi-lane traffic through a road section, in the trajectory form that
:func:`bayes_cf.data.highd_format.write_recording` writes as a HighD recording."""

from __future__ import annotations

import numpy as np
import pandas as pd

from bayes_cf.dynamics.idm import idm_acceleration

__all__ = ["simulate_tracks"]


def simulate_tracks(n_vehicles: int = 1000, duration: float = 1200.0, frame_rate: float = 25.0,
                    lanes_per_direction: int = 3, truck_share: float = 0.15, seed: int = 0,
                    section: tuple = (0.0, 420.0)) -> pd.DataFrame:
    """Congested two-direction traffic through a section, for :func:`write_recording`.

    Each lane is a queue of IDM vehicles behind a lead vehicle with slow-downs, entering the section at
    random headways; speeds mostly between 5 and 20 m/s, so that many vehicles follow one leader for
    more than 30 s. No lane changes (tests add them by hand). For direction 1, ``p`` is shifted by the
    section's length so that HighD's ``x = -p`` lies inside the section.
    """
    rng = np.random.default_rng(seed)
    dt = 1.0 / frame_rate
    steps = int(round(duration * frame_rate))
    lanes = [(direction, lane) for direction in (1, 2)
             for lane in (range(2, 2 + lanes_per_direction) if direction == 1
                          else range(3 + lanes_per_direction, 3 + 2 * lanes_per_direction))]
    per_lane = np.full(len(lanes), n_vehicles // len(lanes))
    per_lane[: n_vehicles - per_lane.sum()] += 1
    out = []
    next_id = 1
    length_span = section[1] - section[0]
    for (direction, lane), n in zip(lanes, per_lane):
        n = int(n)
        length = np.where(rng.random(n) < truck_share, rng.uniform(10, 16, n), rng.uniform(3.8, 5.2, n))
        cls = np.where(length > 8, "Truck", "Car")
        v0 = rng.uniform(18, 28, n)
        T = rng.uniform(1.0, 1.8, n)
        # queue: vehicle i starts behind vehicle i-1 at its equilibrium gap; the head vehicle enters first
        v = np.full(n, 12.0)
        gap0 = 2.0 + v * T
        p = np.empty(n)
        p[0] = section[0] + 5.0
        for i in range(1, n):
            p[i] = p[i - 1] - length[i - 1] - gap0[i]
        frames = np.arange(steps)
        lead_v = 12.0 + 6.0 * np.sin(2 * np.pi * frames * dt / rng.uniform(90, 180)) \
            + rng.normal(0, 0.5, steps).cumsum() * 0.01
        lead_v = np.clip(lead_v, 2.0, 25.0)
        rec_p = np.empty((steps, n), np.float32)
        rec_v = np.empty((steps, n), np.float32)
        rec_a = np.empty((steps, n), np.float32)
        for k in range(steps):
            a = np.empty(n)
            a[0] = (lead_v[k] - v[0]) / 2.0
            s = p[:-1] - length[:-1] - p[1:]
            a[1:] = idm_acceleration(np.maximum(s, 0.5), v[1:] - v[:-1], v[1:], v0[1:], T[1:], 2.0, 1.2, 1.8)
            a = np.clip(a + rng.normal(0, 0.05, n), -8.0, 3.0)
            v_new = np.maximum(v + a * dt, 0.0)
            a = (v_new - v) / dt
            rec_p[k], rec_v[k], rec_a[k] = p, v, a
            p = p + 0.5 * (v + v_new) * dt
            v = v_new
        visible = (rec_p >= section[0] + length) & (rec_p <= section[1])
        kk, ii = np.nonzero(visible)
        out.append(pd.DataFrame({
            "id": (ii + next_id).astype(np.int64), "frame": kk.astype(np.int64),
            "p": rec_p[kk, ii].astype(np.float64) + (0.0 if direction == 2 else -length_span),
            "v": rec_v[kk, ii].astype(np.float64), "a": rec_a[kk, ii].astype(np.float64), "lane": lane,
            "length": length[ii], "direction": direction, "cls": cls[ii],
        }))
        next_id += n
    # direction-1 positions were shifted by the section's length so that x = -p falls inside it
    return pd.concat(out, ignore_index=True)
