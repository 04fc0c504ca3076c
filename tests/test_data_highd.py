"""HighD extraction against hand-computed values, on files written by the tests."""

import numpy as np
import pandas as pd
import pytest

from bayes_cf.data import load, load_highd
from bayes_cf.data.highd_format import write_recording
from bayes_cf.errors import DataError

FPS = 25.0


def _vehicle(vid, frames, p0, v, lane, length, direction, cls="Car"):
    frames = np.asarray(frames)
    k = frames - frames[0]
    return pd.DataFrame({"id": vid, "frame": frames, "p": p0 + v * k / FPS, "v": float(v), "a": 0.0,
                         "lane": lane, "length": length, "direction": direction, "cls": cls})


def _scene():
    """Hand-made scene, 50 s at 25 Hz (frames 0..1250).

    Direction 2, lane 5: truck 1 (12 m) at 10 m/s leads car 2 (4.5 m), 25 m behind its rear: one pair,
    50 s, gap 25 m.
    Direction 1, lane 3: car 3 (4 m) leads car 4 (5 m) at 12 m/s, gap 20 m; car 4 changes to lane 2 at
    frame 900 (36 s), far behind car 6: one pair of 36 s, and 14 s behind car 6 (dropped).
    Direction 1, lane 2: car 5 leads car 6 for frames 0..999 (40 s); then car 7 cuts in between them
    (a leader switch) until the end: two pairs, 40 s and 10 s (the second is dropped by the 30 s filter).
    """
    f = np.arange(0, 1251)
    parts = [
        _vehicle(1, f, 60.0, 10.0, 5, 12.0, 2, "Truck"),
        _vehicle(2, f, 60.0 - 12.0 - 25.0, 10.0, 5, 4.5, 2),
        _vehicle(3, f, -300.0, 12.0, 3, 4.0, 1),
    ]
    car4 = _vehicle(4, f, -300.0 - 4.0 - 20.0, 12.0, 3, 5.0, 1)
    car4.loc[car4.frame >= 900, "lane"] = 2
    car4["p"] = car4["p"] - 200.0 * (car4.frame >= 900)  # it moves far behind traffic in lane 2
    parts.append(car4)
    parts.append(_vehicle(5, f, -250.0, 9.0, 2, 4.2, 1))
    parts.append(_vehicle(6, f, -250.0 - 4.2 - 30.0, 9.0, 2, 4.8, 1))
    parts.append(_vehicle(7, np.arange(1000, 1251), -250.0 - 4.2 - 15.0 + 9.0 * 1000 / FPS, 9.0, 2, 4.0, 1))
    return pd.concat(parts, ignore_index=True)


@pytest.fixture
def highd_dir(tmp_path):
    d = tmp_path / "highd"
    write_recording(d, 1, _scene(), section=(-1000.0, 1000.0))
    return d


def test_extracted_pairs_match_hand_computed_values(highd_dir, tmp_path):
    t = load_highd(highd_dir, cache_dir=tmp_path / "c")
    assert t.dt == pytest.approx(0.04)
    ids = sorted(t.pair_ids)
    assert len(ids) == 3, ids
    meta = t.meta
    by_f = {m.follower_id: pid for pid, m in meta.iterrows()}
    # direction 2: gap 25 m behind a 12 m truck, 50 s, speed positive
    p2 = t.pair(by_f["2"])
    assert np.allclose(p2["s"], 25.0, atol=1e-3) and np.allclose(p2["v"], 10.0) and np.allclose(p2["dv"], 0.0)
    assert (len(p2) - 1) * t.dt == pytest.approx(50.0)
    assert meta.loc[by_f["2"], "leader_class"] == "truck" and meta.loc[by_f["2"], "vehicle_class"] == "car"
    assert np.allclose(p2["leader_length"], 12.0)
    # direction 1 (flipped): gap 20 m, speed +12 m/s; the lane change at frame 900 ends the pair
    p4 = t.pair(by_f["4"])
    assert np.allclose(p4["s"], 20.0, atol=1e-3) and np.allclose(p4["v"], 12.0)
    assert (len(p4) - 1) * t.dt == pytest.approx(899 / FPS)
    assert np.all(np.diff(p4["p"]) > 0)
    # the leader switch: car 6 follows car 5 for frames 0..999 only
    p6 = t.pair(by_f["6"])
    assert meta.loc[by_f["6"], "leader_id"] == "5" and np.allclose(p6["s"], 30.0, atol=1e-3)
    assert (len(p6) - 1) * t.dt == pytest.approx(999 / FPS)
    # dropped: car 4 behind car 6 after its lane change (14 s), car 6 behind car 7 and car 7 behind
    # car 5 (10 s each)
    assert t.dropped == {"shorter than 30 s": 3}
    assert t.info["highd_lane_changes"] == 1 and t.info["highd_leader_switches"] == 1
    assert t.info["highd_dhw_convention"] == ["gap"]


def test_dhw_headway_convention_and_differentiated_acceleration(tmp_path):
    d = tmp_path / "hd"
    write_recording(d, 2, _scene(), section=(-1000.0, 1000.0), dhw="headway")
    t = load_highd(d, acceleration="differentiate", cache=False)
    assert t.info["highd_dhw_convention"] == ["headway"]
    assert np.allclose(t.frame["a"], 0.0, atol=1e-6)


def test_cache_hit_gives_the_same_table(highd_dir, tmp_path):
    c = tmp_path / "cache"
    cold = load_highd(highd_dir, cache_dir=c)
    warm = load_highd(highd_dir, cache_dir=c)
    assert cold.info["highd_cache"] == ["miss"] and warm.info["highd_cache"] == ["hit"]
    pd.testing.assert_frame_equal(cold.frame, warm.frame)
    pd.testing.assert_frame_equal(cold.meta, warm.meta)
    assert cold.dropped == warm.dropped
    # changing a file's content changes the key
    tracks = highd_dir / "01_tracks.csv"
    tracks.write_text(tracks.read_text().replace("\n1250,1,", "\n1250,1,", 1) + "")
    other = load_highd(highd_dir, min_duration=20.0, cache_dir=c)
    assert other.info["highd_cache"] == ["miss"] and len(other) == 3


def test_load_infers_highd_and_downsamples(highd_dir, cache_dir):
    t = load(highd_dir)
    assert t.dt == 0.2 and t.info["native_dt"] == pytest.approx(0.04)
    assert len(t.pair(t.pair_ids[0])) == 1251 // 5 + 1


def test_highd_bad_inputs(tmp_path, highd_dir):
    tr = pd.read_csv(highd_dir / "01_tracks.csv")
    bad = tmp_path / "bad"
    bad.mkdir()
    for k in ("tracksMeta", "recordingMeta"):
        (bad / f"01_{k}.csv").write_text((highd_dir / f"01_{k}.csv").read_text())
    tr.drop(columns="dhw").to_csv(bad / "01_tracks.csv", index=False)
    with pytest.raises(DataError, match=r"01_tracks.csv, column 'dhw': required column is missing"):
        load_highd(bad, cache=False)
    tr2 = tr.copy()
    tr2.loc[10, "xVelocity"] = np.nan
    tr2.to_csv(bad / "01_tracks.csv", index=False)
    with pytest.raises(DataError, match=r"column 'xVelocity', row 12"):
        load_highd(bad, cache=False)
    tr3 = tr.copy()
    tr3["dhw"] = tr3["dhw"] * 2 + 5
    tr3.to_csv(bad / "01_tracks.csv", index=False)
    with pytest.raises(DataError, match="column 'dhw'.*disagrees"):
        load_highd(bad, cache=False)
    with pytest.raises(DataError, match="no usable pair"):
        load_highd(highd_dir, min_duration=100.0, cache=False)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="no HighD recording"):
        load_highd(empty)
