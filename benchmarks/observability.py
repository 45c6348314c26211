#!/usr/bin/env python3
"""What a COLMAP reference can certify about intrinsics and poses; prints JSON.

Camera-recovery experiments score refined cameras against an SfM model. This asks the SfM's own
feature tracks how well they pin the intrinsics down, with pycolmap's bundle adjuster:

* ``held``: the reference's focal length (or principal point) is moved by an offset and held there
  while the poses and points are re-adjusted: the mean reprojection error says what the offset
  costs on the tracks, the pose change how far the poses follow it;
* ``free``: one bundle adjustment of the reference with focal, principal point and distortion all
  free: where the tracks themselves put the intrinsics the reference holds (COLMAP keeps the
  principal point at the image centre by default), with their statistical standard deviations
  (pycolmap's BA covariance) and how many of those the reference's principal point lies from the
  fit; ``free_distortion_held`` the same with the reference's distortion held. Where the two fits
  differ by more than their deviations, the camera model, not the keypoints' noise, sets where the
  tracks put the principal point;
* ``pp_signal``: the field that tells a principal point 2 px off from the turn that makes up for
  it, beside what undistorting the photos about wrong intrinsics leaves that no pinhole camera
  absorbs (rms and max over the image, full-resolution pixels);

* for each ``--refined`` model: its errors against the reference (as ``refine-cameras eval``) and
  against the reference re-adjusted to the refined intrinsics (its intrinsics held, poses and points
  re-adjusted), which separates the pose error from the error the intrinsics' offset drags along.

* for each ``--perturbed`` model (``refine-cameras perturb`` of the reference): the classical
  baseline, a bundle adjustment of it on the tracks alone (no photometry), with the focal length free
  and the principal point held where the perturbation put it, then with both free, scored against
  the reference: what the tracks recover from that start, and where they put the principal point.

* ``other_reference``: an independent pose set of the capture (fox: instant-ngp's, cameras only)
  against the model, with the turn all its cameras share (``refine-cameras eval`` explains it).

usage: python benchmarks/observability.py [--model ../shared/data/fox/sparse/0] [--refined OUT/sparse/0 ...]
                                         [--perturbed NOISY ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pycolmap

from posesplat.metrics import pose_errors
from posesplat.ba import IntrinsicsFit, bundle_adjust, reprojection_errors, tracks_intrinsics, with_cameras
from posesplat.scene import load_model, pinhole_intrinsics, set_pinhole_intrinsics

ROOT = Path(__file__).resolve().parents[1]
FOX = ROOT.parent / "shared" / "data" / "fox" / "sparse" / "0"


def medians(errors: dict) -> dict:
    out = {k: round(errors[k]["median"], 5) for k in ("rotation_deg", "translation_rel", "focal_pct", "pp_px")}
    out["rotation_without_common_turn_deg"] = round(errors["common_rotation"]["rotation_deg_without_common"]["median"], 5)
    return out


def held(ref: pycolmap.Reconstruction, focal: float = 0.0, pp: float = 0.0) -> dict:
    """Every camera's focal scaled by (1 + focal) and cx moved by pp pixels, held; poses and points re-adjusted."""
    K = {cid: pinhole_intrinsics(ref.camera(cid)) for cid in ref.cameras}
    K = {cid: (fx * (1 + focal), fy * (1 + focal), cx + pp, cy) for cid, (fx, fy, cx, cy) in K.items()}
    adjusted = bundle_adjust(with_cameras(ref, intrinsics=K), poses=True)
    return {"focal_offset_pct": 100 * focal, "pp_offset_px": pp,
            "reprojection_px": round(reprojection_errors(adjusted)["mean"], 5),
            "poses_move": {k: v for k, v in medians(pose_errors(adjusted, ref)).items() if k in ("rotation_deg", "translation_rel")}}


def sigmas(fit: IntrinsicsFit) -> dict:
    """Standard deviation of each fitted intrinsic (pixels; distortion coefficients unitless)."""
    return {n: float(f"{sd:.4g}") for n, sd in zip(fit.names, np.sqrt(np.diag(fit.covariance)))}


def pp_off_by_sigmas(fit: IntrinsicsFit, cam: pycolmap.Camera) -> float:
    """How far ``cam``'s principal point lies from the fitted one, in the fit's standard deviations
    (Mahalanobis distance over (cx, cy))."""
    idx = [fit.names.index(n) for n in ("cx", "cy")]
    d = np.asarray(pinhole_intrinsics(cam)[2:], dtype=np.float64) - fit.values[idx]
    return round(float(np.sqrt(d @ np.linalg.solve(fit.covariance[np.ix_(idx, idx)], d))), 2)


def tracks_only(perturbed: pycolmap.Reconstruction, ref: pycolmap.Reconstruction) -> dict:
    """Bundle adjustments of ``perturbed`` on its tracks (points and poses free, focal free; the
    principal point held, then free), each scored against ``ref`` (medians)."""
    out = {}
    for name, pp in (("pp_held", False), ("pp_free", True)):
        adjusted = bundle_adjust(perturbed, poses=True, focal=True, principal_point=pp)
        out[name] = dict(medians(pose_errors(adjusted, ref)),
                         reprojection_px=round(reprojection_errors(adjusted)["mean"], 5))
    return out


def _beyond_pinhole(p: np.ndarray, q: np.ndarray) -> dict:
    """How far the pixel map p -> q [N,2] is from any pinhole change (a scale and shift per axis,
    fitted by least squares): rms and max of the rest (pixels)."""
    rest = np.empty_like(q)
    for a in (0, 1):
        A = np.c_[p[:, a], np.ones(len(p))]
        rest[:, a] = q[:, a] - A @ np.linalg.lstsq(A, q[:, a], rcond=None)[0]
    n = np.linalg.norm(rest, axis=1)
    return {"rms_px": round(float(np.sqrt((n ** 2).mean())), 4), "max_px": round(float(n.max()), 4)}


def pp_signal(cam: pycolmap.Camera, pp: float = 2.0) -> dict:
    """What tells a principal point ``pp`` px off from the turn of the camera that makes up for it:
    the turn moves pixel (u, v) (normalised) by pp * (u^2, u v) beyond the shift, which no pinhole
    change absorbs. Beside it, what undistorting the photos about wrong intrinsics (the model's
    distortion, taken about a principal point 10 px off or a focal length 3 % off) leaves that is no
    pinhole camera. All at full resolution over the image."""
    fx, fy, cx, cy = pinhole_intrinsics(cam)
    xs, ys = np.meshgrid(np.linspace(0.02, 0.98, 28) * cam.width, np.linspace(0.02, 0.98, 48) * cam.height)
    p = np.c_[xs.ravel(), ys.ravel()]
    u, v = (p[:, 0] - cx) / fx, (p[:, 1] - cy) / fy
    out = {f"turn_for_pp_{pp:g}px": _beyond_pinhole(p, p + pp * np.c_[u * u, u * v])}
    K0 = np.array([fx, fy, cx, cy])
    for name, K in (("undistorted_about_pp_10px_off_x", K0 + [0, 0, 10, 0]),
                    ("undistorted_about_pp_10px_off_y", K0 + [0, 0, 0, 10]),
                    ("undistorted_about_focal_3pct_off", K0 * [1.03, 1.03, 1, 1])):
        wrong = pycolmap.Camera(model=cam.model_name, width=cam.width, height=cam.height,
                                params=list(cam.params), camera_id=cam.camera_id)
        set_pinhole_intrinsics(wrong, *K)
        photo = cam.img_from_cam(np.c_[u, v, np.ones(len(u))])  # what the true camera sees at p
        r = wrong.cam_from_img(photo)  # where the photo undistorted about K puts it
        out[name] = _beyond_pinhole(p, np.c_[K[0] * r[:, 0] + K[2], K[1] * r[:, 1] + K[3]])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=FOX, help="the reference COLMAP model")
    ap.add_argument("--refined", type=Path, nargs="*", default=[], help="refined models to score")
    ap.add_argument("--perturbed", type=Path, nargs="*", default=[],
                    help="perturbed copies of the model: a tracks-only bundle adjustment from each")
    ap.add_argument("--other-reference", type=Path, default=FOX.parents[1] / "reference_ngp",
                    help="an independent pose set of the same capture (cameras only), compared with the model")
    a = ap.parse_args()
    ref, _ = load_model(a.model)
    out = {"model": str(a.model), "reference_reprojection_px": round(reprojection_errors(ref)["mean"], 5),
           "reference_intrinsics": {cid: pinhole_intrinsics(ref.camera(cid)) for cid in ref.cameras}}
    if a.other_reference.is_dir():
        e = pose_errors(load_model(a.other_reference, need_points=False)[0], ref)
        c = e["common_rotation"]
        out["other_reference"] = {"model": str(a.other_reference), "against_reference": medians(e),
                                  "common_turn_deg": [round(v, 4) for v in c["deg"]],
                                  "common_turn_makes_up_for_pp_px": [round(v, 2) for v in c["as_pp_px"]]}
    out["pp_signal"] = {cid: pp_signal(ref.camera(cid)) for cid in ref.cameras}
    out["held"] = [held(ref, focal=f) for f in (0.003, 0.01, 0.03)] + [held(ref, pp=p) for p in (2.0, 5.0, 10.0)]
    for key, distortion in (("free", True), ("free_distortion_held", False)):
        free, fits = tracks_intrinsics(ref, distortion=distortion)
        out[key] = {"reprojection_px": round(reprojection_errors(free)["mean"], 5),
                    "intrinsics": {cid: pinhole_intrinsics(free.camera(cid)) for cid in free.cameras},
                    "intrinsics_sigma_px": {cid: sigmas(fit) for cid, fit in fits.items()},
                    "reference_pp_off_by_sigmas": {cid: pp_off_by_sigmas(fit, ref.camera(cid)) for cid, fit in fits.items()},
                    "against_reference": medians(pose_errors(free, ref))}
    scored = []
    for path in a.refined:
        pred, _ = load_model(path)
        K = {cid: pinhole_intrinsics(pred.camera(cid)) for cid in pred.cameras}
        given_k = bundle_adjust(with_cameras(ref, intrinsics=K), poses=True)
        scored.append({"model": str(path), "against_reference": medians(pose_errors(pred, ref)),
                       "against_reference_readjusted_to_its_intrinsics": medians(pose_errors(pred, given_k)),
                       "readjusted_reference_reprojection_px": round(reprojection_errors(given_k)["mean"], 5)})
    out["refined"] = scored
    out["tracks_only"] = [dict(model=str(path), **tracks_only(load_model(path)[0], ref)) for path in a.perturbed]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
