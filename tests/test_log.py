"""posesplat's messages go through logging: the CLI's --quiet and -v choose what reaches stderr."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from posesplat import cli
from posesplat.log import configure, logger


@pytest.fixture(autouse=True)
def _restore_logger():
    handlers, level, propagate = list(logger.handlers), logger.level, logger.propagate
    yield
    logger.handlers[:], logger.level, logger.propagate = handlers, level, propagate


@pytest.mark.parametrize("quiet, verbose, shown", [(True, 0, ["w"]), (False, 0, ["i", "w"]), (False, 1, ["d", "i", "w"])])
def test_configure_sets_the_level_of_the_flags(capsys, quiet, verbose, shown):
    configure(quiet=quiet, verbose=verbose)
    configure(quiet=quiet, verbose=verbose)  # idempotent: one handler, each message once
    logger.debug("d")
    logger.info("i")
    logger.warning("w")
    assert capsys.readouterr().err.splitlines() == shown


def test_a_library_user_sees_warnings_bare_without_configuring():
    """No logging set up (a script that imports posesplat): a warning reaches stderr as it is, an
    info note does not."""
    code = ("from posesplat import viz; from posesplat.log import logger; "
            "logger.info('a note'); viz._warn('no viewer')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert r.stderr.strip() == "refine-cameras: warning: no viewer"


@pytest.mark.slow
def test_verbose_says_what_each_stage_did_and_quiet_says_nothing(demo, tmp_path, capsys):
    args = [str(demo / "sparse" / "0"), "--images", str(demo / "images"), "--no-rerun", "--set", "optim.steps=20",
            "--set", "cameras.warmup=5", "--set", "splats.restart_at=[]", "--set", "run.checkpoint_every=0"]
    assert cli.main(args + ["--out", str(tmp_path / "v"), "--quiet", "-v"]) == 0  # --quiet wins: no notes
    assert capsys.readouterr().err == ""
    assert cli.main(args + ["--out", str(tmp_path / "w"), "-v"]) == 0
    err = capsys.readouterr().err
    assert "loaded 16 images of 1 camera(s)" in err
    assert "keypoint stage:" in err and "not adopted" in err  # the demo's gate rejects it (docs/accuracy.md)
    assert "stages: " in err and "train " in err
