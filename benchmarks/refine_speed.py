#!/usr/bin/env python3
"""Where a refine-cameras run's time goes, per phase, for the demo and for fox; prints JSON.

Each scene runs as a user runs it (``refine-cameras --demo --out ...``; fox with the default config
on ``../shared/data/fox``), in a child process of its own so its peak memory is its own, with
timers wrapped around the refiner's methods (the code under test is not changed):

- ``load``, ``initial_ba``, ``steps`` (the optimisation loop's steps) and, inside the steps,
  ``render`` (the forward render), ``loss`` (L1 + SSIM forward), ``track_term``, ``backward`` (all of
  autograd's backward: inside it ``raster_backward`` and ``project_backward`` are the C++ kernels,
  the rest is mostly the loss's backward), ``adam`` and ``densify``;
- ``restarts``, ``evaluate``, ``camera_polish``, ``camera_lm``, ``final_ba``, ``final_ba_splats``,
  ``rerun`` (logging), ``write`` (the model and the PLY);
- each phase's share of the run's wall time and the time outside every timer (``other``).

Nested timers report inclusive times under their path (``steps/render``, ``camera_lm/render``).
A calibration figure measured in the same process (a float32 matmul's GFLOP/s at the run's thread
count) lets runs on other machines be compared as ratios; ``environment`` says which machine.

usage: python benchmarks/refine_speed.py [--scenes demo fox] [--threads 2] [--set key=value ...]
           [--json out.json]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout this script lies in, not another installed copy

DATA = ROOT.parent / "shared" / "data"
SCENES = ("demo", "fox")


class PhaseTimer:
    """Inclusive wall times of nested, named phases, keyed by their path ("steps/render")."""

    def __init__(self):
        self.total = defaultdict(float)
        self.calls = defaultdict(int)
        self._stack: list[str] = []

    @contextlib.contextmanager
    def phase(self, name: str):
        self._stack.append(name)
        key = "/".join(self._stack)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.total[key] += time.perf_counter() - t0
            self.calls[key] += 1
            self._stack.pop()

    def wrap(self, owner, attr: str, name: str, static: bool = False) -> None:
        """Time every call of ``owner.attr`` as phase ``name``."""
        fn = getattr(owner, attr)

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            with self.phase(name):
                return fn(*args, **kwargs)

        setattr(owner, attr, staticmethod(timed) if static else timed)


def calibration(threads: int, n: int = 1024, reps: int = 20) -> dict:
    """GFLOP/s of a float32 [n,n] @ [n,n] at ``threads`` (median of 5 rounds of ``reps``)."""
    import statistics

    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    rounds = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(reps):
            a @ b
        rounds.append(time.perf_counter() - t0)
    return {"matmul_n": n, "gflops": 2 * n**3 * reps / statistics.median(rounds) / 1e9}


def instrument(timer: PhaseTimer) -> None:
    import importlib

    import torch

    from posesplat import adam, densify, gaussians, refiner, scene, stages, tracks, viz

    render = importlib.import_module("posesplat.render")  # the package exports the function of that name

    R = refiner.Refiner
    for attr, name in (("train_step", "steps"), ("render_view", "render"), ("loss", "loss"),
                       ("_densify", "densify"), ("restart_splats", "restarts"), ("evaluate", "evaluate")):
        timer.wrap(R, attr, name)
    for cls, attr, name in ((stages.CameraPolish, "run_at", "camera_polish"), (stages.CameraLM, "run", "camera_lm"),
                            (stages.InitialAdjustment, "run", "initial_ba"), (stages.FinalAdjustment, "adjust", "final_ba"),
                            (stages.SplatRefit, "fit", "final_ba_splats")):
        timer.wrap(cls, attr, name)
    timer.wrap(tracks.TrackTerm, "cost", "track_term")
    timer.wrap(densify.Densifier, "update", "densify")
    timer.wrap(torch.Tensor, "backward", "backward")
    timer.wrap(render._Rasterize, "backward", "raster_backward", static=True)
    timer.wrap(render._Project, "backward", "project_backward", static=True)
    timer.wrap(adam.Adam, "step", "adam")
    timer.wrap(scene.Scene, "load", "load")
    timer.wrap(scene, "write_refined_model", "write")  # run_refine imports these at call time: the wrappers
    timer.wrap(gaussians, "save_ply", "write")
    for attr in ("on_step", "finish", "close"):
        timer.wrap(viz.RerunLogger, attr, "rerun")


def timed_refine(argv: list[str], out: Path, what: str) -> tuple[float, dict]:
    """``refine-cameras ARGV`` in this process: its wall time (s) and the report it wrote to ``out``."""
    from posesplat import cli

    t0 = time.perf_counter()
    rc = cli.main_refine(argv)
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"{what} exited {rc}")
    return wall, json.loads((out / "report.json").read_text())


def child(scene: str, threads: int, sets: list[str]) -> dict:
    from posesplat import cli
    from posesplat.environment import describe

    if scene == "demo":
        cli.demo_scene()  # built once, not timed: a user's second run finds it
    timer = PhaseTimer()
    cal = calibration(threads)
    instrument(timer)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / scene
        if scene == "demo":
            argv = ["--demo", "--out", str(out)]
        else:
            argv = [str(DATA / "fox" / "sparse" / "0"), "--images", str(DATA / "fox" / "images"), "--out", str(out)]
        argv += ["--quiet", "--threads", str(threads)] + [x for s in sets for x in ("--set", s)]
        wall, report = timed_refine(argv, out, f"refine_speed: {scene}")
    phases = {k: {"s": round(v, 3), "calls": timer.calls[k], "share": round(v / wall, 4)} for k, v in sorted(timer.total.items())}
    top = sum(v for k, v in timer.total.items() if "/" not in k)
    return {"scene": scene, "argv": argv, "wall_s": round(wall, 3), "phases": phases,
            "other_s": round(wall - top, 3), "report_time_s": report["time_s"],
            "steps": report.get("iterations"), "gaussians": report.get("gaussians"),
            "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "calibration": cal, "environment": describe(threads)}


def run_child(cmd: list[str]) -> dict | None:
    """Run a benchmark's child process (this checkout first on its path); the JSON of its last
    stdout line, or None (its stderr shown) where it failed."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    run = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    if run.returncode != 0:
        sys.stderr.write(run.stderr)
        return None
    return json.loads(run.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--child", choices=SCENES, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(a.child, a.threads, a.sets)))
        return 0
    results = []
    for scene in a.scenes:
        cmd = [sys.executable, __file__, "--child", scene, "--threads", str(a.threads)]
        cmd += [x for s in a.sets for x in ("--set", s)]
        result = run_child(cmd)
        if result is None:
            return 1
        results.append(result)
    doc = {"benchmark": "refine_speed", "threads": a.threads, "sets": a.sets, "results": results}
    from posesplat.environment import print_results

    print_results(doc, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
