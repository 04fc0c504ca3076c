"""Splitting pairs into train, validation and test sets (a pair never straddles two sets)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bayes_cf.data.table import PairTable
from bayes_cf.errors import DataError

__all__ = ["Split", "TEST_SELECTIONS", "split_pairs"]


@dataclass
class Split:
    """Three disjoint tables of whole pairs."""

    train: PairTable
    val: PairTable
    test: PairTable

    def ids(self) -> dict[str, list[str]]:
        """The pair ids of each set, for provenance."""
        return {"train": self.train.pair_ids, "val": self.val.pair_ids, "test": self.test.pair_ids}


#: How the test pairs are chosen among those longer than ``min_test_duration``.
TEST_SELECTIONS = ("random", "longest")


def split_pairs(table: PairTable, n_test: int = 30, min_test_duration: float = 50.0,
                val_fraction: float = 0.3, seed: int = 0, test_selection: str = "random",
                train_fraction: float = 1.0) -> Split:
    """Split by pair, following the paper's protocol.

    The test set is ``n_test`` pairs drawn at random (with ``seed``) among the pairs that last longer than
    ``min_test_duration`` seconds, as the paper draws its 30 (all that qualify, if fewer); with
    ``test_selection="longest"`` it is the ``n_test`` longest of them instead (ties broken by pair id). The
    remaining pairs are shuffled with ``seed`` and split into ``1 - val_fraction`` for training and
    ``val_fraction`` for validation.

    Parameters
    ----------
    table : PairTable
    n_test : int
        Number of test pairs (default 30, as in the paper).
    min_test_duration : float
        Minimum duration of a test pair in seconds (default 50 s).
    val_fraction : float
        Share of the non-test pairs used for validation (default 0.3).
    seed : int
        Seed of the test draw and of the train/validation shuffle.
    test_selection : {"random", "longest"}
        A seeded random draw among the long pairs (the paper's protocol, the default) or the longest.
    train_fraction : float
        Share of the training pairs' driving time to keep, in (0, 1] (a learning curve's axis): the first
        pairs of the seeded shuffle until that much time is reached (at least one pair). Validation and test
        pairs do not change, and a smaller fraction's pairs are a subset of a larger one's.
    """
    if not 0.0 < train_fraction <= 1.0:
        raise DataError(table.name, f"train_fraction must be in (0, 1], got {train_fraction}")
    if test_selection not in TEST_SELECTIONS:
        raise DataError(table.name, f"test_selection must be one of {', '.join(TEST_SELECTIONS)}, "
                                    f"got {test_selection!r}")
    if not 0.0 <= val_fraction < 1.0:
        raise DataError(table.name, f"val_fraction must be in [0, 1), got {val_fraction}")
    dur = table.durations()
    order = sorted(dur.index, key=lambda p: (-dur[p], str(p)))
    long = [p for p in order if dur[p] > min_test_duration]
    rng = np.random.default_rng(seed)
    if test_selection == "random":  # a draw that depends on the seed and the set of pairs only, from a stream
        pool = sorted(long, key=str)  # of its own, so that the train/validation shuffle below is not moved by it
        draw = np.random.default_rng([int(seed), 0x7E57])
        long = [pool[i] for i in draw.permutation(len(pool))]
    chosen = set(long[: max(int(n_test), 0)])
    test = [p for p in order if p in chosen]  # longest first, whichever way they were chosen
    rest = sorted(set(dur.index) - set(test), key=str)
    if not rest:
        raise DataError(table.name, "no pairs left for training after taking the test set")
    perm = [rest[i] for i in rng.permutation(len(rest))]
    n_val = int(round(val_fraction * len(perm)))
    if len(perm) > 1:
        n_val = min(max(n_val, 1 if val_fraction > 0 else 0), len(perm) - 1)
    else:
        n_val = 0
    val, train = perm[:n_val], perm[n_val:]
    if train_fraction < 1.0:
        need, acc, keep = train_fraction * float(dur[train].sum()), 0.0, []
        for p in train:
            if acc >= need - 1e-9 and keep:
                break
            keep.append(p)
            acc += float(dur[p])
        train = keep
    return Split(table.subset(train, f"{table.name}[train]"), table.subset(val, f"{table.name}[val]"),
                 table.subset(test, f"{table.name}[test]"))
