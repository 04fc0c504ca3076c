"""The ``bayes-cf`` command line in a child process that starts warm.

``run(*args)`` is ``subprocess.run([python, "-m", "bayes_cf", *args], capture_output=True)`` with the same
result (a ``CompletedProcess`` with the exit status, stdout and stderr), but the child is forked from a
server process that has already imported bayes_cf and its heavy dependencies (torch, Pyro, GPyTorch,
pandas), so a probe that is refused after reading its data costs a fraction of a second instead of the
several seconds of a fresh interpreter's imports. Each command still runs in a process of its own, with its
own exit status, working folder, environment (the caller's, as ``subprocess.run`` passes it) and standard
streams (files, not a terminal), so nothing it changes reaches the test process or the next command.

The server is a fresh interpreter (``multiprocessing``'s ``forkserver``), not the test process: a fork of a
process that has run torch's thread pools is not safe, and the test's warning filters must not apply. It
imports ``bayes_cf`` first, as ``python -m bayes_cf`` does, so the package's filters of third-party notices
are in place before the libraries that emit them. Tests of what a fresh interpreter does (that bad data is
refused before torch is imported, that third-party notices stay quiet at import) keep a real subprocess.
"""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
import tempfile
from pathlib import Path

#: imported once by the server, in this order (bayes_cf first: its warning filters before the libraries)
PRELOAD = ["bayes_cf", "bayes_cf.cli", "numpy", "pandas", "pyarrow.parquet", "scipy.stats", "torch", "pyro",
           "gpytorch", "arviz", "bayes_cf.api", "torch._dynamo"]

_context = None


def _ctx():
    global _context
    if _context is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        _context = ctx
    return _context


def _child(argv: list[str], cwd: str, env: dict, out_path: str, err_path: str) -> None:
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    out = os.open(out_path, os.O_WRONLY)
    err = os.open(err_path, os.O_WRONLY)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(out, 1)
    os.dup2(err, 2)
    os.close(out)
    os.close(err)
    sys.argv = ["bayes-cf", *argv]
    from bayes_cf.cli import main

    sys.exit(main(argv))


def run(*args, cwd=None, env=None, timeout: float = 600) -> subprocess.CompletedProcess:
    argv = [str(a) for a in args]
    with tempfile.TemporaryDirectory(prefix="bayes-cf-cli-") as tmp:
        out_path, err_path = Path(tmp) / "stdout", Path(tmp) / "stderr"
        out_path.touch()
        err_path.touch()
        proc = _ctx().Process(target=_child, args=(argv, str(cwd or os.getcwd()), dict(os.environ if env is None
                                                                                        else env),
                                                   str(out_path), str(err_path)))
        proc.start()
        proc.join(timeout)
        if proc.is_alive():
            proc.kill()
            proc.join()
            raise subprocess.TimeoutExpired(["bayes-cf", *argv], timeout)
        return subprocess.CompletedProcess(["bayes-cf", *argv], proc.exitcode,
                                           out_path.read_text(errors="replace"),
                                           err_path.read_text(errors="replace"))
