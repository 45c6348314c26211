"""The antialiased renderer (``render(..., antialiased=True)``): against the reference, gradcheck
(thread counts: test_render.py), and the property it exists for (a small render matches a large one area-downsampled)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

import posesplat
from posesplat import reference

from scenes import GRAD_KEYS, args_of, random_scene, with_grad
from test_render import _gradcheck_render, _loss, _project, _small


@pytest.mark.parametrize("seed,n", [(0, 1), (1, 10), (2, 200), (3, 2000), (5, 64)])
@pytest.mark.parametrize("sh", [None, 3])
def test_forward_matches_reference(seed, n, sh):
    s = random_scene(seed, n, sh_degree=sh)
    bg = torch.tensor([0.2, 0.5, 0.9])
    out = posesplat.render(*args_of(s, bg), antialiased=True)
    ref = reference.render(*args_of(s, bg), antialiased=True)
    assert (out.image - ref.image).abs().max() < 1e-5
    assert (out.alpha - ref.alpha).abs().max() < 1e-5
    assert torch.equal(out.radii, ref.radii.to(out.radii.dtype))


@pytest.mark.parametrize("seed,n", [(0, 10), (2, 200), (3, 2000)])
@pytest.mark.parametrize("sh", [None, 2])
def test_backward_matches_reference(seed, n, sh):
    s = random_scene(seed, n, sh_degree=sh)
    a, b = with_grad(s), with_grad(s, torch.float64)
    _loss(posesplat.render(*args_of(a), antialiased=True)).backward()
    _loss(reference.render(*args_of(b), antialiased=True)).backward()
    for k in GRAD_KEYS:
        scale = float(b[k].grad.abs().max())
        err = float((a[k].grad.double() - b[k].grad).abs().max())
        assert err <= 1e-4 * max(scale, 1e-6), f"{k}: max error {err:.3g}, max |grad| {scale:.3g}"


def test_backward_float64_matches_reference_tightly():
    s = random_scene(3, 400, sh_degree=3, dtype=torch.float64)
    a, b = with_grad(s), with_grad(s)
    _loss(posesplat.render(*args_of(a), antialiased=True)).backward()
    _loss(reference.render(*args_of(b), antialiased=True)).backward()
    for k in GRAD_KEYS:
        scale = float(b[k].grad.abs().max())
        assert float((a[k].grad - b[k].grad).abs().max()) <= 1e-9 * max(scale, 1.0), k


def _aa_render(*args, **kw):
    return posesplat.render(*args, antialiased=True, **kw)


@pytest.mark.parametrize("seed", [0, 1])
def test_gradcheck_every_input(seed):
    s = _small(seed)
    s["scales"] = s["scales"] * 0.15  # footprints near the blur's size, where the factor varies most
    _gradcheck_render(s, GRAD_KEYS, antialiased=True)


def test_gradcheck_covariance_variant():
    s = _small(3)
    g = torch.Generator().manual_seed(3)
    M = torch.randn(6, 3, 3, generator=g, dtype=torch.float64) * 0.05
    S = M @ M.transpose(1, 2) + 1e-3 * torch.eye(3, dtype=torch.float64)
    s["covars"] = torch.stack([S[:, 0, 0], S[:, 0, 1], S[:, 0, 2], S[:, 1, 1], S[:, 1, 2], S[:, 2, 2]], -1)
    _gradcheck_render(s, ("means", "covars", "opacities", "colors", "viewmat", "intrinsics"), covars=True,
                      antialiased=True)


def test_gradcheck_compensation_reaches_the_camera():
    """The opacity factor alone: through the 2D covariance to the Gaussians and the camera."""
    s = _small(4, n=8, sh=3)
    s["scales"] = s["scales"] * 0.15
    f = _project(s, 3, antialiased=True)
    names = ["means", "quats", "scales", "viewmat", "intrinsics", "colors"]
    ins = [s[k].detach().clone().requires_grad_(True) for k in names]
    comp = f(*ins)[4]
    assert bool(((comp > 0.05) & (comp < 0.95)).any())  # the factor is not saturated
    assert torch.autograd.gradcheck(lambda *x: f(*x)[4], ins, eps=1e-6, atol=1e-7, rtol=1e-5)
    f(*ins)[4].sum().backward()
    assert float(ins[3].grad.abs().sum()) > 0 and float(ins[4].grad[:2].abs().sum()) > 0


def test_compensation_lowers_small_splats_only():
    s = random_scene(4, 500, kinds=False, opacity=(0.02, 0.05))  # faint: the image is about linear in opacity
    # footprints of 3 px (sigma) or more keep their weight; sub-pixel ones lose most of it: the blur
    # no longer fattens them
    sums = {}
    for name, factor in (("big", 20.0), ("tiny", 0.01)):
        t = dict(s, scales=s["scales"] * factor)
        sums[name] = float(_aa_render(*args_of(t)).alpha.sum()) / float(posesplat.render(*args_of(t)).alpha.sum())
    assert 0.95 < sums["big"] <= 1.0 and sums["tiny"] < 0.2, sums


def test_half_size_render_matches_area_downsampling():
    # the property the mode is for: at half the size, the render of small splats is close to the
    # full-size render area-downsampled, which the classic blur misses by fattening them
    s = random_scene(6, 3000, 160, 120, kinds=False, opacity=(0.3, 0.9))
    s["scales"] = s["scales"] * 0.05
    big = dict(s, intrinsics=s["intrinsics"] * 2, width=320, height=240)
    errs = {}
    for aa in (False, True):
        full = posesplat.render(*args_of(big), antialiased=aa).image
        down = F.interpolate(full.permute(2, 0, 1)[None], size=(120, 160), mode="area")[0].permute(1, 2, 0)
        half = posesplat.render(*args_of(s), antialiased=aa).image
        errs[aa] = float((half - down).abs().mean())
    assert errs[True] < 0.5 * errs[False], errs
