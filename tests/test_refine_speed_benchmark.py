"""benchmarks/refine_speed.py's plumbing on a short demo run: every phase it claims to time is timed."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow  # runs the refiner in a child process


def test_every_phase_of_the_steps_is_timed(tmp_path):
    steps = 30
    sets = [f"optim.steps={steps}", "cameras.warmup=5", "splats.densify_from=5", "splats.densify_until=25",
            "splats.densify_every=10", "optim.coarse_to_fine=[1]"]
    cmd = [sys.executable, str(ROOT / "benchmarks" / "refine_speed.py"), "--scenes", "demo", "--threads", "1",
           "--json", str(tmp_path / "out.json")] + [x for s in sets for x in ("--set", s)]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=600)
    doc = json.loads((tmp_path / "out.json").read_text())
    (r,) = doc["results"]
    assert r["steps"] == steps
    ph = r["phases"]
    # each wrapped method was found and called (a wrapper on a method the code no longer calls,
    # as torch.optim.Adam.step once was, would leave its phase out)
    assert ph["steps"]["calls"] == steps
    for name in ("render", "loss", "backward", "adam", "densify", "track_term"):
        assert ph[f"steps/{name}"]["calls"] >= steps and ph[f"steps/{name}"]["s"] > 0, name
    for name in ("raster_backward", "project_backward"):
        assert ph[f"steps/backward/{name}"]["calls"] == steps, name
    assert ph["camera_lm"]["calls"] == 1 and ph["initial_ba"]["calls"] == 1 and ph["evaluate"]["calls"] >= 2
    # the phases nest: the inner ones fit inside the outer, and the top ones inside the wall time
    assert sum(ph[f"steps/{n}"]["s"] for n in ("render", "loss", "backward", "adam")) <= ph["steps"]["s"]
    assert 0 <= r["other_s"] < r["wall_s"]
    assert r["calibration"]["gflops"] > 0 and r["environment"]["threads"] == 1
