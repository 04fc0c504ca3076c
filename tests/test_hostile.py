"""A hostile corpus, through the real command line in a subprocess: every probe expects exit status 2, one
line on stderr and the key words of its message, or (for the run-folder probes) that nothing finished is
lost. Classes: CLI values at and past their bounds, spec values at and past theirs, CSV and parquet quirks,
output paths that are files, damaged run folders, two writers on one folder, an interrupted and a killed fit
followed by a rerun, and a full disk (a stub at the write call)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

import cli_runner
from conftest import canonical_frame

from bayes_cf.specs import INFERENCE_DIR, MODELS_DIR

ROOT = Path(__file__).resolve().parents[1]
IDM = str(MODELS_DIR / "idm-se.toml")


def cli(*args, cwd=ROOT, timeout=600):
    """``python -m bayes_cf ARGS`` in a process of its own, forked warm (tests/cli_runner.py)."""
    return cli_runner.run(*args, cwd=cwd, timeout=timeout)


def refused(proc, *words):
    """Exit 2, exactly one line on stderr, no traceback, and the key words in it."""
    err = proc.stderr.strip()
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for w in words:
        assert w.lower() in err.lower(), (w, err)
    return err


@pytest.fixture(scope="module")
def csv_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    f = canonical_frame(n_pairs=3, steps=400, dt=0.2)
    path = d / "pairs.csv"
    f.to_csv(path, index=False)
    return path, f


# -- command-line values ------------------------------------------------------------------------------------
CLI_PROBES = [
    (["evaluate", "RUN", "--samples", "0"], ["--samples", "between 2"]),
    (["evaluate", "RUN", "--samples", "-5"], ["--samples"]),
    (["evaluate", "RUN", "--samples", "1"], ["--samples", "between 2"]),
    (["evaluate", "RUN", "--horizon", "0"], ["--horizon", "greater than 0"]),
    (["evaluate", "RUN", "--horizon", "-3"], ["--horizon"]),
    (["evaluate", "RUN", "--horizon", "nan"], ["--horizon", "finite"]),
    (["evaluate", "RUN", "--seed", "-1"], ["--seed", "between 0"]),
    (["evaluate", "RUN", "--seed", str(2 ** 70)], ["--seed"]),
    (["data-info", "--dt", "nan"], ["--dt", "finite"]),
    (["data-info", "--dt", "inf"], ["--dt", "finite"]),
    (["data-info", "--dt", "-0.2"], ["--dt", "greater than 0"]),
    (["data-info", "--dt", "0.2", "--native"], ["--dt", "--native"]),
    (["data-info", "--min-duration", "nan"], ["--min-duration", "finite"]),
    (["data-info", "--min-duration", "-5"], ["--min-duration", "at least 0"]),
    (["fit", "--max-epochs", "0"], ["--max-epochs", "between 1"]),
    (["fit", "--max-epochs", "-1"], ["--max-epochs"]),
    (["ablate", "--seeds", "-1"], ["--seeds", "between 0"]),
    (["ablate", "--seeds", "0,0"], ["--seeds", "repeat"]),
    (["ablate", "--workers", "0"], ["--workers", "between 1"]),
    (["ablate", "--samples", "1"], ["--samples"]),
    (["data-info-synthetic", "glitch_rate=1"], ["glitch_rate", "[0, 1)"]),
    (["data-info-synthetic", "glitch_rate=-0.1"], ["glitch_rate", "[0, 1)"]),
    (["data-info-synthetic", "glitch_size=0"], ["glitch_size"]),
]


@pytest.mark.parametrize("args,words", CLI_PROBES, ids=[" ".join(a) for a, _ in CLI_PROBES])
def test_cli_values_past_their_bounds(args, words, tmp_path):
    head, rest = args[0], args[1:]
    if head == "evaluate":
        full = ["evaluate", tmp_path, "--data", "fhwa-hv", "--out", tmp_path / "e", *rest[1:]]
    elif head == "data-info":
        full = ["data", "info", "fhwa-hv", *rest]
    elif head == "data-info-synthetic":
        full = ["data", "info", f"synthetic:idm-se?hours=0.1&{rest[0]}"]
    elif head == "fit":
        full = ["fit", IDM, "--data", "fhwa-hv", "--out", tmp_path / "r", *rest]
    else:
        full = ["ablate", "--models", IDM, "--inference", INFERENCE_DIR / "map.toml", "--data", "fhwa-hv",
                "--out", tmp_path / "g", *rest]
    refused(cli(*full), *words)
    assert not (tmp_path / "r" / "model.pt").exists() and not (tmp_path / "e").exists()


# -- spec values ----------------------------------------------------------------------------------------------
SPEC_PROBES = [
    ('name="x"\nmean="mlp"\nresidual="se"\n[mean_options]\ndropout=1.5\n', ["mean_options.dropout", "[0, 1)"]),
    ('name="x"\nmean="deepar"\nresidual="se"\n[mean_options]\ndropout=1.0\n', ["mean_options.dropout"]),
    ('name="x"\nmean="deepar"\nresidual="se"\n[mean_options]\ndropout_at="heads"\n',
     ["mean_options.dropout_at", "layers, output"]),
    ('name="x"\nmean="mlp"\nresidual="se"\n[mean_options]\ndropout_at="layers"\n',
     ["mean_options.dropout_at", "unknown key"]),
    ('name="x"\nmean="deepar"\nresidual="se"\n[mean_options]\nhidden=0\n', ["mean_options.hidden", "between 1"]),
    ('name="x"\nmean="mlp"\nresidual="se"\n[mean_options]\ndelay=0\n', ["mean_options.delay", "between 1"]),
    ('name="x"\nmean="deepar"\nresidual="se"\n[mean_options]\nhidden=99999999999999\n', ["hidden", "at most"]),
    ('name="x"\nmean="idm"\nresidual="se"\n[noise]\nsigma_0=nan\n', ["noise.sigma_0", "finite"]),
    ('name="x"\nmean="idm"\nresidual="se"\n[segments]\nlength=1\n', ["segments"]),
    ('name="x"\nmean="idm"\nresidual="se"\nnoise_family="student_t"\n[noise]\nnu=0\n', ["noise.nu", "positive"]),
    ('name="x"\nmean="idm"\nresidual="se"\nnoise_family="student_t"\n[noise]\nnu=-3.0\n', ["noise.nu", "negative"]),
    ('name="x"\nmean="idm"\nresidual="se"\n[noise]\nweight_iterations=0\n', ["noise.weight_iterations"]),
    ('name="x"\nmean="idm"\nresidual="se"\nnoise_family="cauchy"\n', ["noise_family", "gaussian, student_t"]),
]


@pytest.mark.parametrize("text,words", SPEC_PROBES, ids=[f"spec{i}" for i in range(len(SPEC_PROBES))])
def test_spec_values_past_their_bounds(text, words, tmp_path):
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    refused(cli("fit", spec, "--data", "fhwa-hv", "--out", tmp_path / "r"), "bad.toml", *words)


def test_inference_spec_bounds_and_a_spec_path_that_is_a_folder(tmp_path):
    inf = tmp_path / "inf.toml"
    inf.write_text('method="map"\n[map]\nmax_epochs=0\n')
    refused(cli("fit", IDM, "--inference", inf, "--data", "fhwa-hv", "--out", tmp_path / "r"), "inf.toml", "map")
    inf.write_text('method="map"\n[split]\ntest_selection="shortest"\n')
    refused(cli("fit", IDM, "--inference", inf, "--data", "fhwa-hv", "--out", tmp_path / "r"), "test_selection")
    refused(cli("fit", tmp_path, "--data", "fhwa-hv", "--out", tmp_path / "r"), str(tmp_path))


# -- data quirks ----------------------------------------------------------------------------------------------
def test_csv_with_a_repeated_column(csv_file, tmp_path):
    path, f = csv_file
    text = path.read_text().splitlines()
    bad = tmp_path / "dup.csv"
    bad.write_text("\n".join([text[0] + ",v"] + [r + ",1.0" for r in text[1:]]) + "\n")
    refused(cli("data", "info", bad), "dup.csv", "'v'", "2 times")


@pytest.mark.parametrize("value", ["", "NA"])
def test_csv_with_a_missing_pair_id(csv_file, tmp_path, value):
    _, f = csv_file
    g = f.copy()
    g["pair_id"] = g["pair_id"].astype(object)
    g.loc[5, "pair_id"] = value
    bad = tmp_path / "ids.csv"
    g.to_csv(bad, index=False)
    refused(cli("data", "info", bad), "ids.csv", "pair_id", "missing pair id")



@pytest.mark.parametrize("model", ["idm-se", "deepar-gibbs", "mlp-matern52"])
def test_a_fit_of_bad_data_is_refused_before_torch_is_imported(csv_file, tmp_path, model):
    """The shipped specs are checked and the data refused without importing torch, GPyTorch or Pyro (the
    command's own promise: a bad input costs a fraction of a second, not the seconds those imports take)."""
    _, f = csv_file
    bad = tmp_path / "neg.csv"
    g = f.copy()
    g.loc[7, "s"] = -1.0
    g.to_csv(bad, index=False)
    code = ("import sys\nfrom bayes_cf.cli import main\n"
            f"rc = main(['fit', {model!r}, '--data', {str(bad)!r}, '--out', {str(tmp_path / 'r')!r}])\n"
            "print(rc, sorted({'torch', 'gpytorch', 'pyro'} & set(sys.modules)))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.stdout.split("\n")[-2:] == ["2 []", ""], (proc.stdout, proc.stderr[-2000:])
    assert "neg.csv" in proc.stderr and "'s'" in proc.stderr, proc.stderr

def test_a_gap_of_a_million_km_is_refused(csv_file, tmp_path):
    _, f = csv_file
    g = f.copy()
    shift = 1e9
    g["p_leader"] += shift
    g["s"] += shift
    bad = tmp_path / "far.csv"
    g.to_csv(bad, index=False)
    refused(cli("data", "info", bad, "--native"), "far.csv", "'s'", "exceeds")


def test_parquet_with_boolean_or_datetime_columns(csv_file, tmp_path):
    _, f = csv_file
    g = f.copy()
    g["a"] = g["a"] > 0
    g.to_parquet(tmp_path / "bool.parquet", index=False)
    refused(cli("data", "info", tmp_path / "bool.parquet"), "bool.parquet", "'a'", "true/false")
    h = f.copy()
    h["t"] = pd.to_datetime(h["t"], unit="s")
    h.to_parquet(tmp_path / "time.parquet", index=False)
    refused(cli("data", "info", tmp_path / "time.parquet"), "time.parquet", "'t'", "dates")


# -- output paths ---------------------------------------------------------------------------------------------
def test_out_that_is_a_file_or_under_one(tmp_path):
    f = tmp_path / "a-file"
    f.write_text("keep me")
    refused(cli("fit", IDM, "--data", "fhwa-hv", "--out", f, "--max-epochs", "1"), "a-file", "is a file")
    refused(cli("fit", IDM, "--data", "fhwa-hv", "--out", f / "sub", "--max-epochs", "1"), "a-file", "is a file")
    assert f.read_text() == "keep me"


def test_a_full_disk_is_one_line_and_leaves_nothing_half_written(tmp_path, monkeypatch, capsys):
    """ENOSPC when ``fit.json``'s temporary file is flushed to disk (the operating system's call is replaced:
    no small file system can be mounted here for the test)."""
    import errno
    import os

    from bayes_cf.cli import main

    real_fsync = os.fsync

    def fsync(fd):
        if os.readlink(f"/proc/self/fd/{fd}").endswith("-fit.json"):
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "r" / "fit.json"))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    rc = main(["fit", IDM, "--data", "fhwa-hv", "--out", str(tmp_path / "r"), "--max-epochs", "1", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "No space left on device" in err
    assert not (tmp_path / "r" / "fit.json").exists()
    assert not [p for p in (tmp_path / "r").iterdir() if p.name.startswith(".")]   # no temporary left


# -- damaged run folders ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("finished") / "run"
    proc = cli("fit", IDM, "--data", "fhwa-hv", "--out", run, "--max-epochs", "2", "--quiet")
    assert proc.returncode == 0, proc.stderr
    return run


def _copy(run, dst):
    import shutil

    shutil.copytree(run, dst)
    return dst


@pytest.mark.parametrize("name,content,words", [
    ("fit.json", "{}", ["fit.json", "key 'format' is missing"]),
    ("fit.json", "{broken", ["fit.json", "damaged"]),
    ("fit.json", "[]", ["fit.json", "not bayes_cf's"]),
    ("model.pt", b"\x00\x01garbage" * 50, ["model.pt", "damaged"]),
    ("model.pt", "TRUNCATE", ["model.pt", "damaged"]),
    ("model.pt", "FOREIGN", ["model.pt", "not bayes_cf's"]),
    ("model.pt", "OTHER_VERSION", ["model.pt", "another version of bayes_cf"]),
    ("posterior.nc", b"\x89HDF not really" * 20, ["posterior.nc", "damaged"]),
])
def test_damaged_run_folder_files(finished_run, tmp_path, name, content, words):
    run = _copy(finished_run, tmp_path / "run")
    target = run / name
    if content == "TRUNCATE":
        target.write_bytes(target.read_bytes()[:200])
    elif content == "FOREIGN":
        torch.save({"weights": torch.zeros(3)}, target)
    elif content == "OTHER_VERSION":  # bayes_cf's layout, parameters named as another version names them
        blob = torch.load(target, weights_only=True)
        blob["state"] = {k.replace("residual.", "kernel."): v for k, v in blob["state"].items()}
        torch.save(blob, target)
    else:
        target.write_bytes(content if isinstance(content, bytes) else content.encode())
    err = refused(cli("evaluate", run, "--data", "fhwa-hv", "--out", tmp_path / "e", "--samples", "4"), *words)
    assert "weights_only=False" not in err


def test_damaged_checkpoint_on_resume_and_a_damaged_grid_record(finished_run, tmp_path):
    run = _copy(finished_run, tmp_path / "run")
    (run / "checkpoint.pt").write_bytes(b"not a checkpoint")
    err = refused(cli("fit", IDM, "--data", "fhwa-hv", "--out", run, "--max-epochs", "2"), "checkpoint.pt", "damaged")
    assert "weights_only=False" not in err
    torch.save({"model": {}, "optimizer": {}, "epoch": 1, "history": [], "best_state": {}}, run / "checkpoint.pt")
    (run / "model.pt").unlink()                        # not finished: the fit resumes from the foreign checkpoint
    refused(cli("fit", IDM, "--data", "fhwa-hv", "--out", run, "--max-epochs", "2"), "checkpoint.pt")
    grid = tmp_path / "grid"
    grid.mkdir()
    (grid / "grid.json").write_text("[]")
    refused(cli("report", grid), "grid.json", "not bayes_cf's")


# -- one writer at a time, nothing finished lost ----------------------------------------------------------------
def test_a_finished_fit_is_not_overwritten_without_asking(finished_run, tmp_path):
    run = _copy(finished_run, tmp_path / "run")
    (run / "checkpoint.pt").unlink()                      # even without its checkpoint
    before = (run / "model.pt").read_bytes()
    assert cli("evaluate", run, "--data", "fhwa-hv", "--out", run / "eval", "--samples", "4").returncode == 0
    refused(cli("fit", IDM, "--data", "fhwa-hv", "--out", run, "--seed", "1", "--max-epochs", "1"),
            "different seed", "--overwrite")
    assert (run / "model.pt").read_bytes() == before and (run / "eval" / "scores.parquet").exists()
    ok = cli("fit", IDM, "--data", "fhwa-hv", "--out", run, "--seed", "1", "--max-epochs", "1", "--overwrite",
             "--quiet")
    assert ok.returncode == 0, ok.stderr
    assert json.loads((run / "fit.json").read_text())["seed"] == 1
    assert not (run / "eval").exists()                     # no stale evaluation beside the new fit
    # an evaluation folder of another protocol is not overwritten either
    assert cli("evaluate", run, "--data", "fhwa-hv", "--out", tmp_path / "e", "--samples", "4").returncode == 0
    refused(cli("evaluate", run, "--data", "fhwa-hv", "--out", tmp_path / "e", "--samples", "6"),
            "different protocol", "--overwrite")
    assert cli("evaluate", run, "--data", "fhwa-hv", "--out", tmp_path / "e", "--samples", "6",
               "--overwrite").returncode == 0


def _wait_for(pred, timeout, proc):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("timed out")


def _popen(*args):
    # SIGINT back to its default in the child: a suite started as a background job of a non-interactive shell
    # inherits SIGINT ignored, and the interrupted fit below would then finish instead of stopping
    return subprocess.Popen([sys.executable, "-m", "bayes_cf", *map(str, args)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def test_two_writers_one_folder_and_a_killed_writers_lock(tmp_path):
    run = tmp_path / "run"
    args = ["fit", MODELS_DIR / "deepar-se.toml", "--data", "fhwa-hv", "--out", run, "--max-epochs", "40",
            "--quiet"]
    first = _popen(*args)
    _wait_for(lambda: (run / "checkpoint.pt").exists(), 300, first)
    second = cli(*args[:-1], "--seed", "3", "--quiet")
    refused(second, "being written by pid", str(first.pid))
    first.send_signal(signal.SIGKILL)                      # the holder dies; its lock stays behind
    first.communicate()
    assert (run / ".bayes_cf.lock").exists()
    again = cli(*args[:6], "--max-epochs", "2", "--quiet")  # the same fit: takes the stale lock over, resumes
    assert again.returncode == 0, again.stderr
    assert not (run / ".bayes_cf.lock").exists()


def test_an_interrupted_fit_resumes_to_the_uninterrupted_result(tmp_path):
    args = ["fit", IDM, "--data", "fhwa-hv", "--max-epochs", "12", "--quiet"]
    ref = cli(*args, "--out", tmp_path / "ref")
    assert ref.returncode == 0, ref.stderr
    run = tmp_path / "run"
    proc = _popen(*args, "--out", run)
    _wait_for(lambda: (run / "checkpoint.pt").exists(), 300, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate()
    if proc.returncode == 0:                               # it finished before the signal landed
        pytest.skip("the fit finished before SIGINT arrived")
    assert proc.returncode == 130 and "interrupted" in err and len(err.strip().splitlines()) == 1
    assert cli(*args, "--out", run).returncode == 0
    a = torch.load(tmp_path / "ref" / "model.pt", weights_only=True)["state"]
    b = torch.load(run / "model.pt", weights_only=True)["state"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_second_grid_on_the_same_folder_is_refused(tmp_path):
    from bayes_cf.runfolder import locked

    out = tmp_path / "grid"
    with locked(out, "grid folder"):                       # held by this (live) process
        proc = cli("ablate", "--models", IDM, "--inference", INFERENCE_DIR / "map.toml", "--data", "fhwa-hv",
                   "--out", out, "--max-epochs", "1", "--samples", "4")
        refused(proc, "grid folder", "being written by pid", str(os.getpid()))
    assert not (out / ".bayes_cf.lock").exists()


def test_third_party_notices_are_quiet_and_the_users_warnings_are_not(tmp_path):
    code = ("import warnings, bayes_cf, arviz, pyro, gpytorch\n"
            "warnings.warn('a warning of the user', FutureWarning)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, "HOME": str(tmp_path), "XDG_CACHE_HOME": str(tmp_path / "cache")})
    assert proc.returncode == 0 and "ArviZ is undergoing" not in proc.stderr
    assert "a warning of the user" in proc.stderr


@pytest.mark.parametrize("delay", [1.5, 4.0])
def test_a_killed_evaluation_reruns_to_the_uninterrupted_result(finished_run, tmp_path, delay):
    run = _copy(finished_run, tmp_path / "run")
    args = ["evaluate", run, "--data", "fhwa-hv", "--samples", "60", "--decompose", "--quiet"]
    ref = cli(*args, "--out", tmp_path / "ref")
    assert ref.returncode == 0, ref.stderr
    out = tmp_path / "e"
    proc = _popen(*args, "--out", out)
    time.sleep(delay)                                       # somewhere in the import, the rollouts or the writes
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    again = cli(*args, "--out", out)                        # takes a stale lock over, writes everything anew
    assert again.returncode == 0, again.stderr
    for name in ("scores.parquet", "calibration.parquet"):
        assert pd.read_parquet(out / name).equals(pd.read_parquet(tmp_path / "ref" / name)), name
    assert not [p for p in out.iterdir() if p.name.startswith(".") and p.name != ".bayes_cf.lock"]


def _temporary(folder, pid, name="model.pt", host=None):
    """A temporary of the atomic writer's form, as process ``pid`` on ``host`` (this one) would leave it."""
    import hashlib
    import socket

    tag = hashlib.sha256((host or socket.gethostname()).encode()).hexdigest()[:8]
    path = Path(folder) / f".bayes_cf-tmp-{tag}-{pid}-abcd_123-{name}"
    path.write_bytes(b"half written")
    return path


USERS_FILES = {".my.notes.txt": "notes", ".env.local": "KEY=1", ".pre-commit-config.yaml": "repos: []",
               "sub/.keep.json": "{}", "sub/deeper/.eslintrc.json": "{}", "eval/.plot.cfg": "[plot]",
               ".fit.json.abc123xy": "a user's file named like an old temporary", "notes.md": "# mine"}


def _users_files(folder):
    for name, text in USERS_FILES.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(text)


def _users_files_intact(folder):
    for name, text in USERS_FILES.items():
        assert (folder / name).read_text() == text, name


def _dead_pid():
    return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)


def test_a_stale_lock_takeover_removes_only_a_dead_writers_temporaries(tmp_path):
    from bayes_cf.runfolder import LOCK, locked

    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "fit.json").write_text("{}")                   # finished: kept
    _users_files(folder)
    dead = _dead_pid()
    gone = [_temporary(folder, dead, "fit.json"), _temporary(folder / "eval", dead, "summary.json")]
    kept = [_temporary(folder, os.getpid(), "model.pt"),               # a live writer's
            _temporary(folder, dead, "model.pt", host="another-host")]  # another host's: its pid means nothing here
    (folder / LOCK).write_text(json.dumps({"pid": dead, "host": __import__("socket").gethostname(),
                                           "since": "earlier", "time": 0}))
    with locked(folder):
        assert json.loads((folder / LOCK).read_text())["pid"] == os.getpid()
    assert (folder / "fit.json").exists() and not any(p.exists() for p in gone)
    assert all(p.exists() for p in kept)
    _users_files_intact(folder)
    assert not (folder / LOCK).exists()


def test_a_takeover_does_not_follow_links_out_of_the_folder(tmp_path):
    """A symbolic link in the run folder to a folder elsewhere: nothing there is touched, not even a file of
    the temporaries' form."""
    from bayes_cf.runfolder import LOCK, locked

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    _users_files(elsewhere)
    dead = _dead_pid()
    theirs = _temporary(elsewhere, dead, "fit.json")
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "fit.log").write_text("epoch 1\n")
    (folder / "linked").symlink_to(elsewhere, target_is_directory=True)
    (folder / LOCK).write_text(json.dumps({"pid": dead, "host": __import__("socket").gethostname(),
                                           "since": "earlier", "time": 0}))
    with locked(folder):
        pass
    assert theirs.exists()
    _users_files_intact(elsewhere)


def test_a_rerun_after_a_kill_keeps_the_users_files(tmp_path):
    """SIGKILL of a fit after its first checkpoint, the user's files (hidden ones too, in the folder and below
    it) added beside the run: the rerun takes the dead writer's lock over, removes the temporary the dead
    writer left and nothing else, and finishes."""
    run = tmp_path / "run"
    args = ["fit", IDM, "--data", "fhwa-hv", "--out", run, "--max-epochs", "40", "--quiet"]
    first = _popen(*args)
    _wait_for(lambda: (run / "checkpoint.pt").exists(), 300, first)
    _users_files(run)
    left = _temporary(run, first.pid, "checkpoint.pt")      # what a write cut off by the kill leaves
    first.send_signal(signal.SIGKILL)
    first.communicate()
    assert (run / ".bayes_cf.lock").exists()
    again = cli(*args[:6], "--max-epochs", "2", "--quiet")
    assert again.returncode == 0, again.stderr
    assert (run / "model.pt").exists() and not left.exists() and not (run / ".bayes_cf.lock").exists()
    _users_files_intact(run)


@pytest.mark.parametrize("command", ["fit", "evaluate", "ablate"])
def test_a_folder_of_the_users_does_not_become_an_output_folder(finished_run, tmp_path, command):
    project = tmp_path / "project"
    project.mkdir()
    _users_files(project)
    (project / "src").mkdir()
    (project / "src" / ".eslintrc.json").write_text("{}")
    before = sorted(p.relative_to(project) for p in project.rglob("*"))
    args = {"fit": ["fit", IDM, "--data", "fhwa-hv", "--out", project, "--max-epochs", "1"],
            "evaluate": ["evaluate", finished_run, "--data", "fhwa-hv", "--out", project, "--samples", "4"],
            "ablate": ["ablate", "--models", IDM, "--inference", "map", "--data", "fhwa-hv", "--out", project,
                       "--max-epochs", "1", "--samples", "4"]}[command]
    refused(cli(*args), str(project), "did not write", "new or empty folder")
    assert sorted(p.relative_to(project) for p in project.rglob("*")) == before
    _users_files_intact(project)


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0 or not __import__("shutil").which("setpriv"),
                    reason="needs root and setpriv to run the probe as an ordinary user")
def test_an_output_folder_without_write_permission(tmp_path):
    """As an ordinary user (nobody), for whom the folder is read-only: one line, exit 2, nothing written."""
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    tmp_path.chmod(0o755)
    cmd = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "env", f"HOME={tmp_path}",
           sys.executable, "-m", "bayes_cf"]
    for args in (["fit", IDM, "--data", "fhwa-hv", "--out", ro / "run", "--max-epochs", "1"],
                 ["fit", IDM, "--data", "fhwa-hv", "--out", ro, "--max-epochs", "1"]):
        proc = subprocess.run(cmd + [str(a) for a in args], cwd=ROOT, capture_output=True, text=True, timeout=300)
        refused(proc, str(ro), "permission denied")
    assert list(ro.iterdir()) == []


def test_a_write_that_fails_leaves_no_empty_folder_behind(tmp_path):
    from bayes_cf.runfolder import locked

    new = tmp_path / "new" / "run"
    with pytest.raises(RuntimeError, match="before anything was written"):
        with locked(new):
            raise RuntimeError("failed before anything was written")
    assert not new.exists()
    # a folder that was there before stays, and so does one the block wrote into
    for folder, write in ((tmp_path / "existing", False), (tmp_path / "written", True)):
        if not write:
            folder.mkdir()
        with pytest.raises(RuntimeError):
            with locked(folder):
                if write:
                    (folder / "fit.log").write_text("epoch 1\n")
                raise RuntimeError("later")
        assert folder.is_dir()


# -- data that is wrong in a way that would fit silently ------------------------------------------------------
@pytest.fixture(scope="module")
def good_frame():
    return canonical_frame(n_pairs=3, steps=200, dt=0.1)


@pytest.mark.parametrize("column,factor,words", [
    ("a", 1 / 9.81, ["0.102 x", "in g", "9.81"]),
    ("a", 1 / 0.3048, ["3.28 x", "ft/s^2"]),
    ("a", 3.6, ["3.6 x", "km/h per second"]),
    ("a", -1.0, ["correlation -1.00", "opposite sign"]),
    ("a", 6.0, ["6 x", "no unit"]),
    ("a_leader", 1 / 9.81, ["'a_leader'", "in g"]),
], ids=["g", "ft", "kmh", "sign", "unknown", "leader-g"])
def test_accelerations_in_another_unit_than_the_speeds(good_frame, tmp_path, column, factor, words):
    g = good_frame.copy()
    g[column] = g[column] * factor
    bad = tmp_path / "units.csv"
    g.to_csv(bad, index=False)
    refused(cli("data", "info", bad), "units.csv", f"'{column}'", "rate of change", *words)


def test_accelerations_of_a_file_read_as_feet_whose_accelerations_are_metres(good_frame, tmp_path):
    g = good_frame.copy()
    for c in ("s", "dv", "v", "p", "p_leader", "v_leader", "a_leader", "leader_length"):
        g[c] = g[c] / 0.3048                                # every length in feet but a
    bad = tmp_path / "mixed.csv"
    g.to_csv(bad, index=False)
    refused(cli("data", "info", bad, "--units", "ft"), "mixed.csv", "'a'", "0.305 x", "read as feet")
    g["a"] = g["a"] / 0.3048                                 # all in feet: accepted
    g.to_csv(bad, index=False)
    ok = cli("data", "info", bad, "--units", "ft")
    assert ok.returncode == 0, ok.stderr


@pytest.mark.parametrize("source", ["fhwa-hv", "fhwa-acc"])
def test_the_bundled_accelerations_agree_with_their_speeds(source):
    from bayes_cf.data import load
    from bayes_cf.data.table import acceleration_factor

    t = load(source, dt=None)
    starts = t.frame.groupby("pair_id", sort=False).indices
    first = sorted(int(v[0]) for v in starts.values())
    import numpy as np

    for acol, vcol in (("a", "v"), ("a_leader", "v_leader")):
        found = acceleration_factor(t.frame, np.array(first), t.dt, acol, vcol)
        assert 0.98 < found["factor"] < 1.02 and found["correlation"] > 0.99, (acol, found)


@pytest.fixture(scope="module")
def other_fit(tmp_path_factory):
    """A second finished fit: the same spec and data, another seed."""
    run = tmp_path_factory.mktemp("other") / "run"
    proc = cli("fit", IDM, "--data", "fhwa-hv", "--out", run, "--max-epochs", "1", "--seed", "1", "--quiet")
    assert proc.returncode == 0, proc.stderr
    return run


def _edit_model(target, edit):
    blob = torch.load(target, weights_only=True)
    edit(blob)
    torch.save(blob, target)


@pytest.mark.parametrize("change,words", [
    ("OTHER_FIT", ["seed"]),
    (lambda b: b.update(seed=5), ["seed differs"]),
    (lambda b: b.update(data_hash="0" * 64), ["data differs"]),
    (lambda b: b["inference_spec"]["map"].update(max_epochs=3), ["inference spec differs"]),
    (lambda b: b["model_spec"].update(name="idm-other"), ["model spec differs"]),
    (lambda b: b.update(dt=0.1), ["step differs"]),
    (lambda b: b.update(format=2), ["another version of bayes_cf"]),
], ids=["another-fit", "seed", "data", "inference", "spec-name", "step", "format"])
def test_a_model_file_of_another_fit(finished_run, other_fit, tmp_path, change, words):
    run = _copy(finished_run, tmp_path / "run")
    if change == "OTHER_FIT":
        import shutil

        shutil.copy(other_fit / "model.pt", run / "model.pt")     # a valid model file, of another fit
    else:
        _edit_model(run / "model.pt", change)
    refused(cli("evaluate", run, "--data", "fhwa-hv", "--out", tmp_path / "e", "--samples", "4"), "model.pt",
            "another", *words)
    assert not (tmp_path / "e").exists()


@pytest.mark.parametrize("key,words", [
    ("inference_spec", ["another", "inference spec differs"]),
    ("seed", ["another", "seed differs"]),
    ("format", ["another version of bayes_cf", "format None"]),
    ("state", ["not bayes_cf's", "no state"]),
])
def test_a_model_file_missing_a_record_is_refused(finished_run, tmp_path, key, words):
    """Every model file records its format, specs, seed and data: one without one of them is refused in
    one line, not read by another rule."""
    run = _copy(finished_run, tmp_path / "run")
    _edit_model(run / "model.pt", lambda b: b.pop(key))
    refused(cli("evaluate", run, "--data", "fhwa-hv", "--out", tmp_path / "e", "--samples", "4"), "model.pt", *words)
    assert not (tmp_path / "e").exists()


# -- files that are not what they claim to be -----------------------------------------------------------------
_MEASURE = ("import resource, subprocess, sys\n"
            "proc = subprocess.run(sys.argv[2:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)\n"
            "open(sys.argv[1], 'w').write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss))\n"
            "sys.stderr.write(proc.stderr)\n"
            "sys.exit(proc.returncode)\n")


def _peak_rss_mb(args, tmp_path):
    """Run the CLI in a subprocess; its exit status, stderr and peak resident memory in MB. The CLI is started
    by a small Python process whose only child it is (getrusage(RUSAGE_CHILDREN) there), so that the memory
    of this test process, which a forked child shares until it executes, is not counted."""
    peak = tmp_path / "peak.txt"
    proc = subprocess.run([sys.executable, "-c", _MEASURE, peak, sys.executable, "-m", "bayes_cf", *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    return proc, int(peak.read_text()) / 1024


@pytest.mark.parametrize("name", ["zeros.csv", "zeros.parquet"])
def test_a_large_file_of_nul_bytes_is_refused_at_once_in_bounded_memory(tmp_path, name):
    junk = tmp_path / name
    with open(junk, "wb") as fh:                           # 200 MB of NUL bytes (sparse: no disk is used)
        fh.truncate(200 * 1024 * 1024)
    proc, peak = _peak_rss_mb(["data", "info", junk], tmp_path)
    assert peak < 400, f"peak memory {peak:.0f} MB for a 200 MB file"
    refused(proc, name, "nul bytes")


def _gzip(data: bytes) -> bytes:
    import gzip

    return gzip.compress(data, mtime=0)


def _zip(members: dict) -> bytes:
    import io
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k, v in members.items():
            zf.writestr(k, v)
    return buf.getvalue()


JUNK = [
    ("picture.csv", lambda csv, pq: b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 10, ["a PNG image"]),
    ("paper.csv", lambda csv, pq: b"%PDF-1.7\n%\xe2\xe3\xcf\xd3\n1 0 obj\n" + b"x" * 500, ["a PDF document"]),
    ("table.csv", lambda csv, pq: pq, ["a parquet file", "--format parquet"]),
    ("text.parquet", lambda csv, pq: csv, ["text", "not a parquet file", "--format csv"]),
    ("noise.csv", lambda csv, pq: bytes((i * 7919) % 251 + 1 for i in range(20000)) + b"\x00", ["nul bytes"]),
    ("zeros.csv.gz", lambda csv, pq: _gzip(b"\x00" * 10_000_000), ["nothing but nul bytes", "gzip"]),
    ("broken.csv.gz", lambda csv, pq: _gzip(csv)[:40], ["gzip-compressed but damaged"]),
    ("two.zip", lambda csv, pq: _zip({"a.csv": csv, "b.csv": csv}), ["zip archive of 2 files"]),
    ("sheet.csv", lambda csv, pq: _zip({"[Content_Types].xml": b"<x/>", "xl/workbook.xml": b"<x/>"}),
     ["excel workbook"]),
    ("utf16.csv", lambda csv, pq: csv.decode().encode("utf-16"), ["utf-16", "utf-8"]),
    ("latin1.csv", lambda csv, pq: csv.replace(b"pair_id", b"pair_id\xe9", 1), ["not utf-8", "0xe9"]),
    ("oneline.csv", lambda csv, pq: b"a," * 1_500_000, ["no line break"]),
    ("model.csv", lambda csv, pq: b"\x80\x02}q\x00(X\x05\x00\x00\x00state" + b"\x00" * 100, ["nul bytes"]),
]


@pytest.mark.parametrize("name,make,words", JUNK, ids=[j[0] for j in JUNK])
def test_a_file_that_is_not_what_its_name_says(good_frame, tmp_path, name, make, words):
    csv = good_frame.to_csv(index=False).encode()
    good_frame.to_parquet(tmp_path / "_.parquet", index=False)
    (tmp_path / name).write_bytes(make(csv, (tmp_path / "_.parquet").read_bytes()))
    refused(cli("data", "info", tmp_path / name), name, *words)


@pytest.mark.parametrize("name,pack", [("pairs.csv.gz", _gzip), ("pairs.csv", _gzip),
                                       ("pairs.zip", lambda b: _zip({"pairs.csv": b})),
                                       ("pairs.csv.gz", lambda b: b)],
                         ids=["gzip", "gzip-named-csv", "zip", "plain-named-gz"])
def test_a_compressed_csv_is_read_whatever_its_name(good_frame, tmp_path, name, pack):
    (tmp_path / name).write_bytes(pack(good_frame.to_csv(index=False).encode()))
    ok = cli("data", "info", tmp_path / name)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["pairs"] == 3


def test_a_highd_folder_of_nul_files(tmp_path):
    d = tmp_path / "highd"
    d.mkdir()
    for k in ("tracks", "tracksMeta", "recordingMeta"):
        with open(d / f"01_{k}.csv", "wb") as fh:
            fh.truncate(1024 * 1024)
    refused(cli("data", "info", d), "01_", ".csv", "nul bytes")


# -- damaged run folders, beyond broken files: records that parse but are not what bayes_cf wrote -------------
def _set(path, value):
    def edit(rec):
        *head, last = path.split(".")
        for k in head:
            rec = rec[k]
        if value is KeyError:
            del rec[last]
        else:
            rec[last] = value
    return edit


FIT_DAMAGE = [
    ("empty", lambda rec: rec.clear(), ["key 'format' is missing", "another version of bayes_cf"]),
    ("no-spec", _set("model_spec", KeyError), ["key 'model_spec' is missing"]),
    ("seed-null", _set("seed", None), ["key 'seed' is null"]),
    ("seed-text", _set("seed", "zero"), ["key 'seed' is a string, not an integer"]),
    ("seed-bool", _set("seed", True), ["key 'seed' is a true/false"]),
    ("data-list", _set("data", []), ["key 'data' is a list, not a table"]),
    ("no-hash", _set("data.hash", KeyError), ["key 'data.hash' is missing"]),
    ("dt-nan", _set("data.dt", float("nan")), ["key 'data.dt'", "not finite"]),
    ("split-text", _set("split.test", "hv-1,hv-2"), ["key 'split.test' is a string, not a list"]),
    ("split-ids", _set("split.train", [1, 2]), ["key 'split.train[0]' is an integer, not a string"]),
    ("spec-no-mean", _set("model_spec.mean", KeyError), ["key 'model_spec.mean' is missing"]),
    ("method-null", _set("inference_spec.method", None), ["key 'inference_spec.method' is null"]),
    ("parameters-list", _set("parameters", [1.0]), ["key 'parameters' is a list"]),
    ("history-numbers", _set("history", [1, 2]), ["key 'history[0]'"]),
    ("format-2", _set("format", 2), ["another version of bayes_cf", "format"]),
]


def _damaged_fit_cases():
    """Every damage through evaluate; four of them through report and fit, too."""
    for name, edit, words in FIT_DAMAGE:
        for command in ("evaluate", "report", "fit"):
            if command == "evaluate" or name in ("empty", "seed-null", "data-list", "format-2"):
                yield pytest.param(name, edit, words, command, id=f"{command}-{name}")


@pytest.mark.parametrize("name,edit,words,command", list(_damaged_fit_cases()))
def test_a_fit_record_that_is_not_bayes_cfs(finished_run, tmp_path, name, edit, words, command):
    run = _copy(finished_run, tmp_path / "run")
    rec = json.loads((run / "fit.json").read_text())
    edit(rec)
    (run / "fit.json").write_text(json.dumps(rec))
    args = {"report": ["report", run],
            "evaluate": ["evaluate", run, "--data", "fhwa-hv", "--out", tmp_path / "e", "--samples", "4"],
            "fit": ["fit", IDM, "--data", "fhwa-hv", "--out", run, "--max-epochs", "2"]}[command]
    refused(cli(*args), "fit.json", *words)
    assert not (run / "report.html").exists() and not (tmp_path / "e").exists()


SUMMARY_DAMAGE = [
    ("empty", "{}", ["key 'by_model' is missing"]),
    ("by-model-table", '{"by_model": {}}', ["key 'by_model' is a table, not a list"]),
    ("diagnostics-list", '{"by_model": [], "mean_diagnostics": [1]}', ["key 'mean_diagnostics' is a list"]),
    ("run-number", '{"by_model": [], "run": 3}', ["key 'run' is an integer, not a string"]),
]


@pytest.mark.parametrize("name,text,words", SUMMARY_DAMAGE, ids=[d[0] for d in SUMMARY_DAMAGE])
def test_an_evaluation_summary_that_is_not_bayes_cfs(finished_run, tmp_path, name, text, words):
    run = _copy(finished_run, tmp_path / "run")
    (run / "eval").mkdir()
    (run / "eval" / "summary.json").write_text(text)
    refused(cli("report", run), "summary.json", *words)
    refused(cli("evaluate", run, "--data", "fhwa-hv", "--out", run / "eval", "--samples", "4"), "summary.json", *words)


def test_a_damaged_evaluation_summary_is_replaced_when_asked(finished_run, tmp_path):
    run = _copy(finished_run, tmp_path / "run")
    (run / "eval").mkdir()
    (run / "eval" / "summary.json").write_text("{}")
    ok = cli("evaluate", run, "--data", "fhwa-hv", "--out", run / "eval", "--samples", "4", "--overwrite")
    assert ok.returncode == 0, ok.stderr
    assert "by_model" in json.loads((run / "eval" / "summary.json").read_text())


# -- bayes-cf compare: the folder, its scores table and the options ------------------------------------------
def _tiny_scores(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rows = [(m, m.split("-")[0], m.split("-")[1], "map", "conditioned", f"p{i}", k, 0, "v", "CRPS", 1.0 + 0.1 * i + d)
            for m, d in (("idm-se", 0.0), ("mlp-gibbs", 0.2)) for i in range(6) for k in range(2)]
    pd.DataFrame(rows, columns=["model", "mean", "residual", "method", "mode", "pair", "start", "seed", "state",
                                "metric", "value"]).to_parquet(folder / "scores.parquet")
    return folder


def test_compare_refuses_what_it_cannot_read_in_one_line(tmp_path):
    good = _tiny_scores(tmp_path / "good")
    ok = cli("compare", good, "--state", "v")
    assert ok.returncode == 0 and "idm-se" in ok.stdout and "mlp-gibbs" in ok.stdout, ok.stderr
    refused(cli("compare", tmp_path / "nowhere"), "nowhere", "no scores.parquet")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "scores.parquet").write_bytes(b"\x00" * 64)
    refused(cli("compare", junk), "scores.parquet")
    short = tmp_path / "short"
    short.mkdir()
    pd.read_parquet(good / "scores.parquet").drop(columns="pair").to_parquet(short / "scores.parquet")
    refused(cli("compare", short), "pair")
    refused(cli("compare", good, "--metric", "MAE"), "--metric", "MAE", "RMSE, CRPS, ES")
    refused(cli("compare", good, "--state", "x"), "--state", "'x'")
    refused(cli("compare", good, "--reference", "deepar-white"), "reference model 'deepar-white' is not in the scores")
