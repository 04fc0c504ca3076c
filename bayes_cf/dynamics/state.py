"""The kinematic state update shared by synthetic truth and simulation (the paper's Algorithm 1)."""

from __future__ import annotations

__all__ = ["integrate_step"]


def integrate_step(p, v, a, dt):
    """Advance position and speed by one step of length ``dt`` under acceleration ``a``.

    ``v_new = v + a dt`` and ``p_new = p + (v + v_new) dt / 2``. Works on floats, arrays and tensors.
    Speeds are not clipped here: the caller decides what a negative speed means and counts it.
    """
    v_new = v + a * dt
    p_new = p + 0.5 * (v + v_new) * dt
    return p_new, v_new
