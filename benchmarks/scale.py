#!/usr/bin/env python3
"""How a refine-cameras run's cost grows with the number of images; prints JSON.

For each image count N (default 100, 300 and 1,000) it builds the demo scene with N views at
640x480 (``posesplat.demo.make_demo``: the same still life and ring, the same kind of SfM-like
input) with 20 track points per view, each point observed in 12 consecutive views (as SfM's tracks,
which do not span a capture; ``--points-per-image``, ``--track-length``; ``--track-length 0``: every
view that sees a point, on 2,500 points, the embedded demo's tracks), cached under
``~/.cache/posesplat/scale`` (outside the repository),
and runs ``refine-cameras`` on it with the default config and ``--set`` overrides (by default
300 steps, no splat re-fit after the final adjustment, no checkpoints), each run in a child
process of its own so that its peak memory is its own. It reports, per N:

- the wall time per phase (``refine_speed``'s timers: ``load``, ``initial_ba`` with the keypoint
  stage inside it, ``steps``, ``final_ba``, ``rerun``, ``write``, ...), the start-up
  (everything before the first step) and its cost per image, and the time per step;
- the peak resident memory of the run, and the decoded-image cache's bound (``data.cache_mb``);
- the cameras against the scene's exact truth (``reference/0``), medians.

Building a scene is not part of its run's time (it is reported apart). A calibration figure
(float32 matmul GFLOP/s, same process) and ``environment`` say which machine it ran on.

usage: python benchmarks/scale.py [--images 100 300 1000] [--size 640 480] [--threads 2]
           [--set key=value ...] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout this script lies in, not another installed copy
sys.path.insert(0, str(ROOT / "benchmarks"))

CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "posesplat" / "scale"
DEFAULT_SETS = ["optim.steps=300", "cameras.final_ba_splat_steps=0", "run.checkpoint_every=0"]


def build(n: int, size: tuple[int, int], points_per_image: int = 20, track_length: int = 12) -> tuple[Path, float]:
    """The cached scene of ``n`` views at ``size``, and the seconds it took to build (0 if cached).
    ``track_length`` 0: every view that sees a point observes it, on the demo's 2,500 points."""
    from posesplat.demo import make_demo

    tracks = f"-{points_per_image}ppi-t{track_length}" if track_length else ""
    folder = CACHE / f"demo-{n}-{size[0]}x{size[1]}{tracks}"
    if (folder / "reference" / "0" / "images.bin").exists():
        return folder, 0.0
    folder.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if track_length:
        make_demo(folder, num_images=n, size=size, num_points=points_per_image * n, track_length=track_length)
    else:
        make_demo(folder, num_images=n, size=size)
    return folder, time.perf_counter() - t0


def child(n: int, size: tuple[int, int], threads: int, sets: list[str], points_per_image: int = 20,
          track_length: int = 12) -> dict:
    import pycolmap
    import yaml

    from posesplat.environment import describe
    from posesplat.metrics import pose_errors
    from refine_speed import PhaseTimer, calibration, instrument, timed_refine

    folder, build_s = build(n, size, points_per_image, track_length)
    timer = PhaseTimer()
    cal = calibration(threads)
    instrument(timer)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        argv = [str(folder / "sparse" / "0"), "--images", str(folder / "images"), "--out", str(out),
                "--quiet", "--threads", str(threads)] + [x for s in sets for x in ("--set", s)]
        wall, report = timed_refine(argv, out, f"scale: {n} images")
        config = (out / "config.yaml").read_text()
        errors = {}
        for name, path in (("input", folder / "sparse" / "0"), ("refined", out / "sparse" / "0")):
            e = pose_errors(pycolmap.Reconstruction(str(path)), pycolmap.Reconstruction(str(folder / "reference" / "0")))
            errors[name] = {k: e[k]["median"] for k in ("rotation_deg", "translation_rel", "focal_pct", "pp_px")}
    t = timer.total
    steps = report.get("iterations") or 0
    before_steps = t.get("load", 0.0) + t.get("initial_ba", 0.0)
    cache_mb = yaml.safe_load(config)["data"]["cache_mb"]
    return {
        "images": n, "size": list(size), "points_per_image": points_per_image if track_length else None,
        "track_length": track_length or None, "observations": report.get("initial_ba", {}).get("keypoints", {}).get("observations"),
        "build_s": round(build_s, 1), "wall_s": round(wall, 2),
        "phases_s": {k: round(v, 3) for k, v in sorted(t.items())},
        "startup_s": round(before_steps, 3), "startup_ms_per_image": round(1000 * before_steps / n, 2),
        "steps": steps, "ms_per_step": round(1000 * t.get("steps", 0.0) / max(steps, 1), 1),
        "final_ba_ms_per_image": round(1000 * t.get("final_ba", 0.0) / n, 2),
        "peak_memory_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "cache_mb": cache_mb, "gaussians": report.get("gaussians"), "errors": errors,
        "argv": argv[4:], "calibration": cal, "environment": describe(threads),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, nargs="+", default=[100, 300, 1000])
    ap.add_argument("--size", type=int, nargs=2, default=[640, 480], metavar=("W", "H"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--points-per-image", type=int, default=20, help="track points per view (with --track-length)")
    ap.add_argument("--track-length", type=int, default=12,
                    help="views that observe each point (consecutive); 0: all that see it, on the demo's 2,500 points")
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE",
                    help=f"config overrides after the benchmark's own ({' '.join(DEFAULT_SETS)})")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    from refine_speed import run_child
    sets = DEFAULT_SETS + a.sets
    if a.child:
        print(json.dumps(child(a.child, tuple(a.size), a.threads, sets, a.points_per_image, a.track_length)))
        return 0
    doc = {"benchmark": "scale", "threads": a.threads, "sets": sets, "points_per_image": a.points_per_image,
           "track_length": a.track_length}
    results = []
    for n in a.images:
        cmd = [sys.executable, __file__, "--child", str(n), "--size", *map(str, a.size), "--threads", str(a.threads),
               "--points-per-image", str(a.points_per_image), "--track-length", str(a.track_length)]
        cmd += [x for s in a.sets for x in ("--set", s)]
        result = run_child(cmd)
        if result is None:
            return 1
        results.append(result)
        if a.json:  # what is measured so far, in case a later, larger run does not finish
            a.json.write_text(json.dumps(dict(doc, results=results), indent=2) + "\n")
        print(json.dumps({k: results[-1][k] for k in ("images", "wall_s", "startup_s", "ms_per_step", "peak_memory_mb")}),
              file=sys.stderr)
    doc["results"] = results
    from posesplat.environment import print_results

    print_results(doc, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
