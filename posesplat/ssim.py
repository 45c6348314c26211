"""SSIM in C++ beside the rasterizer: kornia's ``metrics.ssim`` (11x11 Gaussian window, sigma 1.5,
reflect padding, max value 1) on [H,W,C] images, with an analytic backward to the first image.

kornia's SSIM is five blurred moment maps through autograd; this is one pass each way, bitwise the
same whatever the thread count, and agrees with kornia to about 1e-7 (tests/test_ssim.py).
"""

from __future__ import annotations

import torch

from . import _C

__all__ = ["ssim_map", "WINDOW"]

WINDOW = 11


class _SSIM(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, y):
        H, W, C = x.shape
        out = torch.empty_like(x)
        moments = x.new_empty((5, H, W, C))
        _C.ssim_forward(x.detach(), y.detach(), out, moments)
        ctx.save_for_backward(x, y, moments)
        return out

    @staticmethod
    def backward(ctx, g):
        x, y, moments = ctx.saved_tensors
        g_x = torch.empty_like(x)
        _C.ssim_backward(x.detach(), y.detach(), moments, g.detach().contiguous(), g_x)
        return g_x, None


def ssim_map(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """[H,W,C] SSIM map of ``x`` [H,W,C] against the target ``y`` [H,W,C] (same dtype, float32 or
    float64, both larger than 5x5); differentiable in ``x`` only.

    >>> import torch
    >>> a = torch.rand(16, 16, 3)
    >>> float(ssim_map(a, a).mean())  # doctest: +ELLIPSIS
    1.0...
    """
    if x.shape != y.shape or x.dim() != 3:
        raise ValueError(f"ssim_map: expected two [H,W,C] images of one shape, got {list(x.shape)} and {list(y.shape)}")
    if x.dtype != y.dtype or x.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"ssim_map: expected float32 or float64 images of one dtype, got {x.dtype} and {y.dtype}")
    if y.requires_grad:
        raise ValueError("ssim_map: the target y gets no gradient; pass it detached")
    return _SSIM.apply(x.contiguous(), y.contiguous())
