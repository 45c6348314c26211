"""benchmarks/lone_cameras.py gives chosen images cameras of their own, put off by the asked amounts,
keeps everything else of the model, and scores those images apart from the others."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmark_scripts import load_benchmark
from posesplat.demo import make_demo
from posesplat.metrics import pose_errors
from posesplat.scene import load_model, pinhole_intrinsics


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    demo = make_demo(tmp_path_factory.mktemp("lone") / "demo")
    out = tmp_path_factory.mktemp("lone") / "split"
    load_benchmark("lone_cameras").main(
        ["make", str(demo / "sparse" / "0"), str(demo / "reference" / "0"), str(out), "--images", "3",
         "--focal", "0.05", "--pp", "7", "--seed", "4"])
    return demo, out


def test_the_split_gives_three_images_a_camera_each_and_keeps_the_rest(made):
    demo, out = made
    src, _ = load_model(demo / "sparse" / "0")
    got, _ = load_model(out / "input")
    lone = (out / "lone.txt").read_text().split()
    assert len(lone) == 3 and got.num_cameras() == 4
    by_name = {got.image(i).name: got.image(i) for i in got.reg_image_ids()}
    src_by_name = {src.image(i).name: src.image(i) for i in src.reg_image_ids()}
    assert set(by_name) == set(src_by_name)
    shared = {im.camera_id for n, im in by_name.items() if n not in lone}
    assert len(shared) == 1
    assert len({by_name[n].camera_id for n in lone} | shared) == 4
    for name, im in by_name.items():
        old = src_by_name[name]
        np.testing.assert_array_equal(im.cam_from_world().matrix(), old.cam_from_world().matrix())
        assert im.num_points3D == old.num_points3D
    assert got.num_points3D() == src.num_points3D()
    (cid,) = shared
    np.testing.assert_array_equal(got.cameras[cid].params, src.cameras[next(iter(src.cameras))].params)


def test_the_lone_cameras_are_off_by_what_was_asked_and_the_reference_is_not(made):
    demo, out = made
    mod = load_benchmark("lone_cameras")
    ref0, _ = load_model(demo / "reference" / "0")
    K = np.array(pinhole_intrinsics(next(iter(ref0.cameras.values()))))
    ref, _ = load_model(out / "reference")
    assert ref.num_cameras() == 4
    for cam in ref.cameras.values():
        np.testing.assert_allclose(pinhole_intrinsics(cam), K, rtol=0, atol=1e-9)
    s = mod.score(str(out / "input"), out)
    assert s["lone"]["focal_pct"] == pytest.approx(5.0, abs=1e-6)
    assert s["lone"]["pp_px"] == pytest.approx(7.0, abs=1e-6)
    # the other images are the input's own errors, as refine-cameras eval gives them
    whole = pose_errors(load_model(demo / "sparse" / "0")[0], ref0)["per_image"]
    others = sorted(set(whole) - set((out / "lone.txt").read_text().split()))
    assert s["shared"]["focal_pct"] == pytest.approx(np.median([whole[n]["focal_pct"] for n in others]), abs=1e-6)
    assert s["shared"]["rotation_deg"] == pytest.approx(np.median([whole[n]["rotation_deg"] for n in others]), abs=1e-6)
    clean = mod.score(str(out / "reference"), out)
    assert clean["lone"]["focal_pct"] < 1e-9 and clean["lone"]["pp_px"] < 1e-9
    assert clean["lone"]["rotation_deg"] < 1e-5


def test_score_prints_json(made, capsys):
    _, out = made
    load_benchmark("lone_cameras").main(["score", str(out / "reference"), str(out)])
    got = json.loads(capsys.readouterr().out)
    assert set(got) == {"lone", "shared", "per_lone_image"} and len(got["per_lone_image"]) == 3
