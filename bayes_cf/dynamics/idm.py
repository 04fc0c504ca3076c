"""The Intelligent Driver Model (Treiber, Hennecke and Helbing, 2000).

.. math::

    a_\\mathrm{IDM}(s, \\Delta v, v) = a \\left[1 - \\left(\\frac{v}{v_0}\\right)^\\delta
        - \\left(\\frac{s^*(v, \\Delta v)}{s}\\right)^2\\right], \\qquad
    s^* = s_0 + \\max\\left(0,\\; v T + \\frac{v \\Delta v}{2\\sqrt{a b}}\\right)

with ``dv = v - v_leader`` (positive when closing in), gap ``s`` in m, speeds in m/s, the desired speed
``v0`` (m/s), time gap ``T`` (s), jam distance ``s0`` (m), maximum acceleration ``a`` and comfortable
deceleration ``b`` (m/s^2), and ``delta = 4``. The functions work on floats, NumPy arrays and torch
tensors alike (broadcasting), so the synthetic-truth generator, the mean model and the simulator share
one formula.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["IDM_DELTA", "IDMParams", "idm_acceleration", "equilibrium_gap"]

#: The acceleration exponent, fixed at 4 as in the paper.
IDM_DELTA = 4.0


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters in SI units."""

    v0: float = 30.0
    T: float = 1.2
    s0: float = 2.0
    a: float = 1.0
    b: float = 1.5

    def as_dict(self) -> dict:
        return asdict(self)


def idm_acceleration(s, dv, v, v0, T, s0, a, b, delta: float = IDM_DELTA):
    """IDM acceleration (m/s^2) for gap ``s``, closing speed ``dv = v - v_leader`` and speed ``v``."""
    interaction = v * T + v * dv / (2.0 * (a * b) ** 0.5)
    s_star = s0 + _relu(interaction)
    return a * (1.0 - (v / v0) ** delta - (s_star / s) ** 2)


def equilibrium_gap(v, v0, T, s0, a=None, b=None, delta: float = IDM_DELTA):
    """The steady-state gap (m) at speed ``v < v0``: ``(s0 + v T) / sqrt(1 - (v / v0)^delta)``."""
    return (s0 + v * T) / (1.0 - (v / v0) ** delta) ** 0.5


def _relu(x):
    if hasattr(x, "clamp"):  # torch
        return x.clamp(min=0.0)
    try:
        return x.clip(min=0.0)  # numpy
    except AttributeError:
        return max(x, 0.0)
