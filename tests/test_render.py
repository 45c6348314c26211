"""The C++ renderer against the plain-PyTorch reference and torch.autograd.gradcheck."""

from __future__ import annotations

import pytest
import torch

import posesplat
from posesplat import reference
from posesplat.render import _Project

from scenes import GRAD_KEYS, args_of, random_scene, with_grad

CASES = [(seed, n) for seed, n in [(0, 1), (1, 10), (2, 200), (3, 2000), (4, 500), (5, 64)]]


def _loss(out, seed=7):
    g = torch.Generator().manual_seed(seed)
    # drawn in float64 whatever the dtype, so that float32 and float64 runs see the same weights
    w = torch.randn(out.image.shape, generator=g, dtype=torch.float64).to(out.image.dtype)
    wa = torch.randn(out.alpha.shape, generator=g, dtype=torch.float64).to(out.alpha.dtype)
    return (out.image * w).sum() + (out.alpha * wa).sum()


@pytest.mark.parametrize("seed,n", CASES)
@pytest.mark.parametrize("sh", [None, 3])
def test_forward_matches_reference(seed, n, sh):
    s = random_scene(seed, n, sh_degree=sh)
    bg = torch.tensor([0.2, 0.5, 0.9])
    out = posesplat.render(*args_of(s, bg))
    ref = reference.render(*args_of(s, bg))
    assert out.image.shape == (23, 37, 3) and out.alpha.shape == (23, 37)
    assert (out.image - ref.image).abs().max() < 1e-5
    assert (out.alpha - ref.alpha).abs().max() < 1e-5
    assert torch.equal(out.radii, ref.radii.to(out.radii.dtype))
    vis = out.radii > 0
    assert torch.allclose(out.means2d[vis], ref.means2d[vis], atol=1e-3, rtol=1e-5)
    assert float(out.alpha.max()) > 0 or n == 0 or not bool(vis.any())


def test_zero_gaussians_give_background():
    s = random_scene(0, 0)
    bg = torch.tensor([0.1, 0.2, 0.3])
    out = posesplat.render(*args_of(s, bg))
    assert torch.equal(out.image, bg.expand(23, 37, 3))
    assert torch.equal(out.alpha, torch.zeros(23, 37))


def test_opaque_stack_stops_like_reference():
    # many opaque Gaussians over the same pixels exercise the 1e-4 transmittance stop
    s = random_scene(11, 300, kinds=False, opacity=(0.9, 1.0))
    s["scales"] = s["scales"] * 4
    out = posesplat.render(*args_of(s))
    ref = reference.render(*args_of(s))
    assert float(out.alpha.max()) > 1 - 1e-3
    assert (out.image - ref.image).abs().max() < 1e-5


@pytest.mark.parametrize("seed,n", [(0, 10), (2, 200), (3, 2000), (5, 64)])
@pytest.mark.parametrize("sh", [None, 2])
def test_backward_matches_reference(seed, n, sh):
    s = random_scene(seed, n, sh_degree=sh)
    a, b = with_grad(s), with_grad(s, torch.float64)
    bg_a = torch.tensor([0.2, 0.5, 0.9], requires_grad=True)
    bg_b = bg_a.detach().double().requires_grad_(True)
    _loss(posesplat.render(*args_of(a, bg_a))).backward()
    _loss(reference.render(*args_of(b, bg_b))).backward()
    for k in GRAD_KEYS + ("bg",):
        ga = bg_a.grad if k == "bg" else a[k].grad
        gb = bg_b.grad if k == "bg" else b[k].grad
        scale = float(gb.abs().max())
        err = float((ga.double() - gb).abs().max())
        assert err <= 1e-4 * max(scale, 1e-6), f"{k}: max error {err:.3g}, max |grad| {scale:.3g}"


def test_backward_float64_matches_reference_tightly():
    s = random_scene(3, 400, sh_degree=3, dtype=torch.float64)
    a, b = with_grad(s), with_grad(s)
    _loss(posesplat.render(*args_of(a))).backward()
    _loss(reference.render(*args_of(b))).backward()
    for k in GRAD_KEYS:
        scale = float(b[k].grad.abs().max())
        assert float((a[k].grad - b[k].grad).abs().max()) <= 1e-9 * max(scale, 1.0), k


def _small(seed, n=6, sh=None, w=13, h=11):
    s = random_scene(seed, n, w, h, sh_degree=sh, dtype=torch.float64, kinds=False,
                     opacity=(0.3, 0.9))
    s["scales"] = s["scales"] * 2.0
    return s


def _gradcheck_render(s, keys, bg=None, covars=False, **render_kw):
    inputs = [s[k].detach().clone().requires_grad_(True) for k in keys]

    def f(*xs):
        d = dict(s)
        d.update(zip(keys, xs))
        if covars:
            out = posesplat.render(d["means"], None, None, d["opacities"], d["colors"], d["viewmat"],
                                   d["intrinsics"], d["width"], d["height"], bg, covars=d["covars"], **render_kw)
        else:
            out = posesplat.render(*args_of(d, bg), **render_kw)
        return out.image, out.alpha

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_gradcheck_every_input_rgb(seed):
    s = _small(seed)
    bg = torch.tensor([0.3, 0.1, 0.7], dtype=torch.float64, requires_grad=True)
    _gradcheck_render(s, GRAD_KEYS, bg)
    inputs = [bg]
    assert torch.autograd.gradcheck(lambda b: posesplat.render(*args_of(s, b)).image, inputs)


@pytest.mark.parametrize("degree", [1, 3])
def test_gradcheck_every_input_sh(degree):
    _gradcheck_render(_small(2, sh=degree), GRAD_KEYS)


def test_gradcheck_covariance_variant():
    s = _small(3)
    R = reference._quat_to_rotmat(s["quats"]) if hasattr(reference, "_quat_to_rotmat") else None
    g = torch.Generator().manual_seed(3)
    M = torch.randn(6, 3, 3, generator=g, dtype=torch.float64) * 0.3
    S = M @ M.transpose(1, 2) + 0.01 * torch.eye(3, dtype=torch.float64)
    s["covars"] = torch.stack([S[:, 0, 0], S[:, 0, 1], S[:, 0, 2], S[:, 1, 1], S[:, 1, 2], S[:, 2, 2]], -1)
    _gradcheck_render(s, ("means", "covars", "opacities", "colors", "viewmat", "intrinsics"), covars=True)
    del R


def _project(s, sh_degree, antialiased=False):
    def f(means, quats, scales, viewmat, intrinsics, sh):
        m2, con, col, dep, _, _, comp = _Project.apply(means, quats, scales, None, s["opacities"], sh,
                                                       viewmat, intrinsics, s["width"], s["height"],
                                                       sh_degree, 0.01, antialiased)
        return m2, con, col, dep, comp
    return f


@pytest.mark.parametrize("path", ["means2d", "conics", "colors", "depths"])
def test_gradcheck_each_camera_path(path):
    """Each projection output separately: 2D mean, 2D covariance (J and R), SH view direction."""
    s = _small(4, n=8, sh=3)
    f = _project(s, 3)
    names = ["means", "quats", "scales", "viewmat", "intrinsics", "colors"]
    ins = [s[k].detach().clone().requires_grad_(True) for k in names]
    idx = ["means2d", "conics", "colors", "depths"].index(path)
    assert torch.autograd.gradcheck(lambda *x: f(*x)[idx], ins, eps=1e-6, atol=1e-7, rtol=1e-5)
    out = f(*ins)[idx]
    out.sum().backward()
    assert float(ins[3].grad.abs().sum()) > 0  # the camera is reached along this path


def test_gradcheck_frustum_clamp_reaches_principal_point():
    """Gaussians beyond the J clamp: the clamp bounds depend on fx, fy, cx, cy."""
    w, h = 16, 12
    K = torch.tensor([14.0, 13.0, 3.0, 9.5], dtype=torch.float64)  # principal point far off-centre
    z = torch.tensor([2.0, 2.5, 3.0, 2.2], dtype=torch.float64)
    u = torch.tensor([-0.5, 1.4, 0.5, -0.4]) * w  # pixel x beyond the 0.15 W margin both sides
    v = torch.tensor([0.5, 0.4, 1.35, -0.3]) * h
    means = torch.stack([(u - K[2]) / K[0] * z, (v - K[3]) / K[1] * z, z], -1)
    s = dict(means=means, quats=torch.tensor([[1.0, 0.2, -0.1, 0.3]] * 4, dtype=torch.float64),
             scales=torch.full((4, 3), 1.2, dtype=torch.float64),
             opacities=torch.full((4,), 0.8, dtype=torch.float64),
             colors=torch.rand(4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)),
             viewmat=torch.eye(4, dtype=torch.float64), intrinsics=K, width=w, height=h)
    uc = means[:, 0] / means[:, 2]
    lo, hi = (-0.15 * w - K[2]) / K[0], (1.15 * w - K[2]) / K[0]
    assert bool(((uc < lo) | (uc > hi)).any())
    out = posesplat.render(*args_of(s))
    assert (out.radii > 0).all() and float(out.alpha.sum()) > 0.1
    _gradcheck_render(s, ("means", "viewmat", "intrinsics"))
    # and it agrees with the reference, whose clamp is written independently
    a, b = with_grad(s), with_grad(s)
    _loss(posesplat.render(*args_of(a))).backward()
    _loss(reference.render(*args_of(b))).backward()
    assert torch.allclose(a["intrinsics"].grad, b["intrinsics"].grad, rtol=1e-9, atol=1e-12)


def test_means2d_gradient_is_exposed():
    s = with_grad(random_scene(2, 200))
    out = posesplat.render(*args_of(s))
    _loss(out).backward()
    assert out.means2d.grad is not None and out.means2d.grad.shape == (200, 2)
    vis = out.radii > 0
    assert float(out.means2d.grad[vis].abs().sum()) > 0
    assert float(out.means2d.grad[~vis].abs().sum()) == 0


@pytest.mark.parametrize("dtype,antialiased", [(torch.float32, False), (torch.float64, False), (torch.float32, True)])
def test_bitwise_identical_across_thread_counts(dtype, antialiased):
    s = random_scene(9, 3000, 97, 61, sh_degree=2, dtype=dtype)
    results = []
    old = posesplat.get_num_threads()
    try:
        for threads in (1, 2, 4):
            posesplat.set_num_threads(threads)
            a = with_grad(s)
            out = posesplat.render(*args_of(a), antialiased=antialiased)
            _loss(out).backward()
            results.append([out.image, out.alpha] + [a[k].grad for k in GRAD_KEYS])
    finally:
        posesplat.set_num_threads(old)
    for other in results[1:]:
        for x, y in zip(results[0], other):
            assert torch.equal(x, y)


def test_bad_inputs_raise_clear_errors():
    s = random_scene(0, 10)
    a = list(args_of(s))
    with pytest.raises(TypeError, match="quats: expected dtype"):
        posesplat.render(a[0], a[1].double(), *a[2:])
    with pytest.raises(ValueError, match=r"scales: expected shape \[10,3\]"):
        posesplat.render(a[0], a[1], a[2][:, :2].contiguous(), *a[3:])
    with pytest.raises(ValueError, match="contiguous"):
        posesplat.render(a[0], a[1], a[2], a[3], a[4].t().contiguous().t(), *a[5:])
    with pytest.raises(ValueError, match="CPU"):
        posesplat.render(a[0].to("meta"), *a[1:])
    with pytest.raises(TypeError, match="float32 or float64"):
        posesplat.render(a[0].half(), *a[1:])
    with pytest.raises(ValueError, match="viewmat"):
        posesplat.render(*a[:5], torch.eye(3), *a[6:])
    with pytest.raises(ValueError, match="focal"):
        posesplat.render(*a[:6], torch.tensor([0.0, 10.0, 5.0, 5.0]), *a[7:])
    with pytest.raises(ValueError, match="SH"):
        posesplat.render(*a[:4], torch.rand(10, 5, 3), *a[5:])
    with pytest.raises(ValueError, match="width and height"):
        posesplat.render(*a[:7], 0, 10)
