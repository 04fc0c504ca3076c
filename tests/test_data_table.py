import numpy as np
import pandas as pd
import pytest

from bayes_cf.data import PairTable, downsample, load_table, segment, split_pairs
from bayes_cf.errors import DataError
from conftest import canonical_frame


def _table(n_pairs=3, steps=60, dt=0.1, seed=0):
    f = canonical_frame(n_pairs, steps, dt, seed)
    meta = pd.DataFrame({"source": "test"}, index=pd.Index(f["pair_id"].unique(), name="pair_id"))
    return PairTable(f, meta, dt, name="test")


def test_csv_round_trip_and_summary(tmp_path, frame):
    path = tmp_path / "pairs.csv"
    frame.to_csv(path, index=False)
    table = load_table(path)
    assert table.dt == pytest.approx(0.1)
    pd.testing.assert_frame_equal(table.frame[frame.columns].reset_index(drop=True), frame, check_dtype=False)
    s = table.summary()
    assert s["pairs"] == 2 and s["steps"] == 120 and s["duration_s"] == pytest.approx(2 * 59 * 0.1)


def test_parquet_round_trip(tmp_path, frame):
    path = tmp_path / "pairs.parquet"
    frame.to_parquet(path, index=False)
    assert np.allclose(load_table(path).frame["s"], frame["s"])


def test_optional_columns_are_derived(tmp_path, frame):
    path = tmp_path / "min.csv"
    frame.drop(columns=["p", "a_leader"]).to_csv(path, index=False)
    t = load_table(path)
    # p = p_leader - leader_length - s
    assert np.allclose(t.frame["p"], frame["p"])
    # a_leader: central differences of v_leader (exact for the linear parts)
    g = frame[frame.pair_id == "P0"]
    expect = np.gradient(g["v_leader"].to_numpy(), g["t"].to_numpy())
    assert np.allclose(t.frame.loc[t.frame.pair_id == "P0", "a_leader"], expect)
    # without p nor leader_length, the leader length is 0 and p_leader is read as its rear bumper
    path2 = tmp_path / "min2.csv"
    frame.drop(columns=["p", "leader_length"]).to_csv(path2, index=False)
    t2 = load_table(path2)
    assert (t2.frame["leader_length"] == 0).all()
    assert np.allclose(t2.frame["p"], frame["p_leader"] - frame["s"])
    # leader length from positions when p is given
    path3 = tmp_path / "min3.csv"
    frame.drop(columns=["leader_length"]).to_csv(path3, index=False)
    assert np.allclose(load_table(path3).frame["leader_length"], 4.5)


def test_column_map_and_feet(tmp_path, frame):
    ft = 0.3048
    ng = frame.copy()
    for c in ("s", "dv", "v", "a", "p", "p_leader", "v_leader", "a_leader", "leader_length"):
        ng[c] = ng[c] / ft
    ng = ng.rename(columns={"pair_id": "Vehicle_ID", "s": "Space_Headway", "v": "v_Vel"})
    path = tmp_path / "ngsim.csv"
    ng.to_csv(path, index=False)
    t = load_table(path, units="ft", columns={"pair_id": "Vehicle_ID", "s": "Space_Headway", "v": "v_Vel"})
    assert np.allclose(t.frame["s"], frame["s"]) and np.allclose(t.frame["v"], frame["v"])
    with pytest.raises(DataError, match="unknown canonical column 'gap'"):
        load_table(path, columns={"gap": "Space_Headway"})
    with pytest.raises(DataError, match="'Nope'"):
        load_table(path, columns={"s": "Nope"})


def test_feet_read_as_metres_is_a_unit_error(tmp_path, frame):
    """Positions in metres but speeds in ft/s: speeds disagree with dp/dt."""
    bad = frame.copy()
    bad["v"] = bad["v"] / 0.3048
    bad["v_leader"] = bad["v_leader"] / 0.3048
    bad["dv"] = bad["v"] - bad["v_leader"]
    path = tmp_path / "mixed.csv"
    bad.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"column 'v'.*ft/s read as m/s"):
        load_table(path)


def test_downsample_take_and_mean():
    t = _table(steps=61, dt=0.1)
    d = downsample(t, 0.2, "take")
    assert d.dt == 0.2 and len(d.frame) == 3 * 31
    g = t.pair("P0")
    assert np.allclose(d.pair("P0")["s"], g["s"].to_numpy()[::2])
    m = downsample(t, 0.2, "mean")
    assert len(m.pair("P0")) == 30
    assert np.isclose(m.pair("P0")["v"].iloc[1], g["v"].iloc[2:4].mean())
    assert m.info["native_dt"] == 0.1
    with pytest.raises(DataError, match="not a whole number"):
        downsample(t, 0.25)


def test_split_is_by_pair_and_seeded():
    f = pd.concat([canonical_frame(1, n, 0.2, i).assign(pair_id=f"P{i}") for i, n in
                   enumerate([400, 300, 100, 90, 80, 70, 60, 50, 40, 30])], ignore_index=True)
    table = PairTable(f, pd.DataFrame(index=pd.Index(f.pair_id.unique(), name="pair_id")), 0.2)
    sp = split_pairs(table, n_test=3, min_test_duration=50.0, seed=1)
    # the two pairs longer than 50 s are the test set (fewer than n_test qualify)
    assert sp.test.pair_ids == ["P0", "P1"]
    ids = sp.ids()
    assert not set(ids["train"]) & set(ids["val"]) and not set(ids["train"]) & set(ids["test"])
    assert len(ids["val"]) == round(0.3 * 8) and len(ids["train"]) == 8 - len(ids["val"])
    assert split_pairs(table, n_test=3, seed=1).ids() == ids
    assert split_pairs(table, n_test=3, seed=2).ids()["val"] != ids["val"]


def test_segments_cover_pairs_without_padding():
    t = _table(n_pairs=2, steps=70, dt=0.2)
    segs = segment(t, length=25, warmup=5, min_span=10)
    # 70 steps: warm-up 5, spans 25, 25, then a tail of 15 (>= 10): kept, grouped by length
    lengths = sorted(b.length for b in segs.batches)
    assert lengths == [15, 25]
    b25 = next(b for b in segs.batches if b.length == 25)
    assert len(b25) == 4 and b25.columns["s"].shape == (4, 30)
    assert b25.context.shape == (4, 30, 3)
    # spans are consecutive, non-overlapping steps of their pair
    g = t.pair("P0")["s"].to_numpy()
    first = [i for i in range(len(b25)) if b25.pair_id[i] == "P0" and b25.start[i] == 5][0]
    assert np.array_equal(b25.span("s")[first], g[5:30])
    assert np.array_equal(b25.columns["s"][first][:5], g[:5])
    assert segs.n_steps == 2 * 65
    # a pair too short for warm-up + min_span is dropped and counted
    f = pd.concat([canonical_frame(1, 70, 0.2, 0), canonical_frame(1, 20, 0.2, 1).assign(pair_id="Q")])
    mixed = PairTable(f, pd.DataFrame(index=pd.Index(["P0", "Q"], name="pair_id")), 0.2)
    segs2 = segment(mixed, length=25, warmup=15, min_span=10)
    assert set(segs2.batches[0].pair_id) == {"P0"}
    assert segs2.dropped == {"pairs shorter than warm-up + 10 steps": 1, "pair tails shorter than 10 steps": 1}
    with pytest.raises(DataError, match="no pair is long enough"):
        segment(t, length=25, warmup=70, min_span=10)
    short = segment(t, length=25, warmup=55, min_span=10)
    assert short.n_segments == 2 and not short.dropped
    tails = segment(t, length=25, warmup=5, min_span=20)
    assert tails.dropped == {"pair tails shorter than 20 steps": 2}


def test_test_pairs_are_a_seeded_draw_among_the_long_pairs():
    lengths = [400, 390, 380, 370, 360, 350, 340, 330, 100, 90, 80, 70]
    f = pd.concat([canonical_frame(1, n, 0.2, i).assign(pair_id=f"P{i}") for i, n in enumerate(lengths)],
                  ignore_index=True)
    table = PairTable(f, pd.DataFrame(index=pd.Index(f.pair_id.unique(), name="pair_id")), 0.2)
    long = {f"P{i}" for i in range(8)}                      # the pairs longer than 50 s
    draws = [frozenset(split_pairs(table, n_test=3, seed=s).test.pair_ids) for s in range(12)]
    assert all(len(d) == 3 and d <= long for d in draws)
    assert len(set(draws)) > 3                               # the draw moves with the seed ...
    assert split_pairs(table, n_test=3, seed=5).ids() == split_pairs(table, n_test=3, seed=5).ids()  # ... and only
    assert set().union(*draws) - {"P0", "P1", "P2"}          # not always the longest
    longest = split_pairs(table, n_test=3, seed=5, test_selection="longest")
    assert longest.test.pair_ids == ["P0", "P1", "P2"]
    with pytest.raises(DataError, match="test_selection"):
        split_pairs(table, n_test=3, test_selection="shortest")
