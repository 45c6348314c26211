"""Synthetic perturbations of a COLMAP model's cameras (benchmarks, experiments, ``refine-cameras perturb``)."""

from __future__ import annotations

import math

import numpy as np
import pycolmap

from .io import (
    image_pose,
    pinhole_intrinsics,
    set_image_pose,
    set_pinhole_intrinsics,
)
from .metrics import camera_centers, scene_scale

__all__ = ["perturb"]


def _random_rotation(rng: np.random.Generator, sigma_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = math.radians(rng.normal(0.0, sigma_deg)) if sigma_deg > 0 else 0.0
    return pycolmap.Rotation3d(axis * angle).matrix()


def perturb(reconstruction: pycolmap.Reconstruction, rot_deg: float = 0.0, trans: float = 0.0,
            focal: float = 0.0, pp: float = 0.0, seed: int = 0) -> pycolmap.Reconstruction:
    """A perturbed copy of a reconstruction (the input is untouched), deterministic for ``seed``.

    Per image (in image id order): the world-to-camera rotation is multiplied on the left by a
    rotation of random axis and angle ~ N(0, rot_deg) degrees, about the camera centre; the centre
    moves by N(0, (trans * r)^2) per axis, r = :func:`scene_scale` of the model's camera centres.
    Per camera (in camera id order): fx, fy are multiplied by (1 + focal) (a fixed factor, e.g.
    0.03 for +3%), and (cx, cy) moves by ``pp`` pixels in a random direction. Points3D are kept.
    """
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction(reconstruction)
    ids = sorted(rec.reg_image_ids())
    r = scene_scale(camera_centers(rec, ids)) if ids else 0.0
    for iid in ids:
        T = image_pose(rec, iid)
        R, c = T[:3, :3], rec.image(iid).projection_center()
        Rn = _random_rotation(rng, rot_deg) @ R
        cn = c + rng.normal(0.0, trans * r, size=3) if trans > 0 else c
        Tn = np.eye(4)
        Tn[:3, :3] = Rn
        Tn[:3, 3] = -Rn @ cn
        set_image_pose(rec, iid, Tn)
    for cid in sorted(rec.cameras):
        cam = rec.camera(cid)
        fx, fy, cx, cy = pinhole_intrinsics(cam)
        phi = rng.uniform(0.0, 2 * math.pi)
        set_pinhole_intrinsics(cam, fx * (1 + focal), fy * (1 + focal), cx + pp * math.cos(phi), cy + pp * math.sin(phi))
    return rec
