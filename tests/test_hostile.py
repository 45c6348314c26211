"""Hostile input and hostile environments (issue 23), through the real command line.

The classes that are one bad input each (image names, configs, numbers, degenerate models, odd
--out places, misleading messages) are cases of tests/test_cli_errors.py. Here are the ones that
need a run, a second process, a signal or a full disk: a 2-image model that runs; a full disk
(outputs, a checkpoint); two runs on one --out; staging folders that SIGKILL leaves; a signal
after the training loop; and a fuzz of the model files.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch

from test_cli_errors import PREFIX, TINY, cli, listing, tree_hashes
from small_models import subset_text_model

pytestmark = pytest.mark.slow  # runs the refiner or subprocesses: pytest -m "not slow" leaves it out

HERE = Path(__file__).parent
# long enough to be interrupted or raced; a checkpoint every 20 steps
LONG = ["--quiet", "--no-rerun", "--set", "cameras.warmup=10", "--set", "data.downscale=4",
        "--set", "splats.densify_from=10", "--set", "splats.densify_until=30", "--set", "splats.densify_every=10",
        "--set", "optim.steps=200", "--set", "run.checkpoint_every=20", "--set", "optim.threads=1"]




def command(model: Path, images: Path, out: Path, *args: str) -> list:
    return [sys.executable, "-m", "posesplat.cli", str(model), "--images", str(images), "--out", str(out), *args]


def one_line_error(r, *words: str) -> str:
    assert r.returncode == 2, f"exit {r.returncode}: {r.stderr[-3000:]}"
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(PREFIX), r.stderr
    for w in words:
        assert w in lines[0].lower(), (w, lines[0])
    return lines[0]


def partials(folder: Path) -> list:
    return sorted(n for n in os.listdir(folder) if n.endswith(".partial"))


def wait_for(pred, p: subprocess.Popen, what: str, timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert p.poll() is None, f"the run ended before {what}: " + p.communicate()[1][-3000:]
        assert time.monotonic() < deadline, f"no {what}"
        time.sleep(0.02)


@contextlib.contextmanager
def killed_at_exit(p: subprocess.Popen):
    try:
        yield p
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()


# --------------------------------------------------------------------------------------------
# Class 4: two images with enough points run
# --------------------------------------------------------------------------------------------


def test_two_images_run(demo, text_model, tmp_path):
    model = subset_text_model(text_model, tmp_path / "model", [1, 2])  # two neighbours: 417 shared points
    before = tree_hashes(model, demo / "images")
    out = tmp_path / "out"
    r = cli(str(model), "--images", str(demo / "images"), "--out", str(out), *TINY)
    assert r.returncode == 0, r.stderr[-3000:]
    assert tree_hashes(model, demo / "images") == before
    inp, res = pycolmap.Reconstruction(str(model)), pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert sorted(res.reg_image_ids()) == [1, 2]
    # the gauge is removed (the cameras stay in the input's frame): the centres stay near the input's
    centre = lambda rec, i: rec.image(i).projection_center()
    baseline = np.linalg.norm(centre(inp, 1) - centre(inp, 2))
    for i in (1, 2):
        assert np.linalg.norm(centre(res, i) - centre(inp, i)) < 0.1 * baseline
    assert sorted(os.listdir(tmp_path)) == ["model", "out"]


# --------------------------------------------------------------------------------------------
# Class 6: a full disk
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def tmpfs(path: Path, size: str):
    """A tmpfs of ``size`` mounted at ``path`` (skips where mounting is not allowed)."""
    path.mkdir()
    mount, umount = shutil.which("mount"), shutil.which("umount")
    if os.geteuid() != 0 or mount is None or umount is None:
        pytest.skip("mounting a small tmpfs needs root (and mount/umount)")
    r = subprocess.run([mount, "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run([umount, "-l", str(path)], capture_output=True)


def fill(folder: Path) -> Path:
    """Fill the file system of ``folder`` to the last byte with one file."""
    filler = folder / "filler"
    with open(filler, "wb", buffering=0) as f:
        chunk = b"\0" * (64 << 10)
        while chunk:
            try:
                f.write(chunk)
            except OSError:
                chunk = chunk[: len(chunk) // 2]
    return filler


def test_outputs_that_do_not_fit(demo, tmp_path):
    with tmpfs(tmp_path / "disk", "300k") as disk:
        before = tree_hashes(demo)
        out = disk / "runs" / "out"
        r = cli(str(demo / "sparse" / "0"), "--images", str(demo / "images"), "--out", str(out), *TINY)
        line = one_line_error(r, "the disk is full", "needed", "free")
        assert str(out) in line
        assert listing(disk) == [], "something was left on the full disk"
        assert tree_hashes(demo) == before


def test_checkpoint_that_does_not_fit_keeps_the_last_good_one(demo, tmp_path):
    with tmpfs(tmp_path / "disk", "64m") as disk:
        before = tree_hashes(demo)
        out = disk / "out"
        ckpt = disk / "out.checkpoint.pt"
        p = subprocess.Popen(command(demo / "sparse" / "0", demo / "images", out, *LONG), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        with killed_at_exit(p):
            wait_for(ckpt.exists, p, "checkpoint")
            filler = fill(disk)  # the next checkpoint (20 steps on) cannot be written
            _, stderr = p.communicate(timeout=240)
        r = subprocess.CompletedProcess(p.args, p.returncode, "", stderr)
        line = one_line_error(r, "the disk is full", "checkpoint", "needed")
        assert str(ckpt) in line
        st = torch.load(ckpt, weights_only=True)["refiner"]  # the last good one, whole
        assert 0 < st["step"] < 200 and st["step"] % 20 == 0
        assert sorted(os.listdir(disk)) == ["filler", "out.checkpoint.pt"], "a partial checkpoint or output is left"
        filler.unlink()
        res = subprocess.run(command(demo / "sparse" / "0", demo / "images", out, *LONG, "--resume"),
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-3000:]
        assert sorted(os.listdir(disk)) == ["out"]
        assert tree_hashes(demo) == before


# --------------------------------------------------------------------------------------------
# Classes 7 and 8: two runs on one --out; staging folders a SIGKILL leaves
# --------------------------------------------------------------------------------------------


def test_two_runs_at_once_one_wins(demo, tmp_path):
    out = tmp_path / "out"
    args = command(demo / "sparse" / "0", demo / "images", out, *TINY)
    ps = [subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = []
    for p in ps:
        with killed_at_exit(p):
            _, err = p.communicate(timeout=300)
        results.append(subprocess.CompletedProcess(p.args, p.returncode, "", err))
    codes = sorted(r.returncode for r in results)
    assert codes == [0, 2], [(r.returncode, r.stderr[-2000:]) for r in results]
    loser = next(r for r in results if r.returncode == 2)
    one_line_error(loser)
    assert any(w in loser.stderr for w in ("another run", "filled by something else", "already exists")), loser.stderr
    assert sorted(os.listdir(tmp_path)) == ["out"], "a staging folder or checkpoint is left"
    assert (out / "report.json").is_file()


def test_second_run_refused_while_one_runs_and_stale_staging_removed(demo, tmp_path):
    out = tmp_path / "out"
    ckpt = tmp_path / "out.checkpoint.pt"
    a = subprocess.Popen(command(demo / "sparse" / "0", demo / "images", out, *LONG), stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    with killed_at_exit(a):
        wait_for(ckpt.exists, a, "checkpoint")
        staged = partials(tmp_path)
        assert len(staged) == 1 and f".{a.pid}-" in staged[0], staged
        b = cli(str(demo / "sparse" / "0"), "--images", str(demo / "images"), "--out", str(out), *TINY)
        one_line_error(b, f"another run (pid {a.pid})")
        assert partials(tmp_path) == staged, "the refused run left a staging folder"
        a.send_signal(signal.SIGKILL)  # dies mid-run: its staging folder stays behind
        a.wait()
    assert partials(tmp_path) == staged
    (tmp_path / "out.checkpoint.pt.tmp").write_bytes(b"half a checkpoint")  # as a kill mid-write leaves it
    # the next run on the same --out (a resume) removes what the dead process left, and finishes
    r = subprocess.run(command(demo / "sparse" / "0", demo / "images", out, *LONG, "--resume"),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_kills_do_not_pile_up_staging_folders(demo, tmp_path):
    """SIGKILL three runs mid-way: each next run removes the last one's staging folder."""
    out = tmp_path / "out"
    for k in range(3):
        p = subprocess.Popen(command(demo / "sparse" / "0", demo / "images", out, *LONG), stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
        with killed_at_exit(p):
            wait_for(lambda: any(f".{p.pid}-" in n for n in partials(tmp_path)), p, "staging folder")
            assert len(partials(tmp_path)) == 1, partials(tmp_path)  # the dead run's is gone already
            p.send_signal(signal.SIGKILL)
            p.wait()
    assert len(partials(tmp_path)) == 1


# --------------------------------------------------------------------------------------------
# Class 9: a signal after the training loop
# --------------------------------------------------------------------------------------------


class StderrWatch:
    """Reads a process's stderr (tqdm's \\r-separated updates) and tells when a text appeared."""

    def __init__(self, p: subprocess.Popen):
        self.text, self.p = "", p
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        while True:
            chunk = self.p.stderr.read(1)
            if not chunk:
                return
            self.text += chunk

    def saw(self, what: str) -> bool:
        return what in self.text


AFTER = ["--no-rerun", "--set", "cameras.warmup=5", "--set", "data.downscale=4", "--set", "optim.steps=30",
         "--set", "splats.densify_from=5", "--set", "splats.densify_until=20", "--set", "splats.densify_every=5",
         "--set", "optim.threads=1", "--set", "run.checkpoint_every=0"]
PHASES = {
    "pose-LM": ("poses (LM)", ["--set", "cameras.final_ba=none", "--set", "cameras.lm_iterations=8"]),
    "splats-after-the-adjustment": ("splats (cameras held)", ["--set", "cameras.final_ba=poses+focal",
                                                              "--set", "cameras.final_ba_splat_steps=500"]),
}


@pytest.mark.parametrize("phase", list(PHASES))
def test_sigterm_after_the_loop_stops_and_resumes(phase, demo, tmp_path):
    label, extra = PHASES[phase]
    model, images = demo / "sparse" / "0", demo / "images"
    before = tree_hashes(demo)
    out = tmp_path / "out"
    p = subprocess.Popen(command(model, images, out, *AFTER, *extra), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    with killed_at_exit(p):
        watch = StderrWatch(p)
        wait_for(lambda: watch.saw(label), p, f"phase {label!r}")
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=120)
        watch.thread.join(10)
    assert p.returncode == 128 + signal.SIGTERM, (p.returncode, watch.text[-3000:])
    assert "Traceback" not in watch.text, watch.text[-3000:]
    ckpt = tmp_path / "out.checkpoint.pt"
    assert str(ckpt) in watch.text and "--resume" in watch.text
    assert torch.load(ckpt, weights_only=True)["refiner"]["step"] == 30  # the end of the steps
    assert sorted(os.listdir(tmp_path)) == ["out.checkpoint.pt"], "an output or staging folder is left"
    r = subprocess.run(command(model, images, out, *AFTER, *extra, "--quiet", "--resume"), capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    ref = tmp_path / "ref"
    r = subprocess.run(command(model, images, ref, *AFTER, *extra, "--quiet"), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    for f in ("sparse/0/images.bin", "sparse/0/cameras.bin", "sparse/0/frames.bin", "splats.ply"):
        assert (out / f).read_bytes() == (ref / f).read_bytes(), f"{f}: the resumed run differs"
    assert sorted(os.listdir(tmp_path)) == ["out", "ref"]
    assert tree_hashes(demo) == before


WRITE_STOP = """
import os, signal, sys
import posesplat.gaussians as g
save = g.save_ply
def save_ply(*a, **k):  # a SIGTERM that arrives while the outputs are written
    os.kill(os.getpid(), signal.SIGTERM)
    return save(*a, **k)
g.save_ply = save_ply
from posesplat.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_sigterm_while_writing_stops_and_leaves_nothing(demo, tmp_path):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-c", WRITE_STOP, str(demo / "sparse" / "0"), "--images", str(demo / "images"),
                        "--out", str(out), *TINY], capture_output=True, text=True, timeout=300)
    assert r.returncode == 128 + signal.SIGTERM, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr and "--resume" in r.stderr, r.stderr
    assert sorted(os.listdir(tmp_path)) == ["out.checkpoint.pt"]
    assert torch.load(tmp_path / "out.checkpoint.pt", weights_only=True)["refiner"]["step"] == 20


def test_publish_onto_a_filled_out_is_one_line(tmp_path):
    """The last guard of class 7: --out filled by someone else between the check and the rename."""
    from posesplat.app import _publish
    from posesplat.errors import InputError

    stage, out = tmp_path / ".out.partial", tmp_path / "out"
    stage.mkdir()
    (stage / "report.json").write_text("{}")
    out.mkdir()
    (out / "theirs.txt").write_text("not ours")
    with pytest.raises(InputError, match="filled by something else"):
        _publish(stage, out)
    assert (out / "theirs.txt").read_text() == "not ours"


# --------------------------------------------------------------------------------------------
# The fuzz test
# --------------------------------------------------------------------------------------------


FUZZ_CASES, FUZZ_REFINES = 240, 4


def test_fuzzed_model_files_never_crash(demo, text_model, tmp_path):
    """240 byte-level mutations (fixed seed) of a small model's .bin and .txt files: each is refused
    with one InputError line or loads (the first loaded ones are refined a few steps); never an
    other exception, a crash or a hang."""
    txt = subset_text_model(text_model, tmp_path / "txt", [1, 6, 11], max_points=40)
    binary = tmp_path / "bin"
    binary.mkdir()
    pycolmap.Reconstruction(str(txt)).write_binary(str(binary))
    work = tmp_path / "work"
    work.mkdir()
    try:
        r = subprocess.run([sys.executable, str(HERE / "fuzz_models.py"), str(binary), str(txt), str(demo / "images"),
                            str(work), "23", str(FUZZ_CASES), str(FUZZ_REFINES)],
                           capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired as e:
        last = [line for line in (e.stdout or b"").decode().splitlines() if line.startswith("CASE")][-1:]
        pytest.fail(f"the fuzz hung (in {last})")
    lines = r.stdout.splitlines()
    assert r.returncode == 0, f"the worker crashed ({r.returncode}) in {lines[-1:]}:\n{r.stderr[-3000:]}"
    fails = [line for line in lines if line.startswith("FAIL")]
    assert not fails, "\n".join(fails) + "\n" + r.stderr[-3000:]
    done = lines[-1].split()
    assert done[0] == "DONE" and int(done[1]) == FUZZ_CASES
    assert int(done[2]) > 0 and int(done[3]) > 0, "no mutated model loaded: the fuzz tests nothing but refusals"


def test_sigterm_keeps_the_programs_own_handler_after_pycolmap_loads(tmp_path):
    """pycolmap's glog installs a SIGTERM handler on import that prints a native crash report (and
    can deadlock in malloc): posesplat loads pycolmap first and puts back what SIGTERM did, so a
    program's own handler still runs, and an uncaught SIGTERM ends the process without a word."""
    root = Path(__file__).resolve().parents[1]
    own = ("import os, signal, sys\n"
           "signal.signal(signal.SIGTERM, lambda *a: (print('own handler'), sys.exit(7)))\n"
           "import posesplat.scene\n"
           "os.kill(os.getpid(), signal.SIGTERM)\n"
           "signal.pause()\n")
    r = subprocess.run([sys.executable, "-c", own], cwd=root, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(root)))
    assert r.returncode == 7 and r.stdout.strip() == "own handler" and "Aborted" not in r.stderr, r.stderr[-2000:]
    default = "import os, signal, posesplat.scene\nos.kill(os.getpid(), signal.SIGTERM)\nsignal.pause()\n"
    r = subprocess.run([sys.executable, "-c", default], cwd=root, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(root)))
    assert r.returncode == -signal.SIGTERM and r.stderr == "", r.stderr[-2000:]
