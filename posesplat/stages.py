"""The refiner's stages: the work before and after the photometric steps, one object each.

:class:`posesplat.refiner.Refiner` composes them. When it is built, :class:`InitialAdjustment`
(the keypoint stage, then the first bundle adjustment); then the steps, with :class:`CameraPolish`
every ``cameras.polish_every`` of them; then ``Refiner.stages`` in order (:func:`after_the_steps`):
:class:`CameraPolish`, :class:`CameraLM`, :class:`FinalAdjustment`, :class:`SplatRefit`.

Every stage has one interface: ``due(r)`` (does it run now, in this run) and ``run(r)``, on the
refiner ``r``'s state (``scene``, ``cfg``, ``cams``, ``splats``, ...) and its primitives
(``render_view``, ``target_image``, ``loss_weights``, ``loss``, ``train_step``, ``check_stop``);
``stop_after`` names where a stop asked for during it is honoured (None: at the next stage).
Each stage records its seconds and what it did on the refiner (``polish_s``, ``lm_s``,
``lm_costs``, ``ba_report``, ...), which the report reads.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Optional

import numpy as np
import torch

from .adam import Adam
from .cameras import rotation_angle_deg
from .gauge import camera_similarity
from .gaussians import active_sh_degree
from .geometry import apply_sim3
from .io import image_pose, pinhole_intrinsics
from .keypoints import KeypointOptions, refine_keypoints
from .lm import block_levenberg_marquardt, levenberg_marquardt
from .ba import reprojection_errors, with_cameras
from .render import render, render_jvp
from .splat_tracks import SplatTrackOptions, splat_tracks
from .tracks import (
    adjust_everything,
    adjust_to_tracks,
    focal_lengths,
    lone_camera_ids,
    principal_points,
    principal_points_from_tracks,
    retriangulated,
    with_observations_of,
)

# a posesplat.refiner.Refiner: it imports this module, so an import back would be a cycle
Refiner = Any

__all__ = ["Stage", "InitialAdjustment", "CameraPolish", "CameraLM", "FinalAdjustment", "SplatRefit",
           "after_the_steps", "camera_residual", "camera_jacobian"]


class Stage:
    """One stage of a run: ``due(r)`` says whether it runs now, ``run(r)`` does it."""

    name: str = "stage"
    stop_after: Optional[str] = None  # a stop asked for during the stage is honoured here, after it

    def due(self, r: Refiner) -> bool:
        return True

    def run(self, r: Refiner) -> None:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


def keypoint_options(c) -> KeypointOptions:
    """The keypoint alignment as ``cameras`` (a CamerasConfig) sets it."""
    return KeypointOptions(patch_radius=c.keypoint_patch_radius, max_shift_px=c.keypoint_max_shift,
                           min_ncc=c.keypoint_min_ncc, plane=c.keypoint_plane)


class InitialAdjustment(Stage):
    """``cameras.keypoints`` and ``cameras.initial_ba``: the scene adopts its model with the
    keypoints aligned photometrically (:func:`posesplat.keypoints.refine_keypoints`), then
    bundle-adjusted with every intrinsic free (:func:`posesplat.tracks.adjust_everything`), two
    rounds. Runs before the splats are seeded; sets ``r.initial_ba_report`` (None: neither asked)
    and ``r.keypoints_s``."""

    name = "initial adjustment"

    def due(self, r: Refiner) -> bool:
        return r.cfg.cameras.any_refined

    def run(self, r: Refiner) -> None:
        r.keypoints_s = 0.0
        r.initial_ba_report = self.adjust(r) if self.due(r) else None

    def adjust(self, r: Refiner) -> Optional[dict]:
        c, scene = r.cfg.cameras, r.scene
        rec = scene.reconstruction
        ka = moved = None
        if c.keypoints != "none" and len(rec.points3D) > 0:
            t0 = time.perf_counter()
            moved, ka = refine_keypoints(rec, scene.read_photo, keypoint_options(c))
            r.keypoints_s = time.perf_counter() - t0  # in the report's time_s, with the other timings
        if c.initial_ba == "none":
            if ka is None:
                return None
            scene.adopt(moved)
            return {"mode": "none", "keypoints": dict(ka, adopted=True)}
        out, report = self.bundle_adjust(r, rec)
        if ka is not None:
            # the aligned keypoints stay only where the adjustment fits them better than SfM's: where
            # the photos' patches are not views of one surface (the demo's overlapping blobs, whose
            # parallax no planar warp follows) the alignment moves them by ~1 px and the fit worsens
            out_ka, report_ka = self.bundle_adjust(r, moved)
            after = lambda rep: rep.get("reprojection_px", {}).get("after", math.inf)
            adopted = out_ka is not None and after(report_ka) < after(report)
            ka.update(adopted=adopted, reprojection_px_without=after(report), reprojection_px_with=after(report_ka))
            if adopted:
                out, report = out_ka, report_ka
            report = dict(report, keypoints=ka)
        if out is not None:
            scene.adopt(out)
        return report

    def bundle_adjust(self, r: Refiner, rec) -> tuple[Optional[object], dict]:
        """``cameras.initial_ba`` on ``rec``: the model bundle-adjusted (None where skipped) and what
        the adjustment did."""
        c, scene = r.cfg.cameras, r.scene
        lone = lone_camera_ids(rec)
        lone_set = set(lone)
        lone_images = sum(1 for iid in rec.reg_image_ids() if int(rec.image(iid).camera_id) in lone_set)
        if lone_images > 0.5 * rec.num_reg_images():
            return None, {"mode": c.initial_ba, "skipped": "most images have a camera of their own"}
        if len(rec.points3D) == 0:
            return None, {"mode": c.initial_ba, "skipped": "no points"}
        names = {im.name: im.image_id for im in scene.images}
        fixed_images = [names[n] for n in c.fixed_images if n in names]
        fixed_cameras = sorted(lone_set | {int(cid) for cid in c.fixed_cameras})

        def adjust(model):
            return adjust_everything(model, poses=c.poses, focal=c.focal, principal_point=c.principal_point,
                                     constant_images=fixed_images, constant_cameras=fixed_cameras)

        def finite(model) -> bool:
            return all(np.isfinite(image_pose(model, iid)).all() for iid in model.reg_image_ids()) and \
                all(np.isfinite(model.camera(cid).params).all() for cid in model.cameras)

        out = adjust(rec)
        if not finite(out):
            return None, {"mode": c.initial_ba, "skipped": "the adjustment gave non-finite cameras"}
        # once more from points triangulated under the adjusted cameras: from the input's points
        # (triangulated from wrong cameras) the first can stop in a local minimum (fox seed 2: the
        # distortion at 0.004 instead of 0.056, the principal point 22 px off; the second reaches
        # the others' 2.1 px) or leave a point behind a camera; where it is not better, the first stays
        rounds = [reprojection_errors(out)["mean"]]
        again = adjust(retriangulated(out))
        if finite(again):
            rounds.append(reprojection_errors(again)["mean"])
            if rounds[1] <= rounds[0]:
                out = again
        ids = [im.image_id for im in scene.images]
        R0 = torch.from_numpy(np.stack([image_pose(rec, i)[:3, :3] for i in ids]))
        R1 = torch.from_numpy(np.stack([image_pose(out, i)[:3, :3] for i in ids]))
        moved = rotation_angle_deg(R1 @ R0.transpose(1, 2))
        return out, {"mode": c.initial_ba, "held_cameras": fixed_cameras,
                     "reprojection_px": {"before": reprojection_errors(rec)["mean"], "after": min(rounds), "rounds": rounds},
                     "rotation_moved_deg": {"median": float(np.median(moved)), "max": float(np.max(moved))},
                     "cameras": {str(cid): {"before": [float(v) for v in rec.camera(cid).params],
                                            "after": [float(v) for v in out.camera(cid).params]}
                                 for cid in sorted(out.cameras)}}


class CameraPolish(Stage):
    """``cameras.polish_epochs`` epochs of camera-only steps (every image once an epoch) with the
    splats, background and exposure held, at the pyramid level and SH degree of the step: every
    ``cameras.polish_every`` steps after the warm-up, and once after the last.

    Joint steps let the splats absorb part of each camera's error at every visit; here the cameras
    move to the optimum of the splats as they are. A fresh Adam each time (nothing to checkpoint),
    its rates from the schedule at the step, decaying 10x over the epochs."""

    name = "camera polish"

    def due(self, r: Refiner) -> bool:
        return self.due_at(r, r.step)

    def run(self, r: Refiner) -> None:
        self.run_at(r, r.step)

    def due_at(self, r: Refiner, step: int) -> bool:
        c = r.cfg.cameras
        if r.cam_opt is None or not c.polish_every or step <= c.warmup:
            return False
        return step == r.cfg.optim.steps or (step - c.warmup) % c.polish_every == 0

    def run_at(self, r: Refiner, step: int) -> None:
        c, o = r.cfg.cameras, r.cfg.optim
        t0 = time.perf_counter()
        r.set_lrs(min(step, o.steps - 1))
        factor = o.pyramid_factor(min(step, o.steps - 1))
        degree = active_sh_degree(step, r.cfg.splats.sh_every, r.cfg.splats.sh_degree)
        groups = [{"params": g["params"], "lr": g["lr"], "betas": g["betas"], "name": g["name"]}
                  for g in r.cam_opt.param_groups if c.polish_intrinsics or g["name"] == "pose"]
        if not groups:
            return
        opt = Adam(groups)
        base = [g["lr"] for g in opt.param_groups]
        held = [p for p in [*r.splats.parameters(), r.background] if p.requires_grad]
        for p in held:
            p.requires_grad_(False)
        try:
            n = len(r.scene)
            for epoch in range(c.polish_epochs):
                for g, lr in zip(opt.param_groups, base):
                    g["lr"] = lr * 0.1 ** (epoch / max(1, c.polish_epochs - 1))
                for index in torch.randperm(n, generator=r.gen).tolist():
                    _, target, img = r.render_view(index, factor, sh_degree=degree)
                    loss = r.loss(img, target, r.loss_weights(index, factor, target))
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    if not (math.isfinite(float(loss.detach())) and r.finite_grads()):
                        r.reject(step, index, "non-finite loss or gradient (camera polish)")
                        continue
                    r.step_cameras(opt, step)
        finally:
            for p in held:
                p.requires_grad_(True)
            r.zero_grad()
        r.polish_s += time.perf_counter() - t0


class CameraLM(Stage):
    """``cameras.lm_iterations`` Levenberg-Marquardt iterations on the cameras against the photos,
    the splats, background and exposure held, at the working resolution, on exact Jacobians from
    :func:`posesplat.render_jvp` (``cameras.lm_jacobian``). With ``cameras.lm_intrinsics`` every
    pose and every shared camera's intrinsics together (:meth:`cameras`), else the poses alone
    (:meth:`poses`). Skipped where the final adjustment overwrites the poses."""

    name = "pose LM"
    stop_after = "after the pose LM"

    def due(self, r: Refiner) -> bool:
        c = r.cfg.cameras
        return bool(c.lm_iterations and c.poses and r.step >= c.warmup and not r.final_ba_moves()[0])

    def run(self, r: Refiner) -> None:
        (self.cameras if r.cfg.cameras.lm_intrinsics else self.poses)(r)

    @torch.no_grad()
    def poses(self, r: Refiner) -> None:
        """Every free image's pose (:func:`posesplat.lm.levenberg_marquardt`), the intrinsics held. A
        pose the step would throw behind the scene (``r.behind_the_scene``) is a rejected step.
        Data-parallel ranks take every size-th image each (the images are independent here) and
        then exchange the poses."""
        t0 = time.perf_counter()
        cams, world = r.cams, r.world
        done: dict[int, tuple] = {}
        for first in range(0, len(r.scene), world.size):  # in rounds: every rank checks for a stop in each
            r.check_stop("in the pose LM")
            index = first + world.rank
            if index >= len(r.scene) or not bool(cams.pose_free[index, 0]):
                continue
            x0 = cams.pose_delta[index].detach().clone()
            target = r.target_image(index, 1)
            weights = r.loss_weights(index, 1, target)

            def residual(x: torch.Tensor):
                cams.pose_delta[index] = x
                return camera_residual(r, index, target, weights)

            def jacobian(x: torch.Tensor) -> torch.Tensor:
                cams.pose_delta[index] = x
                return camera_jacobian(r, index, target, weights)

            exact = r.cfg.cameras.lm_jacobian == "exact"
            x, before, after = levenberg_marquardt(residual, x0, iterations=r.cfg.cameras.lm_iterations,
                                                   jacobian=jacobian if exact else None)
            cams.pose_delta[index] = x
            done[index] = (x, before, after)
            if r.on_phase is not None:
                r.on_phase("poses (LM)", index + 1, len(r.scene))
        if world.size > 1:
            for part in world.gather(done):
                done.update(part)
            for index, (x, _, _) in done.items():
                cams.pose_delta[index] = x
        r.lm_costs = [done[i][1:] for i in sorted(done)]
        r.lm_s += time.perf_counter() - t0

    @torch.no_grad()
    def cameras(self, r: Refiner) -> None:
        """Every image's pose and every camera's focal lengths and principal point together
        (:func:`posesplat.lm.block_levenberg_marquardt`: the poses eliminated per image, the shared
        intrinsics solved). Cameras that one image alone sees, held cameras and groups switched off
        (``cameras.focal``, ``cameras.principal_point``) keep their intrinsics."""
        t0 = time.perf_counter()
        cams, c = r.cams, r.cfg.cameras
        n = len(r.scene)
        group_of = [int(g) for g in cams.camera_index.tolist()]
        G = cams.num_cameras
        active = torch.zeros(G, 4, dtype=torch.bool)
        free = (cams.intr_free[:, 0] > 0) & ~r.lone_cameras
        active[:, 0] = free & c.focal
        active[:, 1] = free & c.focal & ~cams.tie_focal
        active[:, 2:] = (free & c.principal_point)[:, None]
        targets = [r.target_image(i, 1) for i in range(n)]
        weights = [r.loss_weights(i, 1, targets[i]) for i in range(n)]

        def put(i: int, x: torch.Tensor, y: torch.Tensor) -> None:
            g = group_of[i]
            cams.pose_delta[i] = x
            cams.log_focal_delta[g] = y[:2]
            cams.pp_delta[g] = y[2:]

        def residual(i: int, x: torch.Tensor, y: torch.Tensor):
            put(i, x, y)
            return camera_residual(r, i, targets[i], weights[i])

        def jacobian(i: int, x: torch.Tensor, y: torch.Tensor):
            put(i, x, y)
            J = camera_jacobian(r, i, targets[i], weights[i], intrinsics=True)  # [M, 10]
            return J[:, :6], J[:, 6:]

        r.check_stop("in the camera LM")
        x0 = cams.pose_delta.detach().clone()
        y0 = torch.cat([cams.log_focal_delta.detach(), cams.pp_delta.detach()], 1)
        x, y, before, after = block_levenberg_marquardt(group_of, x0, y0, residual, jacobian, y_active=active,
                                                        iterations=c.lm_iterations)
        cams.pose_delta.copy_(x)
        cams.log_focal_delta.copy_(y[:, :2])
        cams.pp_delta.copy_(y[:, 2:])
        r.lm_costs = [(before, after)]
        r.lm_s += time.perf_counter() - t0


def camera_residual(r: Refiner, index: int, target: torch.Tensor, weights) -> Optional[torch.Tensor]:
    """[h*w*3] (``r.render_view``'s colour - target, weighted) of image ``index`` at its current
    camera, or None where that camera is thrown behind the scene (only this image moved: tested
    alone)."""
    if bool(r.behind_the_scene(index)[0]):
        return None
    _, _, img = r.render_view(index, 1)
    res = img - target
    return (res if weights is None else res * weights[0]).reshape(-1)


def camera_jacobian(r: Refiner, index: int, target: torch.Tensor, weights, intrinsics: bool = False) -> torch.Tensor:
    """[h*w*3, 6] d (``r.render_view``'s colour - target, weighted) / d pose_delta[index] (and with
    ``intrinsics`` [h*w*3, 10]: then d / d its camera's log_focal_delta (2) and pp_delta (2)), from
    one forward-mode render at the size of ``target``."""
    h, w = target.shape[:2]
    V, K = r.cams(index, size=(w, h))
    dV = r.cams.viewmat_jacobian(index)
    dK = None
    if intrinsics:
        dV = torch.cat([dV, torch.zeros(4, 4, 4, dtype=dV.dtype)])
        dK = torch.cat([torch.zeros(6, 4, dtype=torch.float64), r.cams.intrinsics_jacobian(index, (w, h))]).float()
    _, d = render_jvp(*r.splats.render_args(), V.float().contiguous(), K.float().contiguous(), w, h,
                      r.background, viewmat_tangents=dV.float(), intrinsics_tangents=dK,
                      sh_degree=r.splats.sh_degree, antialiased=r.cfg.splats.antialiased)  # [D,h,w,3]
    if r.exposure is not None:
        d = d @ (r.exposure[index] + torch.eye(3, 4))[:, :3].T
    if weights is not None:
        d = d * weights[0]
    return d.reshape(d.shape[0], -1).T


class FinalAdjustment(Stage):
    """``cameras.final_ba``: the cameras re-adjusted to the model's tracks (:meth:`adjust`); sets
    ``r.ba_report``. Skipped with ``none``, before the warm-up ended, and where most images have a
    camera of their own."""

    name = "final adjustment"

    def due(self, r: Refiner) -> bool:
        return any(r.final_ba_moves())

    def run(self, r: Refiner) -> None:
        poses, focal = r.final_ba_moves()
        t0 = time.perf_counter()
        self.adjust(r, poses=poses, focal=focal)
        r.ba_s += time.perf_counter() - t0
        r.check_stop("in the final adjustment")

    @torch.no_grad()
    def adjust(self, r: Refiner, poses: bool = True, focal: bool = True) -> None:
        """The current cameras re-adjusted to the model's tracks (:func:`posesplat.tracks.adjust_to_tracks`:
        points triangulated from these cameras, distortion held, fixed images and cameras held; the
        principal points free with ``final_ba: all``; with ``focal``, a camera one image alone sees
        takes its principal point from the tracks where they pin it, ``cameras.lone_pp_from_tracks``),
        then moved by the similarity that maps their centres back onto the current ones, so the
        splats' frame stays."""
        cams, c = r.cams, r.cfg.cameras
        rec = with_cameras(r.scene.reconstruction, viewmats=cams.export_viewmats(),
                           intrinsics=cams.export_intrinsics())
        fixed_images = [iid for k, iid in enumerate(cams.image_ids) if not bool(cams.pose_free[k, 0])]
        fixed_cameras = [cid for k, cid in enumerate(cams.camera_ids) if not bool(cams.intr_free[k, 0])]
        start = retriangulated(rec)
        r.ba_report = {"mode": c.final_ba, "poses": poses, "focal": focal, "points": len(start.points3D)}
        if not start.points3D:  # no track seen by two images from apart: nothing to adjust to
            r.ba_report.update(poses=False, focal=False, skipped="no tracks")
            return
        free_pp = c.final_ba == "all" and c.principal_point
        if free_pp and c.splat_tracks > 0:
            t0 = time.perf_counter()
            start, rep = splat_tracks(start, self.depth_maps(r, start), r.scene.read_photo,
                                      SplatTrackOptions(corners=c.splat_tracks, min_kept=c.splat_tracks_min_kept),
                                      keypoint_options(c), check=lambda: r.check_stop("in the splats' tracks"))
            r.ba_report["splat_tracks"] = rep
            r.splat_tracks_s = time.perf_counter() - t0  # in the report's time_s, with the other timings
        if free_pp:  # every shared camera's principal point too; lone ones follow lone_pp_from_tracks
            fixed_cameras = sorted(set(fixed_cameras) | {cid for k, cid in enumerate(cams.camera_ids)
                                                         if bool(r.lone_cameras[k])})
        out = adjust_to_tracks(start, poses=poses, focal=focal, principal_point=free_pp, constant_images=fixed_images,
                               constant_cameras=fixed_cameras, triangulated=True)
        if free_pp and poses and c.final_ba_keypoints == "input" and self.keypoints_adopted(r):
            # the poses once more, on the input's keypoints, every intrinsic held where the aligned
            # keypoints put it: those pin the intrinsics better but bend the path (docs/accuracy.md)
            again = with_observations_of(r.scene.input_reconstruction, out)
            out2 = adjust_to_tracks(again, poses=True, focal=False, principal_point=False,
                                    constant_images=fixed_images, constant_cameras=fixed_cameras, triangulated=True)
            r.ba_report["input_keypoints"] = {"points": len(again.points3D), "reprojection_px": {
                "before": reprojection_errors(again)["mean"], "after": reprojection_errors(out2)["mean"]}}
            out = out2
        lone, limit, std = (self.lone_pp_cameras(r) if focal else []), c.lone_pp_from_tracks, {}
        if lone:
            out, std = principal_points_from_tracks(out, lone, limit, poses=poses, focal=focal,
                                                    constant_images=fixed_images)
        pinned = torch.tensor([std.get(cid, math.inf) <= limit or (free_pp and not bool(r.lone_cameras[k]))
                               for k, cid in enumerate(cams.camera_ids)])
        V0 = cams.viewmats()
        V = torch.stack([torch.from_numpy(image_pose(out, iid)) for iid in cams.image_ids])
        f = focal_lengths(out, cams.camera_ids)
        pp = principal_points(out, cams.camera_ids)
        if not (bool(torch.isfinite(V).all()) and bool(torch.isfinite(f).all()) and bool((f > 0).all())
                and bool(torch.isfinite(pp).all())):
            r.ba_report.update(poses=False, focal=False, skipped="the adjustment gave non-finite cameras")
            return
        if not fixed_images:  # else those images hold the frame already
            sim = camera_similarity(V, V0)  # umeyama on the centres (2 images: their axes too)
            V = apply_sim3(V, float(sim.scale), torch.as_tensor(sim.rotation), torch.as_tensor(sim.translation))
        K0 = cams.camera_intrinsics()
        if poses:
            cams.set_viewmats(V)
        if focal:
            cams.set_focal(f)
        if bool(pinned.any()):
            cams.set_principal_point(pp, pinned)
        moved = rotation_angle_deg(cams.viewmats()[:, :3, :3] @ V0[:, :3, :3].transpose(1, 2))
        if lone:
            pp_moved = torch.linalg.norm(cams.camera_intrinsics()[:, 2:] - K0[:, 2:], dim=1)
            r.ba_report["lone_principal_points"] = {
                str(cid): {"std_px": std[cid] if math.isfinite(std[cid]) else None, "from_tracks": std[cid] <= limit,
                           "moved_px": float(pp_moved[cams.camera_ids.index(cid)])} for cid in lone}
        r.ba_report.update({
            "reprojection_px": {"before": reprojection_errors(start)["mean"], "after": reprojection_errors(out)["mean"]},
            "rotation_moved_deg": {"median": float(np.median(moved)), "max": float(np.max(moved))},
            "focal_moved_pct": [float(v) for v in (100 * (cams.camera_intrinsics()[:, :2] / K0[:, :2] - 1)).abs().amax(1)],
        })

    @staticmethod
    def depth_maps(r: Refiner, rec) -> Callable[[int], tuple[np.ndarray, np.ndarray]]:
        """Image id -> the splats' depth (camera z) and opacity [H,W] under ``rec``'s pinhole
        camera of that image (its intrinsics without the distortion) at full resolution."""
        means, quats, scales, opacities, _ = r.splats.render_args()

        @torch.no_grad()
        def depth(iid: int) -> tuple[np.ndarray, np.ndarray]:
            V = torch.from_numpy(image_pose(rec, iid)).to(means.dtype)
            cam = rec.camera(rec.image(iid).camera_id)
            z = (means @ V[:3, :3].T + V[:3, 3])[:, 2:].expand(-1, 3).contiguous()
            out = render(means, quats, scales, opacities, z, V,
                         torch.tensor(pinhole_intrinsics(cam), dtype=means.dtype), cam.width, cam.height)
            alpha = out.alpha.numpy()
            return out.image[..., 0].numpy() / np.maximum(alpha, 1e-6), alpha
        return depth

    @staticmethod
    def keypoints_adopted(r: Refiner) -> bool:
        """Whether the model's keypoints are the keypoint stage's (the initial adjustment adopted them)."""
        rep = r.initial_ba_report or {}
        return bool(rep.get("keypoints", {}).get("adopted"))

    @staticmethod
    def lone_pp_cameras(r: Refiner) -> list[int]:
        """Ids of the cameras one image alone sees whose principal point the final adjustment may
        take from the tracks (``cameras.lone_pp_from_tracks``): refined and not held."""
        c, cams = r.cfg.cameras, r.cams
        if c.lone_pp_from_tracks <= 0 or not c.principal_point or not cams.pp_delta.requires_grad:
            return []
        return [cid for k, cid in enumerate(cams.camera_ids)
                if bool(r.lone_cameras[k]) and bool(cams.intr_free[k, 0])]


class SplatRefit(Stage):
    """After a final adjustment that moved the cameras: the photos undistorted afresh
    (``data.reundistort``) and ``cameras.final_ba_splat_steps`` splat-only steps (:meth:`fit`), so
    the splats fit the adjusted cameras."""

    name = "splat re-fit"
    stop_after = "after the final adjustment"

    def due(self, r: Refiner) -> bool:
        return r.ba_report is not None and "skipped" not in r.ba_report

    def run(self, r: Refiner) -> None:
        r.reundistort()
        self.fit(r, r.cfg.cameras.final_ba_splat_steps)

    def fit(self, r: Refiner, steps: int) -> None:
        """``steps`` splat-only steps (cameras held) at the last step's schedule, images in the run's order."""
        t0 = time.perf_counter()
        last = r.cfg.optim.steps - 1
        for k in range(steps):
            r.check_stop("in the splat fit after the final adjustment")
            if not r.order:
                r.order = torch.randperm(len(r.scene), generator=r.gen).tolist()
            r.train_step(last, r.order.pop(), splats_only=True)
            if r.on_phase is not None:
                r.on_phase("splats (cameras held)", k + 1, steps)
        if r.ba_report is not None:
            r.ba_report["splat_steps"] = steps
        r.ba_splats_s += time.perf_counter() - t0


def after_the_steps(polish: Optional[CameraPolish] = None) -> list[Stage]:
    """The stages after the photometric steps, in the order a run takes them (``polish``: the
    polish the steps use, so one object holds its settings)."""
    return [polish or CameraPolish(), CameraLM(), FinalAdjustment(), SplatRefit()]
