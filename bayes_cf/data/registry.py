"""``load(source)``: one entry point for bundled sets, HighD folders and CSV/parquet files."""

from __future__ import annotations

from pathlib import Path

from bayes_cf.data.fhwa import SETS, load_fhwa
from bayes_cf.data.highd import load_highd
from bayes_cf.data.resample import downsample
from bayes_cf.data.table import PairTable
from bayes_cf.data.tabular import load_table
from bayes_cf.errors import DataError

__all__ = ["BUNDLED", "load", "filter_duration", "register_source"]

#: The bundled sets that :func:`load` finds by name.
BUNDLED = tuple(SETS)
FORMATS = ("highd", "csv", "parquet")
#: Named sources of other layers, by scheme (``"synthetic"`` -> ``load("synthetic:idm-se")``): a provider
#: registers its loader here, so the data layer names every source without importing what makes them.
SOURCES: dict = {}
#: Where the provider of a scheme lives, imported on the first use of its name.
PROVIDERS = {"synthetic": "bayes_cf.dynamics.sources"}


def register_source(scheme: str, loader, options=()) -> None:
    """Make ``load("<scheme>:...")`` call ``loader(source, **options)`` (``options``: the keys it accepts)."""
    SOURCES[scheme] = (loader, tuple(options))


def _named(name: str):
    scheme = name.partition(":")[0] if ":" in name else None
    if scheme in PROVIDERS and scheme not in SOURCES:
        import importlib

        importlib.import_module(PROVIDERS[scheme])
    return SOURCES.get(scheme)


def filter_duration(table: PairTable, min_duration: float) -> PairTable:
    """Drop (and count) pairs shorter than ``min_duration`` seconds."""
    dur = table.durations()
    short = dur[dur < min_duration - 1e-9].index
    if len(short) == 0:
        return table
    drop = set(short)
    out = table.subset([p for p in dur.index if p not in drop])
    out.dropped = dict(table.dropped)
    key = f"shorter than {min_duration:g} s"
    out.dropped[key] = out.dropped.get(key, 0) + len(short)
    return out


def load(source, *, format: str | None = None, units: str = "si", columns: dict | None = None,
         dt: float | None = 0.2, resample: str = "take", min_duration: float | None = None,
         **loader_options) -> PairTable:
    """Load car-following pairs from a bundled name or a path, resampled to ``dt``.

    Parameters
    ----------
    source : str or Path
        ``"fhwa-hv"`` or ``"fhwa-acc"`` (bundled), a named synthetic truth (``"synthetic:idm-se"``,
        ``"synthetic:idm-gibbs?hours=2&seed=1"``; see :mod:`bayes_cf.dynamics.sources`), a HighD folder, or a
        CSV or parquet file.
    format : {"highd", "csv", "parquet"}, optional
        Inferred from the path when not given (a folder is HighD).
    units : {"si", "ft"}
        Units of a CSV or parquet file.
    columns : dict, optional
        Column map (canonical name -> the file's name) for a CSV or parquet file.
    dt : float or None
        The step to resample to (default 0.2 s, the library's 5 Hz); ``None`` keeps the native step.
    resample : {"take", "mean"}
        How to downsample (see :func:`bayes_cf.data.downsample`).
    min_duration : float, optional
        Drop pairs shorter than this, in seconds (counted in ``dropped``). HighD applies its own
        ``min_duration`` (default 30 s) while extracting pairs.
    **loader_options
        Passed to the loader: ``leader_length`` for the bundled sets; ``hours``, ``seed``, ``cache`` and
        ``cache_dir`` for a synthetic source; ``recordings``, ``acceleration``, ``cache``, ``cache_dir`` and
        ``min_duration`` for HighD.

    Returns
    -------
    PairTable
    """
    name = str(source)
    if format is not None and format not in FORMATS:
        raise DataError(name, f"unknown format {format!r} (one of {', '.join(FORMATS)})")
    named = _named(name) if format is None else None
    if name in SETS and format is None:
        table = load_fhwa(name, **_only(loader_options, ("leader_length",), name))
    elif named is not None:
        loader, allowed = named
        table = loader(name, **_only(loader_options, allowed, name))
    else:
        path = Path(source)
        if not path.exists():
            raise DataError(name, f"no such file or folder, and not a bundled set ({', '.join(BUNDLED)}) "
                                  "or a synthetic source (synthetic:idm-se, synthetic:idm-gibbs)")
        fmt = format or ("highd" if path.is_dir() else
                         "parquet" if path.suffix.lower() in (".parquet", ".pq") else "csv")
        if fmt == "highd":
            opts = _only(loader_options, ("recordings", "acceleration", "cache", "cache_dir"), name)
            if min_duration is not None:
                opts["min_duration"] = min_duration
            table = load_highd(path, **opts)
            min_duration = None
        else:
            _only(loader_options, (), name)
            table = load_table(path, fmt=fmt, units=units, columns=columns)
    if dt is not None:
        table = downsample(table, dt, resample)
    if min_duration is not None:
        table = filter_duration(table, min_duration)
    if len(table) == 0:
        raise DataError(name, "no usable pair is left after filtering")
    return table


def _only(options: dict, allowed, origin: str) -> dict:
    extra = [k for k in options if k not in allowed]
    if extra:
        raise DataError(origin, f"unknown loader option {extra[0]!r} for this source"
                        + (f" (allowed: {', '.join(allowed)})" if allowed else ""))
    return dict(options)
