"""The data layer: pair tables, loaders, splitting, segmenting and resampling.

>>> from bayes_cf.data import load, split_pairs, segment
>>> table = load("fhwa-hv")                       # bundled, resampled to 5 Hz   # doctest: +SKIP
>>> split = split_pairs(table, n_test=10, min_test_duration=50, seed=0)         # doctest: +SKIP
>>> batches = segment(split.train, length=256, warmup=10)                        # doctest: +SKIP
"""

from bayes_cf.data.fhwa import load_fhwa
from bayes_cf.data.highd import load_highd
from bayes_cf.data.registry import BUNDLED, filter_duration, load
from bayes_cf.data.resample import downsample
from bayes_cf.data.segments import SegmentBatch, Segments, segment
from bayes_cf.data.split import Split, split_pairs
from bayes_cf.data.table import COLUMNS, META_COLUMNS, PairTable, validate_frame
from bayes_cf.data.tabular import load_table

__all__ = [
    "BUNDLED", "COLUMNS", "META_COLUMNS", "PairTable", "SegmentBatch", "Segments", "Split",
    "downsample", "filter_duration", "load", "load_fhwa", "load_highd", "load_table", "segment",
    "split_pairs", "validate_frame",
]
