"""Levenberg-Marquardt on a few parameters whose residual comes from a renderer.

The joint Adam steps move a camera along its weak directions (e.g. orbiting the object: a turn
and a sideways shift that almost cancel in the image) only slowly. With the splats held, one
image's pose is a small least-squares problem: its 6 columns of the Jacobian come from one
forward-mode pass of the renderer (:func:`posesplat.render_jvp`) or cost 12 renders by central
differences, and a damped Gauss-Newton step then moves along every direction at once, the weak
ones included.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import torch

__all__ = ["robust_scale", "huber_weights", "huber_cost", "levenberg_marquardt", "block_levenberg_marquardt"]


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


def _huber_sum(r: torch.Tensor, threshold: float) -> float:
    return huber_cost(r, threshold) * r.numel()


def block_levenberg_marquardt(group_of: Sequence[int], x0: torch.Tensor, y0: torch.Tensor,
                              residual: Callable[[int, torch.Tensor, torch.Tensor], Optional[torch.Tensor]],
                              jacobian: Callable[[int, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
                              *, y_active: Optional[torch.Tensor] = None, iterations: int = 3,
                              damping: float = 1e-3, max_tries: int = 6, huber_k: float = 2.0,
                              ) -> tuple[torch.Tensor, torch.Tensor, float, float]:
    """Levenberg-Marquardt on blocks that share group parameters: block i has its own x_i [P]
    and its group's y_g [Q] (g = group_of[i]); its residuals depend on those two alone (an image's
    pose and its camera's intrinsics). Each step eliminates the x's (Schur complement), solves for
    the y's, then back-substitutes; it is kept only where it lowers the mean Huber loss of all the
    residuals.

    Args:
        group_of: [n] group index of each block.
        x0: [n,P] float64 block parameters; y0: [G,Q] float64 group parameters.
        residual: (i, x_i, y_g) -> residuals [M_i], or None where not acceptable (deterministic).
        jacobian: (i, x_i, y_g) -> (d r_i / d x_i [M_i,P], d r_i / d y_g [M_i,Q]), exact.
        y_active: [G,Q] bool, the group parameters that move (None: all).
        iterations, damping, max_tries, huber_k: as :func:`levenberg_marquardt` (one Huber
            threshold per block, from its residuals at the start).
    Returns:
        (x [n,P], y [G,Q], loss at the start, loss at the end): mean Huber losses over all
        residuals; the start's values (the same tensors' values) when no step lowered it.
    """
    x = x0.detach().to(torch.float64).clone()
    y = y0.detach().to(torch.float64).clone()
    n, P = x.shape
    G, Q = y.shape
    active = torch.ones(G, Q, dtype=torch.bool) if y_active is None else y_active.to(torch.bool)

    def evaluate(xs: torch.Tensor, ys: torch.Tensor):
        rs = []
        for i in range(n):
            r = residual(i, xs[i], ys[group_of[i]])
            if r is None or not bool(torch.isfinite(r).all()):
                return None
            rs.append(r.detach().to(torch.float64).reshape(-1))
        return rs

    rs = evaluate(x, y)
    if rs is None:
        return x, y, float("nan"), float("nan")
    thresholds = [huber_k * robust_scale(r) for r in rs]
    count = sum(r.numel() for r in rs)

    def total(rs_) -> float:
        return sum(_huber_sum(r, c) for r, c in zip(rs_, thresholds)) / count

    cost0 = cost = total(rs)
    lam = damping
    for _ in range(iterations):
        Hxx, Hxy, gx = [], [], []
        Hyy = torch.zeros(G, Q, Q, dtype=torch.float64)
        gy = torch.zeros(G, Q, dtype=torch.float64)
        for i in range(n):
            Jx, Jy = (J.to(torch.float64) for J in jacobian(i, x[i], y[group_of[i]]))
            w = huber_weights(rs[i], thresholds[i])
            wJx, wJy = w[:, None] * Jx, w[:, None] * Jy
            Hxx.append(Jx.T @ wJx)
            Hxy.append(wJx.T @ Jy)
            gx.append(wJx.T @ rs[i])
            Hyy[group_of[i]] += Jy.T @ wJy
            gy[group_of[i]] += wJy.T @ rs[i]
        if not all(bool(torch.isfinite(h).all()) for h in Hxx + Hxy) or not bool(torch.isfinite(Hyy).all()):
            break
        moved = False
        for _ in range(max_tries):
            S, b, inv = Hyy.clone(), gy.clone(), []
            for g in range(G):
                S[g] += lam * torch.diag(torch.diag(Hyy[g]).clamp_min(1e-12))
            for i in range(n):
                A = Hxx[i] + lam * torch.diag(torch.diag(Hxx[i]).clamp_min(1e-12))
                Ai = torch.linalg.inv(A)
                inv.append(Ai)
                S[group_of[i]] -= Hxy[i].T @ Ai @ Hxy[i]
                b[group_of[i]] -= Hxy[i].T @ (Ai @ gx[i])
            dy = torch.zeros(G, Q, dtype=torch.float64)
            for g in range(G):
                a = active[g]
                if bool(a.any()):
                    dy[g, a] = -torch.linalg.solve(S[g][a][:, a], b[g][a])
            dx = torch.stack([-(inv[i] @ (gx[i] + Hxy[i] @ dy[group_of[i]])) for i in range(n)])
            rn = evaluate(x + dx, y + dy)
            if rn is not None:
                cn = total(rn)
                if cn < cost:  # NaN compares False: a non-finite render is a rejected step
                    x, y, rs, cost, lam, moved = x + dx, y + dy, rn, cn, lam * 0.3, True
                    break
            lam *= 10
        if not moved:
            break
    return x, y, cost0, cost
