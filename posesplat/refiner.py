"""The optimisation loop: splats and COLMAP cameras, fitted together to the photos.

Data flows one way: Scene (images, input cameras) -> Refiner (splats, camera parameters,
optimisers) -> per step: camera parameters -> viewmat, K -> render -> loss -> backward -> step ->
densify -> log -> RefineResult (refined cameras in the input's frame and scale, splats, report).

The stages before and after the steps (the keypoint stage and the initial adjustment, the camera
polish, the pose LM, the final adjustment and the splat re-fit) are objects in stages.py, run in
``Refiner.stages``' order on the primitives here (render_view, target_image, loss_weights, loss,
train_step, check_stop). Over 500 lines, and knowingly: the loop, those primitives, the checkpoint
state (state_dict / load_state_dict: everything a resumed run needs, bit for bit) and the result
with its report (finish) share one state. The densification strategies (densify.py), the kernels
(render.py), the LM solver (lm.py) and the tracks (tracks.py) are outside.
"""

from __future__ import annotations

import copy
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .adam import Adam
from .ba import reprojection_errors, retriangulated_reprojection_errors, with_cameras
from .cameras import CameraParams, conditioning_hints, rotation_angle_deg
from .config import Config
from .densify import make_strategy
from .distributed import SINGLE, World
from .errors import InputError
from .gauge import camera_similarity
from .gaussians import Splats, active_sh_degree, sh0_to_rgb
from .geometry import apply_sim3, camera_centres, quat_mul, rotmat_to_quat
from .io import image_pose, pinhole_intrinsics
from .metrics import psnr, scene_scale
from .render import render, set_num_threads
from .report import Report
from .scene import Scene, points3d
from .ssim import WINDOW as _SSIM_WINDOW
from .ssim import ssim_map
from .stages import CameraPolish, InitialAdjustment, after_the_steps
from .tracks import (
    TrackTerm,
    retriangulated,
)


class Interrupted(Exception):
    """The run was asked to stop (SIGINT/SIGTERM); a checkpoint was written first."""


class NumericalError(RuntimeError):
    """The optimisation produced NaN/inf repeatedly; the message names the image and the step."""


@dataclass
class RefineResult:
    viewmats: dict  # image id -> refined T_cw (4x4 float64 numpy), in the input's frame and scale
    intrinsics: dict  # camera id -> refined (fx, fy, cx, cy) at full resolution
    splats: Splats  # in the same frame as the refined cameras
    background: torch.Tensor = None  # [3] the learned (or fixed) background colour
    report: Report = field(default_factory=Report)


def _weighted_mean(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Mean of x [H,W,C] with per-pixel weights [H,W,1]."""
    return (x * weights).sum() / (weights.sum() * x.shape[-1])


def _ssim(a: torch.Tensor, b: torch.Tensor, weights: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Mean SSIM of a render ``a`` against its target ``b``, both [H,W,3] (kornia's, 11x11 Gaussian
    window, in C++: posesplat.ssim); with ``weights`` [H,W,1] the weighted mean of its map."""
    m = ssim_map(a, b.detach())
    return m.mean() if weights is None else _weighted_mean(m, weights)


def _pyramid_level(factor: int) -> Optional[int]:
    """The pyramid level of a factor that is a power of two (0 for 1), else None (area resampling)."""
    level = int(round(math.log2(factor)))
    return level if 2 ** level == factor else None


@torch.no_grad()
def _transform_splats(splats: Splats, s: float, R: torch.Tensor, t: torch.Tensor) -> None:
    """Move the splats with the world, x' = s R x + t. The gauge is a tiny motion, so the SH
    coefficients of degree >= 1 are not rotated (their change is below what is measurable)."""
    dt = splats.means.dtype
    Rf, tf = R.to(dt), t.to(dt)
    splats.means.copy_(s * splats.means @ Rf.T + tf)
    splats.log_scales.add_(math.log(s))
    splats.quats.copy_(quat_mul(rotmat_to_quat(R).to(dt).expand_as(splats.quats), splats.quats))


def _finite_mean(values) -> Optional[float]:
    v = [x for x in values if math.isfinite(x)]
    return float(np.mean(v)) if v else None


class Refiner:
    """Joint refinement of splats and cameras of one :class:`Scene` with one :class:`Config`.

    ``on_step(step, info)`` (optional) is called after every step with a dict of scalars; a
    logger (e.g. Rerun) hooks in there. ``on_phase(name, done, of)`` (optional) tells the
    progress of the work after the steps (the pose LM).
    """

    def __init__(self, scene: Scene, cfg: Config, *, on_step: Optional[Callable] = None,
                 progress: Optional[Callable] = None, on_phase: Optional[Callable] = None,
                 world: Optional[World] = None):
        self.scene, self.cfg = scene, cfg
        self.world = world or SINGLE  # data-parallel ranks (posesplat.distributed); one by default
        self.on_step, self.progress, self.on_phase = on_step, progress, on_phase
        self.gen = torch.Generator().manual_seed(cfg.optim.seed)
        torch.manual_seed(cfg.optim.seed)
        threads = cfg.optim.threads or os.cpu_count() or 1
        set_num_threads(threads)
        torch.set_num_threads(1)  # torch's ops here are small; its threads would only compete
        self.polish = CameraPolish()  # every cameras.polish_every steps, and once after the last
        self.stages = after_the_steps(self.polish)  # posesplat.stages: in this order once the steps end
        t_ba = time.perf_counter()
        InitialAdjustment().run(self)  # sets initial_ba_report and keypoints_s
        self.initial_ba_s = time.perf_counter() - t_ba
        xyz, rgb = points3d(scene)
        self.seed_points = (xyz, rgb)  # [P,3] each: what the splats start from (and restart from)
        self.splats = self._seed_splats()
        names = {im.name: im.index for im in scene.images}
        missing = [n for n in cfg.cameras.fixed_images if n not in names]
        if missing:
            raise ValueError(f"cameras.fixed_images: no image named {missing[0]!r} in the model")
        cam_rows = {cid: k for k, cid in enumerate(sorted(scene.cameras))}
        bad = [c for c in cfg.cameras.fixed_cameras if c not in cam_rows]
        if bad:
            raise ValueError(f"cameras.fixed_cameras: no camera with id {bad[0]} in the model")
        self.cams = CameraParams.from_scene(
            scene, tie_focal=True if cfg.cameras.tie_fx_fy else None,
            learn_poses=cfg.cameras.poses, learn_focal=cfg.cameras.focal,
            learn_pp=cfg.cameras.principal_point,
            fixed_images=[names[n] for n in cfg.cameras.fixed_images],
            fixed_cameras=[cam_rows[c] for c in cfg.cameras.fixed_cameras])
        # [C] cameras seen by one image only: their intrinsics wait for cameras.lone_camera_warmup
        self.lone_cameras = torch.bincount(self.cams.camera_index, minlength=self.cams.num_cameras) == 1
        # restarts and the final bundle adjustment serve intrinsics that many images share. Where most
        # images have a camera of their own (sacre_coeur), only the splats and that image hold those:
        # fresh splats let them drift (focal 3.1 % from the SfM's, 1.2 % without), and the tracks turn
        # the poses to match their errors (focal 1.6 %, translation 0.0040 against 0.0031)
        self.mostly_lone = float(self.lone_cameras[self.cams.camera_index].double().mean()) > 0.5
        self.restart_steps = [] if self.mostly_lone else [r for r in cfg.splats.restart_at if r < cfg.optim.steps]
        V0 = scene.viewmats()
        self.probe = xyz[:: max(1, len(xyz) // 2000)].double()  # points that tell front from behind
        self.front0 = self._front_share(V0)
        c0 = camera_centres(V0)
        # 3DGS's spatial scale: 1.1 x the largest distance of a camera centre to their centroid
        self.scene_scale = float(torch.linalg.norm(c0 - c0.mean(0), dim=1).max()) * 1.1 or 1.0
        self.scene_size = scene_scale(c0.numpy()) or 1.0  # median distance: the unit of errors
        if cfg.cameras.condition:
            # a unit parameter step moves projected points by ~1 px of the full-resolution photos
            h = conditioning_hints(scene, downscale=1.0)
            inv = lambda v: 1.0 / max(float(v), 1e-12)
            self.cams.set_units(pose=[inv(h["translation"])] * 3 + [inv(h["rotation"])] * 3,
                                focal=[inv(h["focal"])] * 2, pp=[inv(h["principal_point"])] * 2)
            self.hints = {k: float(v) for k, v in h.items() if k != "per_image"}
        else:
            self.hints = {}
        s = cfg.splats
        self.background = torch.zeros(3, requires_grad=s.learn_background)
        self.opt = self._splat_optimizer()
        self.base_lrs = [g["lr"] for g in self.opt.param_groups]
        c = cfg.cameras
        cam_lr = {"pose": c.lr_pose, "focal": c.lr_focal, "pp": c.lr_pp}
        # intrinsics are shared by many images and weakly observable (pp ~ rotation, focal ~ depth):
        # a long momentum averages their per-image gradients over ~an epoch before stepping
        betas = {"pose": (0.9, 0.999), "focal": (c.intrinsics_momentum, 0.999), "pp": (c.intrinsics_momentum, 0.999)}
        groups = [dict(g, lr=cam_lr[g["name"]], betas=betas[g["name"]]) for g in self.cams.param_groups()]
        self.cam_opt = Adam(groups) if groups else None
        self.cam_base_lrs = [g["lr"] for g in groups]
        self.exposure = None
        if cfg.optim.exposure:
            n = len(scene)
            self.exposure = torch.zeros(n, 3, 4, dtype=torch.float32, requires_grad=True)  # delta of [A|b]
            self.exp_opt = Adam([self.exposure], lr=1e-3)
        self.densifier = make_strategy(s, self.gen)
        self._weight_cache: dict = {}  # (camera id, pyramid factor) -> the loss's pixel weights
        self.track_term = (TrackTerm(scene.reconstruction, [im.image_id for im in scene.images])
                           if cfg.cameras.track_weight > 0 and self.cam_opt is not None else None)
        self.step = 0
        self.elapsed = 0.0
        self.order: list[int] = []
        self._stop = False
        self._end_state: Optional[dict] = None  # the state at the end of the steps (run() with a checkpoint)
        self._checkpoint: Optional[Callable] = None
        self.skipped: list[dict] = []
        self.history: list[dict] = []
        self.warmup_eval: Optional[dict] = None
        self.polish_s = 0.0  # seconds in camera-only polish epochs
        self.lm_s = 0.0  # seconds in the final Levenberg-Marquardt pose steps
        self.lm_costs: list[tuple[float, float]] = []  # per image: mean Huber loss before, after
        self.ba_report: Optional[dict] = None  # what cameras.final_ba did (stages.FinalAdjustment)
        self.ba_s = self.ba_splats_s = 0.0  # seconds in it and in the splat-only steps after it
        self.splat_tracks_s = 0.0  # of ba_s, making the splats' tracks (stages.FinalAdjustment)

    def _restart_points(self) -> tuple[torch.Tensor, torch.Tensor]:
        """[P,3] points and [P,3] colours a restart seeds from (``splats.restart_points``)."""
        if self.cfg.splats.restart_points == "model":
            return self.seed_points
        if self.cfg.splats.restart_points == "splats":
            return self._splat_seeds()
        rec = retriangulated(with_cameras(self.scene.reconstruction, viewmats=self.cams.export_viewmats(),
                                          intrinsics=self.cams.export_intrinsics()))
        if len(rec.points3D) < 0.5 * len(self.seed_points[0]):  # the cameras lost the tracks: keep the model's
            return self.seed_points
        return points3d(rec)

    def _splat_seeds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The model's points and up to ``splats.restart_splat_points`` centres of the current
        splats with opacity > 0.5 (their colour from SH band 0), chosen by a generator of the seed
        and the step: [P,3] points, [P,3] colours."""
        xyz, rgb = self.seed_points
        with torch.no_grad():
            rows = (self.splats.opacities > 0.5).nonzero().squeeze(1)
            n = min(len(rows), self.cfg.splats.restart_splat_points)
            if n == 0:
                return xyz, rgb
            g = torch.Generator().manual_seed(self.cfg.optim.seed * 1_000_003 + self.step)
            rows = rows[torch.randperm(len(rows), generator=g)[:n]].sort().values
            means = self.splats.means.detach()[rows].to(xyz.dtype)
            colours = sh0_to_rgb(self.splats.sh0.detach()[rows, 0]).clamp(0.0, 1.0).to(rgb.dtype)
        return torch.cat([xyz, means]), torch.cat([rgb, colours])

    def undistort_to(self, K: Optional[Mapping[int, Sequence[float]]]) -> None:
        """The photos undistorted to the intrinsics ``K`` (camera id -> full-resolution fx, fy, cx,
        cy), or to the model's where None; the loss's cached pixel weights follow."""
        changed = False
        for cid in sorted(self.scene.cameras):
            changed |= self.scene.undistort_with(cid, self.scene.cameras[cid].full_intrinsics if K is None else K[cid])
        if changed:
            self._weight_cache.clear()

    def reundistort(self) -> None:
        """With ``data.reundistort``, the photos undistorted afresh about the current intrinsics."""
        if self.cfg.data.reundistort:
            K = self.cams.camera_intrinsics().detach()
            self.undistort_to({cid: K[k].tolist() for k, cid in enumerate(sorted(self.scene.cameras))})

    def _seed_splats(self, xyz: Optional[torch.Tensor] = None, rgb: Optional[torch.Tensor] = None) -> Splats:
        s = self.cfg.splats
        xyz, rgb = self.seed_points if xyz is None else (xyz, rgb)
        return Splats.from_points(xyz, rgb, sh_degree=s.sh_degree, init_opacity=s.init_opacity, knn=s.knn,
                                  init_scale=s.init_scale)

    def restart_splats(self) -> None:
        """Splats seeded afresh from the SfM points, with a fresh optimiser and densification
        statistics; the cameras, their optimiser, the background and the exposure are kept."""
        self.splats = self._seed_splats(*self._restart_points())
        if self.track_term is not None:
            self.track_term.retriangulate(self.cams.viewmats().detach())
        self.opt = self._splat_optimizer()
        self.densifier.restart(len(self.splats))

    def _splat_optimizer(self) -> Adam:
        s = self.cfg.splats
        lrs = {"means": s.lr_means, "log_scales": s.lr_scales, "quats": s.lr_quats,
               "opacity_logits": s.lr_opacity, "sh0": s.lr_sh0, "shN": s.lr_shN}
        groups = self.splats.param_groups(lrs, self.scene_scale)
        if s.learn_background:
            groups.append({"params": [self.background], "lr": 1e-2, "name": "background"})
        return Adam(groups, eps=1e-15)

    # --- one view ----------------------------------------------------------------------------
    def target_image(self, index: int, factor: int) -> torch.Tensor:
        if factor == 1:
            return self.scene.image(index)
        level = _pyramid_level(factor)
        if level is not None:
            return self.scene.pyramid(index, level + 1)[level]
        img = self.scene.image(index)  # a factor that is no power of two: area resampling
        h, w = img.shape[:2]
        size = (max(1, round(h / factor)), max(1, round(w / factor)))
        return F.interpolate(img.permute(2, 0, 1)[None], size=size, mode="area")[0].permute(1, 2, 0)

    def render_view(self, index: int, factor: int = 1, *, refined: bool = True, sh_degree=None):
        """(render output, target image, rendered colour) of image ``index`` at a pyramid factor."""
        target = self.target_image(index, factor)
        h, w = target.shape[:2]
        if refined:
            V, K = self.cams(index, size=(w, h))
        else:  # the input cameras
            V, K = self.cams.viewmats0[index], self.scene.intrinsics(index, size=(w, h))
        degree = self.splats.sh_degree if sh_degree is None else sh_degree
        out = render(*self.splats.render_args(), V.float().contiguous(), K.float().contiguous(), w, h,
                     self.background, sh_degree=degree, antialiased=self.cfg.splats.antialiased)
        img = out.image
        if self.exposure is not None:
            E = self.exposure[index] + torch.eye(3, 4)
            img = img @ E[:, :3].T + E[:, 3]
        return out, target, img

    def loss_weights(self, index: int, factor: int, target: torch.Tensor):
        """(L1, SSIM) pixel weights [h,w,1] of image ``index``'s ``target`` [h,w,3] at a pyramid
        factor, or None where its camera is not undistorted: 0 where the undistorted photo is
        (partly) filled from outside the photo (its black margin), and for SSIM also where its
        window reaches such a pixel."""
        cam = self.scene.camera_of(index)
        if not (cam.distorted and self.cfg.optim.mask_invalid):
            return None
        key = (cam.camera_id, factor)
        if key not in self._weight_cache:
            mask = self.scene.valid_mask(cam.camera_id)[None, None]
            if factor != 1:  # the pyramid's own filter, so a margin blurred into a pixel counts
                from kornia.geometry.transform import build_pyramid

                level = _pyramid_level(factor)
                if level is not None:
                    mask = build_pyramid(mask, level + 1)[level]
                else:
                    mask = F.interpolate(mask, size=target.shape[:2], mode="area")
            valid = (mask > 0.999).float()
            r = _SSIM_WINDOW // 2
            inner = 1 - F.max_pool2d(1 - valid, _SSIM_WINDOW, stride=1, padding=r)
            self._weight_cache[key] = (valid[0].permute(1, 2, 0), inner[0].permute(1, 2, 0))
        return self._weight_cache[key]

    def loss(self, img: torch.Tensor, target: torch.Tensor, weights=None) -> torch.Tensor:
        """The photometric loss of a render [H,W,3] against its target; ``weights`` as :meth:`loss_weights`."""
        o = self.cfg.optim
        diff = (img - target).abs()
        loss = o.l1_weight * (diff.mean() if weights is None else _weighted_mean(diff, weights[0]))
        if o.ssim_weight > 0:
            loss = loss + o.ssim_weight * (1 - _ssim(img, target, None if weights is None else weights[1]))
        return loss

    # --- the loop ----------------------------------------------------------------------------
    def set_lrs(self, step: int) -> None:
        steps = self.cfg.optim.steps
        frac = step / max(1, steps - 1)
        for g, lr in zip(self.opt.param_groups, self.base_lrs):
            if g.get("name") == "means":  # 3DGS: positions decay 100x over the run
                g["lr"] = 0.0 if step < self.cfg.splats.hold_means_until else lr * (0.01 ** frac)
        if self.cam_opt is not None:
            w = self.cfg.cameras.warmup
            f = (step - w) / max(1, steps - 1 - w)
            decay = self.cfg.cameras.lr_decay ** min(max(f, 0.0), 1.0)
            for g, lr in zip(self.cam_opt.param_groups, self.cam_base_lrs):
                g["lr"] = lr * decay

    def finite_grads(self) -> bool:
        params = list(self.splats.parameters()) + list(self.cams.parameters()) + [self.background]
        if self.exposure is not None:
            params.append(self.exposure)
        # max |g| is finite exactly when every element is (amax propagates NaN): 2 passes, not 5
        return all(p.grad is None or p.grad.numel() == 0 or bool(torch.isfinite(p.grad.abs().amax())) for p in params)

    def _trained_parameters(self) -> list[torch.Tensor]:
        """Every tensor a step may change, in a fixed order (the ranks average their gradients in it)."""
        ps = [*self.splats.parameters(), self.background, *self.cams.parameters()]
        return ps + ([self.exposure] if self.exposure is not None else [])

    def zero_grad(self) -> None:
        self.opt.zero_grad(set_to_none=True)
        if self.cam_opt is not None:
            self.cam_opt.zero_grad(set_to_none=True)
        if self.exposure is not None:
            self.exp_opt.zero_grad(set_to_none=True)

    def train_step(self, step: int, index: int, splats_only: bool = False) -> dict:
        """One step on image ``index``; ``splats_only``: the cameras and the densification held."""
        cfg = self.cfg
        factor = cfg.optim.pyramid_factor(step)
        degree = active_sh_degree(step, cfg.splats.sh_every, cfg.splats.sh_degree)
        self.set_lrs(step)
        out, target, img = self.render_view(index, factor, sh_degree=degree)
        loss = self.loss(img, target, self.loss_weights(index, factor, target))
        if self.track_term is not None and not splats_only:
            row = self.cams.camera_index[index]
            loss = loss + cfg.cameras.track_weight * self.track_term.cost(
                index, self.cams.viewmat(index), self.cams.camera_intrinsics()[row])
        extra = self.densifier.loss_term(self.splats)
        if extra is not None:
            loss = loss + extra
        self.zero_grad()
        loss.backward()
        self.world.mean_grads(self._trained_parameters())
        info = {"step": step, "image": index, "loss": float(loss.detach()), "factor": factor, "sh_degree": degree}
        if not (math.isfinite(info["loss"]) and self.finite_grads()):
            self.reject(step, index, "non-finite loss or gradient")
            self.zero_grad()
            info["skipped"] = True
            return info
        self.densifier.after_backward(self.splats, out, (target.shape[1], target.shape[0]))
        self.opt.step()
        if not splats_only and self.cam_opt is not None and step >= cfg.cameras.warmup \
                and not self._held_after_restart(step):
            if not self.step_cameras(self.cam_opt, step):
                info["skipped"] = True
        if self.exposure is not None:
            self.exp_opt.step()
        if not splats_only:
            self._densify(step)
        with torch.no_grad():
            info["psnr"] = psnr(img.detach().clamp(0, 1), target)
        info["gaussians"] = len(self.splats)
        return info

    def step_cameras(self, opt: Adam, step: int) -> bool:
        """One camera optimiser step; images it throws behind the scene are put back (False). The
        intrinsics of cameras seen by one image hold still while ``_lone_held``."""
        before = self.cams.pose_delta.detach().clone()
        held = []
        mask = self._intrinsics_held(step)
        if bool(mask.any()):
            # no gradient, and their values put back after the step: Adam's momentum from before a
            # splat restart would move them otherwise
            for p in (self.cams.log_focal_delta, self.cams.pp_delta):
                if p.grad is not None:
                    p.grad[mask] = 0
                held.append((p, p.detach()[mask].clone()))
        opt.step()  # momentum moves every image, not only this one: check them all
        with torch.no_grad():
            for p, value in held:
                p[mask] = value
        behind = self.behind_the_scene()
        if not behind.any():
            return True
        with torch.no_grad():
            self.cams.pose_delta[behind] = before[behind]
        self.reject(step, int(behind.nonzero()[0]), "camera driven behind the scene")
        return False

    def _intrinsics_held(self, step: int) -> torch.Tensor:
        """[C] bool: the cameras whose intrinsics hold at ``step``: every one before
        ``cameras.intrinsics_from``, and those one image sees while :meth:`_lone_held`."""
        if step < self.cfg.cameras.intrinsics_from:
            return torch.ones_like(self.lone_cameras)
        return self.lone_cameras if self._lone_held(step) else torch.zeros_like(self.lone_cameras)

    def _last_restart(self, step: int) -> Optional[int]:
        """The latest splat restart at or before ``step``, or None before the first."""
        return max([r for r in self.restart_steps if r <= step], default=None)

    def _held_after_restart(self, step: int) -> bool:
        """Whether every camera holds at ``step``: within ``cameras.restart_hold`` steps of a restart."""
        last = self._last_restart(step)
        return last is not None and step - last < self.cfg.cameras.restart_hold

    def _lone_held(self, step: int) -> bool:
        """Whether the intrinsics of cameras seen by one image hold at ``step``: for
        ``cameras.lone_camera_warmup`` steps after the splats start, at step 0 or at a restart."""
        if not bool(self.lone_cameras.any()):
            return False
        start = self._last_restart(step) or 0
        return step - start < self.cfg.cameras.lone_camera_warmup

    def reject(self, step: int, index: int, why: str) -> None:
        """Record a rejected step; many in a short while stop the run with a diagnosis."""
        name = self.scene.images[index].name
        self.skipped.append({"step": step, "image": name, "why": why})
        recent = [s for s in self.skipped if s["step"] > step - 20]
        if len(recent) >= 10:
            raise NumericalError(f"{why} at step {step} on image {name} (10 of the last 20 steps rejected)")

    @torch.no_grad()
    def behind_the_scene(self, index: Optional[int] = None) -> torch.Tensor:
        """[N] bool (or [1] for image ``index`` alone): images whose camera now sees less than half
        the share of the sparse points in front of it that its input camera saw (a pose step threw
        it through or behind the scene)."""
        if index is None:
            V, front0 = self.cams.viewmats(), self.front0
        else:
            V, front0 = self.cams.viewmat(index)[None], self.front0[index:index + 1]
        return self._front_share(V) < 0.5 * front0

    def _front_share(self, V: torch.Tensor) -> torch.Tensor:
        z = torch.einsum("pk,nk->np", self.probe, V[:, 2, :3]) + V[:, 2, 3:]  # [N, P] depths
        return (z > 0).double().mean(1)

    def _densify(self, step: int) -> None:
        s = self.cfg.splats
        if step < s.densify_from or step > s.densify_until:
            return
        if (step - s.densify_from) % s.densify_every or step == s.densify_from:
            return
        self.densifier.synchronize(self.world)
        self.densifier.densify(self.splats, self.opt, step, self.scene_scale)

    @torch.no_grad()
    def evaluate(self, refined: bool = True) -> dict:
        """Loss and PSNR of every image at the working resolution (no training). Data-parallel
        workers each evaluate every size-th image and exchange the figures (every worker holds the
        same state, so each image's figures are those any worker would compute)."""
        done = {}
        for i in range(self.world.rank, len(self.scene), self.world.size):
            _, target, img = self.render_view(i, 1, refined=refined)
            done[i] = (float(self.loss(img, target, self.loss_weights(i, 1, target))), psnr(img.clamp(0, 1), target))
        if self.world.size > 1:
            for part in self.world.gather(done):
                done.update(part)
        losses = [done[i][0] for i in range(len(self.scene))]
        psnrs = [done[i][1] for i in range(len(self.scene))]
        return {"loss": float(np.mean(losses)), "psnr": float(np.mean(psnrs)),
                "per_image_psnr": psnrs}

    def run(self, *, checkpoint: Optional[Callable] = None) -> RefineResult:
        """Train from ``self.step`` (0, or where a loaded checkpoint stopped) to the end.

        ``checkpoint(refiner)`` is called every ``run.checkpoint_every`` steps and when
        ``request_stop()`` was called (e.g. by a signal handler); a stop then raises
        :class:`Interrupted` after the checkpoint is written. After the steps (polish, pose LM,
        final adjustment, splat fit, evaluation) a stop is honoured between the phases and between
        the images or steps of one; its checkpoint is the state at the end of the steps
        (:meth:`resume_state`), from which a resumed run does those phases again.
        """
        cfg = self.cfg
        n = len(self.scene)
        t0 = time.perf_counter() - self.elapsed
        every = cfg.run.checkpoint_every
        while self.step < cfg.optim.steps:
            step = self.step
            if step == cfg.cameras.warmup and self.warmup_eval is None:
                self.warmup_eval = self.evaluate(refined=False)
            if step in self.restart_steps:  # at the step's start: a checkpoint of step S resumes before it
                self.reundistort()
                self.restart_splats()
            if self.polish.due_at(self, step):
                self.polish.run_at(self, step)
            picks = []
            for _ in range(self.world.size):  # one image per rank, the same draws on every rank
                if not self.order:
                    self.order = torch.randperm(n, generator=self.gen).tolist()
                picks.append(self.order.pop())
            info = self.train_step(step, picks[self.world.rank])
            self.step = step + 1
            self.elapsed = time.perf_counter() - t0
            info["elapsed_s"] = self.elapsed
            if self.on_step is not None:
                self.on_step(self, info)
            if self.progress is not None:
                self.progress(info)
            stop = self._agreed_stop()  # every rank stops at the same step
            if checkpoint is not None and (stop or (every and self.step % every == 0 and self.step < cfg.optim.steps)):
                checkpoint(self)
            if stop:
                raise Interrupted(f"stopped at step {self.step} of {cfg.optim.steps}")
        if self.world.size > 1:  # the ranks took the same steps: a difference here is a bug
            state = torch.cat([p.detach().double().reshape(-1) for p in self._trained_parameters()])
            if not self.world.same_everywhere(state):
                raise RuntimeError("the data-parallel workers' states differ after the steps")
        # a stop from here on checkpoints the end of the steps (the phases below change the state;
        # --resume does them again from there)
        self._end_state = copy.deepcopy(self.state_dict()) if checkpoint is not None else None
        self._checkpoint = checkpoint
        self.check_stop("after the steps")
        if self.warmup_eval is None:
            self.warmup_eval = self.evaluate(refined=False)
        for stage in self.stages:
            if stage.due(self):
                stage.run(self)
                self.elapsed = time.perf_counter() - t0
            if stage.stop_after:
                self.check_stop(stage.stop_after)
        return self.finish(self.elapsed)

    def stage(self, name: str):
        """The stage of ``Refiner.stages`` called ``name`` (``posesplat.stages``: "camera polish",
        "pose LM", "final adjustment", "splat re-fit"), e.g. to wrap one of its methods."""
        for st in self.stages:
            if st.name == name:
                return st
        raise KeyError(f"no stage {name!r}; the stages: {[st.name for st in self.stages]}")

    def final_ba_moves(self) -> tuple[bool, bool]:
        """(poses, focal lengths) that ``cameras.final_ba`` re-adjusts to the tracks in this run."""
        c = self.cfg.cameras
        if c.final_ba == "none" or self.cam_opt is None or self.step < c.warmup or self.mostly_lone:
            return False, False
        poses = c.poses and bool(self.cams.pose_free.any())
        focal = c.final_ba in ("poses+focal", "all") and c.focal and bool(self.cams.intr_free.any())
        return poses, focal

    def request_stop(self) -> None:
        """Ask the loop to write a checkpoint and stop after the current step (signal-safe); after
        the steps, at the next phase, image or step of a phase."""
        self._stop = True

    @property
    def stop_requested(self) -> bool:
        return self._stop

    def _agreed_stop(self) -> bool:
        """Whether to stop here, the same answer on every rank (a collective where there are several).
        The flag is read once: a signal handled as the collective returns counts at the next check
        instead of being overwritten by the agreed "go on"."""
        stop = self._stop
        if self.world.size > 1:
            stop = self.world.any(stop)
            self._stop = self._stop or stop
        return stop

    def check_stop(self, where: str) -> None:
        """After the steps: on a stop, checkpoint (the end of the steps) and raise Interrupted.
        Data-parallel ranks agree on it (a collective: every rank calls it at the same points),
        since a signal reaches them at different moments."""
        if self._agreed_stop():
            if self._checkpoint is not None:
                self._checkpoint(self)
            raise Interrupted(f"stopped {where}, after all {self.cfg.optim.steps} steps")

    def resume_state(self) -> dict:
        """The state a checkpoint holds now: :meth:`state_dict` during the steps; after them (once
        :meth:`run` ended its loop) the state at the end of the steps, which the phases after
        them change but --resume does again."""
        return self._end_state if self._end_state is not None else self.state_dict()

    # --- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything the loop needs to continue bit for bit: plain tensors, numbers, lists, dicts
        (loadable with ``torch.load(weights_only=True)``)."""
        return {
            "format": 1, "step": self.step, "elapsed": self.elapsed, "order": list(self.order),
            "splats": {k: v.detach().clone() for k, v in self.splats.params().items()},
            "background": self.background.detach().clone(),
            "opt": self.opt.state_dict(),
            "cams": self.cams.state_dict(),
            "cam_opt": self.cam_opt.state_dict() if self.cam_opt is not None else None,
            "exposure": self.exposure.detach().clone() if self.exposure is not None else None,
            "exp_opt": self.exp_opt.state_dict() if self.exposure is not None else None,
            # each rank's own statistics since the last densification (summed only then)
            "densifier": (self.densifier.state_dict() if self.world.size == 1
                          else {"ranks": self.world.gather(self.densifier.state_dict())}),
            "gen": self.gen.get_state(),
            "skipped": self.skipped, "warmup_eval": self.warmup_eval, "polish_s": self.polish_s,
            "lm_s": self.lm_s,
            "undistort": {int(cid): list(self.scene.undistortion_intrinsics(cid)) for cid in sorted(self.scene.cameras)},
            # the track term's points, triangulated afresh at each restart
            "track_points": self.track_term.X.clone() if self.track_term is not None else None,
        }

    def load_state_dict(self, st: dict) -> None:
        if st.get("format") != 1:
            raise ValueError("unknown checkpoint format")
        self.splats = Splats(**{k: v for k, v in st["splats"].items()})
        with torch.no_grad():
            self.background.copy_(st["background"])
        self.opt = self._splat_optimizer()
        self.opt.load_state_dict(st["opt"])
        self.cams.load_state_dict(st["cams"])
        if self.cam_opt is not None:
            self.cam_opt.load_state_dict(st["cam_opt"])
        if self.exposure is not None:
            with torch.no_grad():
                self.exposure.copy_(st["exposure"])
            self.exp_opt.load_state_dict(st["exp_opt"])
        dens = st["densifier"]
        ranks = len(dens["ranks"]) if isinstance(dens, dict) and "ranks" in dens else 1
        if ranks != self.world.size:
            raise InputError(f"the checkpoint was written by {ranks} worker(s); resume with --workers {ranks}")
        self.densifier.load_state_dict(dens["ranks"][self.world.rank] if ranks > 1 else dens)
        self.gen.set_state(st["gen"])
        self.step, self.elapsed, self.order = int(st["step"]), float(st["elapsed"]), list(st["order"])
        self.skipped, self.warmup_eval = list(st["skipped"]), st["warmup_eval"]
        self.polish_s = float(st.get("polish_s", 0.0))
        self.lm_s = float(st.get("lm_s", 0.0))
        if "undistort" in st:
            self.undistort_to({int(cid): K for cid, K in st["undistort"].items()})
        if self.track_term is not None and st.get("track_points") is not None:
            self.track_term.X = st["track_points"].clone()

    @torch.no_grad()
    def finish(self, train_s: float) -> RefineResult:
        """Evaluate, remove the similarity gauge and build the result. The splats are moved with
        the gauge (into the input's frame) but ``self.cams`` is not: render from
        ``RefineResult.viewmats`` afterwards, not with ``render_view``."""
        scene = self.scene
        final = self.evaluate(refined=True)
        self.undistort_to(None)  # the input cameras are scored on the photos as they undistort them
        input_cams = self.evaluate(refined=False)
        V_in = torch.stack([torch.from_numpy(image_pose(scene.input_reconstruction, im.image_id)) for im in scene.images])
        V1 = self.cams.viewmats()
        # remove the similarity gauge: align the refined centres onto the input's
        sim = camera_similarity(V1, V_in)  # umeyama on the centres (2 images: their axes too)
        s, R, t = float(sim.scale), torch.as_tensor(sim.rotation), torch.as_tensor(sim.translation)
        V = apply_sim3(V1, s, R, t)
        _transform_splats(self.splats, s, R, t)
        K0 = torch.tensor([pinhole_intrinsics(scene.input_reconstruction.camera(cid)) for cid in sorted(scene.cameras)],
                          dtype=torch.float64)  # the input's, before any adjustment
        K1 = self.cams.camera_intrinsics()
        viewmats = {im.image_id: V[k].numpy() for k, im in enumerate(scene.images)}
        intrinsics = {cid: tuple(float(v) for v in K1[k]) for k, cid in enumerate(sorted(scene.cameras))}
        D = V @ torch.linalg.inv(V_in)
        rot = rotation_angle_deg(D[:, :3, :3])
        shift = torch.linalg.norm(camera_centres(V) - camera_centres(V_in), dim=1)
        images = [{"image_id": im.image_id, "name": im.name, "rotation_deg": float(rot[k]),
                   "translation": float(shift[k]), "translation_rel": float(shift[k]) / self.scene_size,
                   "psnr_before": self.warmup_eval["per_image_psnr"][k], "psnr_after": final["per_image_psnr"][k]}
                  for k, im in enumerate(scene.images)]
        cameras = []
        for k, cid in enumerate(sorted(scene.cameras)):
            cameras.append({"camera_id": cid, "model": scene.cameras[cid].model,
                            "before": dict(zip(("fx", "fy", "cx", "cy"), map(float, K0[k]))),
                            # where the photometric fit started: the initial adjustment's, else the input's
                            "start": dict(zip(("fx", "fy", "cx", "cy"), map(float, self.cams.intrinsics0[k]))),
                            "after": dict(zip(("fx", "fy", "cx", "cy"), map(float, K1[k])))})
        reproj_before = reprojection_errors(scene.input_reconstruction)
        reproj_after = reprojection_errors(scene.reconstruction, viewmats=viewmats, intrinsics=intrinsics)
        report = {
            "images": images,
            "cameras": cameras,
            "photometric": {
                "before": {"loss": self.warmup_eval["loss"], "psnr": self.warmup_eval["psnr"],
                           "what": "input cameras, splats after the warm-up"},
                "after": {"loss": final["loss"], "psnr": final["psnr"], "what": "refined cameras, final splats"},
                "input_cameras_final_splats": {"loss": input_cams["loss"], "psnr": input_cams["psnr"]},
            },
            # "retriangulated": the points re-fitted to the cameras first, so the figure judges the
            # cameras alone (consistency with the feature tracks), not the SfM points they came with
            "reprojection_px": {"before": reproj_before, "after": reproj_after,
                                "before_retriangulated": retriangulated_reprojection_errors(scene.input_reconstruction),
                                "after_retriangulated": retriangulated_reprojection_errors(
                                    scene.reconstruction, viewmats=viewmats, intrinsics=intrinsics)},
            "gauge": {"scale": s, "rotation_deg": float(rotation_angle_deg(R[None])[0]),
                      "translation": float(torch.linalg.norm(t))},
            "iterations": self.cfg.optim.steps,
            "mostly_lone_cameras": self.mostly_lone,  # then no restarts and no final_ba
            "splat_restarts": self.restart_steps,
            "initial_ba": self.initial_ba_report,
            "final_ba": self.ba_report,
            "skipped_steps": self.skipped,
            "gaussians": len(self.splats),
            "background": [float(v) for v in self.background.detach()],  # the colour behind the splats
            "conditioning_px_per_unit": self.hints,
            "time_s": {"keypoints": self.keypoints_s, "initial_ba": self.initial_ba_s - self.keypoints_s, "train": train_s, "camera_polish": self.polish_s, "camera_lm": self.lm_s,
                       "final_ba": self.ba_s - self.splat_tracks_s, "splat_tracks": self.splat_tracks_s,
                       "final_ba_splats": self.ba_splats_s,
                       "communication": self.world.comm_s},  # in the data-parallel collectives
            # the final pose Levenberg-Marquardt (cameras.lm_iterations): mean Huber loss of the
            # photometric residual over the images it moved, before and after (null: it did not run)
            "pose_lm": {"iterations": self.cfg.cameras.lm_iterations, "images": len(self.lm_costs),
                        "loss_before": _finite_mean([b for b, _ in self.lm_costs]),
                        "loss_after": _finite_mean([a for _, a in self.lm_costs])},
        }
        return RefineResult(viewmats=viewmats, intrinsics=intrinsics, splats=self.splats,
                            background=self.background.detach().clone(), report=Report(**report))
