"""Segments as tensors: what the Pyro model consumes."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bayes_cf import settings
from bayes_cf.data.segments import SegmentBatch

__all__ = ["ModelBatch", "to_batch"]


@dataclass
class ModelBatch:
    """One batch of equal-length segments.

    Attributes
    ----------
    context : torch.Tensor
        ``(n, warmup + L, 3)`` raw ``(s, dv, v)``, float32 (the networks' dtype).
    t : torch.Tensor
        ``(n, L)`` times of the span (s), in the GP dtype.
    a, v, p : torch.Tensor
        ``(n, L)`` observed acceleration, speed and position over the span, in the GP dtype.
    warmup : int
    dt : float
    pairs : numpy.ndarray, optional
        Each segment's pair id (for leave-one-pair-out checks).
    driver : torch.Tensor, optional
        Each segment's driver index (long), for the hierarchical model.
    """

    context: torch.Tensor
    t: torch.Tensor
    a: torch.Tensor
    v: torch.Tensor
    p: torch.Tensor
    warmup: int
    dt: float
    pairs: object = None
    driver: torch.Tensor | None = None

    @property
    def n_segments(self) -> int:
        return self.context.shape[0]

    @property
    def length(self) -> int:
        return self.t.shape[-1]

    def __getitem__(self, idx) -> "ModelBatch":
        return ModelBatch(self.context[idx], self.t[idx], self.a[idx], self.v[idx], self.p[idx], self.warmup, self.dt,
                          None if self.pairs is None else self.pairs[idx],
                          None if self.driver is None else self.driver[idx])


def to_batch(seg: SegmentBatch, dt: float) -> ModelBatch:
    """Convert a :class:`~bayes_cf.data.SegmentBatch` to tensors (times start at 0 in each segment)."""
    gp = settings.gp_dtype.value()
    span_t = torch.as_tensor(seg.span("t"), dtype=gp)
    return ModelBatch(
        context=torch.as_tensor(seg.context, dtype=torch.float32),
        t=span_t - span_t[:, :1],
        a=torch.as_tensor(seg.span("a"), dtype=gp),
        v=torch.as_tensor(seg.span("v"), dtype=gp),
        p=torch.as_tensor(seg.span("p"), dtype=gp),
        warmup=seg.warmup, dt=float(dt),
    )
