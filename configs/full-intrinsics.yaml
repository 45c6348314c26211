# Everything on: poses, fx and fy free (untied), principal point; a longer run.
# Merged over the defaults (configs/default.yaml).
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
