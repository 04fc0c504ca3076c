"""Splitting pairs into train, validation and test sets (a pair never straddles two sets)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from bayes_cf.data.table import PairTable
from bayes_cf.errors import DataError

__all__ = ["GROUPS", "Split", "TEST_SELECTIONS", "fold_assignment", "split_pairs"]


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
#: What cross-validation keeps together in one fold: a pair, or every pair of one follower (the driver).
GROUPS = ("pair", "follower")


def _groups(table: PairTable, group: str) -> pd.Series:
    """Each pair's group: its own id (``pair``) or its follower's (``follower``, ``meta.follower_id``)."""
    if group not in GROUPS:
        raise DataError(table.name, f"group must be one of {', '.join(GROUPS)}, got {group!r}")
    ids = pd.Series(table.meta.index.astype(str), index=table.meta.index)
    if group == "pair":
        return ids
    fid = table.meta["follower_id"] if "follower_id" in table.meta else None
    if fid is None or fid.isna().all() or (fid.astype(str).str.strip() == "").all():
        raise DataError(table.name, "group = 'follower' needs each pair's follower_id, and this table has none",
                        column="follower_id")
    missing = fid.isna() | (fid.astype(str).str.strip() == "")
    if missing.any():
        raise DataError(table.name, f"group = 'follower' needs each pair's follower_id; pair "
                                    f"{ids[missing].iloc[0]} has none", column="follower_id")
    return fid.astype(str)


def fold_assignment(table: PairTable, folds: int, min_test_duration: float = 50.0, seed: int = 0,
                    group: str = "pair") -> pd.DataFrame:
    """Which fold tests each pair: ``pair_id, group, eligible, fold``.

    The groups (pairs, or followers) that hold at least one pair longer than ``min_test_duration`` are shuffled
    with ``seed`` and dealt in turn to ``folds`` folds, so fold sizes differ by at most one group; a pair's
    ``fold`` is its group's, and it is tested in that fold if it is ``eligible`` (long enough). Pairs of a
    group with no eligible pair have fold -1: they train in every fold. Fewer than two folds, or more folds
    than eligible groups, is :class:`~bayes_cf.errors.DataError`.
    """
    groups = _groups(table, group)
    dur = table.durations()
    eligible = dur.reindex(groups.index) > min_test_duration
    pool = sorted(set(groups[eligible]))
    if int(folds) < 2:
        raise DataError(table.name, f"cross-validation needs at least 2 folds, got {folds}")
    if int(folds) > len(pool):
        raise DataError(table.name, f"{folds} folds need at least {folds} {group}s with a pair longer than "
                                    f"{min_test_duration:g} s, and this table has {len(pool)}")
    draw = np.random.default_rng([int(seed), 0xF01D])
    fold_of = {pool[i]: k % int(folds) for k, i in enumerate(draw.permutation(len(pool)))}
    return pd.DataFrame({"pair_id": groups.index.astype(str), "group": groups.to_numpy(),
                         "eligible": eligible.to_numpy(),
                         "fold": [fold_of.get(g, -1) for g in groups]}).reset_index(drop=True)


def split_pairs(table: PairTable, n_test: int = 30, min_test_duration: float = 50.0,
                val_fraction: float = 0.3, seed: int = 0, test_selection: str = "random",
                train_fraction: float = 1.0, folds: int = 0, fold: int = 0, group: str = "pair") -> Split:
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
    folds, fold, group
        Cross-validation (``folds >= 2``; 0 is the single split above): the test set is fold ``fold`` of
        :func:`fold_assignment` (``n_test`` and ``test_selection`` are not used), and training and
        validation are drawn from the pairs of the other folds' groups, so that with ``group = "follower"``
        no driver of a test pair is trained on. Over ``fold = 0 .. folds - 1`` every eligible pair is a test
        pair exactly once.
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
    if folds:
        if not 0 <= int(fold) < int(folds):
            raise DataError(table.name, f"fold must be in 0 .. {int(folds) - 1}, got {fold}")
        fa = fold_assignment(table, folds, min_test_duration, seed, group)
        test_groups = set(fa.loc[fa["fold"] == int(fold), "group"])
        chosen = set(fa.loc[(fa["fold"] == int(fold)) & fa["eligible"], "pair_id"])
        test = [p for p in order if str(p) in chosen]
        held = set(fa.loc[fa["group"].isin(test_groups), "pair_id"])
        rest = sorted((p for p in dur.index if str(p) not in held), key=str)
        if not rest:
            raise DataError(table.name, "no pairs left for training after taking the test fold")
        return _train_val(table, test, rest, dur, rng, val_fraction, train_fraction)
    if test_selection == "random":  # a draw that depends on the seed and the set of pairs only, from a stream
        pool = sorted(long, key=str)  # of its own, so that the train/validation shuffle below is not moved by it
        draw = np.random.default_rng([int(seed), 0x7E57])
        long = [pool[i] for i in draw.permutation(len(pool))]
    chosen = set(long[: max(int(n_test), 0)])
    test = [p for p in order if p in chosen]  # longest first, whichever way they were chosen
    rest = sorted(set(dur.index) - set(test), key=str)
    if not rest:
        raise DataError(table.name, "no pairs left for training after taking the test set")
    return _train_val(table, test, rest, dur, rng, val_fraction, train_fraction)


def _train_val(table, test, rest, dur, rng, val_fraction, train_fraction) -> Split:
    """The split with ``test`` as its test pairs and ``rest`` shuffled into validation and training."""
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
