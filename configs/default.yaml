# posesplat refine-cameras: the defaults, every key (posesplat/config.py is the schema).
# Any other config file may give only the keys it changes: it is merged over these defaults.
# On the command line: refine-cameras --config configs/x.yaml --set optim.steps=500 --set cameras.focal=false
# Each number's comment starts with its range ([lo, hi] closed, (lo, hi) open ends; for a list, each
# element's), the schema's in posesplat/config.py: a value outside it is refused, naming the key.
# A config file is at most 1 MiB of UTF-8 YAML, nested at most 32 levels, without aliases (*name).

data:
  downscale: 0            # [0.0, 100.0] images are rendered at 1/downscale of full resolution (1 or more); 0 = auto: the
                          # largest power of two leaving the largest camera min_long_side px or more (1920x1080: 4; 800x600: 2)
  min_long_side: 400      # [1, 1000000] px, for downscale 0: fewer pixels cost accuracy (800x600 photos at 4, 200x150:
                          # rotations and the photometric principal point 2x further off than at 2; docs/accuracy.md)
  cache_mb: 1024          # [0, 1048576] bound of the decoded-image cache, MiB
  max_images: 0           # [0, 1000000] use at most this many images; 0 = all
  reundistort: false      # re-undistort the photos about the refined intrinsics at each restart
                          # and after the final adjustment (measured: no gain on fox; docs/accuracy.md)

splats:
  sh_degree: 3            # [0, 3] final spherical-harmonics degree
  sh_every: 400           # (0, 1000000] raise the active SH degree by one every N steps
  init_opacity: 0.1       # (0.0, 1.0) opacity of the Gaussians seeded from the COLMAP points
  knn: 3                  # (0, 64] initial scale from the mean distance to this many nearest points
  init_scale: 1.0         # (0.0, 1000.0] factor on that scale; the demo's sparse points use 0.1, fox is worse at it (docs/accuracy.md)
  strategy: 3dgs          # densification: 3dgs | mcmc | none
  densify_from: 200       # [0, 1000000] first step that densifies
  densify_until: 2500     # [0, 1000000] last step that densifies (>= densify_from); after the last restart too
  densify_every: 100      # (0, 1000000] densify every N steps
  grad_threshold_ndc: 0.0002  # (0.0, 1000.0] densify where the mean 2D-mean gradient exceeds this (3DGS NDC units)
  prune_opacity: 0.005    # [0.0, 1.0) prune Gaussians fainter than this
  max_gaussians: 150000   # (0, 10000000] upper bound on the number of Gaussians
  opacity_reset_every: 0  # [0, 1000000] reset opacities every N steps; 0 = never
  learn_background: true  # a learned constant colour behind the splats (sky, walls beyond the points)
  antialiased: false      # the 0.3 px^2 blur keeps each Gaussian's weight (Mip-Splatting's 2D filter), so a render
                          # at 1/s the size matches the photo area-downsampled. With garden's true splats it moves the
                          # intrinsics' photometric optimum 4x nearer the truth, but through the whole pipeline garden's
                          # translation ends 2x further off (0.00035-0.00044 against 0.00018-0.00022) and nothing else
                          # gains beyond the run-to-run spread (docs/accuracy.md, 2026-12-21 evening)
  lr_means: 1.6e-4        # [0.0, 1e9] learning rate; the same range for all lr_*
  hold_means_until: 0     # [0, 1000000] splat centres held (lr 0) before this step: the cameras move against the SfM geometry
  restart_at: [300, 600, 900, 1200, 1500, 2000]  # each in [1, 1000000]: steps at which the splats start again from the SfM
                          # points, cameras kept: splats grown on camera errors lock part of them in, and the
                          # principal point comes back about 1 px per restart (fox, six perturbations: mean
                          # 1.9 px off with these six, 2.5 with four at 500-2000; docs/accuracy.md); [] = never;
                          # steps past the end are ignored; none where most images have a camera of their own
  restart_points: model   # what a restart seeds from: model (points3D, or the initial adjustment's) |
                          # retriangulated (the tracks triangulated afresh from the current cameras) |
                          # splats (points3D plus centres of the current splats with opacity > 0.5)
  restart_splat_points: 20000  # [0, 10000000] with restart_points: splats, at most this many splat centres
  lr_scales: 5.0e-3       # [0.0, 1e9]
  lr_quats: 1.0e-3        # [0.0, 1e9]
  lr_opacity: 5.0e-2      # [0.0, 1e9]
  lr_sh0: 2.5e-3          # [0.0, 1e9]
  lr_shN: 1.25e-4         # [0.0, 1e9]

cameras:
  poses: true             # refine every image's rotation and translation
  focal: true             # refine each camera's fx, fy
  principal_point: true   # refine each camera's cx, cy
  tie_fx_fy: false        # one focal length per camera (fx = fy moved together)
  initial_ba: all         # first, one bundle adjustment on the model's tracks with poses, points, focal lengths,
                          # principal points and distortion free (the groups above allow; a camera one image alone
                          # sees keeps its intrinsics): SfM holds the principal point at the centre and guesses the
                          # distortion; the photos then undistort with its distortion, the splats seed from its
                          # points. none | all (not where most images have a camera of their own)
  keypoints: photometric  # before the adjustment: each track's keypoints aligned photometrically to its reference
                          # keypoint (patch Gauss-Newton on the photos, gain and bias), so the adjustment works on
                          # sub-pixel tracks instead of SIFT's (garden: keypoint error 0.14 -> 0.12 px); none | photometric
  keypoint_patch_radius: 5  # [1, 50] px: the patch aligned is (2r+1)^2 photo pixels
  keypoint_max_shift: 2.0   # (0.0, 1000.0] px: a keypoint that would move further keeps its SfM position
  keypoint_min_ncc: 0.8     # [-1.0, 1.0] so does one whose aligned patch correlates less with the reference's
  keypoint_plane: facing    # facing | points: the surface a reference patch is mapped on: facing its camera, or the nearest points'
  track_weight: 0.05      # [0.0, 1e6] the model's keypoints in the loss too: weight x mean Huber (2 px) reprojection cost of
                          # the image's keypoints against its tracks' points (triangulated afresh at each restart); without
                          # it the photometric fit moves the principal point 0.6-2.3 px away from the initial adjustment's
                          # and the truth (benchmarks/sfm_truth.py, docs/accuracy.md); 0 = off
  fixed_images: []        # image names held fixed (e.g. [0001.jpg]); gauge anchors
  fixed_cameras: []       # each in [1, 4294967295]: COLMAP camera ids whose intrinsics are held fixed
  warmup: 50              # [0, 1000000] splat-only steps before the cameras move; a longer one lets the splats fit
                          # the input's camera errors first (fox: focal 1.6-2.1 % left after 300, 0.95-1.4 % after 50)
  lone_camera_warmup: 300 # [0, 1000000] the intrinsics of a camera seen by one image only move from this step
                          # (or from `warmup`, if later): only the splats hold such a focal length
  restart_hold: 0         # [0, 1000000] steps after each splat restart during which every camera holds
  intrinsics_from: 0      # [0, 1000000] every camera's focal length and principal point hold before this step (the
                          # poses move from `warmup`): young splats drag them along directions the photos hardly pin; 0 = from the warm-up
  lr_pose: 0.2            # [0.0, 1e9] Adam steps; with `condition`, in full-resolution pixels a step moves the points
  lr_focal: 0.4           # [0.0, 1e9]
  lr_pp: 1.2              # [0.0, 1e9]
  intrinsics_momentum: 0.98  # [0.0, 0.9999] Adam beta1 of the focal and principal-point steps (shared, weakly observable)
  condition: true         # scale steps so a unit step moves points ~1 full-resolution px for every parameter
  lr_decay: 0.1           # (0.0, 1.0] final lr / initial lr of the exponential schedule, all groups
  polish_every: 0         # [0, 1000000] every N steps after the warm-up (and at the end): camera-only epochs, splats held; 0 = never
  polish_epochs: 3        # [1, 1000] epochs (every image once) of each polish, rates decaying 10x
  polish_intrinsics: true # focal length and principal point move in the polish too
  lm_iterations: 2        # [0, 1000] at the end, Levenberg-Marquardt iterations on each image's pose, splats held; 0 = none
                          # (skipped when final_ba moves the poses: it would overwrite them)
  lm_jacobian: exact      # the pose LM's Jacobian: exact (one forward-mode render pass) | differences (12 renders)
  lm_intrinsics: false    # the LM moves every camera's focal lengths and principal point too, jointly with the poses
  final_ba: all           # at the end, the cameras re-adjusted to the model's own feature tracks (the aligned keypoints
                          # where `keypoints` kept them): a bundle adjustment, points triangulated from the cameras (never
                          # points3D), the distortion held; none | poses | poses+focal (principal points held where the
                          # photometric fit put them) | all (those free too); not where most images have a camera of their
                          # own. all: the cameras end where the keypoints and tracks put them (garden through SfM: 0.044 deg,
                          # 0.18 px; none: 0.057 deg, 0.22 px, translation 0.00025 against 0.00032; docs/accuracy.md)
  final_ba_keypoints: input # with all, where the keypoint stage's keypoints were kept: the final poses from those (aligned)
                          # or re-adjusted to the model's own (input), every intrinsic held where the aligned ones put it
                          # (they pin the intrinsics, but bend the path: garden's translation 0.00037 -> 0.00027)
  splat_tracks: 1000      # [0, 1000000] with all: tracks from the splats added for the adjustment that frees the
                          # intrinsics, this many corners per photo placed by the splats' depth and aligned on the photos
                          # (garden through SfM: 0.040 -> 0.017 deg, 0.46 -> 0.17 px); 0 = none
  splat_tracks_min_kept: 0.7  # [0.0, 1.0] used only where the alignment keeps this share of their observations or more
                          # (fewer: the kept ones lean towards the current cameras; fox kept 30 %, would have lost)
  final_ba_splat_steps: 300  # [0, 1000000] splat-only steps after it, cameras held, so the splats fit the adjusted cameras
                          # (fox: 23.5 dB; 600 steps 23.7, 1200 23.9, each 300 about a minute on 2 cores)
  lone_pp_from_tracks: 1.0 # [0.0, 10000.0] with poses+focal: a camera one image alone sees (the others sharing theirs) takes its
                          # principal point from the tracks too where they pin it to this 1-sigma (px) or better;
                          # the photos cannot tell it from a turn of that image; 0 = never

optim:
  steps: 3000             # (0, 1000000] optimisation steps
  batch: 1                # (0, 10000] images per step
  l1_weight: 0.8          # [0.0, 1000.0] photometric loss = l1_weight * L1 + ssim_weight * (1 - SSIM)
  ssim_weight: 0.2        # [0.0, 1.0]
  coarse_to_fine: [2, 1]      # each in [1, 64]: pyramid factors relative to data.downscale, non-increasing;
                              # [1] = no pyramid
  coarse_to_fine_switch: []   # each in [1, 1000000]; [] = equal parts of the steps, one per factor; else the steps at
                              # which each next factor starts, e.g. [300, 900] for [4, 2, 1]
  exposure: false         # per-image affine colour compensation
  mask_invalid: false     # leave the undistorted photos' margins (filled from outside the photo) out of the loss
                          # (fox seeds 0 / 2: principal point 1.89 / 2.93 px with it, 1.12 / 2.22 without)
  seed: 0                 # [0, 4294967295]
  threads: 0              # [0, 1024] kernel threads; 0 = all cores

run:
  log_every: 50           # [0, 1000000] print progress every N steps; 0 = never
  checkpoint_every: 500   # [0, 1000000] write a checkpoint every N steps; 0 = never
  quiet: false            # no progress bar (the command line's --quiet)

rerun:
  enabled: true           # log to a rerun recording
  every: 50               # (0, 1000000] log every N steps
  images: 3               # [0, 1000] how many images to log renders of
  image_max_px: 256       # [8, 16384] longest side of the logged images
