"""Levenberg-Marquardt on a few parameters whose residual comes from a renderer.

The joint Adam steps move a camera along its weak directions (e.g. orbiting the object: a turn
and a sideways shift that almost cancel in the image) only slowly. With the splats held, one
image's pose is a small least-squares problem: its 6 columns of the Jacobian come from one
forward-mode pass of the renderer (:func:`posesplat.render_jvp`) or cost 12 renders by central
differences, and a damped Gauss-Newton step then moves along every direction at once, the weak
ones included.
"""

from __future__ import annotations

from typing import Callable, Optional

import torch

__all__ = ["robust_scale", "huber_weights", "huber_cost", "levenberg_marquardt"]


def robust_scale(r: torch.Tensor) -> float:
    """Robust sigma of residuals [M]: 1.4826 x their median absolute value."""
    return 1.4826 * float(r.abs().median()) + 1e-12


def huber_weights(r: torch.Tensor, threshold: float) -> torch.Tensor:
    """[M] IRLS weights of the Huber loss at ``threshold``: 1 inside, threshold/|r| outside."""
    return torch.clamp(threshold / r.abs().clamp_min(1e-30), max=1.0)


def huber_cost(r: torch.Tensor, threshold: float) -> float:
    """Mean Huber loss of residuals [M]: r^2/2 inside the threshold, threshold (|r| - threshold/2) outside."""
    a = r.abs()
    return float(torch.where(a <= threshold, 0.5 * r * r, threshold * (a - 0.5 * threshold)).mean())


def levenberg_marquardt(residual: Callable[[torch.Tensor], Optional[torch.Tensor]], x0: torch.Tensor, *,
                        iterations: int = 3, fd_step: float = 0.5, damping: float = 1e-3,
                        max_tries: int = 6, huber_k: float = 2.0,
                        jacobian: Optional[Callable[[torch.Tensor], torch.Tensor]] = None,
                        ) -> tuple[torch.Tensor, float, float]:
    """Minimise the mean Huber loss of ``residual(x)`` from ``x0`` (iteratively reweighted
    Gauss-Newton steps, a step kept only where it lowers that loss).

    Args:
        residual: x [P] float64 -> residuals [M] (any float dtype), or None where x is not
            acceptable (e.g. a camera thrown behind the scene); it must be deterministic.
        x0: [P] float64 start; the parameters should be scaled so that ``fd_step`` is a small,
            similar change for each (posesplat's conditioned camera units: ~0.5 px).
        huber_k: the Huber threshold in robust sigmas of the residuals at ``x0`` (then held, so
            that every iteration lowers one and the same loss).
        iterations: Jacobian evaluations (each costs 2P + 1..max_tries residuals, or one
            ``jacobian`` call + 1..max_tries residuals).
        fd_step: central-difference step in the units of x (unused with ``jacobian``).
        jacobian: x [P] -> [M, P] d residual / d x at x, exactly; None: central differences.
        damping: initial lambda of the diagonal (Marquardt) damping; x0.3 after an accepted step,
            x10 after a rejected one.
    Returns:
        (x [P], loss at x0, loss at x): the mean Huber loss; x is x0 (the same values) when no
        step lowered it, and both losses are NaN when x0 itself is not acceptable.
    """
    x = x0.detach().to(torch.float64).clone()
    r = residual(x)
    if r is None or not bool(torch.isfinite(r).all()):
        return x, float("nan"), float("nan")
    r = r.detach().to(torch.float64).reshape(-1)
    c = huber_k * robust_scale(r)
    cost0 = cost = huber_cost(r, c)
    lam = damping
    for _ in range(iterations):
        if jacobian is not None:
            J = jacobian(x).to(torch.float64)
        else:
            cols = []
            for k in range(x.numel()):
                e = torch.zeros_like(x)
                e[k] = fd_step
                rp, rm = residual(x + e), residual(x - e)
                if rp is None or rm is None:
                    return x, cost0, cost
                cols.append((rp.to(torch.float64).reshape(-1) - rm.to(torch.float64).reshape(-1)) / (2 * fd_step))
            J = torch.stack(cols, 1)  # [M, P]
        if not bool(torch.isfinite(J).all()):
            break
        w = huber_weights(r, c)
        H = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        moved = False
        for _ in range(max_tries):
            A = H + lam * torch.diag(torch.diag(H).clamp_min(1e-12))
            dx = -torch.linalg.solve(A, g)
            rn = residual(x + dx)
            if rn is not None:
                rn = rn.detach().to(torch.float64).reshape(-1)
                cn = huber_cost(rn, c)
                if cn < cost:  # NaN compares False: a non-finite render is a rejected step
                    x, r, cost, lam, moved = x + dx, rn, cn, lam * 0.3, True
                    break
            lam *= 10
        if not moved:
            break
    return x, cost0, cost
