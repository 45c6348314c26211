#!/usr/bin/env python3
"""Data-parallel refinement on one machine: 1, 2 and 4 workers (1 thread each); prints JSON.

Each run is ``refine-cameras --demo --workers N --threads 1`` with the demo's config, its steps
and schedule unchanged (the warm-up, densification and pyramid are counted in steps), so a run of
N workers sees N times the images in as many steps. Per run: wall time, train time per step, communication time per step
(rank 0's seconds in the collectives, waiting for the slowest rank included), peak memory of
rank 0, and the cameras against the demo's exact reference (medians). ``environment`` and a
matmul calibration say which machine; with more workers than cores the figures are the cores'
sharing, not the method's.

usage: python benchmarks/distributed.py [--workers 1 2 4] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout this script lies in, not another installed copy


def _calibration_gflops() -> float:
    import torch

    torch.set_num_threads(1)
    a = torch.randn(1024, 1024)
    a @ a
    t0 = time.perf_counter()
    for _ in range(10):
        a @ a
    return 10 * 2 * 1024 ** 3 / (time.perf_counter() - t0) / 1e9


def run(workers: int, folder: Path) -> dict:
    out = folder / f"w{workers}"
    cmd = [sys.executable, "-m", "posesplat.cli", "--demo", "--out", str(out), "--workers", str(workers),
           "--threads", "1", "--no-rerun", "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"workers={workers}: exit {p.returncode}: {p.stderr[-1000:]}")
    r = json.loads((out / "report.json").read_text())
    n = int(r["iterations"])  # the steps run
    after = r["against_reference"]["after"]
    t = r["time_s"]
    return {"workers": workers, "steps": n, "images_seen": n * workers, "wall_s": wall,
            "train_s": t["train"], "train_s_per_step": t["train"] / n,
            "communication_s": t["communication"], "communication_s_per_step": t["communication"] / n,
            "camera_lm_s": t["camera_lm"], "peak_memory_mb_rank0": r["peak_memory_mb"],
            "against_reference": {k: after[k]["median"] for k in ("rotation_deg", "translation_rel", "focal_pct", "pp_px")}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    from posesplat.environment import describe, print_results

    with tempfile.TemporaryDirectory(prefix="posesplat-dist-") as d:
        runs = [run(w, Path(d)) for w in a.workers]
    doc = {"benchmark": "distributed", "scene": "demo", "runs": runs,
           "calibration_gflops_1thread": _calibration_gflops(), "environment": describe(1),
           "cores": os.cpu_count()}
    print_results(doc, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
