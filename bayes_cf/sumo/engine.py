"""Where SUMO is: its Python bindings and its command-line tools, from the ``bayes_cf[sumo]`` extra.

The extra installs Eclipse SUMO's wheels (``eclipse-sumo``, ``libsumo``, ``sumolib``, ``traci``). The
controller talks to a simulation through one connection object with TraCI's API: ``libsumo`` (SUMO in
this process, the default: no socket, a call costs about a microsecond) or ``traci`` (SUMO, or
``sumo-gui`` for a user who wants to watch, as a separate process on a socket). Both expose the same
``vehicle``, ``simulation`` and ``lane`` domains, so the controller does not know which one it drives.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from bayes_cf.errors import BayesCFError

__all__ = ["ENGINES", "SumoMissing", "binary", "connection", "sumo_version"]

#: How a run reaches SUMO: in-process (libsumo) or through a socket to a SUMO process (traci).
ENGINES = ("libsumo", "traci")

_INSTALL = "install the optional extra: pip install 'bayes_cf[sumo]'"


class SumoMissing(BayesCFError):
    """SUMO's wheels are not installed."""


def _home() -> Path:
    try:
        import sumo  # the eclipse-sumo wheel: binaries and data
    except ImportError:
        home = os.environ.get("SUMO_HOME")
        if home and (Path(home) / "bin").is_dir():
            return Path(home)
        raise SumoMissing(f"SUMO is not installed: {_INSTALL}") from None
    return Path(sumo.SUMO_HOME)


def binary(name: str, gui: bool = False) -> str:
    """The path of one of SUMO's programs (``sumo``, ``netconvert``, ...; ``sumo-gui`` with ``gui``)."""
    name = "sumo-gui" if gui and name == "sumo" else name
    path = _home() / "bin" / name
    if path.exists():
        return str(path)
    found = shutil.which(name)
    if found:
        return found
    raise SumoMissing(f"SUMO's program {name!r} was not found: {_INSTALL}")


def connection(engine: str = "libsumo"):
    """The module that drives a simulation: ``libsumo`` or ``traci`` (same API)."""
    if engine not in ENGINES:
        raise BayesCFError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    _home()
    if engine == "traci":
        try:
            import traci
        except ImportError:
            raise SumoMissing(f"SUMO's traci is not installed: {_INSTALL}") from None
        return traci
    # libsumo prints a notice about the pyarrow it was built against at import unless this variable says
    # "quiet"; SUMO writes XML here, never Arrow, so the notice is not the user's business. traci reads the
    # same variable to turn itself into libsumo, and libsumo imports traci: traci is imported first, without
    # the variable, so that it stays TraCI for a later ``engine="traci"``; the variable is restored after.
    if "traci" not in sys.modules and "LIBSUMO_AS_TRACI" not in os.environ:
        try:
            import traci  # noqa: F401
        except ImportError:
            pass
    before = os.environ.get("LIBSUMO_AS_TRACI")
    os.environ["LIBSUMO_AS_TRACI"] = "quiet"
    try:
        import libsumo
    except ImportError:
        raise SumoMissing(f"SUMO's libsumo is not installed: {_INSTALL}") from None
    finally:
        if before is None:
            os.environ.pop("LIBSUMO_AS_TRACI", None)
        else:
            os.environ["LIBSUMO_AS_TRACI"] = before
    return libsumo


def sumo_version() -> str | None:
    """The installed SUMO wheels' version, or ``None``."""
    from importlib.metadata import PackageNotFoundError, version

    for dist in ("eclipse-sumo", "libsumo"):
        try:
            return version(dist)
        except PackageNotFoundError:
            continue
    return None
