"""The embedded demo scene: a synthetic still life made here, free to redistribute.

``make_demo(folder)`` renders a procedural splat scene (a checkered floor, a striped sphere and a
painted cube) into 16 photos with the posesplat renderer and writes them beside two COLMAP models:
``sparse/0`` is what a slightly-off SfM would give (principal point held at the image centre,
focal 2% long, poses off by ~0.5 degrees and 1% of the scene radius, points with noisy tracks),
``reference/0`` the true cameras. Deterministic for a seed. ``num_images`` and ``size`` make larger
versions of the same scene (the same ring, more views; the intrinsics scaled with the size), for
measuring how a run's cost grows with the image count (``benchmarks/scale.py``).
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import torch

from .render import render

WIDTH, HEIGHT = 240, 180
TRUE_K = (212.0, 212.0, 126.5, 85.0)  # the principal point is off-centre: SfM will miss it
NUM_IMAGES = 16


def _look_at(eye, target) -> np.ndarray:
    """World-to-camera 4x4 (OpenCV axes) for a camera at eye looking at target, world up = -y."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def _quat_towards(normals: np.ndarray) -> np.ndarray:
    """(w,x,y,z) quaternions rotating the local y axis onto each normal (flat splats)."""
    y = np.array([0.0, 1.0, 0.0])
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    axis = np.cross(y, n)
    s = np.linalg.norm(axis, axis=1)
    c = n @ y
    half = np.arctan2(s, c) / 2
    axis = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], np.array([1.0, 0, 0]))
    return np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * axis], 1)


def demo_splats(seed: int = 0) -> dict:
    """The ground-truth splats as float32 numpy arrays (means, quats, scales, opacities, colors)."""
    rng = np.random.default_rng(seed)
    parts = []
    # floor: y = 0, checkers of 0.5 with a hue ramp
    g = np.arange(-2.4, 2.4, 0.045)
    X, Z = np.meshgrid(g, g)
    p = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1) + rng.normal(0, 0.006, (X.size, 3)) * [1, 0, 1]
    check = (np.floor(p[:, 0] / 0.5) + np.floor(p[:, 2] / 0.5)) % 2
    col = np.stack([0.25 + 0.5 * check, 0.3 + 0.2 * np.sin(p[:, 0]), 0.35 + 0.4 * (1 - check) * (p[:, 2] + 2.4) / 4.8], 1)
    parts.append((p, np.tile([0, -1.0, 0], (len(p), 1)), 0.03, col))
    # sphere: centre (0, -0.7, 0), radius 0.7, latitude stripes and longitude waves
    n = 5000
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = math.pi * (1 + 5 ** 0.5) * k
    d = np.stack([np.cos(theta) * np.sin(phi), np.cos(phi), np.sin(theta) * np.sin(phi)], 1)
    p = np.array([0, -0.7, 0]) + 0.7 * d
    stripes = 0.5 + 0.5 * np.sign(np.sin(9 * phi))
    col = np.stack([0.9 * stripes + 0.1, 0.4 + 0.3 * np.sin(3 * theta), 0.9 * (1 - stripes) + 0.1], 1)
    parts.append((p, d, 0.028, col))
    # cube: centre (1.2, -0.4, 0.9), side 0.8, each face its own colour with diagonal stripes
    s = np.arange(-0.4, 0.4, 0.03) + 0.015
    U, V = np.meshgrid(s, s)
    U, V = U.ravel(), V.ravel()
    base = np.array([[0.9, 0.6, 0.1], [0.2, 0.7, 0.3], [0.8, 0.2, 0.6], [0.2, 0.4, 0.9], [0.9, 0.9, 0.3], [0.5, 0.3, 0.2]])
    for f, (axis, sign) in enumerate([(0, 1), (0, -1), (1, -1), (2, 1), (2, -1), (1, 1)]):
        q = np.zeros((U.size, 3))
        others = [a for a in range(3) if a != axis]
        q[:, axis] = 0.4 * sign
        q[:, others[0]], q[:, others[1]] = U, V
        normal = np.zeros((U.size, 3))
        normal[:, axis] = sign
        stripe = (np.floor((U + V) / 0.1) % 2)[:, None]
        parts.append((q + [1.2, -0.4, 0.9], normal, 0.02, base[f] * (0.55 + 0.45 * stripe)))
    means = np.concatenate([p for p, *_ in parts])
    normals = np.concatenate([nrm for _, nrm, *_ in parts])
    scales = np.concatenate([np.tile([s, 0.15 * s, s], (len(p), 1)) for p, _, s, _ in parts])
    colors = np.clip(np.concatenate([c for *_, c in parts]), 0, 1)
    N = len(means)
    return dict(means=means.astype(np.float32), quats=_quat_towards(normals).astype(np.float32),
                scales=scales.astype(np.float32), opacities=np.full(N, 0.92, np.float32),
                colors=colors.astype(np.float32))


def demo_cameras(num_images: int = NUM_IMAGES) -> list[np.ndarray]:
    """The true world-to-camera poses: a ring around the still life at two heights, with some
    roll. (A single ring at one height would leave fy nearly unobservable: a vertical stretch of
    the scene would mimic it.)"""
    poses = []
    for i in range(num_images):
        a = 2 * math.pi * i / num_images
        high = i % 2 == 1
        eye = (4.0 * math.cos(a) + 0.4, -2.9 if high else -0.9, 4.0 * math.sin(a) + 0.3)
        T = _look_at(eye, (0.4, -0.45, 0.35))
        roll = math.radians(12.0 * (1 if i % 4 < 2 else -1))
        Rz = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]])
        T[:3, :] = Rz @ T[:3, :]
        poses.append(T)
    return poses


def _render(splats: dict, T: np.ndarray, K, size=(WIDTH, HEIGHT)) -> tuple[np.ndarray, np.ndarray]:
    t = {k: torch.from_numpy(v) for k, v in splats.items()}
    args = (t["means"], t["quats"], t["scales"], t["opacities"], t["colors"],
            torch.from_numpy(T.astype(np.float32)), torch.tensor(K, dtype=torch.float32), *size)
    bg = torch.tensor([0.55, 0.62, 0.7])
    img = render(*args, background=bg).image
    # depth map for the visibility of track points: the alpha-weighted camera depth
    z = (t["means"] @ torch.from_numpy(T[:3, :3].T.astype(np.float32)) + torch.from_numpy(T[:3, 3].astype(np.float32)))[:, 2:]
    out = render(t["means"], t["quats"], t["scales"], t["opacities"], z.expand(-1, 3).contiguous(),
                 *args[5:])
    depth = (out.image[..., 0] / out.alpha.clamp_min(1e-6)).numpy()
    return img.numpy(), depth


def _rigid(T: np.ndarray) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3])


def _perturb_pose(T: np.ndarray, rng: np.random.Generator, rot_deg: float, trans: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = math.radians(rot_deg) * rng.normal()
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    dR = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    R = T[:3, :3]
    c = -R.T @ T[:3, 3] + rng.normal(0, trans, 3)
    out = np.eye(4)
    out[:3, :3] = dR @ R
    out[:3, 3] = -out[:3, :3] @ c
    return out


def _model(poses, K, points, observations, size=(WIDTH, HEIGHT)) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="PINHOLE", width=size[0], height=size[1], params=list(K), camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    for i, T in enumerate(poses):
        kps = np.array([uv for _, uv in observations[i]], dtype=np.float64).reshape(-1, 2)
        im = pycolmap.Image(name=_name(i, len(poses)), keypoints=kps, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(im, _rigid(T))
    elements = [[] for _ in points]  # one pass, in image then keypoint order: linear in the observations
    for i, obs in enumerate(observations):
        for k, (pi, _) in enumerate(obs):
            elements[pi].append((i + 1, k))
    for pid_index, (xyz, rgb) in enumerate(points):
        track = pycolmap.Track()
        for image_id, k in elements[pid_index]:
            track.add_element(image_id, k)
        if track.length() >= 2:
            rec.add_point3D(xyz, track, (np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    return rec


def _bounded_tracks(observations: list, num_points: int, length: int, rng: np.random.Generator) -> list:
    """Each point's observations cut to ``length`` consecutive ones of the views that see it."""
    views = [[] for _ in range(num_points)]
    for i, obs in enumerate(observations):
        for k, _ in obs:
            views[k].append(i)
    keep = set()
    for k, vs in enumerate(views):
        start = int(rng.integers(0, len(vs) - length + 1)) if len(vs) > length else 0
        keep.update((k, i) for i in vs[start:start + length])
    return [[(k, uv) for k, uv in obs if (k, i) in keep] for i, obs in enumerate(observations)]


def _name(i: int, n: int) -> str:
    return f"view_{i:0{max(2, len(str(n - 1)))}d}.png"


def make_demo(folder: str | os.PathLike, seed: int = 0, num_images: int = NUM_IMAGES,
              size: tuple[int, int] = (WIDTH, HEIGHT), num_points: int = 2500,
              track_length: int | None = None) -> Path:
    """Write the demo scene into ``folder`` (images/, sparse/0, reference/0) and return it.

    ``num_images`` views on the ring, photos of ``size`` (width, height) pixels, the intrinsics
    ``TRUE_K`` scaled by ``width / WIDTH``; ``num_points`` track points (splat centres). Each point
    is observed in every view that sees it, or, with ``track_length`` L, in L consecutive ones of
    them (from a random start): SfM's tracks do not span a whole capture, and a ring of many
    views would otherwise give tracks as long as a third of it. The defaults are the embedded demo."""
    folder = Path(folder)
    rng = np.random.default_rng(seed + 1)
    splats = demo_splats(seed)
    poses = demo_cameras(num_images)
    W, H = size
    s = W / WIDTH
    true_k = TRUE_K if size == (WIDTH, HEIGHT) else tuple(float(v) * s for v in TRUE_K)
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    # track points: a subset of the splat centres, seen where they are not hidden
    pick = rng.choice(len(splats["means"]), num_points, replace=False)
    pts = splats["means"][pick].astype(np.float64)
    observations = [[] for _ in poses]
    fx, fy, cx, cy = true_k
    for i, T in enumerate(poses):
        img, depth = _render(splats, T, true_k, size)
        cv2.imwrite(str(tmp / "images" / _name(i, num_images)),
                    cv2.cvtColor((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR))
        pc = pts @ T[:3, :3].T + T[:3, 3]
        u, v = fx * pc[:, 0] / pc[:, 2] + cx, fy * pc[:, 1] / pc[:, 2] + cy
        for k in np.flatnonzero((pc[:, 2] > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)):
            if pc[k, 2] <= depth[int(v[k]), int(u[k])] + 0.05:
                observations[i].append((int(k), (u[k] + rng.normal(0, 0.3), v[k] + rng.normal(0, 0.3))))
    if track_length is not None:
        observations = _bounded_tracks(observations, len(pts), track_length, rng)
    points = [(pts[k] + rng.normal(0, 0.005, 3), splats["colors"][pick[k]]) for k in range(len(pts))]
    radius = float(np.median([np.linalg.norm(-T[:3, :3].T @ T[:3, 3]) for T in poses]))
    noisy = [_perturb_pose(T, rng, 0.5, 0.01 * radius) for T in poses]
    sfm_K = (fx * 1.02, fy * 1.02, W / 2, H / 2)
    for name, P, K in (("sparse", noisy, sfm_K), ("reference", poses, true_k)):
        out = tmp / name / "0"
        out.mkdir(parents=True)
        _model(P, K, points, observations, size).write_binary(str(out))
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder
