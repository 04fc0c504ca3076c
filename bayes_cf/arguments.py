"""What a valid run argument is, defined once: the command line, the grid's protocol and the Python API
check samples, horizons, steps, seeds, epochs, durations and worker counts by these rules.

Each checker takes the value (a string from the command line, or a number) and returns it converted, or
raises :class:`ValueError` with a message that says what is allowed (the command line turns it into its
one-line usage error, exit status 2).
"""

from __future__ import annotations

import math
import os

__all__ = ["RULES", "bound_workers", "check", "usable_cores"]

#: Largest seed: NumPy's and torch's generators take seeds below 2^32 here.
MAX_SEED = 2 ** 32 - 1
#: Counts above this are taken as typing errors (and would overflow torch's sizes).
MAX_COUNT = 10 ** 7


def _int(value, name: str, low: int, high: int = MAX_COUNT) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a whole number, got {value!r}")
    try:
        as_float = float(value)
        number = int(as_float) if float(as_float).is_integer() else None
    except (TypeError, ValueError, OverflowError):
        number = None
    if number is None:
        raise ValueError(f"{name} must be a whole number, got {value!r}")
    if not low <= number <= high:
        raise ValueError(f"{name} must be between {low} and {high:,}, got {number}")
    return number


def _float(value, name: str, low: float, strict: bool, high: float = math.inf) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(number):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if (number <= low if strict else number < low) or number > high:
        bound = f"greater than {low:g}" if strict else f"at least {low:g}"
        raise ValueError(f"{name} must be {bound}{'' if high == math.inf else f' and at most {high:g}'}, "
                         f"got {number:g}")
    return number


def _folds(value) -> int:
    k = _int(value, "folds", 0, 100_000)
    if k == 1:
        raise ValueError("folds must be 0 (a single split) or at least 2, got 1")
    return k


#: name -> checker. ``samples``: rollouts per start (the fair CRPS needs two); ``horizon``, ``duration``:
#: seconds; ``dt``: the step in seconds (at most 10 s); ``min_duration``: seconds (0 keeps every pair).
RULES = {
    "samples": lambda v: _int(v, "samples", 2, 100_000),
    "horizon": lambda v: _float(v, "horizon", 0.0, strict=True, high=3600.0),
    "dt": lambda v: _float(v, "dt", 0.0, strict=True, high=10.0),
    "seed": lambda v: _int(v, "seed", 0, MAX_SEED),
    "epochs": lambda v: _int(v, "epochs", 1, 1_000_000),
    "min_duration": lambda v: _float(v, "min-duration", 0.0, strict=False),
    "duration": lambda v: _float(v, "duration", 0.0, strict=True, high=1e6),
    "workers": lambda v: _int(v, "workers", 1, 1024),
    "vehicles": lambda v: _int(v, "vehicles", 1, 100_000),
    "count": lambda v: _int(v, "count", 0),
    "folds": _folds,
    "fraction": lambda v: _float(v, "train fraction", 0.0, strict=True, high=1.0),
    "tolerance": lambda v: _float(v, "tolerance", 0.0, strict=True, high=1e6),
    "share": lambda v: _float(v, "share", 0.0, strict=False, high=1.0),
}


def check(name: str, value):
    """``value`` checked and converted by the rule ``name`` (see :data:`RULES`)."""
    return RULES[name](value)


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the platform has one, else the machine's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def bound_workers(workers, force: bool = False, flag: str = "--workers") -> int:
    """``workers`` (local worker processes) checked by the ``workers`` rule and bounded by
    :func:`usable_cores`: more processes than cores only slow the work down and can exhaust the machine's
    processes and memory, so a larger count needs ``force``. Raises
    :class:`~bayes_cf.errors.BayesCFError`."""
    from bayes_cf.errors import BayesCFError

    try:
        n = RULES["workers"](workers)
    except ValueError as exc:
        raise BayesCFError(f"{flag}: {exc}") from None
    cores = usable_cores()
    if n > cores and not force:
        raise BayesCFError(f"{flag} {n}: this machine gives this process {cores} core{'s' if cores > 1 else ''}, so "
                           f"at most {cores} worker processes; use --force to start more anyway")
    return n
