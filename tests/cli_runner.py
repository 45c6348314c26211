"""``python -m posesplat.cli ARGS`` in a fresh process, without paying for torch's import each time.

A forkserver that has imported posesplat (and torch, pycolmap) once forks a child per call; the
child points its stdout and stderr (fds 1 and 2) at files, changes to ``cwd`` and runs
``posesplat.cli.main(ARGS)``, exiting with its status, or 1 with a traceback as Python would. The
child is a new process as far as the run can tell (its own signals, files, exit), but its 2 s
start-up is 0.05 s. Calls that need a wrapper command (``prefix``: prlimit, unshare) run as a
plain subprocess.
"""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
import tempfile

_CTX = None


def _context():
    global _CTX
    if _CTX is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["posesplat.cli", "posesplat.app", "posesplat.refiner", "pycolmap"])
        _CTX = ctx
    return _CTX


def _child(argv: list, cwd: str, out: str, err: str) -> None:
    for fd, path in ((1, out), (2, err)):
        f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.dup2(f, fd)
        os.close(f)
    os.chdir(cwd)
    sys.argv = ["posesplat.cli", *argv]
    from posesplat import cli

    sys.exit(cli.main(argv))


def run_cli(argv, *, cwd="/", timeout: float = 120, prefix: tuple = ()) -> subprocess.CompletedProcess:
    """Like ``subprocess.run([sys.executable, "-m", "posesplat.cli", *argv], capture_output=True,
    text=True, timeout=timeout, cwd=cwd)``."""
    argv = [str(a) for a in argv]
    if prefix:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        return subprocess.run([*prefix, sys.executable, "-m", "posesplat.cli", *argv], capture_output=True,
                              text=True, timeout=timeout, env=env, cwd=cwd)
    with tempfile.TemporaryDirectory() as tmp:
        out, err = os.path.join(tmp, "stdout"), os.path.join(tmp, "stderr")
        p = _context().Process(target=_child, args=(argv, str(cwd), out, err))
        p.start()
        p.join(timeout)
        if p.is_alive():
            p.kill()
            p.join()
            raise subprocess.TimeoutExpired(["posesplat.cli", *argv], timeout)
        read = lambda path: open(path, encoding="utf-8", errors="replace").read() if os.path.exists(path) else ""
        # exitcode: the status, or -N for a child a signal killed, as subprocess gives it
        return subprocess.CompletedProcess(["posesplat.cli", *argv], p.exitcode, read(out), read(err))
