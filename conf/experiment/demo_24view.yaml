# @package _global_
# The demo scene seen by 24 views without the MVS regularisation: the dense-view reference for the core
# (issue 3's targets: test PSNR >= 28 dB, Chamfer <= 1% of the radius). The demo's CPU sizes with a
# schedule long enough for 24 views (4000 steps, ~7 minutes on 2 cores): progressive levels through
# ~70% of the run and the learning rate constant for the first half, as in the DTU configs.
defaults:
  - demo
  - override /ablation: none
name: demo_24view
data:
  views: 24
trainer:
  max_steps: 4000
  val_check_interval: 500
system:
  lr_schedule:
    constant_steps: 2000
callbacks:
  progressive:
    sdf_levels: {update_steps: 240}
  checkpoint:
    every_n_train_steps: 250
  mesh_export:
    resolution: 256
    coarse_resolution: 96
