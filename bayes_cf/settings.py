"""Numerical knobs, in one place (as GPyTorch's ``settings`` and ArviZ's ``rcParams``).

Each knob has a default and a validator, is read with ``settings.NAME.value()``, and is changed for a
block with ``with settings.NAME(value): ...`` or for the session with ``settings.NAME.set_default(value)``.
No other module keeps mutable global configuration.

A block's values live in a :class:`contextvars.ContextVar`, so they follow the code that runs in the
block: nested blocks, asyncio tasks, and any work the library hands to another thread or process. Work
leaves the calling thread in three places: the rollouts' thread pool, the NUTS chains' worker processes
and the grid's Dask workers. Each captures :func:`snapshot` where the work is submitted and runs it under
:func:`applied` (or through :func:`carried`), so a knob set around a call holds wherever its work runs.
Code of your own that starts threads or processes does the same::

    snap = settings.snapshot()                # plain values, picklable
    ...                                       # in the worker:
    with settings.applied(snap):
        work()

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

import contextvars
from contextlib import ExitStack, contextmanager

import torch

__all__ = ["applied", "carried", "cholesky_jitter", "cholesky_max_tries", "gp_dtype", "simulation_jitter",
           "snapshot"]


class _Knob:
    def __init__(self, name: str, default, validate, to_plain=None):
        self.name, self._validate = name, validate
        self._to_plain = to_plain or (lambda x: x)
        self._default = validate(default)
        self.initial = self._default   # the built-in default, whatever set_default made of it since
        self._stack = contextvars.ContextVar(f"bayes_cf.settings.{name}", default=())

    def value(self):
        stack = self._stack.get()
        return stack[-1] if stack else self._default

    def plain(self):
        """The current value as a plain Python value (a dtype as its name)."""
        return self._to_plain(self.value())

    def set_default(self, value) -> None:
        self._default = self._validate(value)

    @contextmanager
    def __call__(self, value):
        token = self._stack.set(self._stack.get() + (self._validate(value),))
        try:
            yield
        finally:
            self._stack.reset(token)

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


_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _dtype(x):
    if isinstance(x, str):
        x = _DTYPES.get(x.removeprefix("torch."), x)
    if x not in (torch.float32, torch.float64):
        raise ValueError(f"must be torch.float32 or torch.float64, got {x}")
    return x


def _dtype_name(x) -> str:
    return str(x).removeprefix("torch.")


gp_dtype = _Knob("gp_dtype", torch.float64, _dtype, _dtype_name)
cholesky_jitter = _Knob("cholesky_jitter", 1e-10, _positive_float)
cholesky_max_tries = _Knob("cholesky_max_tries", 6, _count)
simulation_jitter = _Knob("simulation_jitter", 1e-6, _positive_float)

_KNOBS = {k.name: k for k in (gp_dtype, cholesky_jitter, cholesky_max_tries, simulation_jitter)}


def snapshot() -> dict:
    """Every knob's value where this is called, as plain picklable values (``gp_dtype`` as ``"float64"``
    or ``"float32"``): what :func:`applied` takes in another thread or process."""
    return {name: knob.plain() for name, knob in _KNOBS.items()}


@contextmanager
def applied(snap: dict):
    """Run a block with the knobs of a :func:`snapshot` (each validated; an unknown name is refused)."""
    unknown = sorted(set(snap) - set(_KNOBS))
    if unknown:
        raise ValueError(f"unknown settings {', '.join(unknown)}; the knobs are {', '.join(_KNOBS)}")
    with ExitStack() as stack:
        for name, value in snap.items():
            stack.enter_context(_KNOBS[name](value))
        yield


class _Carried:
    """A callable that runs ``fn`` under the knobs captured when it was made (picklable when ``fn`` is)."""

    def __init__(self, fn, snap: dict):
        self.fn, self.snapshot = fn, snap

    def __call__(self, *args, **kwargs):
        with applied(self.snapshot):
            return self.fn(*args, **kwargs)

    def __repr__(self) -> str:
        return f"settings.carried({self.fn!r}, {self.snapshot!r})"


def carried(fn):
    """``fn`` bound to the knobs in force now: calling the result in any thread or process (a pool, Dask)
    runs ``fn`` under them.

    Examples
    --------
    >>> from bayes_cf import settings
    >>> with settings.simulation_jitter(1e-3):
    ...     probe = settings.carried(settings.simulation_jitter.value)
    >>> probe()
    0.001
    """
    return _Carried(fn, snapshot())
