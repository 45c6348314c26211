"""benchmarks/cross_fit.py on the tiny procedural scene: splats grown on one half of the images,
the other half's poses fitted against them, both halves scored against the truth."""

from __future__ import annotations

import json
import math

import pytest
from benchmark_scripts import load_benchmark

pytestmark = pytest.mark.slow  # runs the refiner and pycolmap's SfM


def test_only_the_held_out_half_moves_and_both_are_scored(tmp_path):
    bench = load_benchmark("cross_fit")
    out = tmp_path / "r.json"
    assert bench.main(["--scene", "tiny", "--cache", str(tmp_path / "cache"), "--steps", "40",
                       "--lm-iterations", "2", "--threads", "1", "--set", "data.downscale=1",
                       "--set", "splats.sh_degree=0", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["images"] == 10 and doc["gaussians"] > 0
    for when in ("before", "after"):
        for half in ("trained", "held_out"):
            assert all(math.isfinite(v) and v >= 0 for v in doc[when][half].values())
    # the trained half's cameras are held and scored on their own alignment: not a digit moves
    assert doc["after"]["trained"] == doc["before"]["trained"]
    assert doc["after"]["held_out"]["rotation_deg"] != doc["before"]["held_out"]["rotation_deg"], \
        "the LM did not move the held-out poses"
