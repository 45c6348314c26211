"""Data-parallel refinement (posesplat.distributed, ``refine-cameras --workers N``, torchrun's
environment): reruns byte for byte, agreement with one process, and a lost worker."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# a demo-sized job whose cameras move: 150 steps at half the demo's resolution, the cameras free
# from step 30, a checkpoint every 50 (which changes nothing in the outputs)
SHORT = ["--set", "optim.steps=150", "--set", "cameras.warmup=30", "--set", "splats.densify_from=40",
         "--set", "splats.densify_every=40", "--set", "run.checkpoint_every=50", "--set", "data.downscale=2",
         "--set", "optim.coarse_to_fine=[1]"]

pytestmark = [pytest.mark.skipif(sys.platform != "linux", reason="uses /proc to find the workers"), pytest.mark.slow]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "posesplat.cli", *args]


def _env(**extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")  # the checkout under test
    env.update(extra)
    return env


def _run(out: Path, *args: str) -> dict:
    p = subprocess.run(_cli("--demo", "--out", str(out), "--threads", "1", "--no-rerun", "--quiet", *SHORT, *args),
                       env=_env(), capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads((out / "report.json").read_text())


def _medians(report: dict) -> dict:
    after = report["against_reference"]["after"]
    return {k: after[k]["median"] for k in ("rotation_deg", "translation_rel", "focal_pct", "pp_px")}


@pytest.fixture(scope="module")
def two_workers(tmp_path_factory) -> Path:
    """A finished two-worker run of the short job (read only)."""
    out = tmp_path_factory.mktemp("dp") / "a"
    _run(out, "--workers", "2")
    return out


def test_two_workers_rerun_byte_for_byte_and_agree_with_one(tmp_path, two_workers):
    a = json.loads((two_workers / "report.json").read_text())
    b = _run(tmp_path / "b", "--workers", "2")
    one = _run(tmp_path / "one")
    assert b["workers"] == 2
    assert a["workers"] == 2 and one["workers"] == 1
    for name in ("sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin", "splats.ply"):
        assert (two_workers / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    # every step of two workers sees two images: not the same run as one worker's, but about as good
    # (docs/distributed.md: the spread between world sizes, measured)
    before = {k: a["against_reference"]["before"][k]["median"] for k in ("rotation_deg", "translation_rel")}
    m1, m2 = _medians(one), _medians(a)
    assert m2["rotation_deg"] < 0.5 * before["rotation_deg"] and m2["translation_rel"] < 0.5 * before["translation_rel"]
    for k in m1:
        assert m2[k] < 1.7 * m1[k] and m1[k] < 1.7 * m2[k], (k, m1[k], m2[k])


def _children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            kids += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return kids


def _rank_of(pid: int):
    try:
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return None
    for kv in env:
        if kv.startswith(b"RANK="):
            return int(kv[5:])
    return None


def _wait_for_staging(out: Path, proc: subprocess.Popen, limit: float = 300.0) -> None:
    """Until rank 0 made its staging folder: the group is joined and the scene loaded."""
    t0 = time.monotonic()
    while not list(out.parent.glob(f".{out.name}.*.partial")):
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() - t0 < limit, "the run never started"
        time.sleep(0.2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_killed_worker_stops_the_launcher_with_one_line(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(_cli("--demo", "--out", str(out), "--threads", "1", "--no-rerun", "--quiet", "--workers", "2"),
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_staging(out, proc)
        victim = next(p for p in _children(proc.pid) if _rank_of(p) == 1)
        os.kill(victim, signal.SIGKILL)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=90)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 2, err[-2000:]
    assert took < 60, took
    assert lines and lines[-1].startswith("refine-cameras: error: worker 1 of 2 died (signal 9)"), err[-2000:]
    assert not any("Traceback" in line for line in lines), err[-2000:]
    assert not out.exists() and not list(tmp_path.glob(".out.*.partial")), "half an output left behind"


def test_a_lost_peer_under_torchrun_ends_the_survivor_with_one_line(tmp_path):
    """torchrun's environment without its agent (as on another machine): rank 0 itself must notice
    that rank 1 is gone, say so in one line and exit 2, leaving nothing behind."""
    out = tmp_path / "out"
    port = str(_free_port())
    procs = []
    for rank in (0, 1):
        env = _env(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2", MASTER_ADDR="127.0.0.1", MASTER_PORT=port)
        procs.append(subprocess.Popen(_cli("--demo", "--out", str(out), "--threads", "1", "--no-rerun", "--quiet"),
                                      env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    try:
        _wait_for_staging(out, procs[0])
        procs[1].kill()
        t0 = time.monotonic()
        _, err = procs[0].communicate(timeout=90)
        took = time.monotonic() - t0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    lines = [line for line in err.splitlines() if line.strip()]
    assert procs[0].returncode == 2, err[-2000:]
    assert took < 60, took
    assert len(lines) == 1 and lines[0].startswith("refine-cameras: error: worker 0 of 2: another worker stopped"), err
    assert not out.exists() and not list(tmp_path.glob(".out.*.partial"))


def test_an_interrupted_two_worker_run_resumes_to_the_same_bytes(tmp_path, two_workers):
    """SIGINT to the launcher's process group (Ctrl-C): every rank stops at the same step, rank 0
    writes the checkpoint (each rank's densification statistics in it); --resume with the same
    workers ends where an uninterrupted run ends, byte for byte; with another count it refuses."""
    opts = ["--threads", "1", "--no-rerun", "--quiet", *SHORT]
    out = tmp_path / "out"
    proc = subprocess.Popen(_cli("--demo", "--out", str(out), "--workers", "2", *opts), env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    ckpt = tmp_path / "out.checkpoint.pt"
    try:
        t0 = time.monotonic()
        while not ckpt.exists():  # step 50's checkpoint: the steps are running
            assert proc.poll() is None and time.monotonic() - t0 < 600, proc.communicate()[1][-2000:]
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert "checkpoint" in err and "--resume" in err, err
    assert ckpt.is_file() and not out.exists()
    wrong = subprocess.run(_cli("--demo", "--out", str(out), "--resume", *opts), env=_env(),
                           capture_output=True, text=True, timeout=600)
    assert wrong.returncode == 2 and "resume with --workers 2" in wrong.stderr, wrong.stderr[-2000:]
    assert ckpt.is_file(), "a refused resume removed the checkpoint"
    done = subprocess.run(_cli("--demo", "--out", str(out), "--resume", "--workers", "2", *opts), env=_env(),
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    for name in ("sparse/0/images.bin", "sparse/0/cameras.bin", "splats.ply"):
        assert (out / name).read_bytes() == (two_workers / name).read_bytes(), name


@pytest.mark.parametrize("bad", [["--set", "splats.densify_until=50"], ["--set", "optim.stepz=3"]],
                         ids=["out-of-range", "unknown-key"])
def test_bad_input_under_two_workers_is_one_line(tmp_path, bad):
    """Every worker refuses the same input; rank 0 alone says so, and the one the launcher then
    stops ends without a native crash report (three tries: the stop races the exit)."""
    for k in range(3):
        r = subprocess.run(_cli("--demo", "--out", str(tmp_path / f"o{k}"), "--workers", "2", "--threads", "1", *bad),
                           capture_output=True,
                           text=True, env=_env(), timeout=120)
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith("refine-cameras: error: "), r.stderr
        assert not (tmp_path / f"o{k}").exists()
