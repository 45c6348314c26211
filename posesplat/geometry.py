"""Rotations, quaternions and camera frames: the one home of the small geometry the pipeline shares.

Quaternions are (w, x, y, z); view matrices are world-to-camera T_cw [..., 4, 4] (OpenCV axes).
Similarities: :class:`Sim3` and :func:`umeyama` (numpy, float64; ``posesplat.metrics.align_sim3``
prefers pycolmap's estimator and falls back to it). The SE(3) exponential of the camera
parameters is :func:`posesplat.cameras.se3_exp` (beside the parameters it maps); the
renderer's own copies (posesplat.reference, csrc/) stay apart on purpose: the reference is the
tests' independent oracle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["quat_to_rotmat", "rotmat_to_quat", "quat_mul", "camera_centres", "apply_sim3", "Sim3", "umeyama"]


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """[N,4] quaternions (w, x, y, z), any norm -> [N,3,3] rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """[3,3] rotation -> [4] unit quaternion (w, x, y, z) with w >= 0, for any angle (180 degrees
    included): Shepperd's method, from the largest of 1 + trace and 1 + 2 R_ii - trace."""
    t = R[0, 0] + R[1, 1] + R[2, 2]
    cands = torch.stack([1 + t, 1 + 2 * R[0, 0] - t, 1 + 2 * R[1, 1] - t, 1 + 2 * R[2, 2] - t])
    k = int(torch.argmax(cands))
    s = torch.sqrt(torch.clamp(cands[k], min=1e-12)) / 2  # the largest component's magnitude
    if k == 0:
        q = torch.stack([s, (R[2, 1] - R[1, 2]) / (4 * s), (R[0, 2] - R[2, 0]) / (4 * s), (R[1, 0] - R[0, 1]) / (4 * s)])
    elif k == 1:
        q = torch.stack([(R[2, 1] - R[1, 2]) / (4 * s), s, (R[0, 1] + R[1, 0]) / (4 * s), (R[0, 2] + R[2, 0]) / (4 * s)])
    elif k == 2:
        q = torch.stack([(R[0, 2] - R[2, 0]) / (4 * s), (R[0, 1] + R[1, 0]) / (4 * s), s, (R[1, 2] + R[2, 1]) / (4 * s)])
    else:
        q = torch.stack([(R[1, 0] - R[0, 1]) / (4 * s), (R[0, 2] + R[2, 0]) / (4 * s), (R[1, 2] + R[2, 1]) / (4 * s), s])
    return q if bool(q[0] >= 0) else -q


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a b of [..., 4] quaternions (the rotation b first, then a)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def camera_centres(V: torch.Tensor) -> torch.Tensor:
    """[N,4,4] world-to-camera matrices -> [N,3] camera centres in the world, -R^T t."""
    return -(V[:, :3, :3].transpose(1, 2) @ V[:, :3, 3:])[..., 0]


def apply_sim3(V: torch.Tensor, s: float, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """[N,4,4] world-to-camera matrices after the world moved by x' = s R x + t (camera units scale by s)."""
    out = V.clone()
    out[:, :3, :3] = V[:, :3, :3] @ R.T
    out[:, :3, 3] = -(out[:, :3, :3] @ t) + s * V[:, :3, 3]
    return out


@dataclass
class Sim3:
    """``x_tgt = scale * rotation @ x_src + translation``."""

    scale: float
    rotation: np.ndarray  # [3,3]
    translation: np.ndarray  # [3]

    def apply(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        return self.scale * p @ self.rotation.T + self.translation

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def todict(self) -> dict:
        return {"scale": float(self.scale), "rotation": self.rotation.tolist(), "translation": self.translation.tolist()}


def umeyama(src, tgt) -> Sim3:
    """Least-squares similarity tgt ~ s R src + t (Umeyama 1991), numpy."""
    src = np.asarray(src, dtype=np.float64)
    tgt = np.asarray(tgt, dtype=np.float64)
    if src.shape != tgt.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError("umeyama needs two [M,3] arrays, M >= 3")
    mu_s, mu_t = src.mean(0), tgt.mean(0)
    xs, xt = src - mu_s, tgt - mu_t
    var_s = (xs**2).sum() / len(src)
    if var_s <= 0:
        raise ValueError("umeyama: the source points all coincide")
    cov = xt.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s)
    t = mu_t - s * R @ mu_s
    return Sim3(s, R, t)
