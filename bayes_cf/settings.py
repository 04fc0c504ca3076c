"""Numerical knobs, in one place (as GPyTorch's ``settings`` and ArviZ's ``rcParams``).

Each knob has a default and a validator, is read with ``settings.NAME.value()``, and is changed for a
block with ``with settings.NAME(value): ...`` or for the session with ``settings.NAME.set_default(value)``.
No other module keeps mutable global configuration.

Knobs
-----
gp_dtype
    dtype of the GP linear algebra (default ``torch.float64``).
cholesky_jitter
    First jitter tried when a Cholesky factorisation fails, relative to the mean of the matrix's
    diagonal (default 1e-10).
simulation_jitter
    Noise variance of a residual the simulation drew, relative to its prior variance ``k(x, x)``, when a
    rollout conditions on it (``conditioning = "exact"``; default 1e-6, as the synthetic truth uses).
cholesky_max_tries
    Times the jitter is multiplied by 10 and tried again before giving up (default 6, so up to 1e-5
    relative).
"""

from __future__ import annotations

import threading
from contextlib import contextmanager

import torch

__all__ = ["cholesky_jitter", "cholesky_max_tries", "gp_dtype", "simulation_jitter"]


class _Knob:
    def __init__(self, name: str, default, validate):
        self.name, self._validate = name, validate
        self._default = validate(default)
        self._local = threading.local()

    def value(self):
        stack = getattr(self._local, "stack", None)
        return stack[-1] if stack else self._default

    def set_default(self, value) -> None:
        self._default = self._validate(value)

    @contextmanager
    def __call__(self, value):
        stack = self._local.__dict__.setdefault("stack", [])
        stack.append(self._validate(value))
        try:
            yield
        finally:
            stack.pop()

    def __repr__(self) -> str:
        return f"settings.{self.name}(value={self.value()!r})"


def _positive_float(x):
    x = float(x)
    if not x > 0:
        raise ValueError(f"must be positive, got {x}")
    return x


def _count(x):
    if int(x) != x or x < 0:
        raise ValueError(f"must be a non-negative integer, got {x}")
    return int(x)


def _dtype(x):
    if x not in (torch.float32, torch.float64):
        raise ValueError(f"must be torch.float32 or torch.float64, got {x}")
    return x


gp_dtype = _Knob("gp_dtype", torch.float64, _dtype)
cholesky_jitter = _Knob("cholesky_jitter", 1e-10, _positive_float)
cholesky_max_tries = _Knob("cholesky_max_tries", 6, _count)
simulation_jitter = _Knob("simulation_jitter", 1e-6, _positive_float)
