"""posesplat.ssim (the C++ SSIM) against kornia's metrics.ssim, gradcheck and thread counts."""

from __future__ import annotations

import pytest
import torch
from kornia.metrics import ssim as kornia_ssim

import posesplat
from posesplat.ssim import WINDOW, ssim_map


def _kornia(x, y):
    return kornia_ssim(x.permute(2, 0, 1)[None], y.permute(2, 0, 1)[None], WINDOW)[0].permute(1, 2, 0)


def _pair(seed, h, w, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(h, w, 3, generator=g, dtype=torch.float64)
    b = (a + 0.1 * torch.randn(h, w, 3, generator=g, dtype=torch.float64)).clamp(0, 1)
    return a.to(dtype), b.to(dtype)


@pytest.mark.parametrize("h,w", [(6, 6), (12, 15), (23, 37), (120, 160)])
def test_float64_is_kornias_ssim(h, w):
    a, b = _pair(0, h, w, torch.float64)
    x, xk = a.clone().requires_grad_(True), a.clone().requires_grad_(True)
    gw = torch.rand(h, w, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    m, k = ssim_map(x, b), _kornia(xk, b)
    assert float((m - k).detach().abs().max()) < 1e-12
    (m * gw).sum().backward()
    (k * gw).sum().backward()
    assert float((x.grad - xk.grad).abs().max()) < 1e-10 * float(xk.grad.abs().max())


def test_float32_within_1e6_of_the_exact_value():
    # kornia's own float32 SSIM is ~3e-6 from its float64 value on such images; this one stays within 1e-6
    a, b = _pair(2, 150, 200)
    exact = _kornia(a.double(), b.double())
    assert float((ssim_map(a, b).double() - exact).abs().max()) < 1e-6
    x = a.clone().requires_grad_(True)
    xd = a.double().requires_grad_(True)
    ssim_map(x, b).mean().backward()
    _kornia(xd, b.double()).mean().backward()
    assert float((x.grad.double() - xd.grad).abs().max()) < 1e-6 * float(xd.grad.abs().max()) + 1e-9


def test_gradcheck():
    a, b = _pair(3, 9, 11, torch.float64)
    x = a.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: ssim_map(t, b), (x,), eps=1e-6, atol=1e-8)


def test_identical_images_give_one_and_no_gradient():
    a, _ = _pair(4, 20, 30)
    x = a.clone().requires_grad_(True)
    m = ssim_map(x, a)
    assert torch.allclose(m, torch.ones_like(m), atol=1e-6)
    m.mean().backward()
    assert float(x.grad.abs().max()) < 1e-5  # SSIM's maximum


def test_bitwise_identical_across_thread_counts():
    a, b = _pair(5, 97, 61)
    results = []
    old = posesplat.get_num_threads()
    try:
        for threads in (1, 2, 3):
            posesplat.set_num_threads(threads)
            x = a.clone().requires_grad_(True)
            m = ssim_map(x, b)
            (m * b).sum().backward()
            results.append((m.detach(), x.grad))
    finally:
        posesplat.set_num_threads(old)
    for m, g in results[1:]:
        assert torch.equal(m, results[0][0]) and torch.equal(g, results[0][1])


def test_bad_inputs_raise_clear_errors():
    a, b = _pair(6, 10, 10)
    with pytest.raises(ValueError, match="one shape"):
        ssim_map(a, b[:5])
    with pytest.raises(TypeError, match="dtype"):
        ssim_map(a, b.double())
    with pytest.raises(ValueError, match="detached"):
        ssim_map(a, b.requires_grad_(True))
    with pytest.raises(ValueError, match="larger than 5x5"):
        ssim_map(a[:5], a[:5].clone())
