# Cameras only, in seconds (fox's 50 photos at 1920x1080: about 45 s on 2 cores): the default's cameras without its
# photometric fit. The keypoint stage and the initial bundle adjustment, one splat step with the cameras held, then the
# final adjustment (the stages the default's cameras come from, docs/accuracy.md), without the splats' tracks: the
# default's cameras where those are not used (fox), not where they are (garden: 0.041 deg against the default's 0.017).
# splats.ply and the Rerun recording are of a scene fitted for one step: not worth looking at.
# Merged over the defaults (configs/default.yaml).
splats:
  restart_at: []

cameras:
  warmup: 1               # no camera step: the one step is the splats'
  final_ba_splat_steps: 0 # no splats worth re-fitting
  splat_tracks: 0         # nor worth placing corners with: the default's cameras where its splats' tracks are not used

optim:
  steps: 1

run:
  checkpoint_every: 0

rerun:
  enabled: false
