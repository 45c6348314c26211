"""The renderer of docs/renderer.md in plain PyTorch: the test oracle and the speed baseline.

Every operation that depends on an input is an ordinary differentiable torch op, so autograd gives
the gradient to every input (means, quats, scales or covars, opacities, colours or SH coefficients,
the 4x4 view matrix, the intrinsics fx, fy, cx, cy and the background), in float32 or float64.
It is never the production path (that is the C++ extension behind ``posesplat.render``).

There is no dense [pixels x Gaussians] matrix. Compositing works on a flat list of
(Gaussian, pixel) pairs:

1. per visible Gaussian, the integer pixel box of its opacity-aware footprint (no grad);
2. the pairs of every box, generated in chunks; those with alpha < 1/255 are dropped (they are
   skipped by the definition, so they change neither colour nor transmittance);
3. a stable sort by pixel of the depth-ordered pairs gives (pixel, depth rank) order;
4. the stop rule as a mask: the inclusive transmittance of a pixel's pairs is non-increasing, so the
   pairs with T_inclusive >= 1e-4 are a prefix per pixel and the rest are dropped (no grad);
5. with grad: alpha per pair, the exclusive transmittance by a segmented cumulative sum of
   log(1 - alpha) per pixel in float64, weights alpha * T, index_add into the image.

Over 500 lines: it mirrors every path of the kernels (classic and antialiased footprints, SH to
degree 3, the special Gaussians) so the tests can compare each one.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import torch

from posesplat.conventions import (
    ALPHA_MAX,
    ALPHA_MIN,
    COV2D_BLUR,
    FRUSTUM_MARGIN,
    NEAR_PLANE,
    SH_C0,
    SH_C1,
    SH_C2,
    SH_C3,
    T_STOP,
)
from posesplat.render_output import RenderOutput

__all__ = ["Projection", "project", "composite", "render", "eval_sh", "quat_to_rotmat"]

# Pairs generated per chunk when enumerating footprint boxes: bounds the no-grad working memory.
_PAIR_CHUNK = 1 << 22
_FLOAT_DTYPES = (torch.float32, torch.float64)


@dataclass
class Projection:
    """Per-Gaussian result of :func:`project` (N Gaussians; pixels of the rendered image).

    Attributes:
        means2d: [N, 2] 2D means in pixels ``(fx u + cx, fy v + cy)``, zero where culled.
        conics: [N, 3] inverse 2D covariance ``(A, B, C)`` of ``[[A, B], [B, C]]`` in 1/px^2,
            zero where culled.
        depths: [N] camera z of every Gaussian (culled ones included), world units.
        colors: [N, 3] RGB colour (the input, or evaluated SH, >= 0).
        opacities: [N] the input opacities (antialiased: times the compensation, zero where culled).
        extents: [N, 2] (ex, ey) half extents of the footprint box in pixels, no grad, zero where
            culled.
        radii: [N] int32 ``ceil(max(ex, ey))``, zero where culled.
        valid: [N] bool, True for a Gaussian that is drawn.
    """

    means2d: torch.Tensor
    conics: torch.Tensor
    depths: torch.Tensor
    colors: torch.Tensor
    opacities: torch.Tensor
    extents: torch.Tensor
    radii: torch.Tensor
    valid: torch.Tensor


# ----------------------------------------------------------------------------------------------
# Input validation


def _check_tensor(name: str, t, shape: tuple, dtype: torch.dtype, device: torch.device) -> None:
    """Raise ValueError unless ``t`` is a tensor of ``shape`` (None: any size), dtype and device."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    want = "[" + ",".join("N" if s is None else str(s) for s in shape) + "]"
    if t.dim() != len(shape) or any(s is not None and t.shape[i] != s for i, s in enumerate(shape)):
        raise ValueError(f"{name} must have shape {want}, got {list(t.shape)}")
    if t.dtype != dtype:
        raise ValueError(f"{name} has dtype {t.dtype}, but means has {dtype}: all inputs must share one dtype")
    if t.device != device:
        raise ValueError(f"{name} is on {t.device}, but means is on {device}")


def _check_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def _sh_degree_of(colors: torch.Tensor, sh_degree) -> int | None:
    """The SH degree to use (None for RGB colours [N,3]); raises ValueError when inconsistent."""
    if colors.dim() == 2:
        if sh_degree is not None:
            raise ValueError(f"sh_degree={sh_degree!r} was given, but colors [N,3] is RGB (SH needs [N,K,3])")
        return None
    k = colors.shape[1]
    max_degree = {1: 0, 4: 1, 9: 2, 16: 3}.get(k)
    if max_degree is None:
        raise ValueError(f"colors [N,K,3] needs K = (d+1)^2 with d in 0..3 (1, 4, 9 or 16), got K={k}")
    if sh_degree is None:
        return max_degree
    if isinstance(sh_degree, bool) or not isinstance(sh_degree, numbers.Integral) or not 0 <= sh_degree <= max_degree:
        raise ValueError(f"sh_degree must be an int in 0..{max_degree} for K={k} coefficients, got {sh_degree!r}")
    return int(sh_degree)


def _validate_projection_inputs(means, quats, scales, covars, opacities, colors, viewmat, intrinsics, near):
    if not isinstance(means, torch.Tensor):
        raise ValueError(f"means must be a torch.Tensor, got {type(means).__name__}")
    if means.dtype not in _FLOAT_DTYPES:
        raise ValueError(f"means must be float32 or float64, got {means.dtype}")
    dtype, device = means.dtype, means.device
    _check_tensor("means", means, (None, 3), dtype, device)
    n = means.shape[0]
    if covars is not None:
        if quats is not None or scales is not None:
            raise ValueError("give either covars or quats and scales, not both (quats and scales must be None)")
        _check_tensor("covars", covars, (n, 6), dtype, device)
    else:
        if quats is None or scales is None:
            raise ValueError("quats and scales are required when covars is None")
        _check_tensor("quats", quats, (n, 4), dtype, device)
        _check_tensor("scales", scales, (n, 3), dtype, device)
    _check_tensor("opacities", opacities, (n,), dtype, device)
    if not isinstance(colors, torch.Tensor) or colors.dim() not in (2, 3):
        got = list(colors.shape) if isinstance(colors, torch.Tensor) else type(colors).__name__
        raise ValueError(f"colors must be a tensor [N,3] (RGB) or [N,K,3] (SH), got {got}")
    _check_tensor("colors", colors, (n, 3) if colors.dim() == 2 else (n, None, 3), dtype, device)
    _check_tensor("viewmat", viewmat, (4, 4), dtype, device)
    _check_tensor("intrinsics", intrinsics, (4,), dtype, device)
    if isinstance(near, bool) or not isinstance(near, numbers.Real) or not near > 0:
        raise ValueError(f"near must be a positive float, got {near!r}")


# ----------------------------------------------------------------------------------------------
# Projection


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """[N,4] quaternions (w, x, y, z), any non-zero norm -> [N,3,3] rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def _covars_from_upper(covars: torch.Tensor) -> torch.Tensor:
    """[N,6] upper triangle (xx, xy, xz, yy, yz, zz) -> [N,3,3] symmetric matrices."""
    xx, xy, xz, yy, yz, zz = covars.unbind(-1)
    return torch.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], dim=-1).reshape(covars.shape[:-1] + (3, 3))


def eval_sh(sh: torch.Tensor, dirs: torch.Tensor, degree: int) -> torch.Tensor:
    """3DGS ``computeColorFromSH``: [N,K,3] coefficients, [N,3] unit directions -> [N,3] RGB >= 0.

    Uses the first (degree+1)^2 coefficients, adds 0.5 and clamps at 0 (basis order and signs of 3DGS:
    real spherical harmonics with the Condon-Shortley phase, m = -l..l within degree l).
    """
    x, y, z = (dirs[:, i : i + 1] for i in range(3))  # [N,1] to broadcast over RGB
    result = SH_C0 * sh[:, 0]
    if degree > 0:
        result = result - SH_C1 * y * sh[:, 1] + SH_C1 * z * sh[:, 2] - SH_C1 * x * sh[:, 3]
    if degree > 1:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        result = (
            result
            + SH_C2[0] * xy * sh[:, 4]
            + SH_C2[1] * yz * sh[:, 5]
            + SH_C2[2] * (2 * zz - xx - yy) * sh[:, 6]
            + SH_C2[3] * xz * sh[:, 7]
            + SH_C2[4] * (xx - yy) * sh[:, 8]
        )
    if degree > 2:
        result = (
            result
            + SH_C3[0] * y * (3 * xx - yy) * sh[:, 9]
            + SH_C3[1] * xy * z * sh[:, 10]
            + SH_C3[2] * y * (4 * zz - xx - yy) * sh[:, 11]
            + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
            + SH_C3[4] * x * (4 * zz - xx - yy) * sh[:, 13]
            + SH_C3[5] * z * (xx - yy) * sh[:, 14]
            + SH_C3[6] * x * (xx - 3 * yy) * sh[:, 15]
        )
    return torch.clamp_min(result + 0.5, 0.0)


def _footprint_boxes(means2d: torch.Tensor, extents: torch.Tensor, width: int, height: int):
    """Integer pixel boxes (x0, x1, y0, y1), inclusive and clipped, and a non-empty mask (no grad).

    Pixel u is inside when its centre u + 0.5 lies in [mx - ex, mx + ex]; evaluated in float64.
    """
    m = means2d.detach().double()
    e = extents.detach().double()
    x0 = torch.ceil(m[:, 0] - e[:, 0] - 0.5).clamp(0, width)  # clamp first: no int overflow far away
    x1 = torch.floor(m[:, 0] + e[:, 0] - 0.5).clamp(-1, width - 1)
    y0 = torch.ceil(m[:, 1] - e[:, 1] - 0.5).clamp(0, height)
    y1 = torch.floor(m[:, 1] + e[:, 1] - 0.5).clamp(-1, height - 1)
    nonempty = (x0 <= x1) & (y0 <= y1)  # False for NaN extents too
    zero = torch.zeros_like(x0)
    box = [torch.where(nonempty, b, zero).long() for b in (x0, x1, y0, y1)]
    return box, nonempty


def project(
    means: torch.Tensor,
    quats: torch.Tensor | None,
    scales: torch.Tensor | None,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmat: torch.Tensor,
    intrinsics: torch.Tensor,
    width: int,
    height: int,
    *,
    covars: torch.Tensor | None = None,
    sh_degree: int | None = None,
    near: float = NEAR_PLANE,
    antialiased: bool = False,
) -> Projection:
    """Project N Gaussians into a ``width`` x ``height`` image (docs/renderer.md, "Projection").

    Args:
        means: [N,3] world positions.
        quats: [N,4] rotations (w, x, y, z), any norm; None when ``covars`` is given.
        scales: [N,3] linear standard deviations along the local axes; None when ``covars`` is given.
        opacities: [N] in [0, 1].
        colors: [N,3] RGB used as is, or [N,K,3] SH coefficients, K = (d+1)^2, d = 0..3.
        viewmat: [4,4] world-to-camera T_cw, OpenCV axes, x_c = R x_w + t.
        intrinsics: [4] fx, fy, cx, cy in pixels of the rendered image.
        width, height: image size in pixels.
        covars: [N,6] world covariance upper triangle (xx, xy, xz, yy, yz, zz), instead of quats+scales.
        sh_degree: SH degree used (<= the degree K allows); None: the degree K allows.
        near: near plane in camera z; a Gaussian with z < near is culled.
        antialiased: opacities times sqrt(det S2 / det(S2 + blur I)), S2 the 2D covariance
            before the blur (docs/renderer.md, "Antialiased").

    Returns:
        A :class:`Projection`; all float outputs are differentiable except ``extents``.
    """
    _validate_projection_inputs(means, quats, scales, covars, opacities, colors, viewmat, intrinsics, near)
    width, height = _check_int("width", width), _check_int("height", height)
    degree = _sh_degree_of(colors, sh_degree)

    rot, trans = viewmat[:3, :3], viewmat[:3, 3]
    p_cam = means @ rot.T + trans
    x, y, z = p_cam.unbind(-1)
    in_front = z >= near
    z_safe = torch.where(in_front, z, torch.ones_like(z))  # culled ones: keep NaN/inf out of the gradients
    u, v = x / z_safe, y / z_safe

    # World covariance, then camera covariance Sc = R S3 R^T.
    if covars is not None:
        cov3 = _covars_from_upper(covars)
    else:
        m = quat_to_rotmat(quats) * scales[:, None, :]  # Rq diag(s)
        cov3 = m @ m.transpose(1, 2)
    cov_cam = rot @ cov3 @ rot.T

    # Frustum clamp on J only, with bounds that follow the principal point (tensor bounds carry grad).
    fx, fy, cx, cy = intrinsics.unbind()
    mw, mh = FRUSTUM_MARGIN * width, FRUSTUM_MARGIN * height
    uc = torch.minimum(torch.maximum(u, (-mw - cx) / fx), (width + mw - cx) / fx)
    vc = torch.minimum(torch.maximum(v, (-mh - cy) / fy), (height + mh - cy) / fy)
    zero = torch.zeros_like(z)
    jac = torch.stack([fx / z_safe, zero, -fx * uc / z_safe, zero, fy / z_safe, -fy * vc / z_safe], -1)
    jac = jac.reshape(-1, 2, 3)
    cov2 = jac @ cov_cam @ jac.transpose(1, 2)
    a = cov2[:, 0, 0] + COV2D_BLUR
    b = cov2[:, 0, 1]
    c = cov2[:, 1, 1] + COV2D_BLUR
    det = a * c - b * b
    ok_det = det > 0
    det_safe = torch.where(ok_det, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], -1)
    means2d = torch.stack([fx * u + cx, fy * v + cy], -1)  # unclamped u, v
    alphas = opacities
    if antialiased:  # the blur keeps the Gaussian's weight: opacity x sqrt(det S2 / det(S2 + blur I))
        det0 = cov2[:, 0, 0] * cov2[:, 1, 1] - cov2[:, 0, 1] ** 2
        ok_det = ok_det & (det0 > 0) & (opacities >= ALPHA_MIN)
        ratio = torch.where(ok_det, det0 / det_safe, torch.ones_like(det))
        alphas = opacities * torch.sqrt(ratio)

    # Opacity-aware footprint: alpha >= 1/255 exactly inside d^T Q d <= q, q = 2 ln(255 o).
    with torch.no_grad():
        ok_opacity = alphas >= ALPHA_MIN
        q = 2.0 * torch.log(255.0 * torch.where(ok_opacity, alphas, torch.ones_like(alphas)))
        extents = torch.stack([torch.sqrt(q * a), torch.sqrt(q * c)], -1)
        drawable = in_front & ok_det & ok_opacity
        _, nonempty = _footprint_boxes(torch.where(drawable[:, None], means2d, 0.0), extents, width, height)
        valid = drawable & nonempty
        extents = torch.where(valid[:, None], extents, torch.zeros_like(extents))
        radii = torch.ceil(extents.max(dim=-1).values.double()).clamp(max=2**31 - 1).to(torch.int32)

    means2d = torch.where(valid[:, None], means2d, torch.zeros_like(means2d))
    conics = torch.where(valid[:, None], conics, torch.zeros_like(conics))
    if antialiased:
        alphas = torch.where(valid, alphas, torch.zeros_like(alphas))

    if degree is None:
        rgb = colors
    else:
        # View direction from the camera centre c = -R^T t, so the colour depends on the pose.
        centre = -(rot.T @ trans)
        offset = means - centre
        dist = offset.norm(dim=-1, keepdim=True)
        dist = torch.where(in_front[:, None], dist, torch.ones_like(dist))  # z >= near > 0 implies dist > 0
        rgb = eval_sh(colors, offset / dist, degree)

    return Projection(
        means2d=means2d,
        conics=conics,
        depths=z,
        colors=rgb,
        opacities=alphas,
        extents=extents,
        radii=radii,
        valid=valid,
    )


# ----------------------------------------------------------------------------------------------
# Compositing


def _pair_alpha(geo: torch.Tensor, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """alpha = min(0.99, o exp(power)) per pair; geo [6, P] rows (mx, my, A, B, C, o); px, py [P]."""
    mx, my, a, b, c, o = geo.unbind(0)  # rows of a [6, P] tensor: contiguous operands
    dx = mx - (px.to(geo.dtype) + 0.5)
    dy = my - (py.to(geo.dtype) + 0.5)
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    return torch.clamp_max(o * torch.exp(power), ALPHA_MAX)


def _segment_starts(pix: torch.Tensor, num_pixels: int) -> torch.Tensor:
    """For pairs sorted by pixel: the index of the first pair of each pair's pixel."""
    counts = torch.bincount(pix, minlength=num_pixels)
    starts = torch.cumsum(counts, 0) - counts
    return starts.index_select(0, pix)


def _exclusive_log_transmittance(logs: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    """Per-pixel exclusive cumulative sum of ``logs`` (float64; pairs sorted by pixel)."""
    before = torch.cumsum(logs, 0) - logs  # global exclusive sum; float64 keeps it precise
    return before - before.index_select(0, starts)


def _blend_pairs(gauss: torch.Tensor, box, width: int, height: int, feats: torch.Tensor):
    """The pairs that the skip and stop rules let through, sorted by (pixel, depth); no grad.

    Args:
        gauss: [G] ids of the drawn Gaussians in depth order.
        box: (x0, x1, y0, y1), each [N] int64, the inclusive pixel boxes of all Gaussians.
        feats: [N, 6] (mx, my, A, B, C, o) of all Gaussians.

    Returns:
        gid [P] Gaussian ids, pix [P] pixel ids (v * width + u), starts [P] the index of the first
        pair of each pair's pixel; all int64.
    """
    device = gauss.device
    x0, x1, y0, y1 = (b.index_select(0, gauss) for b in box)
    geo = feats.index_select(0, gauss).T.contiguous()  # [6, G]
    bw, bh = x1 - x0 + 1, y1 - y0 + 1
    ends = torch.cumsum(bw * bh, 0)
    total = int(ends[-1]) if len(ends) else 0
    cuts = [0]
    targets = torch.tensor(list(range(_PAIR_CHUNK, total, _PAIR_CHUNK)), dtype=ends.dtype, device=device)
    for k in torch.searchsorted(ends, targets, right=True).tolist():  # Gaussians within each target
        if k > cuts[-1]:
            cuts.append(k)
    if cuts[-1] < len(gauss):
        cuts.append(len(gauss))

    ranks, pixels, alphas = [], [], []
    for a, b in zip(cuts[:-1], cuts[1:]):
        # Rows of the boxes first, then the pixels of each row: no division per pair.
        row_rank = torch.repeat_interleave(torch.arange(a, b, device=device), bh[a:b])
        row_first = torch.cumsum(bh[a:b], 0) - bh[a:b]
        row_in_box = torch.arange(len(row_rank), device=device) - row_first.index_select(0, row_rank - a)
        row_y = y0.index_select(0, row_rank) + row_in_box
        row_w = bw.index_select(0, row_rank)
        row_x_offset = x0.index_select(0, row_rank) - (torch.cumsum(row_w, 0) - row_w)  # px = pair id + offset
        row = torch.repeat_interleave(torch.arange(len(row_rank), device=device), row_w)
        px = torch.arange(len(row), device=device) + row_x_offset.index_select(0, row)
        py = row_y.index_select(0, row)
        rank = row_rank.index_select(0, row)
        del row
        alpha = _pair_alpha(geo.index_select(1, rank), px, py)
        keep = torch.nonzero(alpha >= ALPHA_MIN).squeeze(1)  # skipped pairs change nothing: drop them
        ranks.append(rank.index_select(0, keep).int())
        pixels.append((py * width + px).index_select(0, keep).int())  # int32: sorts twice as fast
        alphas.append(alpha.index_select(0, keep))
    empty = torch.zeros(0, dtype=torch.int32, device=device)
    rank = torch.cat(ranks) if ranks else empty
    pix = torch.cat(pixels) if pixels else empty
    alpha = torch.cat(alphas) if alphas else feats.new_zeros(0)
    del ranks, pixels, alphas

    # Pairs were made in depth order: a stable sort by pixel gives (pixel, depth rank) order.
    pix, perm = torch.sort(pix, stable=True)
    pix = pix.long()
    rank, alpha = rank.index_select(0, perm), alpha.index_select(0, perm)
    del perm

    # Stop rule: T_inclusive is non-increasing per pixel, so T_inclusive >= 1e-4 is a prefix.
    logs = torch.log1p(-alpha.double())
    starts = _segment_starts(pix, width * height)
    live = torch.exp(_exclusive_log_transmittance(logs, starts) + logs) >= T_STOP
    if not bool(live.all()):
        keep = torch.nonzero(live).squeeze(1)
        rank, pix = rank.index_select(0, keep), pix.index_select(0, keep)
        starts = _segment_starts(pix, width * height)  # a prefix per pixel: still sorted by pixel
    return gauss.index_select(0, rank), pix, starts


def composite(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    depths: torch.Tensor,
    width: int,
    height: int,
    background: torch.Tensor | None = None,
    *,
    extents: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Alpha-composite N 2D Gaussians front to back (docs/renderer.md, "Compositing, per pixel").

    Args:
        means2d: [N,2] 2D means in pixels (pixel (u, v) has its centre at (u + 0.5, v + 0.5)).
        conics: [N,3] (A, B, C) of the inverse 2D covariance [[A, B], [B, C]], 1/px^2.
        opacities: [N] in [0, 1].
        colors: [N,3] RGB.
        depths: [N] sort key (camera z); ties are broken by index.
        width, height: image size in pixels.
        background: [3] colour behind everything, or None (black).
        extents: [N,2] footprint half extents (ex, ey) in pixels; None: from the conics,
            ``sqrt(2 ln(255 o) S2_ii)`` with S2 = conic^-1.
        valid: [N] bool, the Gaussians to draw; None: those with o >= 1/255 and a positive-definite
            conic. Gaussians whose box holds no pixel centre are dropped either way.

    Returns:
        image [H,W,3] = C + T background and alpha [H,W] = 1 - T, in the inputs' dtype.
    """
    if not isinstance(means2d, torch.Tensor) or means2d.dtype not in _FLOAT_DTYPES:
        raise ValueError("means2d must be a float32 or float64 torch.Tensor")
    dtype, device = means2d.dtype, means2d.device
    _check_tensor("means2d", means2d, (None, 2), dtype, device)
    n = means2d.shape[0]
    _check_tensor("conics", conics, (n, 3), dtype, device)
    _check_tensor("opacities", opacities, (n,), dtype, device)
    _check_tensor("colors", colors, (n, 3), dtype, device)
    _check_tensor("depths", depths, (n,), dtype, device)
    if background is not None:
        _check_tensor("background", background, (3,), dtype, device)
    width, height = _check_int("width", width), _check_int("height", height)

    with torch.no_grad():
        if valid is None:
            a, b, c = conics.unbind(-1)
            valid = (opacities >= ALPHA_MIN) & (a > 0) & (a * c - b * b > 0)
        elif not isinstance(valid, torch.Tensor) or valid.dtype != torch.bool or valid.shape != (n,):
            raise ValueError(f"valid must be a bool tensor of shape [{n}]")
        if extents is None:
            a, b, c = conics.unbind(-1)
            det = torch.where(valid, a * c - b * b, torch.ones_like(a))
            q = 2.0 * torch.log(255.0 * torch.where(valid, opacities, torch.ones_like(opacities)))
            extents = torch.stack([torch.sqrt(q * c / det), torch.sqrt(q * a / det)], -1)
        else:
            _check_tensor("extents", extents, (n, 2), dtype, device)
        box, nonempty = _footprint_boxes(means2d, extents, width, height)
        drawn = torch.nonzero(valid & nonempty).squeeze(1)
        order = torch.sort(depths.detach()[drawn], stable=True).indices  # ties: by index
        gauss = drawn[order]
        feats_nograd = torch.cat([means2d, conics, opacities[:, None]], 1).detach()
        gid, pix, starts = _blend_pairs(gauss, box, width, height, feats_nograd)

    # The differentiable part, only on the pairs that are blended.
    geo = torch.cat([means2d, conics, opacities[:, None]], 1).T.index_select(1, gid)  # [6, P]
    rgb = colors.T.index_select(1, gid)  # [3, P]
    px = pix % width
    py = torch.div(pix, width, rounding_mode="floor")
    alpha = _pair_alpha(geo, px, py)
    logs = torch.log1p(-alpha.double())  # float64: the transmittance of long lists stays exact
    t_before = torch.exp(_exclusive_log_transmittance(logs, starts)).to(dtype)  # T before each pair
    contrib = ((alpha * t_before) * rgb).T  # [P, 3]
    image = torch.zeros(width * height, 3, dtype=dtype, device=device).index_add(0, pix, contrib)
    t_final = torch.exp(torch.zeros(width * height, dtype=torch.float64, device=device).index_add(0, pix, logs))
    t_final = t_final.to(dtype)
    if background is not None:
        image = image + t_final[:, None] * background
    image = image.reshape(height, width, 3)
    alpha_out = (1.0 - t_final).reshape(height, width)
    return image, alpha_out


# ----------------------------------------------------------------------------------------------
# The public renderer


def render(
    means: torch.Tensor,
    quats: torch.Tensor | None,
    scales: torch.Tensor | None,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmat: torch.Tensor,
    intrinsics: torch.Tensor,
    width: int,
    height: int,
    background: torch.Tensor | None = None,
    *,
    covars: torch.Tensor | None = None,
    sh_degree: int | None = None,
    near: float = NEAR_PLANE,
    antialiased: bool = False,
) -> RenderOutput:
    """Render N Gaussians with the renderer of docs/renderer.md, in plain PyTorch.

    Args: as :func:`project`, plus ``background`` [3] (None: black).

    Returns:
        :class:`RenderOutput` with image [H,W,3], alpha [H,W], radii [N] int32, means2d [N,2]
        (pixels; when grad is enabled its ``.grad`` is retained: the 2D-mean gradient) and
        depths [N] (camera z).
    """
    if background is not None and isinstance(means, torch.Tensor):
        _check_tensor("background", background, (3,), means.dtype, means.device)
    proj = project(
        means, quats, scales, opacities, colors, viewmat, intrinsics, width, height,
        covars=covars, sh_degree=sh_degree, near=near, antialiased=antialiased,
    )  # fmt: skip
    if proj.means2d.requires_grad:
        proj.means2d.retain_grad()  # densification reads out.means2d.grad after backward
    image, alpha = composite(
        proj.means2d, proj.conics, proj.opacities, proj.colors, proj.depths, width, height, background,
        extents=proj.extents, valid=proj.valid,
    )  # fmt: skip
    return RenderOutput(image=image, alpha=alpha, radii=proj.radii, means2d=proj.means2d, depths=proj.depths)
