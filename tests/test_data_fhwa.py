import numpy as np
import pandas as pd
import pytest

from bayes_cf.cli import main
from bayes_cf.data import load, load_fhwa
from bayes_cf.data.fhwa import convert_source
from conftest import SHARED_DATA


def test_bundled_sets_by_name():
    hv, acc = load_fhwa("fhwa-hv"), load_fhwa("fhwa-acc")
    assert len(hv) == 139 and len(acc) == 49
    assert len(hv.frame) + len(acc.frame) == 39085
    assert hv.dt == pytest.approx(0.1)
    assert set(hv.meta["leader_class"]) == {"human"} and set(acc.meta["leader_class"]) == {"acc"}
    # closing speed sign and the 5 m leader length of the source's spacing
    f = hv.frame
    assert np.allclose(f["dv"], f["v"] - f["v_leader"])
    assert np.allclose(f["s"], f["p_leader"] - 5.0 - f["p"])
    minutes = hv.durations().sum() / 60
    assert 45 < minutes < 50  # the data's README: 48 min in all


def test_load_resamples_to_5hz_and_leader_length_option():
    t = load("fhwa-hv")
    assert t.dt == 0.2 and t.info["native_dt"] == pytest.approx(0.1)
    t4 = load("fhwa-hv", leader_length=4.0)
    assert np.allclose(t4.frame["s"] - t.frame["s"], 1.0)


@pytest.mark.skipif(not SHARED_DATA.exists(), reason="the source data folder is not beside the checkout")
def test_bundled_copy_matches_the_source(tmp_path):
    import importlib.resources as r
    out = convert_source(SHARED_DATA, tmp_path / "copy.csv.gz")
    bundled = r.files("bayes_cf.data").joinpath("bundled", "fhwa_tgsim.csv.gz").read_bytes()
    assert out.read_bytes() == bundled
    # and the gap we compute reproduces the source's spacing column
    src = pd.read_csv(SHARED_DATA / "HV" / "run-1-veh-16-pair-18.csv")
    ours = load_fhwa("fhwa-hv").pair("hv-18")
    assert np.allclose(ours["s"], src["spacing"]) and np.allclose(ours["dv"], src["speed_difference"])


def test_cli_data_info(capsys):
    import json
    assert main(["data", "info", "fhwa-acc"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["pairs"] == 49 and info["dt"] == 0.2 and info["sources"] == {"fhwa-acc": 49}
    assert set(info) >= {"steps", "duration_s", "dropped", "data_hash"}
