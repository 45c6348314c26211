"""The demo generator's larger scenes (benchmarks/scale.py builds them) and the benchmark's plumbing."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from benchmark_scripts import load_benchmark
from posesplat.demo import TRUE_K, WIDTH, make_demo
from posesplat.metrics import pose_errors
from posesplat.ba import reprojection_errors
from posesplat.scene import load_model


def test_a_larger_demo_is_the_same_scene_with_more_views(tmp_path):
    """30 views at 320x240: every photo is there at that size, the true camera is TRUE_K scaled by
    320/240, the true points reproject onto their keypoints within the added noise, and the SfM-like
    input is off the truth as the demo's is."""
    folder = make_demo(tmp_path / "big", num_images=30, size=(320, 240))
    ref, _ = load_model(folder / "reference" / "0")
    sfm, _ = load_model(folder / "sparse" / "0")
    assert ref.num_reg_images() == 30
    names = sorted(im.name for im in ref.images.values())
    assert names == [f"view_{i:02d}.png" for i in range(30)]
    for name in names:
        assert cv2.imread(str(folder / "images" / name)).shape == (240, 320, 3)
    cam = ref.camera(1)
    assert (cam.width, cam.height) == (320, 240)
    np.testing.assert_allclose(cam.params, np.array(TRUE_K) * 320 / WIDTH, rtol=1e-12)
    np.testing.assert_allclose(sfm.camera(1).params[2:], [160, 120])
    err = reprojection_errors(ref)
    assert err["num_observations"] > 1000 and err["median"] < 1.5  # keypoints: N(0, 0.3 px) noise; points: 5 mm
    e = pose_errors(sfm, ref)
    assert 0.2 < e["rotation_deg"]["median"] < 1.0 and e["pp_px"]["median"] > 10


def test_bounded_tracks_are_runs_of_consecutive_views(tmp_path):
    """track_length L: each point keeps min(L, n) consecutive ones of the n views that see it (the
    same scene without the bound lists them), with the same keypoints."""
    args = dict(num_images=40, size=(160, 120), num_points=800)
    full, _ = load_model(make_demo(tmp_path / "full", **args) / "reference" / "0")
    cut, _ = load_model(make_demo(tmp_path / "cut", track_length=5, **args) / "reference" / "0")

    def tracks(rec):
        out = {}
        for p in rec.points3D.values():
            els = sorted((el.image_id, el.point2D_idx) for el in p.track.elements)
            xy = [tuple(rec.image(i).points2D[k].xy) for i, k in els]
            out[tuple(np.round(xy[0], 9))] = [i for i, _ in els], xy
        return out

    F, C = tracks(full), tracks(cut)
    cut_short = 0
    for views, xy in C.values():
        match = [F[k] for k in F if F[k][1][0] == xy[0]] or [v for v in F.values() if tuple(xy[0]) in map(tuple, v[1])]
        assert match, "a kept keypoint that the full scene does not have"
        fv, fxy = match[0]
        start = fv.index(views[0])
        assert fv[start:start + len(views)] == views and len(views) == min(5, len(fv)), (views, fv)
        assert [tuple(v) for v in fxy[start:start + len(views)]] == [tuple(v) for v in xy]
        cut_short += len(fv) > 5
    assert cut_short > 0.5 * len(C)
    assert reprojection_errors(cut)["median"] < 1.5


def test_image_names_widen_past_100_views(tmp_path):
    folder = make_demo(tmp_path / "many", num_images=101, size=(96, 72))
    names = sorted(p.name for p in (folder / "images").iterdir())
    assert names[0] == "view_000.png" and names[-1] == "view_100.png" and len(names) == 101


@pytest.mark.slow
def test_scale_benchmark_runs_and_scores(tmp_path, monkeypatch):
    """One tiny size through the benchmark's child: a real run, its phases and memory, its cameras
    scored against the truth (the refined better than the input on rotation)."""
    scale = load_benchmark("scale")
    monkeypatch.setattr(scale, "CACHE", tmp_path / "cache")
    sets = scale.DEFAULT_SETS + ["optim.steps=60", "cameras.warmup=10", "splats.densify_from=1000", "rerun.enabled=false"]
    got = scale.child(24, (160, 120), 1, sets, points_per_image=40, track_length=6)
    json.dumps(got)
    assert got["images"] == 24 and got["steps"] == 60 and got["build_s"] > 0 and got["track_length"] == 6
    assert 24 * 40 * 2 <= got["observations"] <= 24 * 40 * 6  # 960 points, each in 2-6 views
    assert got["phases_s"]["steps"] > 0 and got["phases_s"]["load"] > 0
    assert got["startup_s"] == pytest.approx(got["phases_s"]["load"] + got["phases_s"]["initial_ba"], abs=2e-3)
    assert got["ms_per_step"] == pytest.approx(1000 * got["phases_s"]["steps"] / 60, rel=1e-2)
    assert got["peak_memory_mb"] > 50 and got["cache_mb"] == 1024
    assert got["errors"]["refined"]["rotation_deg"] < got["errors"]["input"]["rotation_deg"]
    again = scale.build(24, (160, 120), 40, 6)
    assert again[1] == 0.0  # cached: not built again
