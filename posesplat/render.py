"""The public renderer: thin autograd wrappers around the C++ kernels in posesplat._C.

The renderer's definition (conventions, clamps, thresholds) is docs/renderer.md; the plain-PyTorch
twin in posesplat.reference computes the same function and is what the tests compare against.
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from . import _C
from .conventions import NEAR_PLANE
from .render_output import RenderOutput

__all__ = ["render", "render_jvp", "set_num_threads", "get_num_threads"]


def set_num_threads(n: int) -> None:
    """Threads the C++ kernels use (results do not depend on it, bit for bit)."""
    if int(n) < 1:
        raise ValueError(f"number of threads must be >= 1, got {n}")
    _C.set_num_threads(int(n))


def get_num_threads() -> int:
    return int(_C.get_num_threads())


def _check(name: str, t: Optional[torch.Tensor], shape: tuple, dtype: torch.dtype) -> None:
    if t is None:
        return
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.device.type != "cpu":
        raise ValueError(f"{name}: posesplat renders on the CPU, got a tensor on {t.device}")
    if t.dtype != dtype:
        raise TypeError(f"{name}: expected dtype {dtype} like means, got {t.dtype}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "[" + ",".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(t.shape)}")
    if not t.is_contiguous():
        raise ValueError(f"{name}: tensor must be contiguous (call .contiguous())")


def _sh_degree_for(k: int) -> int:
    d = int(round(math.sqrt(k))) - 1
    if (d + 1) ** 2 != k or not 0 <= d <= 3:
        raise ValueError(f"colors: SH input needs K = 1, 4, 9 or 16 coefficients, got K = {k}")
    return d


def _empty(n: int, *shape: int, like: torch.Tensor) -> torch.Tensor:
    return torch.empty((n, *shape), dtype=like.dtype)


def _raw(t: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
    return None if t is None else t.detach()


def _project(means, quats, scales, covars, opacities, sh, viewmat, intrinsics, width, height,
             sh_degree, near, antialiased):
    """The projection kernel: (means2d, conics, colors, depths, extents, radii, compensation)."""
    n = means.shape[0]
    means2d = _empty(n, 2, like=means)
    conics = _empty(n, 3, like=means)
    colors = _empty(n, 3, like=means) if sh is not None else means.new_empty(0)
    depths = _empty(n, like=means)
    extents = _empty(n, 2, like=means)
    radii = torch.empty(n, dtype=torch.int32)
    comp = _empty(n, like=means) if antialiased else means.new_empty(0)
    _C.project_forward(
        _raw(means), _raw(quats), _raw(scales), _raw(covars), _raw(opacities), _raw(sh),
        sh_degree, _raw(viewmat), _raw(intrinsics), width, height, near, antialiased,
        means2d, conics, colors if sh is not None else None, depths, extents, radii,
        comp if antialiased else None)
    return means2d, conics, colors, depths, extents, radii, comp


def _rasterize(means2d, conics, colors, opacities, background, extents, depths, radii, width, height):
    """The binning and compositing kernels: (image, t_final, binning, pairs evaluated, blended)."""
    image = torch.empty((height, width, 3), dtype=means2d.dtype)
    t_final = torch.empty((height, width), dtype=means2d.dtype)
    binning, n_eval, n_blend = _C.rasterize_forward(
        _raw(means2d), _raw(conics), _raw(colors), _raw(opacities), _raw(extents),
        _raw(depths), radii, _raw(background), width, height, image, t_final)
    return image, t_final, binning, n_eval, n_blend


class _Project(torch.autograd.Function):
    """Per-Gaussian projection: world Gaussians + camera -> 2D means, conics, colours, depths."""

    @staticmethod
    def forward(ctx, means, quats, scales, covars, opacities, sh, viewmat, intrinsics,
                width, height, sh_degree, near, antialiased):
        means2d, conics, colors, depths, extents, radii, comp = _project(
            means, quats, scales, covars, opacities, sh, viewmat, intrinsics, width, height,
            sh_degree, near, antialiased)
        ctx.save_for_backward(means, quats, scales, covars, opacities, sh, viewmat, intrinsics, radii)
        ctx.config = (width, height, sh_degree, near, antialiased)
        ctx.mark_non_differentiable(extents, radii)
        return means2d, conics, colors, depths, extents, radii, comp

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_colors, g_depths, _g_extents, _g_radii, g_comp):
        means, quats, scales, covars, opacities, sh, viewmat, intrinsics, radii = ctx.saved_tensors
        width, height, sh_degree, near, antialiased = ctx.config
        need = ctx.needs_input_grad

        def out(i, t):
            return torch.empty_like(t) if (t is not None and need[i]) else None

        d = [out(0, means), out(1, quats), out(2, scales), out(3, covars), None, out(5, sh),
             out(6, viewmat), out(7, intrinsics)]
        if sh is None:
            g_colors = None
        _C.project_backward(
            _raw(means), _raw(quats), _raw(scales), _raw(covars), _raw(opacities), _raw(sh),
            sh_degree, _raw(viewmat), _raw(intrinsics), width, height, near, antialiased, radii,
            _contig(g_means2d), _contig(g_conics), _contig(g_colors), _contig(g_depths),
            _contig(g_comp) if antialiased else None, d[0], d[1], d[2], d[3], d[5], d[6], d[7])
        return (*d, None, None, None, None, None)


class _Rasterize(torch.autograd.Function):
    """Tile binning + alpha compositing: projected Gaussians -> image and final transmittance."""

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, background, extents, depths, radii,
                width, height):
        image, t_final, binning, n_eval, n_blend = _rasterize(
            means2d, conics, colors, opacities, background, extents, depths, radii, width, height)
        ctx.binning = binning
        ctx.stats = {"tile_entries": int(binning.entries), "pairs_evaluated": int(n_eval),
                     "pairs_blended": int(n_blend)}
        ctx.size = (width, height)
        ctx.save_for_backward(means2d, conics, colors, opacities, background, extents, image, t_final)
        return image, t_final

    @staticmethod
    def backward(ctx, g_image, g_tfinal):
        means2d, conics, colors, opacities, background, extents, image, t_final = ctx.saved_tensors
        width, height = ctx.size
        d_means2d = torch.empty_like(means2d)
        d_conics = torch.empty_like(conics)
        d_colors = torch.empty_like(colors)
        d_opacities = torch.empty_like(opacities)
        d_background = torch.empty_like(background) if (background is not None and ctx.needs_input_grad[4]) else None
        if g_image is None:
            g_image = torch.zeros_like(image)
        _C.rasterize_backward(
            ctx.binning, _raw(means2d), _raw(conics), _raw(colors), _raw(opacities), _raw(extents),
            _raw(background), width, height, image, t_final, _contig(g_image), _contig(g_tfinal),
            d_means2d, d_conics, d_colors, d_opacities, d_background)
        return d_means2d, d_conics, d_colors, d_opacities, d_background, None, None, None, None, None


def _contig(t: Optional[torch.Tensor]) -> Optional[torch.Tensor]:
    return None if t is None else t.detach().contiguous()


def _validate(means, quats, scales, opacities, colors, viewmat, intrinsics, width, height,
              background, covars, sh_degree):
    """Check :func:`render`'s inputs; (SH coefficients or None, SH degree, width, height)."""
    if not isinstance(means, torch.Tensor):
        raise TypeError(f"means: expected a torch.Tensor, got {type(means).__name__}")
    dtype = means.dtype
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"means: dtype must be float32 or float64, got {dtype}")
    _check("means", means, (None, 3), dtype)
    n = means.shape[0]
    if covars is not None:
        if quats is not None or scales is not None:
            raise ValueError("give either covars or quats and scales, not both")
        _check("covars", covars, (n, 6), dtype)
    else:
        if quats is None or scales is None:
            raise ValueError("quats and scales are required unless covars is given")
        _check("quats", quats, (n, 4), dtype)
        _check("scales", scales, (n, 3), dtype)
    _check("opacities", opacities, (n,), dtype)
    if not isinstance(colors, torch.Tensor) or colors.dim() not in (2, 3):
        raise ValueError("colors: expected [N,3] RGB or [N,K,3] SH coefficients")
    rgb = colors.dim() == 2
    _check("colors", colors, (n, 3) if rgb else (n, None, 3), dtype)
    _check("viewmat", viewmat, (4, 4), dtype)
    _check("intrinsics", intrinsics, (4,), dtype)
    _check("background", background, (3,), dtype)
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    with torch.no_grad():
        if not bool(torch.isfinite(viewmat).all()) or not bool(torch.isfinite(intrinsics).all()):
            raise ValueError("viewmat and intrinsics must be finite")
        if not bool((intrinsics[:2] > 0).all()):
            raise ValueError(f"focal lengths must be positive, got fx={float(intrinsics[0])}, fy={float(intrinsics[1])}")
    if rgb:
        sh, degree = None, 0
        if sh_degree is not None:
            raise ValueError("sh_degree applies to SH colours [N,K,3], not RGB [N,3]")
    else:
        sh = colors
        max_degree = _sh_degree_for(colors.shape[1])
        degree = max_degree if sh_degree is None else int(sh_degree)
        if not 0 <= degree <= max_degree:
            raise ValueError(f"sh_degree {degree} needs {(degree + 1) ** 2} coefficients, colors has {colors.shape[1]}")

    return sh, degree, width, height


def render(
    means: torch.Tensor,
    quats: Optional[torch.Tensor],
    scales: Optional[torch.Tensor],
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmat: torch.Tensor,
    intrinsics: torch.Tensor,
    width: int,
    height: int,
    background: Optional[torch.Tensor] = None,
    *,
    covars: Optional[torch.Tensor] = None,
    sh_degree: Optional[int] = None,
    near: float = NEAR_PLANE,
    antialiased: bool = False,
) -> RenderOutput:
    """Render Gaussians into one pinhole camera, differentiably, on the CPU.

    Args:
        means: [N,3] world positions.
        quats: [N,4] rotations (w, x, y, z), any norm; None when ``covars`` is given.
        scales: [N,3] linear standard deviations (world units); None when ``covars`` is given.
        opacities: [N] in [0, 1].
        colors: [N,3] RGB used as is, or [N,K,3] SH coefficients (K = 1, 4, 9, 16).
        viewmat: [4,4] world-to-camera T_cw, OpenCV axes (x right, y down, z forward).
        intrinsics: [4] fx, fy, cx, cy in pixels of this image.
        width, height: image size in pixels.
        background: [3] colour behind the Gaussians (None: black).
        covars: [N,6] world covariances (xx, xy, xz, yy, yz, zz) in place of quats and scales.
        sh_degree: SH degree to use (<= what K allows); None: the degree K allows.
        near: near plane (camera z); Gaussians whose centre is nearer are culled.
        antialiased: scale each opacity by sqrt(det S2 / det(S2 + 0.3 I)) (S2: the 2D covariance
            before the 0.3 px^2 blur), so the blur keeps a Gaussian's weight and a render at 1/s
            the size is close to the full-size render area-downsampled (Mip-Splatting's 2D filter,
            gsplat's ``rasterize_mode="antialiased"``); False: the classic 3DGS blur.

    Returns:
        RenderOutput with image [H,W,3], alpha [H,W], radii [N] int32, means2d [N,2] (pixels;
        ``means2d.grad`` holds the 2D-mean gradient after backward), depths [N].
        Every floating input gets its gradient, viewmat and intrinsics included.
    """
    sh, degree, width, height = _validate(means, quats, scales, opacities, colors, viewmat, intrinsics,
                                          width, height, background, covars, sh_degree)
    rgb = sh is None
    means2d, conics, sh_colors, depths, extents, radii, comp = _Project.apply(
        means, quats, scales, covars, opacities, sh, viewmat, intrinsics, width, height, degree,
        float(near), bool(antialiased))
    rgb_colors = colors if rgb else sh_colors
    if means2d.requires_grad:
        means2d.retain_grad()
    alphas = opacities * comp if antialiased else opacities
    image, t_final = _Rasterize.apply(
        means2d, conics, rgb_colors, alphas, background, extents, depths, radii, width, height)
    return RenderOutput(image=image, alpha=1.0 - t_final, radii=radii, means2d=means2d, depths=depths)


@torch.no_grad()
def render_jvp(
    means: torch.Tensor,
    quats: Optional[torch.Tensor],
    scales: Optional[torch.Tensor],
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmat: torch.Tensor,
    intrinsics: torch.Tensor,
    width: int,
    height: int,
    background: Optional[torch.Tensor] = None,
    *,
    viewmat_tangents: torch.Tensor,
    intrinsics_tangents: Optional[torch.Tensor] = None,
    covars: Optional[torch.Tensor] = None,
    sh_degree: Optional[int] = None,
    near: float = NEAR_PLANE,
    antialiased: bool = False,
) -> tuple[RenderOutput, torch.Tensor]:
    """:func:`render` and the image's forward-mode derivative along D camera directions.

    One pass gives D columns of the Jacobian of the image with respect to the camera (the splats
    and background held), exactly, where finite differences would take 2D renders. The forward's
    branches (the 0.99 clamp, the 1/255 skip, the stop at T < 1e-4, the depth order) are held, so
    this is the derivative of the piecewise-smooth image where it has one. No autograd.

    Args:
        means ... antialiased: as :func:`render`.
        viewmat_tangents: [D,4,4] directions dV of the view matrix (the last row is ignored),
            1 <= D <= 16; e.g. ``hat(xi) @ viewmat`` for a left se(3) step xi.
        intrinsics_tangents: [D,4] directions (dfx, dfy, dcx, dcy) in pixels; None: zero.

    Returns:
        (RenderOutput as :func:`render`, dimage [D,H,W,3]): d image / d t along each direction.

    Example:
        >>> import torch
        >>> from posesplat import render_jvp
        >>> means = torch.tensor([[0.0, 0.0, 2.0]])
        >>> quats, scales = torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.2)
        >>> V, K = torch.eye(4), torch.tensor([50.0, 50.0, 16.0, 16.0])
        >>> dV = torch.zeros(1, 4, 4); dV[0, 0, 3] = 1.0  # move the camera frame along x
        >>> out, d = render_jvp(means, quats, scales, torch.tensor([0.9]), torch.ones(1, 3),
        ...                     V, K, 32, 32, viewmat_tangents=dV)
        >>> d.shape
        torch.Size([1, 32, 32, 3])
    """
    sh, degree, width, height = _validate(means, quats, scales, opacities, colors, viewmat, intrinsics,
                                          width, height, background, covars, sh_degree)
    dtype = means.dtype
    if not isinstance(viewmat_tangents, torch.Tensor) or viewmat_tangents.dim() != 3 or \
            viewmat_tangents.shape[1:] != (4, 4):
        raise ValueError("viewmat_tangents: expected shape [D,4,4]")
    d = viewmat_tangents.shape[0]
    if not 1 <= d <= 16:
        raise ValueError(f"viewmat_tangents: 1 to 16 directions, got {d}")
    cam = torch.zeros(d, 16, dtype=dtype)
    cam[:, :9] = viewmat_tangents[:, :3, :3].reshape(d, 9).to(dtype)
    cam[:, 9:12] = viewmat_tangents[:, :3, 3].to(dtype)
    if intrinsics_tangents is not None:
        if not isinstance(intrinsics_tangents, torch.Tensor) or tuple(intrinsics_tangents.shape) != (d, 4):
            raise ValueError(f"intrinsics_tangents: expected shape [{d},4]")
        cam[:, 12:] = intrinsics_tangents.to(dtype)
    if not bool(torch.isfinite(cam).all()):
        raise ValueError("camera tangents must be finite")
    means2d, conics, sh_colors, depths, extents, radii, comp = _project(
        means, quats, scales, covars, opacities, sh, viewmat, intrinsics, width, height, degree,
        float(near), bool(antialiased))
    rgb_colors = colors if sh is None else sh_colors
    alphas = (opacities * comp if antialiased else opacities).contiguous()
    splat_t = torch.empty((means.shape[0], d, 9), dtype=dtype)
    _C.project_jvp(
        _raw(means), _raw(quats), _raw(scales), _raw(covars), _raw(opacities), _raw(sh), degree,
        _raw(viewmat), _raw(intrinsics), width, height, float(near), bool(antialiased), radii,
        cam.contiguous(), splat_t)
    image = torch.empty((height, width, 3), dtype=dtype)
    t_final = torch.empty((height, width), dtype=dtype)
    dimage = torch.empty((d, height, width, 3), dtype=dtype)
    _C.rasterize_jvp(_raw(means2d), _raw(conics), _raw(rgb_colors.contiguous()), _raw(alphas), _raw(extents),
                     _raw(depths), radii, _raw(background), width, height, image, t_final, splat_t, dimage)
    out = RenderOutput(image=image, alpha=1.0 - t_final, radii=radii, means2d=means2d, depths=depths)
    return out, dimage
