# @package _global_
# A few steps on a tiny synthetic scene: checks that everything runs end to end. Applied after the
# experiment (see sparsecraft.config.merge_overlay), so `+experiment=X debug=fast` is fast; values
# given on the command line still win.
defaults:
  - override /logger: none
data:
  max_test_views: 1
  downscale: 2
trainer:
  max_steps: 20
  val_check_interval: 10
callbacks:
  checkpoint:
    every_n_train_steps: 10
  mesh_export:
    resolution: 48
    coarse_resolution: 32
chamfer_samples: 5000
# Tiny images give few stereo points; the guard against too few is still exercised by tests.
mvs:
  min_points: 100
