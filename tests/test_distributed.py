"""Data-parallel refinement (posesplat.distributed, ``refine-cameras --workers N``, torchrun's
environment): reruns byte for byte, agreement with one process, and a lost worker."""

from __future__ import annotations

import json
import math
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


class _OneOfTwo:
    """Stands in for one rank of two (posesplat.distributed.World's collectives, each logged): a
    collective returns this rank's own value; ``after_any`` runs right after an agreement, as a
    signal arriving then would."""

    def __init__(self, rank: int):
        self.rank, self.size, self.comm_s, self.calls, self.after_any = rank, 2, 0.0, [], None

    main = property(lambda self: self.rank == 0)

    def mean_grads(self, params):
        self.calls.append("mean_grads")

    def sum_(self, t):
        self.calls.append("sum")
        return t

    max_ = sum_

    def any(self, flag):
        self.calls.append("any")
        if self.after_any is not None:
            self.after_any()
        return bool(flag)

    def gather(self, obj):
        self.calls.append("gather")
        return [obj, obj]

    def same_everywhere(self, t):
        return True

    def broadcast(self, obj):
        return obj


def _refiner(demo, world, extra=()):
    from posesplat.config import apply_overrides, load_config
    from posesplat.refiner import Refiner
    from posesplat.scene import Scene

    cfg = apply_overrides(load_config(None), ["data.downscale=4", "optim.threads=1", "optim.steps=12",
                                              "cameras.warmup=0", "splats.densify_from=1000",
                                              "splats.densify_until=1000", "optim.coarse_to_fine=[1]",
                                              "cameras.final_ba=none", *extra])
    return Refiner(Scene.load(demo / "sparse" / "0", demo / "images", downscale=4), cfg, world=world)


def test_a_signal_right_after_a_steps_agreement_stops_this_rank_at_the_next_one(demo):
    """A stop that lands during step 7's agreement (a signal handled as the collective returns) is
    neither lost (overwritten by the agreed "go on": the run went on past the launcher's 30 s and
    was killed without a word) nor taken at step 7 by this rank alone (the other, agreed on going
    on, would be in step 8's collectives while this one writes a checkpoint): both stop at step 8."""
    from posesplat.refiner import Interrupted

    world = _OneOfTwo(0)
    r = _refiner(demo, world, ["cameras.warmup=100"])  # no evaluation (its gather is more than this stand-in's)
    world.after_any = lambda: r.request_stop() if r.step == 7 else None
    saved = []
    with pytest.raises(Interrupted, match="stopped at step 8 of 12"):
        r.run(checkpoint=lambda rr: saved.append(rr.step))
    assert saved == [8]


def test_every_rank_checks_for_a_stop_as_often_in_the_pose_lm(demo, monkeypatch):
    """The pose LM shares the images out (rank k takes every second one from k); a stop is agreed
    on in rounds, so both ranks meet in the same number of agreements."""
    import posesplat.stages as stages

    monkeypatch.setattr(stages, "levenberg_marquardt", lambda res, x0, **kw: (x0, 0.0, 0.0))
    counts = []
    for rank in (0, 1):
        world = _OneOfTwo(rank)
        r = _refiner(demo, world)
        n = len(r.scene)
        r.stage("pose LM").poses(r)
        counts.append(world.calls.count("any"))
    assert counts == [math.ceil(n / 2)] * 2, (counts, n)


@pytest.mark.parametrize("rank0", ["0", "130", None], ids=["had-finished", "said-so", "was-killed"])
def test_a_launcher_stopped_by_a_signal_says_what_rank_0_did(monkeypatch, capsys, rank0):
    """The launcher passes a signal on and waits for the workers; rank 0 leaves its status where
    the launcher reads it. Finished: the launcher says the outputs were written; stopped (it said
    so itself): nothing more; gone without a status: the launcher's own line. Always 130."""
    import torch.distributed.launcher.api as launcher
    from torch.distributed.elastic.multiprocessing.api import SignalException

    from posesplat.app import LOCAL_WORKERS_ENV, RANK0_STATUS_ENV, launch_workers

    def fake_launch(config, entrypoint):
        def run(*args):
            if rank0 is not None:
                Path(os.environ[RANK0_STATUS_ENV]).write_text(rank0 + "\n")
            raise SignalException("stopped", signal.SIGINT)
        return run

    monkeypatch.setattr(launcher, "elastic_launch", fake_launch)
    for name in (LOCAL_WORKERS_ENV, RANK0_STATUS_ENV):  # launch_workers sets them: restored afterwards
        monkeypatch.delenv(name, raising=False)
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert launch_workers(2, ["refine", "--demo"]) == 130
        status = Path(os.environ[RANK0_STATUS_ENV])
    finally:  # it ignores them once the workers are gone
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    err = capsys.readouterr().err
    want = {"0": "interrupted after the workers had finished; the outputs were written", "130": None,
            None: "interrupted; the workers were stopped before they ended"}[rank0]
    if want is None:
        assert err == "", err
    else:
        assert len(err.splitlines()) == 1 and want in err, err
    assert not status.exists(), "the status file stayed behind"
