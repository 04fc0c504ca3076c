"""Cutting pairs into segments of consecutive steps for training.

A segment is a warm-up context of ``warmup`` steps followed by a likelihood span of up to ``length``
consecutive steps. Spans of one pair do not overlap and follow each other: the first starts after the
pair's first ``warmup`` steps, the next where the previous ended (its warm-up is the end of the previous
span), and the last may be shorter than ``length``. Segments are grouped by span length so that every
group is a dense batch with no padding; a pair too short for ``warmup + min_span`` steps is dropped and
counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bayes_cf.data.table import NUMERIC, PairTable
from bayes_cf.errors import DataError

__all__ = ["SegmentBatch", "Segments", "segment"]

CONTEXT = ("s", "dv", "v")


@dataclass
class SegmentBatch:
    """Segments that share one span length.

    Attributes
    ----------
    pair_id : numpy.ndarray
        ``(n,)`` pair of each segment.
    start : numpy.ndarray
        ``(n,)`` row (within its pair) of each segment's first span step.
    warmup, length : int
        Steps of warm-up context and of likelihood span.
    columns : dict of numpy.ndarray
        Each numeric column of the pair table over warm-up and span, ``(n, warmup + length)``.
    """

    pair_id: np.ndarray
    start: np.ndarray
    warmup: int
    length: int
    columns: dict

    def __len__(self) -> int:
        return len(self.pair_id)

    @property
    def context(self) -> np.ndarray:
        """``(n, warmup + length, 3)`` context ``(s, dv, v)`` over warm-up and span."""
        return np.stack([self.columns[c] for c in CONTEXT], axis=-1)

    def span(self, name: str) -> np.ndarray:
        """``(n, length)`` values of a column over the likelihood span."""
        return self.columns[name][:, self.warmup:]


@dataclass
class Segments:
    """All segments of a table, grouped by span length (longest first)."""

    batches: list
    dt: float
    dropped: dict = field(default_factory=dict)

    @property
    def n_segments(self) -> int:
        return sum(len(b) for b in self.batches)

    @property
    def n_steps(self) -> int:
        """Likelihood steps over all segments."""
        return sum(len(b) * b.length for b in self.batches)


def _span_lengths(remaining: int, length: int, min_span: int, lengths: str):
    """Successive span lengths for ``remaining`` steps: ``length`` while it fits, then the tail."""
    out = []
    while remaining >= min_span:
        if remaining >= length:
            span = length
        elif lengths == "pow2":  # the largest power of two (or min_span) that fits: few distinct lengths
            span = max(1 << (remaining.bit_length() - 1), min_span)
        else:
            span = remaining
        out.append(span)
        remaining -= span
    return out, remaining


def segment(table: PairTable, length: int = 256, warmup: int = 0, min_span: int = 2,
            lengths: str = "exact") -> Segments:
    """Cut every pair into segments of consecutive steps.

    Parameters
    ----------
    table : PairTable
    length : int
        Steps in a full likelihood span (default 256, the paper's batch of consecutive steps).
    warmup : int
        Steps of context before each span (for a recurrent mean model's hidden state or a delay
        embedding).
    min_span : int
        The shortest span kept; a shorter tail of a pair is dropped with it counted in ``dropped``.
    lengths : {"exact", "pow2"}
        ``"exact"``: a pair's last span takes all its remaining steps. ``"pow2"``: the remainder is cut
        into spans of powers of two (at least ``min_span``), so that the many short pairs of real data
        fall into a few groups and batch well; each span is still exact consecutive steps.
    """
    if lengths not in ("exact", "pow2"):
        raise DataError(table.name, f"unknown lengths option {lengths!r} (exact or pow2)")
    if length < 1 or warmup < 0 or min_span < 1 or min_span > length:
        raise DataError(table.name, f"bad segmenting arguments length={length}, warmup={warmup}, "
                        f"min_span={min_span}")
    by_len: dict[int, list[tuple[str, int]]] = {}
    dropped_pairs = dropped_tails = 0
    frame = table.frame
    sizes = frame.groupby("pair_id", sort=False).size()
    offsets = np.r_[0, np.cumsum(sizes.to_numpy())[:-1]]
    for (pid, n), off in zip(sizes.items(), offsets):
        if n < warmup + min_span:
            dropped_pairs += 1
            continue
        spans, tail = _span_lengths(n - warmup, length, min_span, lengths)
        start = warmup
        for span in spans:
            by_len.setdefault(span, []).append((pid, int(off), start))
            start += span
        if tail:
            dropped_tails += 1
    values = {c: frame[c].to_numpy(np.float64) for c in NUMERIC}
    batches = []
    for span in sorted(by_len, reverse=True):
        items = by_len[span]
        rows = np.array([off + st - warmup for _, off, st in items])[:, None] + np.arange(warmup + span)
        batches.append(SegmentBatch(
            pair_id=np.array([p for p, _, _ in items], dtype=object),
            start=np.array([st for _, _, st in items]),
            warmup=warmup, length=span,
            columns={c: v[rows] for c, v in values.items()},
        ))
    dropped = {}
    if dropped_pairs:
        dropped[f"pairs shorter than warm-up + {min_span} steps"] = dropped_pairs
    if dropped_tails:
        dropped[f"pair tails shorter than {min_span} steps"] = dropped_tails
    if not batches:
        raise DataError(table.name, f"no pair is long enough for a warm-up of {warmup} and a span of "
                        f"{min_span} steps")
    return Segments(batches, table.dt, dropped)
