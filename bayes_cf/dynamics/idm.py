"""The Intelligent Driver Model (Treiber, Hennecke and Helbing, 2000).

.. math::

    a_\\mathrm{IDM}(s, \\Delta v, v) = a \\left[1 - \\left(\\frac{v}{v_0}\\right)^\\delta
        - \\left(\\frac{s^*(v, \\Delta v)}{s}\\right)^2\\right], \\qquad
    s^* = s_0 + \\max\\left(0,\\; v T + \\frac{v \\Delta v}{2\\sqrt{a b}}\\right)

with ``dv = v - v_leader`` (positive when closing in), gap ``s`` in m, speeds in m/s, the desired speed
``v0`` (m/s), time gap ``T`` (s), jam distance ``s0`` (m), maximum acceleration ``a`` and comfortable
deceleration ``b`` (m/s^2), and ``delta = 4``. The functions work on floats, NumPy arrays and torch
tensors alike (broadcasting), so the synthetic-truth generator, the mean model and the simulator share
one formula. :func:`idm_partials` gives the same acceleration with its partial derivatives with respect
to the five parameters (NumPy), for the closed-form potential that NUTS samples.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["IDM_DELTA", "IDMParams", "idm_acceleration", "idm_partials", "equilibrium_gap"]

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


def idm_partials(s, dv, v, v0, T, s0, a, b, delta: float = IDM_DELTA, *, inv_s=None, v_dv=None):
    """The IDM acceleration and its partial derivatives with respect to ``(v0, T, s0, a, b)`` (NumPy).

    The same formula as :func:`idm_acceleration` (equal to it up to rounding), written for speed: ``v dv``
    and ``1 / s``, which depend only on the data, may be passed precomputed as ``v_dv`` and ``inv_s``
    (``s`` and ``dv`` are then not read), and ``x ** delta`` is two multiplications for ``delta = 4``. The
    parameters broadcast against the data (scalars, or ``(n, 1)`` per row). The derivative of
    ``max(0, .)`` is taken as 0 at 0.

    Returns
    -------
    acceleration : numpy.ndarray
    partials : tuple of numpy.ndarray
        ``d acceleration / d v0, d T, d s0, d a, d b``, each of the acceleration's shape (``d / d s0`` does not
        depend on whether the interaction term is active).

    Examples
    --------
    >>> import numpy as np
    >>> acc, (d_v0, d_T, d_s0, d_a, d_b) = idm_partials(np.array([20.0]), np.array([1.0]), np.array([15.0]),
    ...                                                 30.0, 1.2, 2.0, 1.0, 1.5)
    >>> bool(np.isclose(acc[0], idm_acceleration(20.0, 1.0, 15.0, 30.0, 1.2, 2.0, 1.0, 1.5)))
    True
    """
    if inv_s is None:
        inv_s = 1.0 / s
    if v_dv is None:
        v_dv = v * dv
    i2 = v_dv * (0.5 / np.sqrt(a * b))                # the braking term v dv / (2 sqrt(a b))
    inter = v * T + i2
    on = inter > 0
    ratio = (s0 + np.maximum(inter, 0.0)) * inv_s     # s* / s
    vv = _power(v * (1.0 / v0), delta)
    base = 1.0 - vv - ratio * ratio
    c = (-2.0 * a) * ratio * inv_s                    # d acceleration / d s*
    c_on = c * on
    partials = (a * delta * vv / v0,                  # v0
                c_on * v,                             # T
                c,                                    # s0
                base - c_on * i2 / (2.0 * a),         # a
                -c_on * i2 / (2.0 * b))               # b
    return a * base, partials


def _power(x, delta: float):
    """``x ** delta``, by multiplications for the usual integer exponents (NumPy's ``pow`` is several times
    slower per element)."""
    if delta == 4.0:
        x2 = x * x
        return x2 * x2
    if delta == 2.0:
        return x * x
    return x ** delta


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
