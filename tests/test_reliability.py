"""Reliability of ``refine-cameras`` runs (issue 5), through the real command line.

* determinism: the same config twice gives byte-identical outputs, and so do 1 and 2 kernel threads;
* interruption: SIGTERM / SIGINT mid-run leaves a checkpoint and no output; ``--resume`` finishes
  and gives an uninterrupted run's outputs bit for bit; checkpoints load with weights_only=True;
* crashes: SIGKILL at random moments leaves --out either absent or complete, the input untouched.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pycolmap
import pytest
import torch
import yaml

pytestmark = pytest.mark.slow  # runs the refiner or subprocesses: pytest -m "not slow" leaves it out


COMMON = ["--quiet", "--no-rerun", "--set", "cameras.warmup=10", "--set", "data.downscale=4",
          "--set", "splats.densify_from=10", "--set", "splats.densify_until=30", "--set", "splats.densify_every=10"]
TINY = COMMON + ["--set", "optim.steps=40"]
# long enough to be interrupted mid-way; checkpoints every 20 steps
LONG = COMMON + ["--set", "optim.steps=200", "--set", "run.checkpoint_every=20", "--set", "optim.threads=1"]
# report.json fields that are measurements of the run, not results
UNSTABLE_REPORT_KEYS = ("time_s", "environment", "peak_memory_mb")


# --------------------------------------------------------------------------------------------
# Fixtures and helpers
# --------------------------------------------------------------------------------------------




def tree_hashes(*roots: Path) -> dict:
    out = {}
    for root in roots:
        for p in sorted(Path(root).rglob("*")):
            if p.is_file():
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="session")
def demo_hashes(demo) -> dict:
    return tree_hashes(demo)


def command(demo: Path, out: Path, *args: str) -> list:
    return [sys.executable, "-m", "posesplat.cli", str(demo / "sparse" / "0"), "--images", str(demo / "images"),
            "--out", str(out), *args]


def run(demo: Path, out: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(command(demo, out, *args), capture_output=True, text=True, timeout=timeout)


def checkpoint_of(out: Path) -> Path:
    return out.with_name(out.name + ".checkpoint.pt")


class Runs:
    """Uninterrupted runs, each made once per session: key -> (out folder, wall seconds)."""

    def __init__(self, demo: Path, base: Path):
        self.demo, self.base, self.done = demo, base, {}

    def get(self, key: str, *args: str) -> tuple[Path, float]:
        if key not in self.done:
            out = self.base / key / "out"
            out.parent.mkdir(parents=True)
            t = time.perf_counter()
            r = run(self.demo, out, *args)
            assert r.returncode == 0, r.stderr
            self.done[key] = (out, time.perf_counter() - t)
        return self.done[key]


@pytest.fixture(scope="session")
def runs(demo, tmp_path_factory) -> Runs:
    return Runs(demo, tmp_path_factory.mktemp("runs"))


def _report(path: Path) -> str:
    rep = json.loads(path.read_text())
    for k in UNSTABLE_REPORT_KEYS:
        rep.pop(k, None)
    return json.dumps(rep, sort_keys=True)  # a canonical text (NaN compares equal to NaN here)


def _config(path: Path, drop_threads: bool) -> dict:
    cfg = yaml.safe_load(path.read_text())
    if drop_threads:
        cfg["optim"].pop("threads")
    return cfg


def assert_same_outputs(a: Path, b: Path, *, threads_differ: bool = False) -> None:
    files = lambda d: sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())
    assert files(a) == files(b)
    sparse = [f for f in files(a) if f.startswith("sparse/0/")]
    assert {"sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin"} <= set(sparse)
    for f in sparse + ["splats.ply"]:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f"{f} differs"
    if threads_differ:
        assert _config(a / "config.yaml", True) == _config(b / "config.yaml", True)
    else:
        assert (a / "config.yaml").read_bytes() == (b / "config.yaml").read_bytes(), "config.yaml differs"
    assert _report(a / "report.json") == _report(b / "report.json"), "report.json differs"


def assert_complete(out: Path, demo: Path) -> None:
    """A finished run: every output present and readable, the model holding all the images."""
    from posesplat.config import load_config
    from posesplat.gaussians import load_ply

    inp = pycolmap.Reconstruction(str(demo / "sparse" / "0"))
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    names = lambda r: sorted(r.image(i).name for i in r.reg_image_ids())
    assert names(rec) == names(inp)
    assert rec.num_points3D() == inp.num_points3D()
    assert len(load_ply(out / "splats.ply")) > 0
    report = json.loads((out / "report.json").read_text())
    assert len(report["images"]) == len(names(inp))
    load_config(out / "config.yaml")


# --------------------------------------------------------------------------------------------
# Determinism
# --------------------------------------------------------------------------------------------


def test_same_config_twice_gives_identical_outputs(runs, demo, demo_hashes):
    a, _ = runs.get("tiny-t1", *TINY, "--set", "optim.threads=1")
    b, _ = runs.get("tiny-t1-again", *TINY, "--set", "optim.threads=1")
    assert_same_outputs(a, b)
    assert_complete(a, demo)
    assert tree_hashes(demo) == demo_hashes


def test_one_and_two_threads_give_identical_outputs(runs):
    a, _ = runs.get("tiny-t1", *TINY, "--set", "optim.threads=1")
    b, _ = runs.get("tiny-t2", *TINY, "--set", "optim.threads=2")
    assert_same_outputs(a, b, threads_differ=True)


def test_output_folders_follow_the_umask(runs):
    """The published --out (and its sparse/0) are made like any folder: 0o777 minus the umask, not
    the 0o700 of a private temporary folder."""
    a, _ = runs.get("tiny-t1", *TINY, "--set", "optim.threads=1")
    mask = os.umask(0)
    os.umask(mask)
    want = 0o777 & ~mask
    for d in (a, a / "sparse", a / "sparse" / "0"):
        assert d.stat().st_mode & 0o777 == want, f"{d} has mode {oct(d.stat().st_mode & 0o777)}, want {oct(want)}"


# --------------------------------------------------------------------------------------------
# Interruption and --resume
# --------------------------------------------------------------------------------------------


def _interrupt(demo: Path, out: Path, sig: int, after_checkpoints: int) -> subprocess.CompletedProcess:
    """Start a LONG run, wait for its n-th periodic checkpoint, send ``sig``, wait for the end."""
    ckpt = checkpoint_of(out)
    p = subprocess.Popen(command(demo, out, *LONG), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen, last = 0, None
        deadline = time.monotonic() + 240
        while seen < after_checkpoints:
            assert p.poll() is None, "the run ended before it was interrupted: " + p.communicate()[1]
            assert time.monotonic() < deadline, "no checkpoint appeared"
            if ckpt.exists():
                stamp = ckpt.stat().st_mtime_ns
                if stamp != last:
                    seen, last = seen + 1, stamp
            time.sleep(0.02)
        p.send_signal(sig)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr)


def _check_interrupted(r: subprocess.CompletedProcess, out: Path, sig: int) -> dict:
    assert r.returncode == 128 + sig, (r.returncode, r.stderr)  # the shell's convention: 130 SIGINT, 143 SIGTERM
    assert "Traceback" not in r.stderr, r.stderr
    assert not out.exists(), "an interrupted run left an --out"
    assert [p.name for p in out.parent.iterdir() if p.name.endswith(".partial")] == [], "staging folder left"
    ckpt = checkpoint_of(out)
    assert ckpt.is_file(), "no checkpoint after the interruption"
    assert str(ckpt) in r.stderr and "--resume" in r.stderr, r.stderr
    # checkpoints are plain tensors and containers: loadable without unpickling arbitrary objects
    ck = torch.load(ckpt, weights_only=True)
    st = ck["refiner"]
    assert 0 < st["step"] < 200, st["step"]
    assert isinstance(st["splats"]["means"], torch.Tensor)
    return ck


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_interrupt_then_resume_equals_uninterrupted(sig, runs, demo, demo_hashes, tmp_path):
    out = tmp_path / "out"
    # SIGTERM right after the first checkpoint, SIGINT later (after the second)
    r = _interrupt(demo, out, sig, after_checkpoints=1 if sig == signal.SIGTERM else 2)
    ck = _check_interrupted(r, out, sig)
    stopped_at = ck["refiner"]["step"]
    if sig == signal.SIGINT:
        # resuming with another configuration is refused (one line, exit 2), and changes nothing
        bad = run(demo, out, *LONG, "--set", "optim.seed=7", "--resume")
        assert bad.returncode == 2, bad.stderr
        lines = bad.stderr.splitlines()
        assert len(lines) == 1 and str(checkpoint_of(out)) in lines[0] and "configuration" in lines[0], bad.stderr
        assert not out.exists() and torch.load(checkpoint_of(out), weights_only=True)["refiner"]["step"] == stopped_at
    res = run(demo, out, *LONG, "--resume")
    assert res.returncode == 0, res.stderr
    ref, _ = runs.get("long", *LONG)
    assert_same_outputs(ref, out)
    assert not checkpoint_of(out).exists(), "the checkpoint outlived the finished run"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    assert tree_hashes(demo) == demo_hashes


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_while_starting_leaves_nothing(sig, demo, demo_hashes, tmp_path):
    """A signal after the staging folder was made but before the training loop (while the splats and
    cameras are set up): the run stops cleanly (exit 128 + the signal, a message), removing the staging folder."""
    out = tmp_path / "out"
    p = subprocess.Popen(command(demo, out, *LONG), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not any(n.endswith(".partial") for n in os.listdir(tmp_path)):
            assert p.poll() is None and time.monotonic() < deadline, "no staging folder appeared"
            time.sleep(0.002)
        p.send_signal(sig)
        try:
            _, stderr = p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the process still runs 30 s after {sig.name} (hung in a foreign signal handler?)")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert os.listdir(tmp_path) == [] or os.listdir(tmp_path) == [checkpoint_of(out).name], os.listdir(tmp_path)
    assert p.returncode == 128 + sig, (p.returncode, stderr[-2000:])
    assert "Traceback" not in stderr and "stack trace" not in stderr, stderr[-2000:]
    assert tree_hashes(demo) == demo_hashes


# --------------------------------------------------------------------------------------------
# Crashes
# --------------------------------------------------------------------------------------------


def test_sigkill_at_random_moments_leaves_no_partial_output(runs, demo, demo_hashes, tmp_path):
    """--out is either absent or complete whenever the process dies (staging folders and checkpoints
    of a killed run may remain beside it: nothing can remove them on SIGKILL)."""
    _, duration = runs.get("tiny-t1", *TINY, "--set", "optim.threads=1")
    rng = random.Random(20240605)
    outcomes = []
    for k in range(5):
        out = tmp_path / f"kill{k}" / "out"
        out.parent.mkdir()
        delay = rng.uniform(0.15, 1.05) * duration  # from start-up to (rarely) after the end
        p = subprocess.Popen(command(demo, out, *TINY, "--set", "optim.threads=1"), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        try:
            p.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGKILL)
            p.wait()
        mid_run = any(n.endswith(".partial") for n in os.listdir(out.parent))  # killed while working
        outcomes.append((round(delay, 2), p.returncode, out.exists(), mid_run))
        if out.exists():
            assert_complete(out, demo)
        assert tree_hashes(demo) == demo_hashes, "a killed run changed the input"
    # the draws cover the interesting moments: some runs really were killed, some of them mid-run
    assert any(rc == -signal.SIGKILL for _, rc, _, _ in outcomes), outcomes
    assert any(mid for *_, mid in outcomes), outcomes


# --------------------------------------------------------------------------------------------
# Numerical faults: a camera thrown behind the scene
# --------------------------------------------------------------------------------------------


def test_a_step_that_throws_a_camera_behind_the_scene_is_undone(demo):
    """One camera step that moves image 3 ten scene sizes along its optical axis (through the
    scene): the step is rejected for that image (its pose is put back), recorded with the image's
    name, the other images keep their step, and the run goes on."""
    from posesplat.config import apply_overrides, load_config
    from posesplat.refiner import Refiner
    from posesplat.scene import Scene

    cfg = apply_overrides(load_config(None), ["cameras.warmup=0", "data.downscale=4", "optim.threads=1"])
    scene = Scene.load(demo / "sparse" / "0", demo / "images", downscale=4)
    r = Refiner(scene, cfg)
    adam_step = r.cam_opt.step
    thrown = 3
    far = 10 * r.scene_size / float(r.cams.pose_unit[2])  # parameter units -> 10 scene sizes along z

    def step_and_throw():
        adam_step()
        with torch.no_grad():
            r.cams.pose_delta[thrown, 2] -= far  # moves the camera forward (T_cw translation -z)

    r.cam_opt.step = step_and_throw
    before = r.cams.pose_delta.detach().clone()
    info = r.train_step(0, 0)
    after = r.cams.pose_delta.detach()
    assert info.get("skipped") is True
    assert torch.equal(after[thrown], before[thrown]), "the thrown camera was not put back"
    assert not torch.equal(after, before), "the other images' steps were undone too"
    assert r.skipped == [{"step": 0, "image": scene.images[thrown].name, "why": "camera driven behind the scene"}]
    r.cam_opt.step = adam_step
    assert r.train_step(1, 1).get("skipped") is None  # and the run goes on
