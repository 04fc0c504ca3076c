"""The bad-input corpus: every file gives a DataError naming file, column and row, and the CLI prints
that one line and exits 2 with no traceback."""

import subprocess
import sys

import numpy as np
import pytest

from bayes_cf.cli import main
from bayes_cf.data import load
from bayes_cf.errors import DataError
from conftest import canonical_frame


def _csv(tmp_path, name, df=None, text=None):
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    else:
        df.to_csv(path, index=False)
    return path


def _corpus(tmp_path):
    f = canonical_frame(2, 40, 0.1)
    cases = {}
    cases["empty"] = (_csv(tmp_path, "empty.csv", text=""), None, None, "empty")
    cases["header_only"] = (_csv(tmp_path, "header.csv", text=",".join(f.columns) + "\n"), None, None, "header only")
    cases["missing_column"] = (_csv(tmp_path, "nogap.csv", f.drop(columns="s")), "s", None, "missing")
    nan = f.copy(); nan.loc[7, "v"] = np.nan
    cases["nan"] = (_csv(tmp_path, "nan.csv", nan), "v", 9, "NaN")
    inf = f.copy(); inf["a"] = inf["a"].astype(object); inf.loc[11, "a"] = "inf"
    cases["inf"] = (_csv(tmp_path, "inf.csv", inf), "a", 13, "not finite")
    txt = f.copy(); txt["s"] = txt["s"].astype(object); txt.loc[3, "s"] = "twelve"
    cases["text"] = (_csv(tmp_path, "text.csv", txt), "s", 5, "not a number")
    dup = f.copy(); dup.loc[5, "t"] = dup.loc[4, "t"]
    cases["duplicated_time"] = (_csv(tmp_path, "dup.csv", dup), "t", 7, "duplicated time")
    back = f.copy(); back.loc[5, "t"], back.loc[6, "t"] = back.loc[6, "t"], back.loc[5, "t"]
    cases["non_monotonic"] = (_csv(tmp_path, "back.csv", back), "t", 8, "backwards")
    neg = f.copy(); neg.loc[20, "s"] = -1.0; neg.loc[20, "p"] = neg.loc[20, "p_leader"] - 4.5 + 1.0
    cases["negative_gap"] = (_csv(tmp_path, "neg.csv", neg), "s", 22, "gap must be positive")
    zero = f.copy(); zero.loc[3, "s"] = 0.0
    cases["zero_gap"] = (_csv(tmp_path, "zero.csv", zero), "s", 5, "gap must be positive")
    kmh = f.copy()
    for c in ("v", "v_leader", "dv"):
        kmh[c] = kmh[c] * 3.6
    cases["kmh"] = (_csv(tmp_path, "kmh.csv", kmh), "v", 2, "km/h read as m/s")
    kmh_fast = f.copy()
    for c in ("v", "v_leader", "dv"):
        kmh_fast[c] = kmh_fast[c] * 3.6 * 2
    cases["kmh_no_positions"] = (_csv(tmp_path, "kmh2.csv", kmh_fast.drop(columns=["p"])), "v", None, "exceeds 70")
    fts = f.copy()
    for c in ("v", "v_leader", "dv"):
        fts[c] = fts[c] / 0.3048
    cases["fts"] = (_csv(tmp_path, "fts.csv", fts), "v", 2, "ft/s read as m/s")
    mixed = f.copy(); mixed.loc[10:, "t"] = mixed.loc[10:, "t"] + 0.1
    mixed = mixed[mixed.pair_id == "P0"]
    cases["mixed_steps"] = (_csv(tmp_path, "mixed.csv", mixed), "t", 12, "mixed sampling steps")
    single = f.iloc[[0]]
    cases["single_row_pair"] = (_csv(tmp_path, "single.csv", single), "pair_id", 2, "single row")
    sign = f.copy(); sign["dv"] = -sign["dv"]
    cases["dv_sign"] = (_csv(tmp_path, "sign.csv", sign), "dv", 2, "opposite sign")
    pos = f.copy(); pos.loc[4, "p"] += 3.0
    cases["positions_vs_gap"] = (_csv(tmp_path, "pos.csv", pos), "p", 6, "positions give a gap")
    hd = tmp_path / "highd"; hd.mkdir()
    (hd / "01_tracks.csv").write_text("frame,id\n1,1\n"); (hd / "01_recordingMeta.csv").write_text("id\n1\n")
    cases["highd_missing_file"] = (hd, None, None, "01_tracksMeta.csv")
    return cases


CASES = ["empty", "header_only", "missing_column", "nan", "inf", "text", "duplicated_time", "non_monotonic",
         "negative_gap", "zero_gap", "kmh", "kmh_no_positions", "fts", "mixed_steps", "single_row_pair",
         "dv_sign", "positions_vs_gap", "highd_missing_file"]


@pytest.mark.parametrize("case", CASES)
def test_bad_file_names_file_column_and_row(tmp_path, case, capsys):
    path, column, row, words = _corpus(tmp_path)[case]
    with pytest.raises(DataError) as info:
        load(path)
    msg = str(info.value)
    assert words in msg
    assert path.name in msg or (case == "highd_missing_file" and "tracksMeta" in msg)
    if column is not None:
        assert info.value.column == column and f"column '{column}'" in msg
    if row is not None:
        assert info.value.row == row and f"row {row}" in msg
    # the CLI: one line on stderr, exit 2, nothing on stdout
    rc = main(["data", "info", str(path)])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("bayes-cf: error: ") and "Traceback" not in err


def test_cli_subprocess_has_no_traceback(tmp_path):
    path, *_ = _corpus(tmp_path)["nan"]
    proc = subprocess.run([sys.executable, "-m", "bayes_cf", "data", "info", str(path)], capture_output=True,
                          text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert "nan.csv, column 'v', row 9" in proc.stderr


def test_unknown_option_and_source(tmp_path, capsys):
    with pytest.raises(DataError, match="unknown loader option 'recordings'"):
        load("fhwa-hv", recordings=[1])
    with pytest.raises(DataError, match="not a bundled set"):
        load(tmp_path / "nope.csv")
    assert main(["data", "info", "no-such-set"]) == 2
    assert "no-such-set" in capsys.readouterr().err


def test_too_short_pairs_are_counted_and_nothing_left_is_an_error(tmp_path):
    f = canonical_frame(3, 40, 0.1)
    f = f[~((f.pair_id == "P2") & (f.index % 40 > 9))]  # P2 lasts 0.9 s
    path = tmp_path / "short.csv"
    f.to_csv(path, index=False)
    t = load(path, dt=None, min_duration=2.0)
    assert len(t) == 2 and t.dropped == {"shorter than 2 s": 1}
    with pytest.raises(DataError, match="no usable pair"):
        load(path, dt=None, min_duration=100.0)


@pytest.mark.parametrize("compress", ["bz2", "xz"])
def test_a_compressed_csv_is_read_by_its_content_not_its_name(tmp_path, compress):
    import bz2
    import lzma

    from bayes_cf.data.tabular import load_table

    f = canonical_frame(n_pairs=2, steps=100, dt=0.1)
    raw = f.to_csv(index=False).encode()
    path = tmp_path / "pairs.csv"
    path.write_bytes(bz2.compress(raw) if compress == "bz2" else lzma.compress(raw))
    t = load_table(path)
    assert len(t) == 2 and len(t.frame) == len(f)
    path.write_bytes((bz2.compress if compress == "bz2" else lzma.compress)(b"\x00" * 200_000))
    with pytest.raises(DataError, match=f"nothing but NUL bytes.*inside its {compress} compression"):
        load_table(path)
