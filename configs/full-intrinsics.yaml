# Everything on: poses, fx and fy free (untied), principal point; a longer run with per-image
# exposure. Merged over the defaults (configs/default.yaml). On fox perturbed as in the README
# (seed 0): 0.037 deg, 0.00017, 0.006 %, principal point 1.30 px, in 21 min 44 s at 1 thread beside
# another run (with the default's 50-step warm-up instead: 2.42 px); measured with the four splat restarts
# the defaults had before 2026-12-19 (now six).
splats:
  densify_until: 3000

cameras:
  poses: true
  focal: true
  principal_point: true
  tie_fx_fy: false
  warmup: 500

optim:
  steps: 5000
  exposure: true

run:
  checkpoint_every: 1000
