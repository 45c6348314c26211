"""benchmarks/sfm_truth.py end to end on the tiny procedural scene: photos rendered at 2x and
saved as JPEG, pycolmap's SfM, the bundle-adjustment baseline and a short posesplat run, all scored
against the exactly known cameras."""

from __future__ import annotations

import json
import math

import pytest
from benchmark_scripts import load_benchmark

pytestmark = pytest.mark.slow  # runs the refiner or subprocesses: pytest -m "not slow" leaves it out


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    bench = load_benchmark("sfm_truth")
    tmp = tmp_path_factory.mktemp("sfm_truth")
    out, md = tmp / "r.json", tmp / "r.md"
    assert bench.main(["--scene", "tiny", "--cache", str(tmp / "cache"), "--variants", "PINHOLE",
                       "--methods", "colmap", "ba", "ba_cauchy", "ka_ba", "posesplat", "posesplat_from_truth", "--parallel", "1", "--sfm-threads", "1", "--json", str(out),
                       "--md", str(md)]) == 0
    return json.loads(out.read_text()), md.read_text(), tmp / "cache"


def test_the_scene_goes_through_pycolmaps_sfm_and_every_method_is_scored(run):
    doc, md, cache = run
    row = doc["results"]["PINHOLE"]
    assert row["registered"] == row["of"] == 10 and row["points"] > 100
    # SfM held the principal point at the image centre: the truth's is (6, -5) px off it
    assert row["colmap_camera"][2:] == [160.0, 120.0]
    assert row["colmap"]["pp_px"] == pytest.approx(math.hypot(6, 5), abs=1e-6)
    for method in ("colmap", "ba", "ba_cauchy", "ka_ba", "posesplat"):
        assert all(math.isfinite(row[method][k]) for k in ("rotation_deg", "translation_rel", "focal_pct", "pp_px"))
        assert row[method]["images"] == 10
    # the photos are JPEGs rendered at 2x, the truth a camera-only model
    assert len(list((cache / "tiny" / "images").glob("*.jpg"))) == 10
    assert (cache / "tiny" / "truth" / "images.txt").exists()
    assert f"| ba | {row['ba']['rotation_deg']:.4g} |" in md


def test_the_keypoint_stage_is_scored_on_its_own(run):
    """ka_ba: the keypoints aligned on the photos, then the same adjustment; it moved keypoints,
    by sub-pixel amounts, and its cameras differ from the plain adjustment's."""
    row = run[0]["results"]["PINHOLE"]
    assert row["ka_ba"]["moved"] > 0 and 0 < row["ka_ba"]["shift_px"]["median"] < 1.0
    assert row["ka_ba"]["rotation_deg"] != row["ba"]["rotation_deg"]
    assert row["ba_cauchy"]["rotation_deg"] != row["ba"]["rotation_deg"]


def test_the_baseline_frees_the_principal_point(run):
    row = run[0]["results"]["PINHOLE"]
    assert row["ba"]["pp_px"] < 0.5 * row["colmap"]["pp_px"]


def test_an_off_centre_principal_point_is_recovered_from_sfm_input(run):
    """posesplat's default on SfM output (pp held at the centre, points from the wrong cameras)
    brings the principal point much closer to the truth. (Its rotations, after 60 steps on 342
    points, end between SfM's and the adjustment's: the real scenes measure those.)"""
    row = run[0]["results"]["PINHOLE"]
    assert row["posesplat"]["pp_px"] < 0.5 * row["colmap"]["pp_px"]
    assert row["posesplat"]["rotation_deg"] < row["colmap"]["rotation_deg"]


def test_the_truth_start_model_is_the_truth_and_its_run_is_scored(run):
    """The diagnostic start: the SfM model's tracks with the true cameras (error 0, distortion 0,
    points triangulated from them), refined and scored like the others (60 steps here: how far it
    wanders is for the real scenes to tell)."""
    import pycolmap

    from posesplat.metrics import pose_errors

    doc, _, cache = run
    start = pycolmap.Reconstruction(str(cache / "tiny" / "sfm-PINHOLE" / "truth-start"))
    truth = pycolmap.Reconstruction(str(cache / "tiny" / "truth"))
    e = pose_errors(start, truth)
    assert e["rotation_deg"]["max"] < 1e-9 and e["pp_px"]["max"] < 1e-9 and e["focal_pct"]["max"] < 1e-9
    assert len(start.points3D) > 100
    assert all(c.params[-1] == 0.0 or len(c.params) == 4 for c in start.cameras.values())
    r = doc["results"]["PINHOLE"]["posesplat_from_truth"]
    assert r["images"] == 10 and all(math.isfinite(r[k]) for k in ("rotation_deg", "translation_rel", "focal_pct", "pp_px"))
    assert f"| posesplat_from_truth | {r['rotation_deg']:.4g} |" in run[1]


def test_several_builds_each_leave_out_photos_and_are_summarised_against_ba(tmp_path):
    """--seeds: per seed, a build of the photos less --drop of them (drawn with the seed, the same
    ones every time), mapped again on the shared features; the summary holds each metric's median
    over the builds and the per-build ratio to ba's."""
    import numpy as np
    import pycolmap

    bench = load_benchmark("sfm_truth")
    out = tmp_path / "r.json"
    args = ["--scene", "tiny", "--cache", str(tmp_path / "cache"), "--variants", "PINHOLE", "--methods", "colmap",
            "ba", "--seeds", "0", "1", "--drop", "2", "--sfm-threads", "1", "--json", str(out)]
    assert bench.main(args) == 0
    doc = json.loads(out.read_text())
    rows = [doc["results"][f"PINHOLE seed {s}"] for s in (0, 1)]
    names = []
    for s, row in zip((0, 1), rows):
        assert row["of"] == 8 and 3 <= row["registered"] <= 8
        rec = pycolmap.Reconstruction(str(tmp_path / "cache" / "tiny" / f"sfm-PINHOLE-drop2-seed{s}" / "sparse-input"))
        names.append({rec.image(i).name for i in rec.images})
        assert len(names[-1]) <= 8
    assert names[0] != names[1], "both seeds left out the same photos"
    summary = doc["across_builds"]["PINHOLE"]
    assert summary["builds"] == 2
    for k in ("rotation_deg", "pp_px"):
        assert summary["colmap"][k]["median"] == pytest.approx(np.median([r["colmap"][k] for r in rows]))
        assert summary["colmap"][k]["vs_ba"]["max"] == pytest.approx(max(r["colmap"][k] / r["ba"][k] for r in rows))
    # the same seed leaves out the same photos in a fresh cache
    again = tmp_path / "again"
    assert bench.main([*args[:2], "--cache", str(again), *args[4:-2], "--json", str(tmp_path / "r2.json")]) == 0
    rec = pycolmap.Reconstruction(str(again / "tiny" / "sfm-PINHOLE-drop2-seed0" / "sparse-input"))
    assert {rec.image(i).name for i in rec.images} == names[0]
