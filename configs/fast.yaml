# A smoke run: few steps on coarse images, well under a minute on a laptop CPU.
# Merged over the defaults (configs/default.yaml).
data:
  downscale: 8.0
  max_images: 12

splats:
  sh_degree: 1
  sh_every: 40
  densify_from: 20
  densify_until: 60
  densify_every: 20
  max_gaussians: 20000
  restart_at: []          # no restarts in so short a run (the default's start at step 300)

cameras:
  warmup: 20
  lone_camera_warmup: 40   # the default's 300 is past this run's end
  final_ba_splat_steps: 20 # the default's 300 would outlast the run itself
  splat_tracks: 0         # splats of 80 coarse steps place no corner well, and it would cost more than the run

optim:
  steps: 80
  coarse_to_fine: [2, 1]

run:
  log_every: 10
  checkpoint_every: 0

rerun:
  every: 20
  images: 2
  image_max_px: 128
