"""Tests of the plain-PyTorch reference renderer (posesplat/reference.py) against docs/renderer.md.

The oracles here are written independently of the module: a per-Gaussian numpy projection (the
quaternion through scipy, SH through scipy's complex spherical harmonics) and a dense per-pixel
Python loop for the compositing, both in float64.
"""

import math

import numpy as np
import pytest
import scipy.special
import torch
from scipy.spatial.transform import Rotation

from posesplat import reference
from posesplat.conventions import NEAR_PLANE
from posesplat.render_output import RenderOutput

F64 = torch.float64


# ----------------------------------------------------------------------------------------------
# Independent oracles (numpy, float64)


def real_sh_basis(direction, degree):
    """3DGS's SH basis: real SH with the Condon-Shortley phase, order m = -l..l, via scipy."""
    x, y, z = direction / np.linalg.norm(direction)
    polar, azimuth = math.acos(max(-1.0, min(1.0, z))), math.atan2(y, x)
    basis = []
    for n in range(degree + 1):
        for m in range(-n, n + 1):
            ylm = scipy.special.sph_harm_y(n, abs(m), polar, azimuth)
            if m < 0:
                basis.append(math.sqrt(2) * ylm.imag)
            elif m == 0:
                basis.append(ylm.real)
            else:
                basis.append(math.sqrt(2) * ylm.real)
    return np.array(basis)


def oracle_project(means, quats, scales, opacities, colors, viewmat, intrinsics, width, height,
                   covars=None, sh_degree=None, near=NEAR_PLANE):
    """Per-Gaussian projection of docs/renderer.md; returns a list of dicts (numpy float64)."""
    means, opacities, colors, viewmat, intrinsics = (
        np.asarray(a, dtype=np.float64) for a in (means, opacities, colors, viewmat, intrinsics)
    )
    rot, trans = viewmat[:3, :3], viewmat[:3, 3]
    fx, fy, cx, cy = intrinsics
    centre = -rot.T @ trans
    result = []
    for i in range(len(means)):
        p = rot @ means[i] + trans
        x, y, z = p
        g = dict(drawable=False, visible=False, z=z, radius=0)
        result.append(g)
        if z < near:
            continue
        if covars is not None:
            xx, xy, xz, yy, yz, zz = np.asarray(covars[i], dtype=np.float64)
            s3 = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
        else:
            w, qx, qy, qz = np.asarray(quats[i], dtype=np.float64)
            rq = Rotation.from_quat([qx, qy, qz, w]).as_matrix()  # scipy is scalar-last
            s3 = rq @ np.diag(np.asarray(scales[i], dtype=np.float64) ** 2) @ rq.T
        sc = rot @ s3 @ rot.T
        u, v = x / z, y / z
        uc = min(max(u, (-0.15 * width - cx) / fx), (1.15 * width - cx) / fx)
        vc = min(max(v, (-0.15 * height - cy) / fy), (1.15 * height - cy) / fy)
        jac = np.array([[fx / z, 0, -fx * uc / z], [0, fy / z, -fy * vc / z]])
        s2 = jac @ sc @ jac.T + 0.3 * np.eye(2)
        det = s2[0, 0] * s2[1, 1] - s2[0, 1] ** 2
        o = opacities[i]
        if det <= 0 or o < 1 / 255:
            continue
        conic = np.linalg.inv(s2)
        mean2d = np.array([fx * u + cx, fy * v + cy])
        if colors.ndim == 2:
            colour = colors[i]
        else:
            k = colors.shape[1]
            degree = int(round(math.sqrt(k))) - 1 if sh_degree is None else sh_degree
            basis = real_sh_basis(means[i] - centre, degree)
            colour = np.maximum(basis @ colors[i, : len(basis)] + 0.5, 0.0)
        q = 2 * math.log(255 * o)
        ex, ey = math.sqrt(q * s2[0, 0]), math.sqrt(q * s2[1, 1])
        # Is there a pixel centre c + 0.5 inside [m - e, m + e] on both axes?
        xs = [c + 0.5 for c in range(width) if mean2d[0] - ex <= c + 0.5 <= mean2d[0] + ex]
        ys = [c + 0.5 for c in range(height) if mean2d[1] - ey <= c + 0.5 <= mean2d[1] + ey]
        g.update(drawable=True, visible=bool(xs and ys), mean2d=mean2d, conic=conic, o=o, colour=colour,
                 ex=ex, ey=ey)
        g["radius"] = math.ceil(max(ex, ey)) if g["visible"] else 0
    return result


def oracle_composite(gaussians, width, height, background=None):
    """Dense per-pixel loop over every drawable Gaussian (no footprint culling): image, alpha, stops."""
    order = sorted((i for i, g in enumerate(gaussians) if g["drawable"]), key=lambda i: (gaussians[i]["z"], i))
    bg = np.zeros(3) if background is None else np.asarray(background, dtype=np.float64)
    image = np.zeros((height, width, 3))
    alpha_out = np.zeros((height, width))
    stops = 0
    for v in range(height):
        for u in range(width):
            t, c = 1.0, np.zeros(3)
            for i in order:
                g = gaussians[i]
                dx, dy = g["mean2d"][0] - (u + 0.5), g["mean2d"][1] - (v + 0.5)
                (a, b), (_, cc) = g["conic"]
                power = -0.5 * (a * dx * dx + cc * dy * dy) - b * dx * dy
                alpha = min(0.99, g["o"] * math.exp(power))
                if alpha < 1 / 255:
                    continue
                if t * (1 - alpha) < 1e-4:
                    stops += 1
                    break
                c = c + alpha * t * g["colour"]
                t = t * (1 - alpha)
            image[v, u] = c + t * bg
            alpha_out[v, u] = 1 - t
    return image, alpha_out, stops


def gaussians_2d(means2d, conics, opacities, colors, depths):
    """Wrap 2D inputs for oracle_composite."""
    out = []
    for i in range(len(means2d)):
        a, b, c = (float(x) for x in conics[i])
        out.append(dict(drawable=float(opacities[i]) >= 1 / 255 and a * c - b * b > 0, z=float(depths[i]),
                        mean2d=np.asarray(means2d[i], dtype=np.float64), conic=np.array([[a, b], [b, c]]),
                        o=float(opacities[i]), colour=np.asarray(colors[i], dtype=np.float64)))
    return out


# ----------------------------------------------------------------------------------------------
# Scenes


def look_rotation(rng, max_angle=0.3):
    return Rotation.from_rotvec(rng.uniform(-max_angle, max_angle, 3)).as_matrix()


def random_scene(seed, n=12, width=13, height=9, sh_degree=None, opacity=(0.2, 0.95), scale=(0.02, 0.15),
                 dtype=F64, extras=True):
    """A tiny random scene in front of a random camera, with awkward Gaussians mixed in."""
    rng = np.random.default_rng(seed)
    fx, fy = 1.1 * width, 1.0 * width
    cx, cy = 0.45 * width, 0.55 * height
    rot = look_rotation(rng)
    trans = rng.uniform(-0.5, 0.5, 3)
    z = rng.uniform(0.8, 3.0, n)
    u = rng.uniform(-0.3, 1.3, n) * width
    v = rng.uniform(-0.3, 1.3, n) * height
    p_cam = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], 1)
    scales = rng.uniform(*scale, (n, 3)) * z[:, None]
    opacities = rng.uniform(*opacity, n)
    if extras:
        p_cam[0] = [0.1, 0.1, -0.5]  # behind the camera
        opacities[1] = 0.002  # below 1/255
        p_cam[2] = [30 * p_cam[2, 2], 0.0, p_cam[2, 2]]  # far outside the image, small
        scales[2] = 0.01
        p_cam[3] = [(1.6 * width - cx) / fx * 2.0, (0.5 * height - cy) / fy * 2.0, 2.0]  # outside: J clamp
        scales[3] = [0.8, 0.5, 0.6]
        opacities[3] = 0.9
    means = (p_cam - trans) @ rot  # x_w = R^T (x_c - t)
    quats = rng.normal(size=(n, 4))
    if sh_degree is None:
        colors = rng.uniform(0, 1, (n, 3))
    else:
        colors = rng.normal(scale=0.5, size=(n, (sh_degree + 1) ** 2, 3))
    viewmat = np.eye(4)
    viewmat[:3, :3], viewmat[:3, 3] = rot, trans
    scene = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors, viewmat=viewmat,
                 intrinsics=np.array([fx, fy, cx, cy]))
    scene = {k: torch.tensor(val, dtype=dtype) for k, val in scene.items()}
    scene.update(width=width, height=height)
    return scene


def render_scene(scene, **kw):
    return reference.render(scene["means"], scene["quats"], scene["scales"], scene["opacities"], scene["colors"],
                            scene["viewmat"], scene["intrinsics"], scene["width"], scene["height"], **kw)


def oracle_scene(scene, background=None, **kw):
    gs = oracle_project(*(scene[k].numpy() for k in ("means", "quats", "scales", "opacities", "colors", "viewmat",
                                                      "intrinsics")), scene["width"], scene["height"], **kw)
    return gs, oracle_composite(gs, scene["width"], scene["height"], background)


# ----------------------------------------------------------------------------------------------
# Forward


def test_single_isotropic_gaussian_by_hand():
    # Camera at the origin looking down +z; Gaussian at z = 2 on the optical axis, sigma 0.02:
    # J = diag(fx/z, fy/z) = diag(50, 50), S2 = 50^2 * 0.02^2 + 0.3 = 1.3 px^2, mean2d = (cx, cy) = (8, 8).
    o, colour, bg = 0.8, torch.tensor([1.0, 0.5, 0.25], dtype=F64), torch.tensor([0.1, 0.2, 0.3], dtype=F64)
    out = reference.render(
        torch.tensor([[0.0, 0.0, 2.0]], dtype=F64), torch.tensor([[1.0, 0, 0, 0]], dtype=F64),
        torch.full((1, 3), 0.02, dtype=F64), torch.tensor([o], dtype=F64), colour[None],
        torch.eye(4, dtype=F64), torch.tensor([100.0, 100.0, 8.0, 8.0], dtype=F64), 16, 16, bg,
    )
    assert isinstance(out, RenderOutput)
    assert out.image.shape == (16, 16, 3) and out.alpha.shape == (16, 16)
    assert out.radii.dtype == torch.int32 and out.radii.shape == (1,)
    torch.testing.assert_close(out.means2d, torch.tensor([[8.0, 8.0]], dtype=F64))
    torch.testing.assert_close(out.depths, torch.tensor([2.0], dtype=F64))
    # Pixel (8, 8) has its centre at (8.5, 8.5): d = (-0.5, -0.5), power = -0.5 * 0.5 / 1.3.
    alpha = o * math.exp(-0.25 / 1.3)
    torch.testing.assert_close(out.image[8, 8], alpha * colour + (1 - alpha) * bg)
    assert out.alpha[8, 8].item() == pytest.approx(alpha, rel=1e-12)
    # Pixel (10, 7): d = (8 - 10.5, 8 - 7.5) = (-2.5, 0.5).
    alpha = o * math.exp(-0.5 * (2.5**2 + 0.5**2) / 1.3)
    torch.testing.assert_close(out.image[7, 10], alpha * colour + (1 - alpha) * bg)
    assert out.radii.item() == math.ceil(math.sqrt(2 * math.log(255 * o) * 1.3))
    # Far corner: outside the footprint, background only.
    torch.testing.assert_close(out.image[0, 0], bg)
    assert out.alpha[0, 0].item() == 0.0


def test_alpha_clamp_and_near_plane():
    # o = 1 centred on pixel (3, 2)'s centre: alpha = min(0.99, 1) = 0.99 there.
    bg = torch.tensor([0.0, 0.5, 1.0], dtype=F64)
    t = lambda *a: torch.tensor(a, dtype=F64)  # noqa: E731
    image, alpha = reference.composite(t([3.5, 2.5]), t([2.0, 0.0, 2.0]), t(1.0), t([1.0, 1.0, 1.0]), t(1.0), 6, 5, bg)
    torch.testing.assert_close(image[2, 3], 0.99 + 0.01 * bg)
    assert alpha[2, 3].item() == pytest.approx(0.99, rel=1e-14)
    # Near plane: z < near is culled, z == near is not.
    means = torch.tensor([[0.0, 0.0, 0.005], [0.0, 0.0, 0.01], [0.0, 0.0, 0.5], [0.0, 0.0, 0.6]], dtype=F64)
    args = (means, torch.tensor([[1.0, 0, 0, 0]] * 4, dtype=F64), torch.full((4, 3), 1e-3, dtype=F64),
            torch.full((4,), 0.5, dtype=F64), torch.ones(4, 3, dtype=F64), torch.eye(4, dtype=F64),
            torch.tensor([10.0, 10.0, 4.0, 4.0], dtype=F64), 8, 8)
    assert (reference.project(*args).radii > 0).tolist() == [False, True, True, True]
    assert (reference.project(*args, near=0.6).radii > 0).tolist() == [False, False, False, True]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_render_matches_dense_loop(seed):
    scene = random_scene(seed, sh_degree=[None, 0, 1, 3][seed])
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=F64)
    out = render_scene(scene, background=bg)
    gs, (image, alpha, _) = oracle_scene(scene, background=bg.numpy())
    np.testing.assert_allclose(out.image.numpy(), image, rtol=0, atol=1e-10)
    np.testing.assert_allclose(out.alpha.numpy(), alpha, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(out.radii.numpy(), [g["radius"] for g in gs])
    np.testing.assert_allclose(out.depths.numpy(), [g["z"] for g in gs], rtol=1e-12)
    for i, g in enumerate(gs):
        if g["visible"]:
            np.testing.assert_allclose(out.means2d[i].detach().numpy(), g["mean2d"], rtol=1e-12)
        else:
            assert out.means2d[i].abs().sum() == 0
    # The awkward Gaussians are culled, except the one outside the image whose footprint reaches in.
    assert out.radii[:3].tolist() == [0, 0, 0] and out.radii[3] > 0
    assert out.alpha.max() > 0.5


def test_project_matches_oracle_with_sh():
    scene = random_scene(5, n=10, sh_degree=3, extras=False)
    args = [scene[k] for k in ("means", "quats", "scales", "opacities", "colors", "viewmat", "intrinsics")]
    gs = oracle_project(*(a.numpy() for a in args), scene["width"], scene["height"])
    for degree in (None, 2):
        proj = reference.project(*args, scene["width"], scene["height"], sh_degree=degree)
        gs = oracle_project(*(a.numpy() for a in args), scene["width"], scene["height"], sh_degree=degree)
        for i, g in enumerate(gs):
            if g["visible"]:
                assert proj.valid[i]
                np.testing.assert_allclose(proj.colors[i].numpy(), g["colour"], rtol=1e-10, atol=1e-12)
                conic = g["conic"]
                np.testing.assert_allclose(proj.conics[i].numpy(), [conic[0, 0], conic[0, 1], conic[1, 1]],
                                           rtol=1e-10)
                np.testing.assert_allclose(proj.extents[i].numpy(), [g["ex"], g["ey"]], rtol=1e-10)
            else:
                assert not proj.valid[i] and proj.radii[i] == 0


def test_covars_input_equals_quats_and_scales():
    scene = random_scene(6, sh_degree=1)
    rq = reference.quat_to_rotmat(scene["quats"]) * scene["scales"][:, None, :]
    cov = rq @ rq.transpose(1, 2)
    covars = torch.stack([cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2]], 1)
    a = render_scene(scene)
    b = reference.render(scene["means"], None, None, scene["opacities"], scene["colors"], scene["viewmat"],
                         scene["intrinsics"], scene["width"], scene["height"], covars=covars)
    torch.testing.assert_close(a.image, b.image, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.radii, b.radii)


def random_2d(seed, n, width, height, opacity=(0.3, 1.0), sigma=(0.5, 3.0)):
    rng = np.random.default_rng(seed)
    means2d = np.stack([rng.uniform(-2, width + 2, n), rng.uniform(-2, height + 2, n)], 1)
    conics = []
    for _ in range(n):
        rot = Rotation.from_rotvec([0, 0, rng.uniform(0, np.pi)]).as_matrix()[:2, :2]
        s2 = rot @ np.diag(rng.uniform(*sigma, 2) ** 2) @ rot.T
        q = np.linalg.inv(s2)
        conics.append([q[0, 0], q[0, 1], q[1, 1]])
    t = lambda a: torch.tensor(np.asarray(a), dtype=F64)  # noqa: E731
    return (t(means2d), t(conics), t(rng.uniform(*opacity, n)), t(rng.uniform(0, 1, (n, 3))),
            t(rng.uniform(1, 5, n)))


@pytest.mark.parametrize("seed", [0, 1])
def test_composite_stop_rule_matches_dense_loop(seed):
    # Many opaque, wide Gaussians: most pixels reach T < 1e-4 and stop.
    width, height = 11, 8
    means2d, conics, opacities, colors, depths = random_2d(seed, 40, width, height, opacity=(0.7, 1.0),
                                                           sigma=(2.0, 5.0))
    bg = torch.tensor([0.3, 0.6, 0.1], dtype=F64)
    image, alpha = reference.composite(means2d, conics, opacities, colors, depths, width, height, bg)
    ref_image, ref_alpha, stops = oracle_composite(gaussians_2d(means2d, conics, opacities, colors, depths),
                                                   width, height, bg.numpy())
    assert stops > width * height // 2  # the stop rule is really exercised
    np.testing.assert_allclose(image.numpy(), ref_image, rtol=0, atol=1e-10)
    np.testing.assert_allclose(alpha.numpy(), ref_alpha, rtol=0, atol=1e-12)


def test_composite_sparse_matches_dense_loop():
    width, height = 12, 10
    means2d, conics, opacities, colors, depths = random_2d(7, 25, width, height, opacity=(0.01, 0.9),
                                                           sigma=(0.3, 2.0))
    depths[5] = depths[9]  # a tie: broken by index
    image, alpha = reference.composite(means2d, conics, opacities, colors, depths, width, height)
    ref_image, ref_alpha, _ = oracle_composite(gaussians_2d(means2d, conics, opacities, colors, depths),
                                               width, height)
    np.testing.assert_allclose(image.numpy(), ref_image, rtol=0, atol=1e-12)
    np.testing.assert_allclose(alpha.numpy(), ref_alpha, rtol=0, atol=1e-12)


def test_stop_rule_by_hand():
    # Four Gaussians centred on pixel (2, 1), o = 0.95 there (alpha = 0.95 exactly):
    # T goes 1 -> 0.05 -> 0.0025 -> 1.25e-4; the fourth would take it to 6.25e-6 < 1e-4: stop before it.
    n = 4
    means2d = torch.tensor([[2.5, 1.5]] * n, dtype=F64)
    conics = torch.tensor([[1.0, 0.0, 1.0]] * n, dtype=F64)
    opacities = torch.full((n,), 0.95, dtype=F64)
    colors = torch.tensor([[10.0, 10.0, 10.0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], dtype=F64)
    depths = torch.tensor([4.0, 1.0, 2.0, 3.5], dtype=F64)
    # Depth order 1, 2, 3, 0: Gaussian 0 (the bright one) is never blended.
    bg = torch.tensor([0.5, 0.5, 0.5], dtype=F64)
    image, alpha = reference.composite(means2d, conics, opacities, colors, depths, 5, 3, bg)
    expected = 0.95 * colors[1] + 0.95 * 0.05 * colors[2] + 0.95 * 0.0025 * colors[3] + 1.25e-4 * bg
    torch.testing.assert_close(image[1, 2], expected, rtol=1e-12, atol=1e-14)
    assert alpha[1, 2].item() == pytest.approx(1 - 1.25e-4, rel=1e-12)


def test_depth_ties_broken_by_index():
    means2d = torch.tensor([[1.5, 1.5], [1.5, 1.5]], dtype=F64)
    conics = torch.tensor([[0.5, 0.0, 0.5]] * 2, dtype=F64)
    opacities = torch.tensor([0.6, 0.6], dtype=F64)
    colors = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]], dtype=F64)
    tie, _ = reference.composite(means2d, conics, opacities, colors, torch.tensor([2.0, 2.0], dtype=F64), 3, 3)
    first, _ = reference.composite(means2d, conics, opacities, colors, torch.tensor([1.0, 2.0], dtype=F64), 3, 3)
    second, _ = reference.composite(means2d, conics, opacities, colors, torch.tensor([2.0, 1.0], dtype=F64), 3, 3)
    torch.testing.assert_close(tie, first, rtol=0, atol=0)
    assert not torch.allclose(tie, second)


def test_empty_and_invisible_give_background():
    bg = torch.tensor([0.1, 0.2, 0.3], dtype=F64, requires_grad=True)
    empty = lambda *s: torch.zeros(*s, dtype=F64, requires_grad=True)  # noqa: E731
    k = torch.tensor([10.0, 10.0, 3.0, 2.0], dtype=F64)
    out = reference.render(empty(0, 3), empty(0, 4), empty(0, 3), empty(0), empty(0, 3), torch.eye(4, dtype=F64),
                           k, 6, 4, bg)
    torch.testing.assert_close(out.image, bg.detach().expand(4, 6, 3))
    assert out.alpha.abs().max() == 0 and out.radii.shape == (0,) and out.means2d.shape == (0, 2)
    out.image.sum().backward()
    torch.testing.assert_close(bg.grad, torch.full((3,), 24.0, dtype=F64))

    # Every Gaussian behind the camera: background, zero radii, and backward still runs.
    scene = random_scene(0, n=5)
    scene["means"] = torch.tensor([[0.0, 0.0, -1.0]] * 5, dtype=F64, requires_grad=True)
    scene["viewmat"] = torch.eye(4, dtype=F64)
    out = render_scene(scene, background=bg.detach())
    torch.testing.assert_close(out.image, bg.detach().expand(9, 13, 3))
    assert out.radii.tolist() == [0] * 5
    out.image.sum().backward()
    assert torch.all(scene["means"].grad == 0)


def test_culling_is_exact():
    # Many small, faint Gaussians scattered around and outside the image: every culled one that would
    # be drawable must have alpha < 1/255 at every pixel centre (dense evaluation).
    scene = random_scene(11, n=400, width=20, height=14, opacity=(0.005, 0.3), scale=(0.005, 0.05), extras=False)
    proj = reference.project(*(scene[k] for k in ("means", "quats", "scales", "opacities", "colors", "viewmat",
                                                  "intrinsics")), scene["width"], scene["height"])
    gs, _ = oracle_scene(scene)
    uu, vv = np.meshgrid(np.arange(scene["width"]) + 0.5, np.arange(scene["height"]) + 0.5)
    culled = touching = 0
    for i, g in enumerate(gs):
        if not g["drawable"]:
            continue
        dx, dy = g["mean2d"][0] - uu, g["mean2d"][1] - vv
        (a, b), (_, c) = g["conic"]
        alpha = np.minimum(0.99, g["o"] * np.exp(-0.5 * (a * dx**2 + c * dy**2) - b * dx * dy))
        if not proj.valid[i]:
            culled += 1
            assert alpha.max() < 1 / 255, i
        elif alpha.max() >= 1 / 255:
            touching += 1
    assert culled > 50 and touching > 50


def test_float32_matches_float64():
    s64 = random_scene(3, sh_degree=2)
    s32 = {k: (v.float() if isinstance(v, torch.Tensor) else v) for k, v in s64.items()}
    a, b = render_scene(s64), render_scene(s32)
    assert b.image.dtype == torch.float32 and b.alpha.dtype == torch.float32
    torch.testing.assert_close(b.image.double(), a.image, rtol=0, atol=2e-5)
    torch.testing.assert_close(b.alpha.double(), a.alpha, rtol=0, atol=2e-5)


# ----------------------------------------------------------------------------------------------
# Gradients


def gradcheck_scene(seed, sh_degree=None, with_clamp=True):
    scene = random_scene(seed, n=5, width=8, height=6, sh_degree=sh_degree, extras=False)
    if with_clamp:
        # Gaussian 0 sits right of the frustum margin (u > (1.15 W - cx) / fx) but its footprint
        # reaches into the image: the J clamp is active and its bounds depend on fx and cx.
        width, (fx, _fy, cx, _cy) = scene["width"], scene["intrinsics"].tolist()
        p_cam = torch.tensor([(1.5 * width - cx) / fx * 2.0, 0.3, 2.0], dtype=F64)
        rot, trans = scene["viewmat"][:3, :3], scene["viewmat"][:3, 3]
        scene["means"][0] = rot.T @ (p_cam - trans)
        scene["scales"][0] = torch.tensor([0.9, 0.4, 0.7], dtype=F64)
        scene["opacities"][0] = 0.9
    return scene


def test_gradcheck_all_inputs_with_frustum_clamp():
    scene = gradcheck_scene(21)
    width, height = scene["width"], scene["height"]
    fx, _, cx, _ = scene["intrinsics"].tolist()
    proj = reference.project(*(scene[k] for k in ("means", "quats", "scales", "opacities", "colors", "viewmat",
                                                  "intrinsics")), width, height)
    u = (proj.means2d[0, 0].item() - cx) / fx
    assert u > (1.15 * width - cx) / fx and proj.valid[0]  # the clamp is active on a drawn Gaussian
    names = ("means", "quats", "scales", "opacities", "colors", "viewmat", "intrinsics")
    inputs = [scene[k].clone().requires_grad_(True) for k in names]
    bg = torch.tensor([0.3, 0.1, 0.7], dtype=F64, requires_grad=True)

    def f(*args):
        out = reference.render(*args[:7], width, height, args[7])
        return out.image, out.alpha

    assert torch.autograd.gradcheck(f, (*inputs, bg), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_intrinsics_clamp_path_matters():
    # The gradient to fx and cx must include the clamp bounds' dependence: compare with a finite
    # difference of the J-dependent conic of the clamped Gaussian.
    scene = gradcheck_scene(22)
    k = scene["intrinsics"].clone().requires_grad_(True)

    def conic0(intr):
        proj = reference.project(scene["means"], scene["quats"], scene["scales"], scene["opacities"],
                                 scene["colors"], scene["viewmat"], intr, scene["width"], scene["height"])
        return proj.conics[0]

    fx, _, cx, _ = k.tolist()
    proj = reference.project(scene["means"], scene["quats"], scene["scales"], scene["opacities"],
                             scene["colors"], scene["viewmat"], k, scene["width"], scene["height"])
    assert proj.valid[0] and (proj.means2d[0, 0].item() - cx) / fx > (1.15 * scene["width"] - cx) / fx
    (grad,) = torch.autograd.grad(conic0(k).sum(), k)
    assert grad[2].abs() > 1e-6  # cx moves the clamp bound, hence J, hence the conic
    assert torch.autograd.gradcheck(conic0, (k,), eps=1e-6, atol=1e-8, rtol=1e-5)


def test_gradcheck_sh3_covars_and_viewmat():
    scene = gradcheck_scene(23, sh_degree=3, with_clamp=False)
    rq = reference.quat_to_rotmat(scene["quats"]) * scene["scales"][:, None, :]
    cov = rq @ rq.transpose(1, 2)
    covars = torch.stack([cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2]], 1)
    # SH coefficients fixed (their own gradient is checked on the projected colours below): the image
    # still depends on viewmat through the view direction as well as through the projection.
    inputs = [t.clone().requires_grad_(True) for t in (scene["means"], covars, scene["viewmat"], scene["intrinsics"])]

    def f(means, cov6, viewmat, intr):
        out = reference.render(means, None, None, scene["opacities"], scene["colors"], viewmat, intr,
                               scene["width"], scene["height"], covars=cov6)
        return out.image

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_sh3_colour_has_gradient_to_viewmat():
    scene = random_scene(4, n=6, sh_degree=3, extras=False)
    viewmat = scene["viewmat"].clone().requires_grad_(True)
    proj = reference.project(scene["means"], scene["quats"], scene["scales"], scene["opacities"], scene["colors"],
                             viewmat, scene["intrinsics"], scene["width"], scene["height"])
    (grad,) = torch.autograd.grad(proj.colors.sum(), viewmat)
    assert grad[:3, :3].abs().max() > 1e-3 and grad[:3, 3].abs().max() > 1e-3  # rotation and translation
    assert torch.all(grad[3] == 0)
    # Degree 0 has no view dependence: the same colours carry no gradient to the pose.
    proj0 = reference.project(scene["means"], scene["quats"], scene["scales"], scene["opacities"],
                              scene["colors"], viewmat, scene["intrinsics"], scene["width"], scene["height"],
                              sh_degree=0)
    assert not proj0.colors.requires_grad
    # And it matches finite differences (camera centre and view direction), also to the coefficients.
    def colours(vm, means, sh):
        return reference.project(means, scene["quats"], scene["scales"], scene["opacities"], sh, vm,
                                 scene["intrinsics"], scene["width"], scene["height"]).colors

    inputs = (viewmat, scene["means"].clone().requires_grad_(True), scene["colors"].clone().requires_grad_(True))
    assert torch.autograd.gradcheck(colours, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


def test_means2d_grad_is_the_2d_mean_gradient():
    scene = random_scene(8, sh_degree=None)
    means = scene["means"].clone().requires_grad_(True)
    out = reference.render(means, scene["quats"], scene["scales"], scene["opacities"], scene["colors"],
                           scene["viewmat"], scene["intrinsics"], scene["width"], scene["height"])
    weights = torch.linspace(0, 1, out.image.numel(), dtype=F64).reshape(out.image.shape)
    (out.image * weights).sum().backward()
    assert out.means2d.grad is not None and out.means2d.grad.shape == (12, 2)
    # The same gradient from compositing a leaf copy of the projected 2D quantities.
    proj = reference.project(means.detach(), scene["quats"], scene["scales"], scene["opacities"], scene["colors"],
                             scene["viewmat"], scene["intrinsics"], scene["width"], scene["height"])
    m2 = proj.means2d.clone().requires_grad_(True)
    image, _ = reference.composite(m2, proj.conics, proj.opacities, proj.colors, proj.depths, scene["width"],
                                   scene["height"], extents=proj.extents, valid=proj.valid)
    (grad,) = torch.autograd.grad((image * weights).sum(), m2)
    torch.testing.assert_close(out.means2d.grad, grad, rtol=1e-10, atol=1e-14)
    visible = out.radii > 0
    assert torch.all(out.means2d.grad[~visible] == 0) and out.means2d.grad[visible].abs().sum() > 0


# ----------------------------------------------------------------------------------------------
# Validation


def test_validation_errors():
    s = random_scene(0, n=4)
    base = dict(means=s["means"], quats=s["quats"], scales=s["scales"], opacities=s["opacities"],
                colors=s["colors"], viewmat=s["viewmat"], intrinsics=s["intrinsics"], width=13, height=9)

    def call(**over):
        kw = {**base, **over}
        extra = {k: kw.pop(k) for k in ("covars", "sh_degree", "near", "background") if k in kw}
        return reference.render(**kw, **extra)

    cases = [
        (dict(means=s["means"][:, :2]), "means must have shape"),
        (dict(quats=s["quats"][:3]), "quats must have shape"),
        (dict(opacities=s["opacities"].float()), "dtype"),
        (dict(viewmat=s["viewmat"][:3]), "viewmat must have shape"),
        (dict(intrinsics=s["intrinsics"][:3]), "intrinsics must have shape"),
        (dict(colors=torch.zeros(4, 5, 3, dtype=F64)), "K = "),
        (dict(colors=torch.zeros(4, 4, 3, dtype=F64), sh_degree=2), "sh_degree"),
        (dict(sh_degree=1), "sh_degree"),
        (dict(covars=torch.zeros(4, 6, dtype=F64)), "either covars"),
        (dict(quats=None), "quats and scales are required"),
        (dict(width=0), "width"),
        (dict(height=2.5), "height"),
        (dict(near=0.0), "near"),
        (dict(background=torch.zeros(4, dtype=F64)), "background"),
        (dict(means=s["means"].long()), "float32 or float64"),
        (dict(intrinsics=[1.0, 1.0, 0.5, 0.5]), "intrinsics must be a torch.Tensor"),
    ]
    for over, message in cases:
        with pytest.raises(ValueError, match=message):
            call(**over)
