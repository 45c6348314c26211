"""Refiner options that change what moves when."""

from __future__ import annotations

import torch

from posesplat.config import apply_overrides, load_config
from posesplat.demo import make_demo
from posesplat.refine import Refiner
from posesplat.scene import Scene


def test_hold_means_until_keeps_the_splat_centres_then_lets_them_go(tmp_path_factory):
    demo = tmp_path_factory.getbasetemp() / "posesplat-demo-scene"
    if not (demo / "sparse" / "0").is_dir():
        make_demo(demo)
    cfg = apply_overrides(load_config(None), ["splats.hold_means_until=4", "splats.densify_from=1000",
                                              "splats.densify_until=1000", "cameras.warmup=0", "data.downscale=4",
                                              "optim.threads=1"])
    r = Refiner(Scene.load(demo / "sparse" / "0", demo / "images", downscale=4), cfg)
    start = r.splats.means.detach().clone()
    colours = r.splats.sh0.detach().clone()
    for step in range(4):
        r.train_step(step, step)
    assert torch.equal(r.splats.means.detach(), start), "the centres moved while held"
    assert not torch.equal(r.splats.sh0.detach(), colours), "nothing else trained either"
    r.train_step(4, 4)
    r.train_step(5, 5)
    assert not torch.equal(r.splats.means.detach(), start), "the centres stayed held after the step"
