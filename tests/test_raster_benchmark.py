"""benchmarks/raster.py's plumbing on a tiny scene: its work counts and the arithmetic bound."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tiny_scene(path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 300
    q = rng.normal(size=(n, 4))
    K = np.array([60.0, 60.0, 32.0, 24.0])
    np.savez(path, means=rng.uniform(-1, 1, (n, 3)) * [1, 0.7, 0.3], quats=q / np.linalg.norm(q, axis=1, keepdims=True),
             scales=rng.uniform(0.02, 0.08, (n, 3)), opacities=rng.uniform(0.3, 0.9, n), colors=rng.uniform(0, 1, (n, 3)),
             viewmat=np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 3.0], [0, 0, 0, 1]]), intrinsics=K,
             intrinsics_2x=K * 2, width=64, height=48, width_2x=128, height_2x=96)


def test_reports_work_and_the_bound(tmp_path):
    _tiny_scene(tmp_path / "tiny.npz")
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "raster.py"), "--scene", str(tmp_path / "tiny.npz"),
                          "--runs", "1", "--no-reference"], capture_output=True, text=True, check=True, timeout=300)
    res = json.loads(out.stdout)["resolutions"]
    assert set(res) == {"64x48", "128x96"}
    ops = 59 + 114  # benchmarks/raster.py's OPS_PER_PAIR, forward + backward
    for r in res.values():
        assert r["pairs_evaluated"] >= r["pairs_blended"] > 0
        for threads in (1, 2):
            m = r[f"posesplat_{threads}_threads"]
            rate = m["calibration_gflops"] / 2 * 1e9
            assert m["bound_forward_backward_ms"] == pytest.approx(ops * r["pairs_evaluated"] / rate * 1e3)
            assert m["forward_backward_over_bound"] == pytest.approx(m["forward_backward_ms"] / m["bound_forward_backward_ms"])
            assert m["forward_backward_over_bound"] > 1  # nothing beats the arithmetic
