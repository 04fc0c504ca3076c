"""The shipped specs as a catalogue: what there is (``bayes-cf spec list``) and one spec composed with its bases
and every default, as TOML ready to save and edit (``bayes-cf spec show NAME``).

The TOML written here parses back (:func:`bayes_cf.specs.load_model_spec`, ``load_inference_spec``) to the
same spec: tested for every shipped spec.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

from bayes_cf.errors import SpecError
from bayes_cf.specs import load_inference_spec, load_model_spec, shipped_specs, spec_path

__all__ = ["KINDS", "composed_toml", "dump_toml", "spec_catalogue"]

#: The kinds of spec, in the order they are listed.
KINDS = ("model", "inference")


def _summary(path: Path) -> tuple[str, str | None]:
    """The first sentence of a spec file's leading comment (what it is), and its ``base`` if it has one."""
    text = path.read_text()
    head = []
    for ln in text.splitlines():
        if not ln.startswith("#"):
            break
        head.append(ln.lstrip("#").strip())
    joined = " ".join(head)
    end = joined.find(". ")
    first = joined[:end + 1] if end >= 0 else joined
    try:
        base = tomllib.loads(text).get("base")
    except tomllib.TOMLDecodeError:
        base = None
    return first, base if isinstance(base, str) else None


def spec_catalogue() -> list[dict]:
    """One row per shipped spec: ``kind``, ``name``, ``base`` (or ``None``) and ``about`` (its first comment)."""
    rows = []
    for kind in KINDS:
        for name in shipped_specs(kind):
            about, base = _summary(spec_path(name, kind))
            rows.append({"kind": kind, "name": name, "base": base, "about": about})
    return rows


_MODEL_KEYS = {"name", "mean", "residual", "likelihood", "mean_options", "residual_init", "noise", "segments",
               "priors", "hyperpriors"}
_INFERENCE_KEYS = {"method", "map", "split", "nuts", "svi", "bayes"}


def _kind_of(ref) -> str:
    """Which kind a reference names: a shipped name of one kind, or a file whose keys say it."""
    names = {kind: set(shipped_specs(kind)) for kind in KINDS}
    hits = [kind for kind in KINDS if str(ref) in names[kind]]
    if len(hits) == 1:
        return hits[0]
    path = Path(ref)
    if path.is_file():
        try:
            table = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, OSError, UnicodeDecodeError):
            return "model"   # the parser names the problem
        keys = set(table) - {"base"}
        inference, model = len(keys & _INFERENCE_KEYS), len(keys & _MODEL_KEYS)
        if inference != model:
            return "inference" if inference > model else "model"
        base = table.get("base")
        return _kind_of(base) if isinstance(base, str) and Path(base).name == base else "model"
    shipped = ", ".join(sorted(names["model"] | names["inference"]))
    raise SpecError(str(ref), f"no shipped spec of this name and no such file (shipped: {shipped})", key="name")


def composed_toml(ref, kind: str | None = None) -> str:
    """The spec ``ref`` (a shipped name or a file) with its bases applied and every default filled in, as TOML.

    ``kind`` is ``"model"`` or ``"inference"`` (found from ``ref`` when not given).
    """
    kind = kind or _kind_of(ref)
    if kind not in KINDS:
        raise SpecError(str(ref), f"unknown kind {kind!r} (model or inference)", key="kind")
    spec = load_model_spec(ref) if kind == "model" else load_inference_spec(ref)
    origin = spec_path(ref, kind)
    shown = origin.name if origin.parent.name in ("models", "inference") else str(ref)
    head = (f"# The {kind} spec {shown}, composed: its bases applied and every default written out.\n"
            "# Save it, change what you need, and pass the file where a spec name goes.\n")
    return head + dump_toml(spec.to_dict())


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)   # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def _key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "-_" for c in k) else json.dumps(k)


def dump_toml(table: dict) -> str:
    """A dict of scalars, lists and one level of sub-tables (a spec's :meth:`to_dict`) as TOML text.

    ``None`` values are left out (the parser's default applies); sub-tables become ``[section]`` tables, and
    tables inside them inline tables.
    """
    lines, sections = [], []
    for k, v in table.items():
        if v is None:
            continue
        if isinstance(v, dict):
            sections.append((k, v))
        else:
            lines.append(f"{_key(k)} = {_value(v)}")
    for name, sub in sections:
        lines += ["", f"[{_key(name)}]"]
        lines += [f"{_key(k)} = {_value(v)}" for k, v in sub.items() if v is not None]
    return "\n".join(lines) + "\n"
