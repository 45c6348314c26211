"""benchmarks/error_modes.py: the tracks' reduced camera Hessian, its gauge, and the split of a
camera error over its weak directions; the photometric loss along a run's step to the truth."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from benchmark_scripts import load_benchmark

bench = load_benchmark("error_modes")


@pytest.fixture(scope="module")
def reference(demo):
    return pycolmap.Reconstruction(str(demo / "reference" / "0"))


@pytest.fixture(scope="module")
def modes_of_reference(reference):
    tr = bench.Tracks(reference)
    S, _, _, sigma = tr.schur()
    return tr, S, sigma


def test_the_gauge_is_a_seven_dimensional_null_space(modes_of_reference):
    tr, S, sigma = modes_of_reference
    w, _, _ = bench.modes(S)
    assert S.shape == (tr.num_params, tr.num_params) == (6 * 16 + 4, 6 * 16 + 4)
    assert np.abs(w[:bench.GAUGE]).max() < 1e-9 * w[-1]  # a similarity of cameras and points costs nothing
    assert w[bench.GAUGE] > 1e-6 * w[-1]  # and nothing else is free
    assert 0.2 < sigma < 1.0  # the demo's keypoints carry ~0.5 px of noise


def test_the_truth_against_itself_has_no_error(reference):
    out = bench.analyse(reference, reference)
    assert all(v == pytest.approx(0.0, abs=1e-9) for v in out["errors"].values())
    assert out["chi2_per_dof"] < 1e-12


@pytest.mark.parametrize("which", [0, 3])
def test_a_move_along_one_weak_direction_is_found_in_it(reference, modes_of_reference, which):
    _, S, sigma = modes_of_reference
    w, V, d = bench.modes(S)
    k = bench.GAUGE + which
    size = 3.0 * sigma / np.sqrt(w[k])  # three of the tracks' sigmas along it
    moved = bench.moved_along(reference, V[:, k] / d * size)
    out = bench.analyse(moved, reference)
    share = out["share_in_weakest"]
    if which == 0:
        assert share["1"] > 0.99
    else:
        assert share["3"] < 0.01 and share["5"] - share["3"] > 0.99
    assert abs(out["sigmas_in_weakest"][which]) == pytest.approx(3.0, rel=0.05)
    # the move costs the tracks what its sigmas say, per parameter: 9 over the non-gauge count
    assert out["chi2_per_dof"] == pytest.approx(9.0 / (S.shape[0] - bench.GAUGE), rel=0.1)


def test_photometric_line_is_flat_for_a_zero_step_and_not_otherwise(demo, reference, tmp_path):
    import posesplat

    run = tmp_path / "run"
    posesplat.refine(demo / "sparse" / "0", demo / "images", out=run,
                     optim={"steps": 40, "threads": 1}, run={"checkpoint_every": 0},
                     splats={"restart_at": [], "densify_from": 10, "densify_until": 30, "densify_every": 10,
                             "sh_degree": 0}, cameras={"warmup": 10, "lm_iterations": 0, "final_ba": "none"})
    own = pycolmap.Reconstruction(str(run / "sparse" / "0"))
    flat = bench.photometric_line(run, demo / "images", own, [0.0, 1.0], 1)  # the run as its own truth
    assert flat[0]["loss"] == flat[1]["loss"]
    # beta 0 is the run's own end: the refiner's loss over all images, recomputed
    report = json.loads((run / "report.json").read_text())
    assert flat[0]["loss"] == pytest.approx(report["photometric"]["after"]["loss"], rel=1e-6)
    line = bench.photometric_line(run, demo / "images", reference, [0.0, 1.0], 1)
    assert line[0]["loss"] == flat[0]["loss"]  # beta 0: the run's cameras and splats, whatever the truth
    assert line[1]["loss"] != line[0]["loss"]
