# Cameras only, in seconds (fox's 50 photos at 1920x1080: 33 s on 2 cores): the keypoint stage and the initial bundle adjustment (the two
# stages the default's cameras come from, docs/accuracy.md), one splat step, no final adjustment.
# splats.ply and the Rerun recording are of a scene fitted for one step: not worth looking at.
# Merged over the defaults (configs/default.yaml).
splats:
  restart_at: []

cameras:
  final_ba: none          # the cameras stay where the initial adjustment put them

optim:
  steps: 1                # the cameras never move: their warm-up (50 steps) outlasts the run

run:
  checkpoint_every: 0

rerun:
  enabled: false
