"""Recover a perturbed camera (pose and fx, fy, cx, cy) by photometric optimisation alone."""

from __future__ import annotations

import math

import torch

import posesplat

from scenes import look_at


def _twist(xi: torch.Tensor) -> torch.Tensor:
    """4x4 se(3) matrix of xi = (rho, theta)."""
    rho, th = xi[:3], xi[3:]
    z = xi.new_zeros(())
    W = torch.stack([torch.stack([z, -th[2], th[1]]), torch.stack([th[2], z, -th[0]]),
                     torch.stack([-th[1], th[0], z])])
    top = torch.cat([W, rho[:, None]], 1)
    return torch.cat([top, xi.new_zeros(1, 4)], 0)


def _rot_deg(R: torch.Tensor) -> float:
    c = (torch.trace(R) - 1) / 2
    return math.degrees(math.acos(float(c.clamp(-1, 1))))


def test_recovers_pose_and_intrinsics():
    dtype = torch.float64
    g = torch.Generator().manual_seed(0)
    n, w, h = 1500, 96, 72
    # a textured slab of splats 3 units in front of the camera
    means = torch.stack([torch.rand(n, generator=g) * 4 - 2, torch.rand(n, generator=g) * 3 - 1.5,
                         3 + 0.8 * torch.rand(n, generator=g)], -1).to(dtype)
    scales = (0.03 + 0.05 * torch.rand(n, 3, generator=g)).to(dtype)
    quats = torch.randn(n, 4, generator=g).to(dtype)
    opac = (0.5 + 0.4 * torch.rand(n, generator=g)).to(dtype)
    colors = torch.rand(n, 3, generator=g).to(dtype)
    T_true = look_at((0.1, 0.05, -0.2), (0.0, 0.0, 3.3), dtype=dtype)
    K_true = torch.tensor([80.0, 78.0, 49.0, 35.0], dtype=dtype)
    target = posesplat.render(means, quats, scales, opac, colors, T_true, K_true, w, h).image

    # perturbation: 0.5 degrees, 1% of the depth, focal 2%, principal point 3 px
    axis = torch.tensor([0.3, -0.8, 0.5], dtype=dtype)
    axis = axis / axis.norm()
    d_xi = torch.cat([torch.tensor([0.6, -0.5, 0.62], dtype=dtype) / math.sqrt(1.0) * 0.03 / 0.99,
                      axis * math.radians(0.5)])
    T0 = torch.linalg.matrix_exp(_twist(d_xi)) @ T_true
    K0 = K_true * torch.tensor([1.02, 0.98, 1.0, 1.0], dtype=dtype) + torch.tensor([0, 0, 3.0, -3.0], dtype=dtype)

    xi = torch.zeros(6, dtype=dtype, requires_grad=True)
    dk = torch.zeros(4, dtype=dtype, requires_grad=True)  # log-focal deltas, pp offsets / size
    size = torch.tensor([w, h], dtype=dtype)

    def camera():
        T = torch.linalg.matrix_exp(_twist(xi)) @ T0
        K = torch.cat([K0[:2] * torch.exp(dk[:2]), K0[2:] + dk[2:] * size])
        return T, K

    opt = torch.optim.LBFGS([xi, dk], lr=1, max_iter=200, tolerance_grad=1e-12,
                            tolerance_change=1e-14, history_size=20, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        T, K = camera()
        img = posesplat.render(means, quats, scales, opac, colors, T.contiguous(), K.contiguous(), w, h).image
        loss = ((img - target) ** 2).mean()
        loss.backward()
        return loss

    for _ in range(3):
        opt.step(closure)
    with torch.no_grad():
        T, K = camera()
        rot_err = _rot_deg(T[:3, :3] @ T_true[:3, :3].T)
        focal_err = float(((K[:2] - K_true[:2]).abs() / K_true[:2]).max()) * 100
        pp_err = float((K[2:] - K_true[2:]).abs().max())
        c, c_true = -T[:3, :3].T @ T[:3, 3], -T_true[:3, :3].T @ T_true[:3, 3]
        trans_err = float((c - c_true).norm())
        rot0 = _rot_deg(T0[:3, :3] @ T_true[:3, :3].T)
    print(f"rotation {rot0:.3f} -> {rot_err:.2e} deg, focal -> {focal_err:.2e} %, pp -> {pp_err:.2e} px, centre -> {trans_err:.2e}")
    assert rot0 > 0.45  # the perturbation was real
    assert rot_err < 0.01, rot_err
    assert focal_err < 0.05, focal_err
    assert pp_err < 0.05, pp_err
    assert trans_err < 0.003, trans_err
