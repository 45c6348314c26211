"""Keypoint adjustment: each track's keypoints moved to where the photos themselves agree.

SfM's SIFT keypoints are each found alone in its photo; the same surface point lands a few tenths
of a pixel apart from one photo to the next (scale-space localisation, a view's perspective, JPEG).
A bundle adjustment on those tracks inherits that noise. Here every track's keypoints are aligned
photometrically to one reference keypoint of the track, the idea of pixSfM's keypoint adjustment
(Lindenberger et al. 2021) with the photos' intensities in place of learned features:

- the reference is the observation whose view direction is nearest the track's mean view
  direction, so the others differ from it least;
- a patch around the reference keypoint is mapped into each other photo by the local affine map of
  the plane through the 3D point facing the reference camera (from the model's cameras and point);
- each other keypoint's position, with a gain and bias of the intensities, is the Gauss-Newton
  minimum of the patch's squared difference on lightly blurred grey photos;
- a keypoint keeps its SfM position where the patch has too little texture, the alignment moved it
  further than ``max_shift_px``, or the aligned patches correlate worse than ``min_ncc``.

The photos are sampled in float32 (grid_sample), the rest is float64; everything is elementwise or
reduced along fixed small axes: the same bytes whatever the thread count.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import cv2
import numpy as np
import pycolmap
import torch
import torch.nn.functional as F

from .io import image_pose, pinhole_intrinsics

__all__ = ["KeypointOptions", "point_normals", "refine_keypoints"]


@dataclass(frozen=True)
class KeypointOptions:
    """``patch_radius`` (px): the patch is (2r+1)^2 samples of the reference photo; ``blur_sigma``
    (px) of the Gaussian the grey photos are smoothed with; ``iterations`` of Gauss-Newton;
    ``max_shift_px``: a keypoint moved further is left where SfM put it; ``min_ncc``: so is one whose
    aligned patch correlates less with the reference's; ``min_texture``: so is a track whose
    reference patch's structure tensor has a smaller eigenvalue (mean squared gradient, intensity
    units of [0, 1] per pixel, squared); ``plane``: the surface the reference patch lies on when it
    is mapped into the other photos, ``"facing"`` the reference camera or ``"points"``, through the
    model's nearest points (:func:`point_normals`)."""

    patch_radius: int = 5
    blur_sigma: float = 1.0
    iterations: int = 10
    max_shift_px: float = 2.0
    min_ncc: float = 0.8
    min_texture: float = 1e-4
    affine: bool = False
    plane: Literal["facing", "points"] = "facing"

    def __post_init__(self):
        if self.plane not in ("facing", "points"):
            raise ValueError(f"KeypointOptions.plane: facing or points, got {self.plane!r}")


def _grey(img: np.ndarray, sigma: float) -> np.ndarray:
    """[H,W] float64 in [0,1], blurred: the photo as the alignment sees it."""
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
    scale = 65535.0 if img.dtype == np.uint16 else (255.0 if img.dtype == np.uint8 else 1.0)
    g = img.astype(np.float64) / scale
    return cv2.GaussianBlur(g, (0, 0), sigma) if sigma > 0 else g


def _sample(img: torch.Tensor, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear samples of img [1,C,H,W] (float32) at pixel positions xy [M,S,2] (COLMAP: pixel
    centres at +0.5), [M,S,C] float64, and whether each position lies inside, [M,S]. torch's
    grid_sample: 10x faster than gathering the four neighbours by index; its float32 coordinates
    place a sample to 1e-4 px in a 1,000 px photo, each output computed alone (any thread count)."""
    _, C, H, W = img.shape
    x, y = xy[..., 0] - 0.5, xy[..., 1] - 0.5  # to array indices
    inside = (x >= 0) & (y >= 0) & (x <= W - 1) & (y <= H - 1)
    grid = torch.stack([x * (2.0 / max(W - 1, 1)) - 1.0, y * (2.0 / max(H - 1, 1)) - 1.0], -1).float()
    out = F.grid_sample(img, grid[None], mode="bilinear", padding_mode="border", align_corners=True)
    return out[0].permute(1, 2, 0).double(), inside


def _gradients(g: np.ndarray) -> torch.Tensor:
    """[1,3,H,W] float32: the grey photo and its x, y derivatives (central differences, per pixel)."""
    gx = np.zeros_like(g)
    gy = np.zeros_like(g)
    gx[:, 1:-1] = 0.5 * (g[:, 2:] - g[:, :-2])
    gy[1:-1, :] = 0.5 * (g[2:, :] - g[:-2, :])
    return torch.from_numpy(np.ascontiguousarray(np.stack([g, gx, gy], 0), dtype=np.float32))[None]


@dataclass
class _Track:
    """The observations of the tracks, flattened: obs k is keypoint ``idx[k]`` of image ``img[k]``
    (index into the sorted image ids) at ``xy[k]``, of track ``track[k]``; ``ref[t]`` the index of
    track t's reference observation."""

    img: np.ndarray
    idx: np.ndarray
    xy: np.ndarray
    track: np.ndarray
    ref: np.ndarray
    xyz: np.ndarray


def _tracks(rec: pycolmap.Reconstruction, image_ids: list[int], centres: np.ndarray) -> _Track:
    pos = {iid: k for k, iid in enumerate(image_ids)}
    # each image's keypoints once: pycolmap copies an image's whole list at every points2D access
    kps = [np.array([q.xy for q in rec.image(iid).points2D], dtype=np.float64).reshape(-1, 2) for iid in image_ids]
    img, idx, xy, track, ref, xyz = [], [], [], [], [], []
    for t, (pid, p) in enumerate(sorted(rec.points3D.items())):
        elems = sorted((pos[int(e.image_id)], int(e.point2D_idx)) for e in p.track.elements if int(e.image_id) in pos)
        if len(elems) < 2:
            elems = []
        X = np.asarray(p.xyz, dtype=np.float64)
        first = len(img)
        dirs = []
        for k, i2d in elems:
            img.append(k)
            idx.append(i2d)
            xy.append(kps[k][i2d])
            track.append(len(ref))
            d = centres[k] - X
            dirs.append(d / max(np.linalg.norm(d), 1e-12))
        if elems:
            dirs = np.array(dirs)
            mean = dirs.mean(0)
            ref.append(first + int(np.argmax(dirs @ mean)))
            xyz.append(X)
    return _Track(np.array(img, dtype=np.int64), np.array(idx, dtype=np.int64), np.array(xy).reshape(-1, 2),
                  np.array(track, dtype=np.int64), np.array(ref, dtype=np.int64), np.array(xyz).reshape(-1, 3))


def point_normals(xyz: np.ndarray, k: int = 16) -> np.ndarray:
    """[P,3] unit normals of the surface through each point: the least-variance axis of its ``k``
    nearest points (sign arbitrary)."""
    from scipy.spatial import cKDTree

    k = min(k, len(xyz))
    _, nn = cKDTree(xyz).query(xyz, k=k)
    nb = xyz[nn] - xyz[nn].mean(1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("pki,pkj->pij", nb, nb))
    return vecs[:, :, 0]


def _local_affines(tr: _Track, V: np.ndarray, K: np.ndarray, normals: np.ndarray | None = None,
                   min_cos: float = 0.3) -> np.ndarray:
    """[M,2,2]: d(pixel in the observation's photo) / d(pixel in its reference's photo) on the plane
    through the 3D point facing the reference camera, or normal to ``normals`` [P,3] (per track)
    where the reference sees that plane with |cos| >= ``min_cos`` (pinhole; the distortion's local
    stretch is left out). V [N,4,4] world-to-camera, K [N,4] (fx, fy, cx, cy) per image."""
    r = tr.ref[tr.track]  # each observation's reference observation
    X = tr.xyz[tr.track]
    Rr, tr_ = V[tr.img[r], :3, :3], V[tr.img[r], :3, 3]
    depth_r = np.einsum("mj,mj->m", Rr[:, 2], X) + tr_[:, 2]
    Kr = K[tr.img[r]]
    # world offset of one reference pixel along u and v, on the fronto-parallel plane at the point
    dX = np.stack([Rr[:, 0] * (depth_r / Kr[:, 0])[:, None], Rr[:, 1] * (depth_r / Kr[:, 1])[:, None]], axis=2)  # [M,3,2]
    if normals is not None:  # on the plane of the point's normal instead: Y = c + s d, n.(Y - X) = 0
        n = normals[tr.track]
        c_r = -np.einsum("mji,mj->mi", Rr, tr_)
        ray = X - c_r
        ray = ray / np.linalg.norm(ray, axis=1, keepdims=True)
        nd = np.einsum("mi,mi->m", n, ray)
        use = np.abs(nd) >= min_cos  # a plane seen edge-on from the reference keeps the fronto-parallel map
        P = np.eye(3)[None] - ray[:, :, None] * n[:, None, :] / np.where(use, nd, 1.0)[:, None, None]
        dXn = np.einsum("mij,mjk->mik", P, dX)
        dX = np.where(use[:, None, None], dXn, dX)
    R, t = V[tr.img, :3, :3], V[tr.img, :3, 3]
    Xc = np.einsum("mij,mj->mi", R, X) + t
    z = Xc[:, 2]
    Ko = K[tr.img]
    J = np.zeros((len(X), 2, 3))
    J[:, 0, 0] = Ko[:, 0] / z
    J[:, 0, 2] = -Ko[:, 0] * Xc[:, 0] / z**2
    J[:, 1, 1] = Ko[:, 1] / z
    J[:, 1, 2] = -Ko[:, 1] * Xc[:, 1] / z**2
    return np.einsum("mij,mjk,mkl->mil", J, R, dX)


def refine_keypoints(rec: pycolmap.Reconstruction, read_image: Callable[[str], np.ndarray],
                     options: KeypointOptions = KeypointOptions(),
                     keep_unaligned: bool = True) -> tuple[pycolmap.Reconstruction, dict]:
    """A copy of ``rec`` with every track's keypoints aligned photometrically to its reference
    keypoint (see the module's docstring), and a report: how many moved, how far (px), why the
    others did not. ``read_image(name)`` returns the photo of image ``name`` at its camera's full
    resolution (OpenCV BGR or grey, any of uint8, uint16, float). The 3D points and cameras are
    copied as they are; the keypoints moved are those of tracks of two images or more.
    ``keep_unaligned=False``: the observations neither aligned nor their track's reference leave
    their tracks (a track left with one is deleted), for keypoints that are only projections."""
    image_ids = sorted(int(i) for i in rec.reg_image_ids())
    V = np.stack([image_pose(rec, iid) for iid in image_ids])
    K = np.array([pinhole_intrinsics(rec.camera(rec.image(iid).camera_id)) for iid in image_ids], dtype=np.float64)
    centres = -np.einsum("nji,nj->ni", V[:, :3, :3], V[:, :3, 3])
    tr = _tracks(rec, image_ids, centres)
    out = pycolmap.Reconstruction(rec)
    M = len(tr.img)
    report = {"observations": M, "tracks": len(tr.ref), "options": dict(options.__dict__)}
    if M == 0:
        return out, dict(report, moved=0)
    r = options.patch_radius
    g = torch.arange(-r, r + 1, dtype=torch.float64)
    uv = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)  # [S,2] (du, dv)
    w = torch.exp(-(uv**2).sum(1) / (2.0 * (0.5 * r + 0.5) ** 2))  # centre-weighted window
    S = len(uv)
    A = torch.from_numpy(_local_affines(tr, V, K, point_normals(tr.xyz) if options.plane == "points" else None))
    xy0 = torch.from_numpy(tr.xy)
    is_ref = np.zeros(M, dtype=bool)
    is_ref[tr.ref] = True

    # templates: the reference photo's patch of each track, and its texture
    templ = torch.zeros(len(tr.ref), S, dtype=torch.float64)
    texture = torch.zeros(len(tr.ref), dtype=torch.float64)
    templ_ok = torch.zeros(len(tr.ref), dtype=torch.bool)
    grey = {}

    def photo(k: int):
        if k not in grey:
            grey.clear()  # one photo at a time: memory bounded by the largest photo
            grey[k] = _gradients(_grey(read_image(rec.image(image_ids[k]).name), options.blur_sigma))
        return grey[k]

    ref_img = tr.img[tr.ref]
    for k in np.unique(ref_img):
        ts = torch.from_numpy(np.nonzero(ref_img == k)[0])
        pts = xy0[torch.from_numpy(tr.ref)[ts]][:, None, :] + uv[None]
        smp, inside = _sample(photo(int(k)), pts)
        val, gx, gy = smp.unbind(-1)
        st = torch.stack([(w * gx * gx).sum(1), (w * gx * gy).sum(1), (w * gy * gy).sum(1)], 1) / w.sum()
        lam_min = 0.5 * (st[:, 0] + st[:, 2]) - torch.sqrt(0.25 * (st[:, 0] - st[:, 2]) ** 2 + st[:, 1] ** 2)
        templ[ts], texture[ts] = val, lam_min
        templ_ok[ts] = inside.all(1) & (lam_min >= options.min_texture)

    new_xy = xy0.clone()
    moved = torch.zeros(M, dtype=torch.bool)
    why = {"reference": int(is_ref.sum()), "flat_patch": 0, "off_photo": 0, "shift": 0, "ncc": 0, "singular": 0}
    for k in range(len(image_ids)):
        sel = np.nonzero((tr.img == k) & ~is_ref)[0]
        if len(sel) == 0:
            continue
        sel_t = torch.from_numpy(sel)
        tk = torch.from_numpy(tr.track[sel])
        ok = templ_ok[tk]
        why["flat_patch"] += int((~ok).sum())
        sel_t, tk = sel_t[ok], tk[ok]
        if len(sel_t) == 0:
            continue
        I = photo(k)
        T = templ[tk]
        Am = A[sel_t].clone()  # [m,2,2], free too where options.affine
        t = torch.zeros(len(sel_t), 2, dtype=torch.float64)
        gain = torch.ones(len(sel_t), dtype=torch.float64)
        bias = torch.zeros(len(sel_t), dtype=torch.float64)
        good = torch.ones(len(sel_t), dtype=torch.bool)
        n = 8 if options.affine else 4
        for _ in range(options.iterations):
            pts = xy0[sel_t][:, None, :] + t[:, None, :] + torch.einsum("mij,sj->msi", Am, uv)
            smp, inside = _sample(I, pts)
            val, gx, gy = smp.unbind(-1)
            res = gain[:, None] * val + bias[:, None] - T
            cols = [gain[:, None] * gx, gain[:, None] * gy, val, torch.ones_like(val)]
            if options.affine:
                cols += [gain[:, None] * gx * uv[:, 0], gain[:, None] * gx * uv[:, 1],
                         gain[:, None] * gy * uv[:, 0], gain[:, None] * gy * uv[:, 1]]
            J = torch.stack(cols, -1)  # [m,S,n]
            H = torch.einsum("ms,msi,msj->mij", w.expand(len(val), S), J, J)
            b = torch.einsum("ms,msi,ms->mi", w.expand(len(val), S), J, res)
            H = H + 1e-9 * torch.eye(n, dtype=torch.float64)
            sol, info = torch.linalg.solve_ex(H, -b)
            good &= inside.all(1) & (info == 0)
            sol = torch.where(good[:, None], sol, torch.zeros_like(sol))
            t, gain, bias = t + sol[:, :2], gain + sol[:, 2], bias + sol[:, 3]
            if options.affine:
                Am = Am + sol[:, 4:].reshape(-1, 2, 2)
        pts = xy0[sel_t][:, None, :] + t[:, None, :] + torch.einsum("mij,sj->msi", Am, uv)
        val, inside = _sample(I, pts)
        val = val[..., 0]
        good &= inside.all(1)
        why["off_photo"] += int((~inside.all(1)).sum())
        why["singular"] += int((inside.all(1) & ~good).sum())
        a = val - (w * val).sum(1, keepdim=True) / w.sum()
        c = T - (w * T).sum(1, keepdim=True) / w.sum()
        ncc = (w * a * c).sum(1) / torch.sqrt((w * a * a).sum(1) * (w * c * c).sum(1)).clamp_min(1e-30)
        shift = t.norm(dim=1)
        far = good & ~(shift <= options.max_shift_px)
        poor = good & ~far & (ncc < options.min_ncc)
        why["shift"] += int(far.sum())
        why["ncc"] += int(poor.sum())
        keep = good & ~far & ~poor
        new_xy[sel_t[keep]] = xy0[sel_t[keep]] + t[keep]
        moved[sel_t[keep]] = True
    shifts = (new_xy - xy0).norm(dim=1)[moved]
    moved_np, new_np = moved.numpy(), new_xy.numpy()
    for k, iid in enumerate(image_ids):
        sel = np.nonzero(moved_np & (tr.img == k))[0]
        if len(sel):
            pts = out.image(iid).points2D  # a view: its points change in place
            for m in sel:
                pts[int(tr.idx[m])].xy = new_np[m]
    if not keep_unaligned:
        for m in np.nonzero(~moved_np & ~is_ref)[0]:
            if out.image(image_ids[tr.img[m]]).points2D[int(tr.idx[m])].has_point3D():
                out.delete_observation(image_ids[tr.img[m]], int(tr.idx[m]))
        report["points_left"] = len(out.points3D)
    report.update(moved=int(moved.sum()), kept=why,
                  shift_px={"median": float(shifts.median()) if len(shifts) else 0.0,
                            "p90": float(shifts.quantile(0.9)) if len(shifts) else 0.0})
    return out, report
