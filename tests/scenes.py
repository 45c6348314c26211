"""Random splat scenes for the renderer tests (shared by several test files)."""

from __future__ import annotations

import math

import torch


def look_at(eye, target, up=(0.0, -1.0, 0.0), dtype=torch.float64) -> torch.Tensor:
    """World-to-camera [4,4] (OpenCV axes) of a camera at eye looking at target."""
    eye = torch.as_tensor(eye, dtype=torch.float64)
    z = torch.as_tensor(target, dtype=torch.float64) - eye
    z = z / z.norm()
    x = torch.linalg.cross(torch.as_tensor(up, dtype=torch.float64), z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T.to(dtype)


def random_scene(seed: int, n: int, width: int = 37, height: int = 23, *, sh_degree: int | None = None,
                 dtype=torch.float32, kinds: bool = True, opacity=(0.05, 0.95)) -> dict:
    """A scene in front of a camera with fx != fy and an off-centre principal point.

    With ``kinds`` a share of the Gaussians are special: behind the camera, across the near plane,
    off-screen, huge, needle-thin and near-zero opacity.
    """
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)
    fx, fy = 0.9 * width * (1 + 0.3 * u(1).item()), 0.8 * width * (1 + 0.3 * u(1).item())
    cx, cy = width * (0.2 + 0.6 * u(1).item()), height * (0.2 + 0.6 * u(1).item())
    z = 2.0 + 3.0 * u(n)
    px = (u(n) * 1.4 - 0.2) * width
    py = (u(n) * 1.4 - 0.2) * height
    cam_pts = torch.stack([(px - cx) / fx * z, (py - cy) / fy * z, z], -1)
    scales = 0.02 + 0.25 * u(n, 3)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    opac = opacity[0] + (opacity[1] - opacity[0]) * u(n)
    if kinds and n >= 8:
        k = torch.arange(n) % 8
        cam_pts[k == 1, 2] = -cam_pts[k == 1, 2]                   # behind the camera
        cam_pts[k == 2, 2] = 0.05 * u(int((k == 2).sum()))         # across the near plane
        cam_pts[k == 3, 0] += 3.0 * z[k == 3]                      # off-screen
        scales[k == 4] *= 8.0                                      # huge
        scales[k == 5, 1:] = 1e-3                                  # needle-thin
        opac[k == 6] = 1e-3 + 0.01 * u(int((k == 6).sum()))        # near-zero opacity
    view = look_at((0.3, -0.2, -0.5), (0.0, 0.0, 3.0), dtype=torch.float64)
    R, t = view[:3, :3], view[:3, 3]
    means = (cam_pts - t) @ R  # world points whose camera coordinates are cam_pts
    if sh_degree is None:
        colors = u(n, 3)
    else:
        colors = 0.3 * torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=torch.float64)
        colors[:, 0] += 1.0
    return dict(means=means.to(dtype), quats=quats.to(dtype), scales=scales.to(dtype),
                opacities=opac.to(dtype), colors=colors.to(dtype), viewmat=view.to(dtype),
                intrinsics=torch.tensor([fx, fy, cx, cy], dtype=dtype), width=width, height=height)


def args_of(scene: dict, background=None) -> tuple:
    s = scene
    return (s["means"], s["quats"], s["scales"], s["opacities"], s["colors"], s["viewmat"],
            s["intrinsics"], s["width"], s["height"], background)


GRAD_KEYS = ("means", "quats", "scales", "opacities", "colors", "viewmat", "intrinsics")


def with_grad(scene: dict, dtype=None) -> dict:
    out = dict(scene)
    for k in GRAD_KEYS:
        t = scene[k].detach().clone()
        if dtype is not None:
            t = t.to(dtype)
        out[k] = t.requires_grad_(True)
    return out


def quat_from_axis_angle(axis, angle_rad: float) -> torch.Tensor:
    axis = torch.as_tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    return torch.cat([torch.tensor([math.cos(angle_rad / 2)]), math.sin(angle_rad / 2) * axis])
