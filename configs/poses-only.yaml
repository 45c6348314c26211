# Refine the poses only; every camera's fx, fy, cx, cy stay as COLMAP has them.
# Merged over the defaults (configs/default.yaml).
cameras:
  poses: true
  focal: false
  principal_point: false
