"""benchmarks/photometric_bias.py on the tiny scene: the Newton step of the intrinsics with the true
splats and poses, and what it shows (the classic blur's bias grows with the downscale; the
antialiased renderer matches the photos better)."""

from __future__ import annotations

import json
import math

from benchmark_scripts import load_benchmark
import pytest

pytestmark = pytest.mark.slow  # runs the refiner or subprocesses: pytest -m "not slow" leaves it out


def test_the_classic_blur_biases_the_intrinsics_more_the_smaller_the_render(tmp_path):
    bench = load_benchmark("photometric_bias")
    out = tmp_path / "r.json"
    assert bench.main(["--scene", "tiny", "--cache", str(tmp_path / "cache"), "--downscale", "1", "2", "--views", "4",
                       "--loss", "l2", "--threads", "1", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert len(list((tmp_path / "cache" / "tiny" / "images").glob("*.jpg"))) == 10
    rows = {(r["downscale"], r["antialiased"]): r for r in doc["results"]}
    assert set(rows) == {(1, False), (1, True), (2, False), (2, True)}
    size = {k: math.hypot(*r["newton_step_px"].values()) for k, r in rows.items()}
    for r in rows.values():
        assert all(e > 0 for e in r["hessian_eigenvalues"])  # a minimum nearby, so the step means something
    assert size[(2, False)] > 2 * size[(1, False)]
    assert size[(2, True)] < size[(2, False)]
    assert rows[(2, True)]["loss_at_truth"] < 0.7 * rows[(2, False)]["loss_at_truth"]
