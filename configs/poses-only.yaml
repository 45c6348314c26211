# Refine the poses only; every camera's fx, fy, cx, cy stay as COLMAP has them.
# Slower than the default: no restarts, so the splats grow to ~146 k on fox, plus the polish and the
# LM (fox, 50 photos: 17 min 32 s at 2 threads, against 7.6 min for the default).
# Merged over the defaults (configs/default.yaml).
cameras:
  poses: true
  focal: false
  principal_point: false
  # camera-only epochs every 300 steps: on fox (exact intrinsics, poses 1 deg off) the median
  # rotation error after 3000 steps is 0.183 deg instead of 0.208, for ~35 % more time
  polish_every: 300
  warmup: 300   # what the figures above were measured with
  # no final bundle adjustment: with the input's intrinsics held, the optimum of the input's own
  # tracks is (for a COLMAP model) its own poses, so it would undo a poses-only refinement
  final_ba: none

splats:
  restart_at: []  # the figures above were measured without the default's restarts
  densify_until: 2000  # and with this (the default's 2500 serves its last restart)
