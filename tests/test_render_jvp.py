"""``posesplat.render_jvp``: the image's forward-mode derivative along camera directions, against
the reference renderer's (autograd), across thread counts, and as the pose LM uses it."""

from __future__ import annotations

import pytest
import torch

import posesplat
from posesplat import reference
from posesplat.cameras import so3_hat

from scenes import args_of, random_scene


def _directions(viewmat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """10 camera directions: the 6 left se(3) generators applied to viewmat, then fx, fy, cx, cy."""
    dV = torch.zeros(10, 4, 4, dtype=viewmat.dtype)
    for k in range(6):
        xi = torch.zeros(6, dtype=torch.float64)
        xi[k] = 1.0
        G = torch.zeros(4, 4, dtype=torch.float64)
        G[:3, :3], G[:3, 3] = so3_hat(xi[3:]), xi[:3]
        dV[k] = (G @ viewmat.double()).to(viewmat.dtype)
    dK = torch.zeros(10, 4, dtype=viewmat.dtype)
    dK[6:] = torch.eye(4, dtype=viewmat.dtype)
    return dV, dK


def _reference_jvp(s: dict, bg, dV, dK, **kw) -> torch.Tensor:
    """[D,H,W,3] d image / d t of the reference renderer along each direction (autograd, float64)."""
    s = {k: (v.double() if isinstance(v, torch.Tensor) else v) for k, v in s.items()}
    bg = None if bg is None else bg.double()

    def image(t):
        V = s["viewmat"] + (t[:, None, None] * dV.double()).sum(0)
        K = s["intrinsics"] + (t[:, None] * dK.double()).sum(0)
        return reference.render(s["means"], s["quats"], s["scales"], s["opacities"], s["colors"], V, K,
                                s["width"], s["height"], bg, **kw).image

    t0 = torch.zeros(dV.shape[0], dtype=torch.float64)
    return torch.stack([torch.autograd.functional.jvp(image, t0, torch.eye(dV.shape[0], dtype=torch.float64)[k])[1]
                        for k in range(dV.shape[0])])


@pytest.mark.parametrize("seed,n,sh", [(0, 40, None), (1, 300, 2), (2, 120, 3)])
@pytest.mark.parametrize("antialiased", [False, True])
def test_float64_matches_reference_autograd(seed, n, sh, antialiased):
    s = random_scene(seed, n, sh_degree=sh, dtype=torch.float64)
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
    dV, dK = _directions(s["viewmat"])
    out, d = posesplat.render_jvp(*args_of(s, bg), viewmat_tangents=dV, intrinsics_tangents=dK,
                                  antialiased=antialiased)
    ref = _reference_jvp(s, bg, dV, dK, antialiased=antialiased)
    assert torch.equal(out.image, posesplat.render(*args_of(s, bg), antialiased=antialiased).image)
    for k in range(10):
        scale = float(ref[k].abs().max())
        err = float((d[k] - ref[k]).abs().max())
        assert scale > 0, f"direction {k} moves nothing: a useless test scene"
        assert err <= 1e-8 * max(scale, 1.0), f"direction {k}: max error {err:.3g}, max |d| {scale:.3g}"


@pytest.mark.parametrize("antialiased", [False, True])
def test_float32_close_to_float64(antialiased):
    s = random_scene(3, 500, sh_degree=1)
    s64 = {k: (v.double() if isinstance(v, torch.Tensor) else v) for k, v in s.items()}
    dV, dK = _directions(s["viewmat"])
    out, d32 = posesplat.render_jvp(*args_of(s), viewmat_tangents=dV, intrinsics_tangents=dK, antialiased=antialiased)
    plain = posesplat.render(*args_of(s), antialiased=antialiased)
    assert torch.equal(out.image, plain.image) and torch.equal(out.alpha, plain.alpha), "not the forward's bits"
    _, d64 = posesplat.render_jvp(*args_of(s64), viewmat_tangents=dV.double(), intrinsics_tangents=dK.double(),
                                  antialiased=antialiased)
    for k in range(10):
        scale = float(d64[k].abs().max())
        assert float((d32[k].double() - d64[k]).abs().max()) <= 2e-3 * scale, k


def test_matches_central_differences_where_smooth():
    """Away from the renderer's branches a small central difference is the derivative: a check
    that needs no autograd at all (few, opaque-enough, well-inside Gaussians)."""
    s = random_scene(4, 30, kinds=False, opacity=(0.3, 0.8), width=48, height=40, dtype=torch.float64)
    dV, dK = _directions(s["viewmat"])
    _, d = posesplat.render_jvp(*args_of(s), viewmat_tangents=dV, intrinsics_tangents=dK)
    eps = 1e-6
    for k in range(10):
        a = dict(s, viewmat=s["viewmat"] + eps * dV[k], intrinsics=s["intrinsics"] + eps * dK[k])
        b = dict(s, viewmat=s["viewmat"] - eps * dV[k], intrinsics=s["intrinsics"] - eps * dK[k])
        fd = (posesplat.render(*args_of(a)).image - posesplat.render(*args_of(b)).image) / (2 * eps)
        err = (fd - d[k]).abs()
        # a pixel where a Gaussian crosses the 1/255 cut within eps jumps; there are few
        assert float((err > 1e-5 * float(fd.abs().max())).double().mean()) < 0.01, k


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_bitwise_identical_across_thread_counts(dtype):
    s = random_scene(5, 2000, sh_degree=2, dtype=dtype, width=90, height=70)
    dV, dK = _directions(s["viewmat"])
    old = posesplat.get_num_threads()
    try:
        outs = []
        for threads in (1, 2, 4):
            posesplat.set_num_threads(threads)
            outs.append(posesplat.render_jvp(*args_of(s), viewmat_tangents=dV, intrinsics_tangents=dK)[1])
    finally:
        posesplat.set_num_threads(old)
    assert all(torch.equal(outs[0], o) for o in outs[1:])


def test_bad_tangents_raise_clear_errors():
    s = random_scene(0, 10)
    with pytest.raises(ValueError, match=r"viewmat_tangents: expected shape \[D,4,4\]"):
        posesplat.render_jvp(*args_of(s), viewmat_tangents=torch.zeros(4, 4))
    with pytest.raises(ValueError, match="1 to 16 directions"):
        posesplat.render_jvp(*args_of(s), viewmat_tangents=torch.zeros(17, 4, 4))
    with pytest.raises(ValueError, match=r"intrinsics_tangents: expected shape \[2,4\]"):
        posesplat.render_jvp(*args_of(s), viewmat_tangents=torch.zeros(2, 4, 4), intrinsics_tangents=torch.zeros(3, 4))
    with pytest.raises(ValueError, match="finite"):
        posesplat.render_jvp(*args_of(s), viewmat_tangents=torch.full((1, 4, 4), float("nan")))
