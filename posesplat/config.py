"""Typed, validated configuration for ``refine-cameras`` and for experiments.

A run config is a `Config` of six sections (``data``, ``splats``, ``cameras``, ``optim``, ``run``,
``rerun``), each a dataclass whose fields are the YAML keys. ``configs/default.yaml`` lists every key
with its default and meaning. A YAML file may give any subset of the keys: it is merged over the
defaults.

Strictness (the same for files, ``--set`` overrides and experiment files):

* an unknown key anywhere is an error naming its dotted path, e.g.
  ``unknown config key 'optim.stepz' in configs/x.yaml (did you mean 'optim.steps'?)``;
* a value of the wrong type names the key, the expected and the got type, e.g.
  ``config key 'optim.steps' expects int, got str ('abc') in configs/x.yaml``. ``bool`` is never
  taken for a number, and a float is never taken for an int; an int is taken for a float, and so
  is a string that is a plain decimal number (PyYAML reads ``5e-3`` as a string, YAML 1.2 as a
  float);
* ranges are checked, e.g. ``config key 'optim.steps' must be > 0, got 0 in configs/x.yaml``.

All errors are `ConfigError`, a `ValueError` (and a `posesplat.errors.InputError`, so the command
line prints it and exits with status 2) whose message is one line naming the file or the ``--set``
item it is about.

Coarse to fine (``optim.coarse_to_fine``, ``optim.coarse_to_fine_switch``): the factors are relative
to ``data.downscale`` (factor 2 with downscale 4 renders at 1/8 of full resolution). With
``coarse_to_fine_switch: []`` (the default) the steps are split into equal parts, one per factor
(level ``i`` of ``n`` starts at step ``i * steps // n``); otherwise ``coarse_to_fine_switch`` gives
the steps at which each next level starts: ``len(coarse_to_fine) - 1`` strictly increasing steps in
``(0, steps)``. ``OptimConfig.pyramid_levels()`` / ``pyramid_factor(step)`` and
``Config.downscale_at(step)`` compute the schedule so that no caller re-derives it.

Over 500 lines: most of it is the six sections' fields, each with its range and its meaning (what
``refine-cameras config --list`` prints); the merge and check code is kept (rather than pydantic or
tyro) for its one-line messages naming the file or ``--set`` item, with a "did you mean".
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import math
import os
import re
import reprlib
import stat
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from .errors import InputError, file_kind

__all__ = [
    "ConfigError",
    "DataConfig",
    "SplatsConfig",
    "CamerasConfig",
    "OptimConfig",
    "RunConfig",
    "RerunConfig",
    "Config",
    "SceneSpec",
    "NoiseSpec",
    "VariantSpec",
    "ExperimentConfig",
    "load_config",
    "config_from_dict",
    "apply_overrides",
    "to_dict",
    "dump_yaml",
    "load_experiment",
    "DEFAULT_CONFIG_PATH",
]

#: ``configs/default.yaml`` of this source tree (the default ``base`` of an experiment).
DEFAULT_CONFIG_PATH = str(Path(__file__).resolve().parent.parent / "configs" / "default.yaml")


class ConfigError(InputError, ValueError):
    """An invalid configuration. The message is one line and names the file or ``--set`` item.

    ``.key`` is the dotted key it is about (or None) and ``.source`` the file / ``--set`` item (or
    None).
    """

    def __init__(self, message: str, *, key: str | None = None, source: str | None = None):
        super().__init__(message)
        self.key = key
        self.source = source
        self.path = source


# ------------------------------------------------------------------------------------------------
# Schema
# ------------------------------------------------------------------------------------------------


# Every number has its range here, in one place: ``_f(default, lo, hi)`` puts it in the field's
# metadata; `check_ranges` checks every field (each element of a list) against it, and
# `key_ranges` lists them for the docs (configs/default.yaml and the README give the same ranges).
MAX_STEPS = 1_000_000  # optimisation steps and every key counted in steps
MAX_LR = 1e9  # any learning rate (large ones diverge, and the run stops with a diagnosis)
MAX_SEED = 2**32 - 1


def _f(default: Any = dataclasses.MISSING, lo: float | None = None, hi: float | None = None, *,
       lo_open: bool = False, hi_open: bool = False, factory: Any = None) -> Any:
    """A dataclass field with its default and its range (``lo``/``hi`` None: unbounded that side;
    for a list, the range of each element)."""
    md = {"range": (lo, hi, lo_open, hi_open)}
    if factory is not None:
        return field(default_factory=factory, metadata=md)
    return field(default=default, metadata=md)


@dataclass
class DataConfig:
    # images are rendered at 1/downscale of full resolution; 0 = auto: the largest power of two that
    # leaves the model's largest camera at least `min_long_side` px on its long side (1920x1080 photos:
    # 4; 800x600: 2). Too few pixels cost accuracy: 800x600 photos at 4 (200x150) leave the rotations
    # 2x and the photometric principal point 2x further off than at 2 (benchmarks/sfm_truth.py)
    downscale: float = _f(0.0, 0.0, 100.0)
    min_long_side: int = _f(400, 1, 1_000_000)  # px, with downscale 0
    cache_mb: int = _f(1024, 0, 1 << 20)  # bound of the decoded-image cache
    max_images: int = _f(0, 0, 1_000_000)  # 0 = all
    # undistorted photos are re-made with the refined intrinsics at each splat restart and after the
    # final adjustment: the distortion is taken about the camera's fx, fy, cx, cy
    reundistort: bool = False

    def _check(self, c: _Checker) -> None:
        if 0 < self.downscale < 1:
            c.fail("downscale", f"must be 0 (auto) or at least 1, got {self.downscale:g}")


@dataclass
class SplatsConfig:
    sh_degree: int = _f(3, 0, 3)
    sh_every: int = _f(400, 0, MAX_STEPS, lo_open=True)  # raise the active SH degree every N steps
    init_opacity: float = _f(0.1, 0.0, 1.0, lo_open=True, hi_open=True)
    knn: int = _f(3, 0, 64, lo_open=True)
    # factor on the kNN scale of the seeded Gaussians: blobs as wide as the gaps between sparse
    # points render the scene fatter than it is, and the focal length shrinks to match (demo)
    init_scale: float = _f(1.0, 0.0, 1000.0, lo_open=True)
    strategy: Literal["3dgs", "mcmc", "none"] = "3dgs"
    densify_from: int = _f(200, 0, MAX_STEPS)
    densify_until: int = _f(2500, 0, MAX_STEPS)  # the splats of the last restart (2000) densify too
    densify_every: int = _f(100, 0, MAX_STEPS, lo_open=True)
    grad_threshold_ndc: float = _f(0.0002, 0.0, 1000.0, lo_open=True)  # 3DGS units: |d loss / d mean2d| per NDC unit
    prune_opacity: float = _f(0.005, 0.0, 1.0, hi_open=True)
    max_gaussians: int = _f(150000, 0, 10_000_000, lo_open=True)
    opacity_reset_every: int = _f(0, 0, MAX_STEPS)  # 0 = never
    learn_background: bool = True  # a learned constant colour behind the splats
    # the 0.3 px^2 blur keeps each Gaussian's weight (Mip-Splatting's 2D filter): renders at a lower
    # resolution then match the photos area-downsampled, instead of fattening sub-pixel splats
    antialiased: bool = False
    lr_means: float = _f(1.6e-4, 0.0, MAX_LR)
    hold_means_until: int = _f(0, 0, MAX_STEPS)  # splat centres stay where they are (the SfM points) before this step
    # steps at which the splats start again from the SfM points (cameras, background, exposure kept):
    # splats grown on the input's camera errors lock part of them in; fresh ones let the cameras go on
    # (steps at or after optim.steps are ignored, as densify_until past the end is)
    restart_at: list[int] = _f(lo=1, hi=MAX_STEPS, factory=lambda: [300, 600, 900, 1200, 1500, 2000])
    # what a restart seeds from: the model's points, or its tracks triangulated afresh from the
    # current cameras (so the splats stop re-learning the geometry of the input's camera errors)
    # ("splats": the model's points plus up to restart_splat_points centres of the current splats
    # with opacity > 0.5, so the fresh splats start on the surfaces the photos have shown)
    restart_points: Literal["model", "retriangulated", "splats"] = "model"
    restart_splat_points: int = _f(20000, 0, 10_000_000)
    lr_scales: float = _f(5e-3, 0.0, MAX_LR)
    lr_quats: float = _f(1e-3, 0.0, MAX_LR)
    lr_opacity: float = _f(5e-2, 0.0, MAX_LR)
    lr_sh0: float = _f(2.5e-3, 0.0, MAX_LR)
    lr_shN: float = _f(1.25e-4, 0.0, MAX_LR)

    def _check(self, c: _Checker) -> None:
        if self.densify_until < self.densify_from:
            c.fail(
                "densify_until",
                f"must be >= splats.densify_from ({self.densify_from}), got {self.densify_until}",
            )
        prev = 0
        for i, step in enumerate(self.restart_at):
            if step <= prev:
                c.fail(f"restart_at[{i}]", f"must be strictly increasing steps > 0, got {_short(self.restart_at)}")
            prev = step


@dataclass
class CamerasConfig:
    poses: bool = True
    focal: bool = True
    principal_point: bool = True
    tie_fx_fy: bool = False
    # before the photometric fit: one bundle adjustment on the model's tracks with the poses, the
    # points, the focal lengths, the principal points and the distortion free (as `poses`, `focal`,
    # `principal_point` allow; a camera one image alone sees keeps its intrinsics), moved back onto
    # the input's camera centres; the photos undistort with its distortion and the splats start
    # from its points. Not where most images have a camera of their own. none | all
    initial_ba: Literal["none", "all"] = "all"
    # before that: every track's keypoints moved to where the photos agree with its reference
    # keypoint (posesplat.keypoints: patch Gauss-Newton on the photos' intensities), so the
    # adjustment and the track term work on sub-pixel tracks instead of SIFT's; none | photometric
    keypoints: Literal["none", "photometric"] = "photometric"
    keypoint_patch_radius: int = _f(5, 1, 50)  # px: the aligned patch is (2r+1)^2 photo pixels
    keypoint_max_shift: float = _f(2.0, 0.0, 1000.0, lo_open=True)  # px: a keypoint that would move further stays
    keypoint_min_ncc: float = _f(0.8, -1.0, 1.0)  # a keypoint whose aligned patch correlates less stays
    # the plane a reference patch is mapped on into the other photos: facing its camera, or the
    # surface through the 16 nearest points (their least-variance axis); facing | points
    keypoint_plane: Literal["facing", "points"] = "facing"
    # the model's keypoints in the photometric loss too: this weight x the mean Huber cost (full-
    # resolution pixels, 2 px) of the image's reprojection residuals against its tracks' points
    # (held, triangulated afresh at each splat restart); pulls the cameras to the tracks where the
    # photos leave them free (demo, fox through SfM: the cameras end at the bundle adjustment's
    # figures instead of 0.3-2 px further off in the principal point; docs/accuracy.md). 0 = off
    track_weight: float = _f(0.05, 0.0, 1e6)
    fixed_images: list[str] = field(default_factory=list)  # image names held fixed
    fixed_cameras: list[int] = _f(lo=1, hi=2**32 - 1, factory=list)  # COLMAP camera ids held fixed
    warmup: int = _f(50, 0, MAX_STEPS)  # splat-only steps before the cameras move (longer: the splats absorb the camera errors)
    # a camera seen by one image only: its intrinsics wait this long (the poses do not), since
    # nothing but the splats holds such a focal length, and young splats let it drift with the depth
    lone_camera_warmup: int = _f(300, 0, MAX_STEPS)
    # steps after each splat restart during which every camera holds: the young splats pull the
    # cameras about (docs/accuracy.md, "last session"); 0 = the cameras go on through restarts
    restart_hold: int = _f(0, 0, MAX_STEPS)
    # every camera's focal length and principal point hold before this step (the poses move from
    # `warmup`): young splats drag the intrinsics along a direction the photos hardly pin (focal ~
    # depth, principal point ~ a common turn); 0 = from the warm-up
    intrinsics_from: int = _f(0, 0, MAX_STEPS)
    # Adam steps; with condition=true, in full-resolution pixels of point motion (so a run at another
    # downscale takes steps of the same size in the photos: 800x600 photos at 2 with 4's working-pixel
    # steps ended 2x further off in rotation, benchmarks/sfm_truth.py)
    lr_pose: float = _f(0.2, 0.0, MAX_LR)
    lr_focal: float = _f(0.4, 0.0, MAX_LR)
    lr_pp: float = _f(1.2, 0.0, MAX_LR)
    intrinsics_momentum: float = _f(0.98, 0.0, 0.9999)  # Adam beta1 of the focal and principal-point steps
    condition: bool = True  # scale steps so a unit step moves points ~1 full-resolution px for every parameter
    lr_decay: float = _f(0.1, 0.0, 1.0, lo_open=True)  # final lr / initial lr (exponential schedule), all groups
    # block steps: every N steps after the warm-up (and once at the end), `polish_epochs` epochs
    # of camera-only steps with the splats held, so the cameras reach the optimum of the current
    # splats before the splats adapt to them again; 0 = never
    polish_every: int = _f(0, 0, MAX_STEPS)
    polish_epochs: int = _f(3, 1, 1000)
    polish_intrinsics: bool = True  # the focal length and principal point move in those epochs too
    # after the last step (and the last polish): Levenberg-Marquardt iterations on each image's
    # pose with the splats held; 0 = none
    lm_iterations: int = _f(2, 0, 1000)
    # its Jacobian: exact, from one forward-mode pass of the renderer (render_jvp), or by central
    # differences of half a (conditioned) pixel (12 renders)
    lm_jacobian: Literal["exact", "differences"] = "exact"
    # the LM moves every camera's focal lengths and principal point too, jointly with all the
    # poses (the poses eliminated per image; exact Jacobians whatever lm_jacobian says)
    lm_intrinsics: bool = False
    # after that: the cameras re-adjusted to the model's own feature tracks (the aligned keypoints
    # where cameras.keypoints kept them), a bundle adjustment with the points triangulated from the
    # cameras and the distortion held; none | poses | poses+focal (principal points held where the
    # photometric fit put them) | all (those free too: it ends where the keypoints and the tracks
    # put the cameras, garden 0.044 deg / 0.18 px against 0.057 / 0.22 with none; docs/accuracy.md).
    # When it moves the poses, the pose LM above is skipped: the adjustment would overwrite it
    final_ba: Literal["none", "poses", "poses+focal", "all"] = "all"
    # with all, where the keypoint stage's keypoints were adopted: which keypoints the final poses
    # come from. aligned: those (as the intrinsics); input: the model's own, the poses re-adjusted
    # to them with every intrinsic held where the aligned keypoints put it (those pin the
    # intrinsics better but bend the path: through SfM, garden's translation 0.00037 -> 0.00027,
    # rotation 0.081 -> 0.074 deg; fox's 0.00159 -> 0.00144, 0.160 -> 0.161 deg; docs/accuracy.md)
    final_ba_keypoints: Literal["aligned", "input"] = "input"
    # with final_ba all: tracks from the splats added to the model's for the adjustment that frees
    # the intrinsics (posesplat.splat_tracks: this many corners per photo placed by the splats'
    # depth, projected into the other photos and aligned there on the photos), used where the
    # alignment keeps splat_tracks_min_kept of their observations or more. Through SfM, garden
    # 0.040 -> 0.017 deg, 0.46 -> 0.17 px (kept 92 %); fox kept 30 % and would have lost (pp 1.68 ->
    # 1.53-2.51 px), so it is not used there (docs/accuracy.md, 2026-12-24). 0 = none
    splat_tracks: int = _f(1000, 0, 1000000)
    splat_tracks_min_kept: float = _f(0.7, 0.0, 1.0)
    final_ba_splat_steps: int = _f(300, 0, MAX_STEPS)  # splat-only steps after it, cameras held, so the splats fit them
    # with poses+focal: a camera that one image alone sees (the others sharing theirs) takes its
    # principal point from the tracks too where they pin it to this 1-sigma (full-resolution px) or
    # better; the photos cannot tell it from a turn of that image. 0 = never
    lone_pp_from_tracks: float = _f(1.0, 0.0, 10000.0)

    def _check(self, c: _Checker) -> None:
        for i, name in enumerate(self.fixed_images):
            if not name:
                c.fail(f"fixed_images[{i}]", "must be a non-empty image name")
        c.unique("fixed_images")
        c.unique("fixed_cameras")

    @property
    def any_refined(self) -> bool:
        """Whether any camera parameter moves at all."""
        return self.poses or self.focal or self.principal_point


@dataclass
class OptimConfig:
    steps: int = _f(3000, 0, MAX_STEPS, lo_open=True)
    batch: int = _f(1, 0, 10000, lo_open=True)
    l1_weight: float = _f(0.8, 0.0, 1000.0)
    ssim_weight: float = _f(0.2, 0.0, 1.0)
    # pyramid factors relative to data.downscale (non-increasing); see the module docstring
    coarse_to_fine: list[int] = _f(lo=1, hi=64, factory=lambda: [2, 1])
    # [] = equal parts of the steps; else the steps at which each next level starts
    coarse_to_fine_switch: list[int] = _f(lo=1, hi=MAX_STEPS, factory=list)
    exposure: bool = False  # per-image affine colour compensation
    mask_invalid: bool = False  # leave the undistorted photos' margins filled from outside the photo out of the loss
    seed: int = _f(0, 0, MAX_SEED)
    threads: int = _f(0, 0, 1024)  # 0 = all cores

    def _check(self, c: _Checker) -> None:
        if self.l1_weight + self.ssim_weight <= 0:
            c.fail("l1_weight", "and optim.ssim_weight must not both be 0")
        if not self.coarse_to_fine:
            c.fail("coarse_to_fine", "must list at least one factor (use [1] for no pyramid)")
        for i, f in enumerate(self.coarse_to_fine):
            if i and f > self.coarse_to_fine[i - 1]:
                c.fail("coarse_to_fine", f"must be non-increasing (coarse to fine), got {_short(self.coarse_to_fine)}")
        sw = self.coarse_to_fine_switch
        if sw:
            if len(sw) != len(self.coarse_to_fine) - 1:
                c.fail(
                    "coarse_to_fine_switch",
                    f"must give {len(self.coarse_to_fine) - 1} step(s), one per level after the first "
                    f"of optim.coarse_to_fine {_short(self.coarse_to_fine)}, got {_short(sw)}",
                )
            prev = 0
            for i, s in enumerate(sw):
                if not (prev < s < self.steps):
                    c.fail(
                        f"coarse_to_fine_switch[{i}]",
                        f"must be strictly increasing steps in (0, optim.steps={self.steps}), got {_short(sw)}",
                    )
                prev = s

    def pyramid_levels(self) -> list[tuple[int, int]]:
        """``[(start_step, factor), ...]`` in order; the first starts at step 0."""
        n = len(self.coarse_to_fine)
        if self.coarse_to_fine_switch:
            starts = [0, *self.coarse_to_fine_switch]
        else:
            starts = [i * self.steps // n for i in range(n)]
        return list(zip(starts, self.coarse_to_fine))

    def pyramid_factor(self, step: int) -> int:
        """The pyramid factor (relative to ``data.downscale``) in use at ``step`` (0-based)."""
        factor = self.coarse_to_fine[0]
        for start, f in self.pyramid_levels():
            if step >= start:
                factor = f
        return factor


@dataclass
class RunConfig:
    log_every: int = _f(50, 0, MAX_STEPS)  # 0 = never
    checkpoint_every: int = _f(500, 0, MAX_STEPS)  # 0 = never
    quiet: bool = False

    def _check(self, c: _Checker) -> None:
        pass


@dataclass
class RerunConfig:
    enabled: bool = True
    every: int = _f(50, 0, MAX_STEPS, lo_open=True)
    images: int = _f(3, 0, 1000)
    image_max_px: int = _f(256, 8, 16384)

    def _check(self, c: _Checker) -> None:
        pass


@dataclass
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    splats: SplatsConfig = field(default_factory=SplatsConfig)
    cameras: CamerasConfig = field(default_factory=CamerasConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    run: RunConfig = field(default_factory=RunConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)

    def validate(self, source: str | None = None) -> Config:
        """Check types and ranges; raise `ConfigError` (naming ``source`` if given). Returns self."""
        _check_types(self, "", source)
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            check_ranges(section, f.name, source)
            section._check(_Checker(section, f.name, source))
        return self

    def downscale_at(self, step: int) -> float:
        """The total downscale (``data.downscale`` times the pyramid factor) in use at ``step``; 0 while
        ``data.downscale`` is auto (a run resolves it from the model: :func:`posesplat.scene.auto_downscale`)."""
        return self.data.downscale * self.optim.pyramid_factor(step)


# ------------------------------------------------------------------------------------------------
# Experiments
# ------------------------------------------------------------------------------------------------


@dataclass
class SceneSpec:
    name: str
    model: str  # COLMAP model folder (resolved to an absolute path when loaded from a file)
    images: str  # image folder (likewise)


@dataclass
class NoiseSpec:
    rot_deg: float = _f(0.0, 0.0, 180.0)  # rotation noise, degrees
    trans: float = _f(0.0, 0.0, 100.0)  # translation noise, scene units
    focal: float = _f(0.0, 0.0, 0.5)  # relative focal noise (0.03 = 3 %)
    pp: float = _f(0.0, 0.0, 10000.0)  # principal-point noise, pixels
    # the perturbed model's points: the input's as they are (they still agree with the unperturbed
    # cameras, and the splats start from them), or triangulated from the perturbed cameras, as a
    # model whose points came from its own cameras would have them
    points: Literal["keep", "retriangulate"] = "keep"


@dataclass
class VariantSpec:
    name: str
    set: list[str] = field(default_factory=list)  # overrides applied on top of the base config


@dataclass
class ExperimentConfig:
    name: str
    scenes: list[SceneSpec]
    out: str  # output folder (resolved like the scene paths)
    noise: list[NoiseSpec] = field(default_factory=lambda: [NoiseSpec()])
    seeds: list[int] = _f(lo=0, hi=MAX_SEED, factory=lambda: [0])
    variants: list[VariantSpec] = field(default_factory=lambda: [VariantSpec("default")])
    base: str = DEFAULT_CONFIG_PATH  # run config the variants apply their overrides to

    def validate(self, source: str | None = None) -> ExperimentConfig:
        """Check types, ranges and every variant's overrides against ``base``. Returns self."""
        _check_types(self, "", source)
        c = _Checker(self, "", source)
        if not self.name:
            c.fail("name", "must be a non-empty string")
        if not self.scenes:
            c.fail("scenes", "must list at least one scene")
        for i, s in enumerate(self.scenes):
            for key in ("name", "model", "images"):
                if not getattr(s, key):
                    c.fail(f"scenes[{i}].{key}", "must be a non-empty string")
        c.unique_names("scenes", [s.name for s in self.scenes])
        if not self.noise:
            c.fail("noise", "must list at least one noise level")
        for i, n in enumerate(self.noise):
            check_ranges(n, f"noise[{i}]", source)
        if not self.seeds:
            c.fail("seeds", "must list at least one seed")
        check_ranges(self, "", source)
        c.unique("seeds")
        if not self.variants:
            c.fail("variants", "must list at least one variant")
        for i, v in enumerate(self.variants):
            if not v.name:
                c.fail(f"variants[{i}].name", "must be a non-empty string")
        c.unique_names("variants", [v.name for v in self.variants])
        if not self.out:
            c.fail("out", "must be a non-empty path")
        if not self.base:
            c.fail("base", "must be a non-empty path")
        base = self.base_config(source)
        for i, v in enumerate(self.variants):
            self._variant_config(base, i, source)
        return self

    def base_config(self, source: str | None = None) -> Config:
        """The base run config (built-in defaults if ``base`` is the shipped default.yaml and that
        file is absent, as in an installed, non-editable package)."""
        if self.base == DEFAULT_CONFIG_PATH and not os.path.exists(self.base):
            return Config()
        try:
            return load_config(self.base)
        except ConfigError as e:
            where = f" (experiment 'base' of {source})" if source else ""
            raise ConfigError(f"{e}{where}", key=e.key, source=e.source) from None

    def variant_config(self, name: str) -> Config:
        """The run config of variant ``name``: ``base`` with the variant's ``set`` applied."""
        for i, v in enumerate(self.variants):
            if v.name == name:
                return self._variant_config(self.base_config(), i, None)
        raise KeyError(f"no variant {name!r} in experiment {self.name!r}")

    def _variant_config(self, base: Config, i: int, source: str | None) -> Config:
        v = self.variants[i]
        cfg = base
        for j, item in enumerate(v.set):
            where = f"variants[{i}].set[{j}] {_short(item)}" + (f" of {source}" if source else "")
            cfg = _apply_one(cfg, item, where)
        return cfg


# ------------------------------------------------------------------------------------------------
# Loading, overriding, dumping
# ------------------------------------------------------------------------------------------------


def load_config(path: str | os.PathLike | None, base: Config | None = None) -> Config:
    """Load a run config from YAML, merged over ``base`` (default: the defaults); ``None`` gives
    ``base``."""
    if path is None:
        return (base or Config()).validate()
    source = os.fspath(path)
    data = _read_yaml(source)
    return config_from_dict(data, source, base)


def config_from_dict(data: Any, source: str | None = None, base: Config | None = None) -> Config:
    """A validated `Config` from a (partial) mapping of sections, merged over ``base`` (default:
    the defaults)."""
    if data is None:
        data = {}
    merged = _merge(to_dict(base or Config()), data, Config, "", source)
    return _build(Config, merged, "", source).validate(source)


def apply_overrides(cfg: Config, overrides: typing.Iterable[str]) -> Config:
    """Apply ``--set`` items (``"section.key=value"``, value parsed with ``yaml.safe_load``).

    Returns a new validated `Config` (``cfg`` is not changed). ``"section={key: value, ...}"``
    merges several keys of a section at once. Errors name the item: ``... in --set optim.steps=x``.
    """
    if isinstance(overrides, str):
        overrides = [overrides]
    for item in overrides:
        shown = item if not isinstance(item, str) or len(item) <= 200 else item[:197] + "..."
        cfg = _apply_one(cfg, item, f"--set {shown}")
    return cfg


def to_dict(cfg: Any) -> dict[str, Any]:
    """A plain nested dict (lists, str, int, float, bool) of a config dataclass."""
    return dataclasses.asdict(cfg)


def dump_yaml(cfg: Any, path: str | os.PathLike) -> None:
    """Write the resolved config (every key) as YAML; `load_config` reads it back to an equal one."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(to_dict(cfg), sort_keys=False, default_flow_style=None)
    path.write_text("# resolved posesplat config\n" + text, encoding="utf-8")


def load_experiment(path: str | os.PathLike) -> ExperimentConfig:
    """Load an experiment YAML; relative paths in it are resolved against the YAML's folder."""
    source = os.fspath(path)
    data = _read_yaml(source)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"an experiment config must be a mapping, got {_tname(data)} in {source}", source=source
        )
    folder = os.path.dirname(os.path.abspath(source))
    _reject_unknown(data, ExperimentConfig, "", source)
    for req in ("name", "scenes", "out"):
        if req not in data:
            raise ConfigError(f"missing config key '{req}' in {source}", key=req, source=source)
    exp = _build(ExperimentConfig, data, "", source)

    def resolve(p: str) -> str:
        p = os.path.expanduser(p)
        return os.path.normpath(p if os.path.isabs(p) else os.path.join(folder, p))

    for s in exp.scenes:
        s.model = resolve(s.model) if s.model else s.model
        s.images = resolve(s.images) if s.images else s.images
    exp.out = resolve(exp.out) if exp.out else exp.out
    if "base" in data and exp.base:
        exp.base = resolve(exp.base)
    return exp.validate(source)


# ------------------------------------------------------------------------------------------------
# Internals
# ------------------------------------------------------------------------------------------------

_NUMBER_RE = re.compile(r"^[-+]?(?:\d[\d_]*\.?[\d_]*|\.\d[\d_]*)(?:[eE][-+]?\d+)?$")


def _suffix(source: str | None) -> str:
    return f" in {source}" if source else ""


def _tname(value: Any) -> str:
    if value is None:
        return "null"
    return {dict: "mapping", list: "list"}.get(type(value), type(value).__name__)


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxdict, _REPR.maxlist, _REPR.maxtuple, _REPR.maxset = 3, 4, 6, 6, 6
_REPR.maxstring, _REPR.maxlong, _REPR.maxother = 40, 40, 40


def _short(value: Any) -> str:
    """At most 40 characters saying what ``value`` is; bounded in time and memory whatever its
    size (reprlib looks at a few elements of a few levels, never the whole)."""
    text = " ".join(_REPR.repr(value).split())
    return text if len(text) <= 40 else text[:37] + "..."


#: the largest config or experiment file read (a few KiB is what they are)
MAX_CONFIG_BYTES = 1 << 20
#: the deepest nesting of mappings and lists in a config (they need 3)
MAX_YAML_DEPTH = 32


class _Loader(yaml.SafeLoader):
    """``yaml.SafeLoader`` without aliases and with a bounded depth: an alias (``*name``, also
    in a ``<<:`` merge) is refused before anything is expanded, so a few hundred bytes of nested
    aliases (an alias bomb) cannot grow to gigabytes; the depth bound keeps the composer's
    recursion short."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(None, None, "aliases (*name) are not allowed in a config",
                                              event.start_mark)
        self._depth = getattr(self, "_depth", 0) + 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested more than {MAX_YAML_DEPTH} levels deep",
                                                  self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def _yaml_load(text: str) -> Any:
    """``yaml.safe_load`` with `_Loader`. Raises yaml.YAMLError, or ValueError for a value Python
    will not make (an integer of more than 4300 digits)."""
    loader = _Loader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def _yaml_problem(e: Exception) -> tuple[str, str]:
    """(" at line L, column C" or "", the problem in one bounded line) of a YAML load error."""
    mark = getattr(e, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    if isinstance(e, ValueError) and "integer string conversion" in str(e):
        return where, "a number of more than 4300 digits"
    problem = " ".join(str(getattr(e, "problem", None) or e).split())
    return where, problem if len(problem) <= 200 else problem[:197] + "..."


def _read_yaml(source: str) -> Any:
    try:
        st = os.stat(source)
    except OSError as e:
        raise ConfigError(f"cannot read config file {source}: {e.strerror or e}", source=source) from None
    if not stat.S_ISREG(st.st_mode):  # /dev/zero, a FIFO (whose open would wait), a folder
        raise ConfigError(f"config file {source} is {file_kind(st.st_mode)}, not a regular file", source=source)
    try:
        with open(source, "rb") as fh:
            data = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"cannot read config file {source}: {e.strerror or e}", source=source) from None
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"config file {source} is larger than {MAX_CONFIG_BYTES >> 20} MiB "
                          "(a config is a few KiB)", source=source)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"config file {source} is not UTF-8 text (byte {e.start})", source=source) from None
    try:
        return _yaml_load(text)
    except (yaml.YAMLError, ValueError, RecursionError) as e:
        where, problem = _yaml_problem(e)
        raise ConfigError(f"invalid YAML in {source}{where}: {problem}", source=source) from None


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _dotted(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _unknown(key: Any, prefix: str, valid: typing.Iterable[str], source: str | None) -> ConfigError:
    key = str(key) if isinstance(key, str) and len(key) <= 60 else _short(key)
    dotted = _dotted(prefix, key)
    close = difflib.get_close_matches(key, list(valid), n=1)
    hint = f" (did you mean '{_dotted(prefix, close[0])}'?)" if close else ""
    return ConfigError(f"unknown config key '{dotted}'{_suffix(source)}{hint}", key=dotted, source=source)


def _reject_unknown(data: dict, cls: type, prefix: str, source: str | None) -> None:
    names = [f.name for f in dataclasses.fields(cls)]
    for key in data:
        if key not in names:
            raise _unknown(key, prefix, names, source)


def _merge(base: dict, data: Any, cls: type, prefix: str, source: str | None) -> dict:
    """``data`` merged over ``base`` (a `to_dict` of ``cls``), nested sections merged key by key."""
    if not isinstance(data, dict):
        what = f"section '{prefix}'" if prefix else "a config"
        raise ConfigError(
            f"{what} must be a mapping, got {_tname(data)} ({_short(data)}){_suffix(source)}",
            key=prefix or None,
            source=source,
        )
    _reject_unknown(data, cls, prefix, source)
    out = copy.deepcopy(base)
    hints = _hints(cls)
    for key, value in data.items():
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if value is None:  # an empty section (`data:` with nothing under it)
                continue
            out[key] = _merge(base[key], value, tp, _dotted(prefix, key), source)
        else:
            out[key] = value
    return out


def _build(cls: type, data: dict, prefix: str, source: str | None) -> Any:
    """Instantiate dataclass ``cls`` from a mapping, converting and type-checking each value."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"config key '{prefix}' expects a mapping, got {_tname(data)} ({_short(data)}){_suffix(source)}",
            key=prefix,
            source=source,
        )
    _reject_unknown(data, cls, prefix, source)
    hints = _hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                dotted = _dotted(prefix, f.name)
                raise ConfigError(f"missing config key '{dotted}'{_suffix(source)}", key=dotted, source=source)
            continue
        kwargs[f.name] = _convert(data[f.name], hints[f.name], _dotted(prefix, f.name), source)
    return cls(**kwargs)


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin is list:
        return f"list[{_type_name(typing.get_args(tp)[0])}]"
    if dataclasses.is_dataclass(tp):
        return "mapping"
    return getattr(tp, "__name__", str(tp))


def _type_error(key: str, tp: Any, value: Any, source: str | None) -> ConfigError:
    return ConfigError(
        f"config key '{key}' expects {_type_name(tp)}, got {_tname(value)} ({_short(value)}){_suffix(source)}",
        key=key,
        source=source,
    )


def _convert(value: Any, tp: Any, key: str, source: str | None) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, key, source)
    if origin is list:
        if not isinstance(value, list):
            raise _type_error(key, tp, value, source)
        (inner,) = typing.get_args(tp)
        return [_convert(v, inner, f"{key}[{i}]", source) for i, v in enumerate(value)]
    if origin is Literal:
        if not isinstance(value, str) or value not in typing.get_args(tp):
            raise ConfigError(
                f"config key '{key}' must be {_type_name(tp)}, got {_short(value)}{_suffix(source)}",
                key=key,
                source=source,
            )
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise _type_error(key, tp, value, source)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _type_error(key, tp, value, source)
        return value
    if tp is float:
        if isinstance(value, str) and _NUMBER_RE.match(value.strip()):
            value = float(value.strip().replace("_", ""))
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _type_error(key, tp, value, source)
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"config key '{key}' must be finite, got {value}{_suffix(source)}", key=key, source=source)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise _type_error(key, tp, value, source)
        return value
    raise TypeError(f"unsupported config type {tp!r} for {key}")  # a bug in the schema


def _check_types(obj: Any, prefix: str, source: str | None) -> None:
    """Type-check an already-built dataclass tree (for configs made or edited in code)."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        key = _dotted(prefix, f.name)
        tp = hints[f.name]
        value = getattr(obj, f.name)
        _check_value(value, tp, key, source)


def _check_value(value: Any, tp: Any, key: str, source: str | None) -> None:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, tp):
            raise _type_error(key, tp, value, source)
        _check_types(value, key, source)
    elif origin is list:
        if not isinstance(value, list):
            raise _type_error(key, tp, value, source)
        (inner,) = typing.get_args(tp)
        for i, v in enumerate(value):
            _check_value(v, inner, f"{key}[{i}]", source)
    elif tp is float:
        # ints are fine for floats here (Config(data=DataConfig(downscale=2)) in code)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _type_error(key, tp, value, source)
        if not math.isfinite(value):
            raise ConfigError(f"config key '{key}' must be finite, got {value}{_suffix(source)}", key=key, source=source)
    else:
        _convert(value, tp, key, source)


class _Checker:
    """Range checks on one section; errors name ``<prefix>.<key>`` and the source."""

    def __init__(self, obj: Any, prefix: str, source: str | None):
        self.obj, self.prefix, self.source = obj, prefix, source

    def fail(self, key: str, problem: str) -> typing.NoReturn:
        dotted = _dotted(self.prefix, key)
        raise ConfigError(f"config key '{dotted}' {problem}{_suffix(self.source)}", key=dotted, source=self.source)

    def _v(self, key: str) -> Any:
        return getattr(self.obj, key)

    def unique(self, key: str) -> None:
        self.unique_names(key, self._v(key))

    def unique_names(self, key: str, values: list) -> None:
        seen = set()
        for v in values:
            if v in seen:
                self.fail(key, f"lists {_short(v)} twice")
            seen.add(v)


def _num(v: float) -> str:
    """A range bound or a value as the docs write it (1e9, not 1000000000.0)."""
    if isinstance(v, float) and abs(v) >= 1e6:
        return f"{v:.0e}".replace("e+0", "e").replace("e+", "e")
    text = str(v)
    return text if len(text) <= 24 else text[:10] + "..." + text[-10:] + f" ({len(text)} digits)"


def range_text(rng: tuple) -> str:
    """``[lo, hi]``, ``(lo, hi]``... of a field's range (``>= lo`` with no upper bound)."""
    lo, hi, lo_open, hi_open = rng
    if hi is None:
        return f"{'>' if lo_open else '>='} {_num(lo)}"
    return f"{'(' if lo_open else '['}{_num(lo)}, {_num(hi)}{')' if hi_open else ']'}"


def key_ranges(cls: type = None, prefix: str = "") -> dict[str, str]:
    """Dotted key -> its range in words (``[1, 100]``), for every key of the run config (or of
    dataclass ``cls``) that has one: the schema's ranges, for the docs and their tests."""
    out: dict[str, str] = {}
    for f in dataclasses.fields(cls or Config):
        tp = _hints(cls or Config)[f.name]
        if dataclasses.is_dataclass(tp):
            out.update(key_ranges(tp, _dotted(prefix, f.name)))
        elif "range" in f.metadata:
            out[_dotted(prefix, f.name)] = range_text(f.metadata["range"])
    return out


def check_ranges(obj: Any, prefix: str, source: str | None) -> None:
    """Check every field of dataclass ``obj`` (every element of a list field) against the range in
    its metadata; raise `ConfigError` naming the key: ``config key 'optim.steps' must be > 0 and
    <= 1000000, got 0``."""
    for f in dataclasses.fields(obj):
        rng = f.metadata.get("range")
        if rng is None:
            continue
        value = getattr(obj, f.name)
        items = [(f"{f.name}[{i}]", v) for i, v in enumerate(value)] if isinstance(value, list) else [(f.name, value)]
        lo, hi, lo_open, hi_open = rng
        for key, v in items:
            ok = (lo is None or (v > lo if lo_open else v >= lo)) and (hi is None or (v < hi if hi_open else v <= hi))
            if not ok:
                parts = []
                if lo is not None:
                    parts.append(f"{'>' if lo_open else '>='} {_num(lo)}")
                if hi is not None:
                    parts.append(f"{'<' if hi_open else '<='} {_num(hi)}")
                dotted = _dotted(prefix, key)
                raise ConfigError(f"config key '{dotted}' must be {' and '.join(parts)}, got {_num(v)}"
                                  f"{_suffix(source)}", key=dotted, source=source)


def _apply_one(cfg: Config, item: str, where: str) -> Config:
    if not isinstance(item, str) or "=" not in item:
        raise ConfigError(f"an override must be 'section.key=value'{_suffix(where)}", source=where)
    key, _, text = item.partition("=")
    key = key.strip()
    try:
        value = _yaml_load(text) if text.strip() else None
    except (yaml.YAMLError, ValueError, RecursionError) as e:
        problem = _yaml_problem(e)[1]
        raise ConfigError(f"cannot parse the value of '{key}' ({problem}){_suffix(where)}", key=key, source=where) from None
    parts = key.split(".") if key else [""]
    if any(not p for p in parts):
        raise ConfigError(f"an override must be 'section.key=value', got key {key!r}{_suffix(where)}", source=where)
    # nest the value as a partial config, e.g. {"optim": {"steps": 500}}; unknown keys are caught
    # by the merge with the dotted path
    partial: Any = value
    for p in reversed(parts):
        partial = {p: partial}
    if len(parts) == 1 and not isinstance(value, dict):
        names = [f.name for f in dataclasses.fields(Config)]
        if parts[0] not in names:
            raise _unknown(parts[0], "", names, where)
        raise ConfigError(
            f"config key '{key}' is a section: set 'section.key=value' or '{key}={{key: value}}'{_suffix(where)}",
            key=key,
            source=where,
        )
    return config_from_dict(_merge(to_dict(cfg), partial, Config, "", where), where)
