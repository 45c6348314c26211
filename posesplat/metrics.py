"""Scoring: Sim(3)-aligned pose errors, intrinsics errors, PSNR (perturbations: perturb.py;
bundle adjustment and reprojection errors: ba.py).

Definitions (used by the report and the benchmarks):

- Scene size: the MEDIAN distance of the reference camera centres to their centroid
  (:func:`scene_scale`); ``posesplat.perturb.perturb`` uses the same quantity of the model it perturbs.
- Alignment: a similarity ``x_ref = s R x_pred + t`` fitted to the camera centres of the images
  both models share (matched by name), least squares (Umeyama; pycolmap's ``estimate_sim3d``).
- Rotation error: the angle of ``R_ref (R_pred R^T)^T`` in degrees (the predicted world-to-camera
  rotation carried into the reference frame).
- Translation error: ``|s R c_pred + t - c_ref| / scene size`` (camera centres, dimensionless).
- Focal error: ``100 * max(|fx/fx_ref - 1|, |fy/fy_ref - 1|)`` percent.
- Principal-point error: ``|(cx, cy) - (cx_ref, cy_ref)|`` in pixels of the reference camera's
  image (a predicted camera of another size is first scaled to the reference size).
- Common rotation: the mean over images of each image's residual rotation in its own camera frame
  (rotation vector of ``R_pred R^T R_ref^T``, degrees). A turn that every camera shares in its own
  frame trades with a principal-point offset (a tilt by ``a`` moves the image by ``fy tan a``,
  as moving ``cy`` does), which feature tracks and photos barely tell apart; so ``pose_errors``
  also gives the rotation error with that common turn removed, and ``as_pp_px``: the offset of the
  predicted principal point from the reference's that the turn makes up for.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np
import pycolmap
import torch

from .cameras import rotation_angle_deg
from .geometry import Sim3, umeyama
from .io import (
    pinhole_intrinsics,
)

__all__ = [
    "align_sim3",
    "scene_scale",
    "camera_centers",
    "pose_errors",
    "psnr",
]


def align_sim3(pred_centers, ref_centers) -> Sim3:
    """Similarity that maps ``pred_centers`` [M,3] onto ``ref_centers`` [M,3] (least squares).

    Uses pycolmap's ``estimate_sim3d`` (Umeyama) and falls back to :func:`umeyama` if pycolmap
    finds none; the two agree (tests/test_metrics.py).
    """
    src = np.ascontiguousarray(pred_centers, dtype=np.float64)
    tgt = np.ascontiguousarray(ref_centers, dtype=np.float64)
    if src.shape != tgt.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError("align_sim3 needs two [M,3] arrays of matching camera centres, M >= 3")
    sim = pycolmap.estimate_sim3d(src, tgt)
    if sim is None:
        return umeyama(src, tgt)
    return Sim3(float(sim.scale), np.array(sim.rotation.matrix(), dtype=np.float64), np.array(sim.translation, dtype=np.float64).reshape(3))


def scene_scale(centers) -> float:
    """Median distance of camera centres [M,3] to their centroid."""
    c = np.asarray(centers, dtype=np.float64)
    return float(np.median(np.linalg.norm(c - c.mean(0), axis=1)))


def camera_centers(rec: pycolmap.Reconstruction, image_ids=None) -> np.ndarray:
    ids = sorted(rec.reg_image_ids()) if image_ids is None else list(image_ids)
    return np.array([rec.image(i).projection_center() for i in ids], dtype=np.float64).reshape(-1, 3)


# an alignment whose rms residual exceeds this share of the scene size is reported as poor: good
# models leave ~0.001-0.02, a model folded or broken in two 0.3 and more
POOR_ALIGNMENT = 0.1


def _stats(values, thresholds: Mapping[str, float] | None = None) -> dict:
    v = np.asarray(values, dtype=np.float64)
    out = {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max())}
    for name, th in (thresholds or {}).items():
        out[name] = float((v < th).mean())
    return out


def pose_errors(pred: pycolmap.Reconstruction, ref: pycolmap.Reconstruction) -> dict:
    """Errors of ``pred``'s cameras against ``ref``'s after a Sim(3) alignment (module docstring).

    Images are matched by name (registered images only; at least 3 needed). Returns a
    JSON-serialisable dict: ``num_images``, ``scene_size``, ``sim3``, ``unmatched`` (names in one
    model only), ``per_image`` (name -> rotation_deg, translation_rel, focal_pct, pp_px,
    pp_offset_px), and aggregates ``rotation_deg`` (mean, median, max, frac_below_0.1deg,
    frac_below_1deg), ``translation_rel``, ``focal_pct``, ``pp_px`` (mean, median, max) and
    ``pp_offset_px`` (the per-axis median of pred's cx, cy minus ref's, full-resolution pixels),
    and ``alignment``: the rms and largest distance (x scene size) between the aligned and the
    reference centres, ``poor`` where the rms exceeds :data:`POOR_ALIGNMENT`.
    """
    pred_by_name = {pred.image(i).name: i for i in pred.reg_image_ids()}
    ref_by_name = {ref.image(i).name: i for i in ref.reg_image_ids()}
    names = sorted(set(pred_by_name) & set(ref_by_name))
    if len(names) < 3:
        raise ValueError(f"pose_errors: only {len(names)} images in common (by name); need at least 3")
    pid = [pred_by_name[n] for n in names]
    rid = [ref_by_name[n] for n in names]
    cp, cr = camera_centers(pred, pid), camera_centers(ref, rid)
    sim = align_sim3(cp, cr)
    size = scene_scale(cr)
    aligned = sim.apply(cp)
    per_image = {}
    rot, trans, foc, pp, offsets, vecs, Ks = [], [], [], [], [], [], []
    for k, name in enumerate(names):
        Rp = pred.image(pid[k]).cam_from_world().rotation.matrix()
        Rr = ref.image(rid[k]).cam_from_world().rotation.matrix()
        r_err = float(rotation_angle_deg(Rr @ (Rp @ sim.rotation.T).T))
        vecs.append(rotvec(Rp @ sim.rotation.T @ Rr.T))
        t_err = float(np.linalg.norm(aligned[k] - cr[k]) / size)
        cam_p, cam_r = pred.image(pid[k]).camera, ref.image(rid[k]).camera
        Kp = np.array(pinhole_intrinsics(cam_p))
        Kr = np.array(pinhole_intrinsics(cam_r))
        Ks.append(Kr)
        if (cam_p.width, cam_p.height) != (cam_r.width, cam_r.height):
            sx, sy = cam_r.width / cam_p.width, cam_r.height / cam_p.height
            Kp = Kp * np.array([sx, sy, sx, sy])
        f_err = float(100 * max(abs(Kp[0] / Kr[0] - 1), abs(Kp[1] / Kr[1] - 1)))
        offset = [float(Kp[2] - Kr[2]), float(Kp[3] - Kr[3])]
        p_err = float(math.hypot(*offset))
        per_image[name] = {"rotation_deg": r_err, "translation_rel": t_err, "focal_pct": f_err, "pp_px": p_err,
                           "pp_offset_px": offset}
        offsets.append(offset)
        rot.append(r_err)
        trans.append(t_err)
        foc.append(f_err)
        pp.append(p_err)
    resid = np.linalg.norm(aligned - cr, axis=1) / size
    return {
        "num_images": len(names),
        "scene_size": size,
        "sim3": sim.todict(),
        # how well one similarity maps the centres: large where a model is folded or broken, and
        # then every error below measures the alignment, not the cameras
        "alignment": {"residual_rel": float(np.sqrt(np.mean(resid ** 2))), "residual_max_rel": float(resid.max()),
                      "poor": bool(np.sqrt(np.mean(resid ** 2)) > POOR_ALIGNMENT)},
        "unmatched": sorted(set(pred_by_name) ^ set(ref_by_name)),
        "rotation_deg": _stats(rot, {"frac_below_0.1deg": 0.1, "frac_below_1deg": 1.0}),
        "translation_rel": _stats(trans),
        "focal_pct": _stats(foc),
        "pp_px": _stats(pp),
        "pp_offset_px": [float(v) for v in np.median(np.array(offsets), axis=0)],
        "common_rotation": _common_rotation(np.array(vecs), np.array(Ks)),
        "per_image": per_image,
    }


def rotvec(R: np.ndarray) -> np.ndarray:
    """[3] rotation vector (radians) of a rotation matrix, via pycolmap's quaternion."""
    x, y, z, w = np.asarray(pycolmap.Rotation3d(np.ascontiguousarray(R, dtype=np.float64)).quat, dtype=np.float64)
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    v = np.array([x, y, z])
    n = float(np.linalg.norm(v))
    return v * (2 * math.atan2(n, w) / n) if n > 1e-15 else 2 * v


def _common_rotation(vecs: np.ndarray, Ks: np.ndarray) -> dict:
    """The turn all cameras share in their own frames (module docstring), from per-image residual
    rotation vectors [M,3] (radians, camera frame) and reference intrinsics [M,4], and the
    rotation errors without it (pixels: at the images' median focal length)."""
    mean = vecs.mean(0)
    rest = np.degrees(np.linalg.norm(vecs - mean, axis=1))
    fx, fy = (float(v) for v in np.median(Ks[:, :2], axis=0))
    # a turn b about the camera's y axis moves the image by fx tan b in x, a turn a about x by
    # -fy tan a in y: they make up for a principal point moved the other way
    pp_equiv = [-fx * math.tan(float(mean[1])), fy * math.tan(float(mean[0]))]
    return {"deg": [float(v) for v in np.degrees(mean)], "as_pp_px": pp_equiv,
            "rotation_deg_without_common": _stats(rest)}


def psnr(a, b, max_val: float = 1.0, mask=None) -> float:
    """PSNR in dB of two images (torch or numpy, same shape). ``mask`` (broadcastable to the
    images, e.g. [H,W,1]) weights the pixels. Returns inf for identical images."""
    a = torch.as_tensor(a, dtype=torch.float64)
    b = torch.as_tensor(b, dtype=torch.float64)
    if a.shape != b.shape:
        raise ValueError(f"psnr: shapes differ {tuple(a.shape)} vs {tuple(b.shape)}")
    d2 = (a - b) ** 2
    if mask is None:
        mse = float(d2.mean())
    else:
        m = torch.as_tensor(mask, dtype=torch.float64).expand_as(d2)
        mse = float((d2 * m).sum() / m.sum().clamp_min(1e-12))
    if mse == 0:
        return float("inf")
    return 10.0 * math.log10(max_val**2 / mse)


def errors_markdown(err: dict) -> str:
    """A markdown table of :func:`pose_errors`' figures (what ``refine-cameras eval --md`` writes)."""
    r = err["rotation_deg"]
    rows = ["| metric | mean | median | max |", "| --- | --- | --- | --- |"]
    for k, unit in (("rotation_deg", "deg"), ("translation_rel", "x scene size"), ("focal_pct", "%"), ("pp_px", "px")):
        v = err[k]
        rows.append(f"| {k} ({unit}) | {v['mean']:.4g} | {v['median']:.4g} | {v['max']:.4g} |")
    c = err["common_rotation"]
    rows.append(f"| rotation without the common turn (deg) | {c['rotation_deg_without_common']['mean']:.4g} | "
                f"{c['rotation_deg_without_common']['median']:.4g} | {c['rotation_deg_without_common']['max']:.4g} |")
    dx, dy = err["pp_offset_px"]
    rows.append(f"| principal point offset, median (px) | | ({dx:.3g}, {dy:.3g}) | |")
    al = err["alignment"]
    rows.append(f"| alignment residual, rms (x scene size) | | {al['residual_rel']:.3g} | {al['residual_max_rel']:.3g} |")
    rows.append(f"\nimages: {err['num_images']}, under 0.1 deg: {100 * r['frac_below_0.1deg']:.0f}%, "
                f"under 1 deg: {100 * r['frac_below_1deg']:.0f}%; the turn all cameras share in their own "
                f"frames: {math.hypot(*c['deg'][:2]):.3g} deg of tilt/pan, which makes up for a principal point "
                f"({c['as_pp_px'][0]:.3g}, {c['as_pp_px'][1]:.3g}) px off the reference's")
    return "\n".join(rows)
