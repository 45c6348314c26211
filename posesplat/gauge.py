"""The similarity that maps one set of cameras onto another (the gauge of a joint refinement).

With three or more images whose centres do not all coincide it is :func:`posesplat.geometry.umeyama`
on the camera centres, exactly. Two images (or centres that all coincide) do not fix a similarity
by their centres alone: the rotation about the line through them is free. There the points of each
camera's axes are added, a baseline (the largest distance between two centres, or 1 where they
coincide) along each of the camera's x, y and z: the rotation follows the cameras' orientations
and the scale the baseline.
"""

from __future__ import annotations

import numpy as np
import torch

from .geometry import Sim3, camera_centres, umeyama

__all__ = ["camera_similarity"]


def _axis_points(V: np.ndarray, length: float) -> np.ndarray:
    """[4N,3]: each camera's centre and the points ``length`` along its x, y and z axes."""
    R, t = V[:, :3, :3], V[:, :3, 3]
    c = -np.einsum("nji,nj->ni", R, t)
    return np.concatenate([c, *(c + length * R[:, k, :] for k in range(3))])


def _baseline(c: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(c[:, None] - c[None], axis=-1))) if len(c) > 1 else 0.0


def camera_similarity(V_src: torch.Tensor, V_tgt: torch.Tensor) -> Sim3:
    """The similarity ``x' = s R x + t`` of the world that best maps the cameras ``V_src`` [N,4,4]
    (world-to-camera) onto ``V_tgt`` [N,4,4] (see the module docstring)."""
    c_src, c_tgt = camera_centres(V_src).numpy(), camera_centres(V_tgt).numpy()
    if len(c_src) >= 3:
        try:
            return umeyama(c_src, c_tgt)
        except ValueError:  # the centres all coincide: the cameras' axes decide
            pass
    d_src, d_tgt = _baseline(c_src), _baseline(c_tgt)
    if not (d_src > 1e-12 and d_tgt > 1e-12):
        d_src = d_tgt = 1.0
    V_s = V_src.detach().to(torch.float64).numpy()
    V_t = V_tgt.detach().to(torch.float64).numpy()
    return umeyama(_axis_points(V_s, d_src), _axis_points(V_t, d_tgt))
