"""Bundle adjustment through pycolmap and the reprojection errors of a model's feature tracks.

``bundle_adjust`` (poses, points and the chosen intrinsics free), ``tracks_intrinsics`` (the
intrinsics the tracks imply and their covariance), ``with_cameras`` (a copy under other cameras) and
``reprojection_errors`` / ``retriangulated_reprojection_errors`` (how well cameras fit the tracks,
with the model's points or with points re-fitted to them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import pycolmap
import torch

from .io import (
    all_observations,
    image_pose,
    set_image_pose,
    set_pinhole_intrinsics,
)

__all__ = ["bundle_adjust", "tracks_intrinsics", "IntrinsicsFit", "with_cameras", "reprojection_errors",
           "retriangulated_reprojection_errors", "mean_reprojection_error"]


def reprojection_errors(rec: pycolmap.Reconstruction, viewmats: Mapping[int, object] | None = None,
                        intrinsics: Mapping[int, object] | None = None) -> dict:
    """Reprojection error of the model's own 3D points (tracks) under given cameras.

    ``viewmats`` (image id -> T_cw) and ``intrinsics`` (camera id -> full-resolution
    (fx, fy, cx, cy), written into the camera's own model, distortion kept) override the model's;
    by default the model's own cameras are used. Each observation is projected with the full camera
    model and compared with its stored keypoint. Returns ``{"mean", "median", "max",
    "mean_per_point", "num_observations", "num_behind"}`` in pixels: ``mean`` is over observations,
    ``mean_per_point`` averages each point's mean track error (COLMAP's
    ``compute_mean_reprojection_error`` definition). Observations behind the camera are counted in
    ``num_behind`` and left out.
    """
    viewmats = {int(k): v for k, v in (viewmats or {}).items()}
    if intrinsics:
        cams = {cid: _camera_copy(rec.camera(cid)) for cid in rec.cameras}
        for cid, K in intrinsics.items():
            set_pinhole_intrinsics(cams[int(cid)], *_pinhole4(K))
    else:
        cams = {cid: rec.camera(cid) for cid in rec.cameras}
    errs, pids, behind = [], [], 0
    for iid, (xyz, uv, pid) in all_observations(rec).items():
        if len(xyz) == 0:
            continue
        T = viewmats.get(iid)
        T = image_pose(rec, iid) if T is None else (T.detach().cpu().double().numpy() if isinstance(T, torch.Tensor) else np.asarray(T, dtype=np.float64))
        pc = xyz @ T[:3, :3].T + T[:3, 3]
        front = pc[:, 2] > 1e-12
        behind += int((~front).sum())
        proj = cams[rec.image(iid).camera_id].img_from_cam(np.ascontiguousarray(pc[front]), check_cheirality=False)
        errs.append(np.linalg.norm(proj - uv[front], axis=1))
        pids.append(pid[front])
    e = np.concatenate(errs) if errs else np.zeros(0)
    if len(e) == 0:
        nan = float("nan")
        return {"mean": nan, "median": nan, "max": nan, "mean_per_point": nan, "num_observations": 0,
                "num_behind": behind}
    _, inv, counts = np.unique(np.concatenate(pids), return_inverse=True, return_counts=True)
    per_point = np.bincount(inv, weights=e) / counts
    return {"mean": float(e.mean()), "median": float(np.median(e)), "max": float(e.max()),
            "mean_per_point": float(per_point.mean()), "num_observations": int(len(e)), "num_behind": behind}


def _pinhole4(K) -> np.ndarray:
    """(fx, fy, cx, cy) as 4 float64 numbers, from a tensor or a sequence."""
    K = K.detach().cpu().double().numpy() if isinstance(K, torch.Tensor) else np.asarray(K, dtype=np.float64)
    return K.reshape(4)


def _camera_copy(cam: pycolmap.Camera) -> pycolmap.Camera:
    new = pycolmap.Camera.create_from_model_name(cam.camera_id, cam.model_name, 1.0, cam.width, cam.height)
    new.params = np.array(cam.params, dtype=np.float64)
    return new


def with_cameras(rec: pycolmap.Reconstruction, viewmats: Mapping[int, object] | None = None,
                 intrinsics: Mapping[int, object] | None = None) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with some poses (image id -> T_cw) and pinhole intrinsics (camera id ->
    full-resolution (fx, fy, cx, cy), distortion kept) replaced."""

    work = pycolmap.Reconstruction(rec)
    for iid, T in (viewmats or {}).items():
        set_image_pose(work, int(iid), T)
    for cid, K in (intrinsics or {}).items():
        set_pinhole_intrinsics(work.camera(int(cid)), *_pinhole4(K))
    return work


def _adjuster(work: pycolmap.Reconstruction, *, poses: bool, focal: bool, principal_point: bool, distortion: bool,
              constant_images=(), constant_cameras=(), cauchy_px: float = 0.0) -> pycolmap.CeresBundleAdjuster:
    """pycolmap's Ceres bundle adjuster of ``work`` in place, as :func:`bundle_adjust` describes."""
    config = pycolmap.BundleAdjustmentConfig()
    for iid in work.reg_image_ids():
        config.add_image(iid)
    for cid in work.cameras if not (focal or principal_point or distortion) else constant_cameras:
        config.set_constant_cam_intrinsics(cid)
    held = set(work.frames) if not poses else {work.image(iid).frame_id for iid in constant_images}
    for fid in sorted(held):
        config.set_constant_rig_from_world_pose(fid)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length, options.refine_principal_point = focal, principal_point
    options.refine_extra_params, options.refine_rig_from_world = distortion, poses
    options.print_summary = False
    options.ceres.solver_options.num_threads = 1
    options.ceres.solver_options.max_num_iterations = 200
    if cauchy_px > 0:
        options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        options.ceres.loss_function_scale = cauchy_px
    return pycolmap.create_default_ceres_bundle_adjuster(options, config, work)


def bundle_adjust(rec: pycolmap.Reconstruction, *, poses: bool, focal: bool = False, principal_point: bool = False,
                  distortion: bool = False, constant_images=(), constant_cameras=(),
                  cauchy_px: float = 0.0) -> pycolmap.Reconstruction:
    """pycolmap's bundle adjustment of a copy of ``rec`` on its feature tracks: the 3D points always
    move, the poses and intrinsics as asked (the rest held), never those of ``constant_images``
    (image ids) and ``constant_cameras`` (camera ids). Squared residuals, or Cauchy's robust loss of
    scale ``cauchy_px`` (px) where > 0. One solver thread: the same result on every machine."""
    work = pycolmap.Reconstruction(rec)
    _adjuster(work, poses=poses, focal=focal, principal_point=principal_point, distortion=distortion,
              constant_images=constant_images, constant_cameras=constant_cameras, cauchy_px=cauchy_px).solve()
    return work


@dataclass
class IntrinsicsFit:
    """Where a camera's feature tracks put its intrinsics, and how tightly (statistically)."""
    names: list[str]  # the fitted parameters, in pycolmap's order: e.g. ["fx", "fy", "cx", "cy"]
    values: np.ndarray  # (P,) the bundle-adjusted values (pixels)
    covariance: np.ndarray  # (P, P) their covariance (pixels^2), residual variance from the fit


def tracks_intrinsics(rec: pycolmap.Reconstruction, *, distortion: bool = False,
                      constant_cameras=()) -> tuple[pycolmap.Reconstruction, dict[int, IntrinsicsFit]]:
    """A bundle adjustment of a copy of ``rec`` with poses, points, focal lengths and principal
    points free (and the distortion if asked), and per camera id the covariance of its fitted
    intrinsics (pycolmap's BA covariance, scaled by the residual variance sum(r^2) / (n - p)).
    The intrinsics of ``constant_cameras`` (ids) are held and get no entry.

    The covariance is statistical only: it assumes the camera model is right and the keypoint
    errors independent, so it says how much the tracks could tell, not how wrong the model is.
    Raises RuntimeError where pycolmap cannot estimate it (a gauge left free)."""
    work = pycolmap.Reconstruction(rec)
    adjuster = _adjuster(work, poses=True, focal=True, principal_point=True, distortion=distortion,
                         constant_cameras=constant_cameras)
    summary = adjuster.solve().ceres_summary
    variance = 2.0 * summary.final_cost / max(summary.num_residuals - summary.num_effective_parameters, 1)
    cov = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), work, adjuster)
    if cov is None:
        raise RuntimeError("pycolmap could not estimate the bundle adjustment's covariance")
    fits = {}
    held = {int(c) for c in constant_cameras}
    for cid, cam in work.cameras.items():
        if int(cid) in held:
            continue
        free = sorted(list(cam.focal_length_idxs()) + list(cam.principal_point_idxs())
                      + (list(cam.extra_params_idxs()) if distortion else []))
        names = [n.strip() for n in cam.params_info.split(",")]
        C = cov.get_other_params_cov(cam.params)
        if C is None or C.shape != (len(free), len(free)):
            raise RuntimeError(f"no covariance for camera {cid}'s intrinsics")
        fits[int(cid)] = IntrinsicsFit([names[i] for i in free], np.array(cam.params)[free], variance * C)
    return work, fits


def retriangulated_reprojection_errors(rec: pycolmap.Reconstruction, viewmats: Mapping[int, object] | None = None,
                                       intrinsics: Mapping[int, object] | None = None) -> dict:
    """:func:`reprojection_errors` after the 3D points are re-fitted to the given cameras.

    The cameras (overridden as in :func:`reprojection_errors`) are held fixed and only the points
    move (pycolmap's bundle adjuster), so the figure says how consistent the cameras are with the
    model's feature tracks whatever points they came with: the SfM's own cameras score their
    bundle-adjusted error, cameras off by a pose or focal error score more. ``rec`` is not modified.
    """
    return reprojection_errors(bundle_adjust(with_cameras(rec, viewmats, intrinsics), poses=False))


def mean_reprojection_error(rec: pycolmap.Reconstruction, viewmats=None, intrinsics=None) -> float:
    """Mean of :func:`reprojection_errors` (pixels)."""
    return reprojection_errors(rec, viewmats, intrinsics)["mean"]
