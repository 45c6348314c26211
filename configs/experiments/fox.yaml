# Camera-recovery experiment on the fox scene: perturb the COLMAP cameras with `noise`, refine,
# and measure how much of the perturbation each variant recovers, over `seeds`.
# Relative paths are resolved against this file's folder (configs/experiments/).
name: fox
base: ../default.yaml     # run config the variants' overrides apply to
out: ../../out/experiments/fox

scenes:
  - name: fox
    model: ../../../shared/data/fox/sparse/0
    images: ../../../shared/data/fox/images

noise:   # a level may add `points: retriangulate`: the points triangulated from the perturbed cameras
  - {rot_deg: 1.0, trans: 0.01, focal: 0.03, pp: 10}

seeds: [0, 1, 2]

variants:
  - name: default
    set: []
  - name: poses-only
    set: [cameras.focal=false, cameras.principal_point=false, cameras.polish_every=300, cameras.warmup=300,
          cameras.final_ba=none, "splats.restart_at=[]", splats.densify_until=2000]  # = configs/poses-only.yaml
  - name: photometric   # the cameras as the photometric fit leaves them: no final bundle adjustment
    set: [cameras.final_ba=none]
  - name: held-centres   # splat centres held at the SfM points, cameras start early (docs/accuracy.md)
    set: [splats.lr_means=0, cameras.warmup=50]
  - name: late-cameras   # the warm-up before 2026-12-16: 300 splat-only steps
    set: [cameras.warmup=300]
