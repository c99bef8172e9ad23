# @package _global_
# Your own photographs: a COLMAP model (python -m sparsecraft.prepare images=DIR out=DIR makes one), a
# few views of it, the official custom-data schedule (method.md s5: 30,000 steps, linear warm-up over the
# first 1000, then exponential decay to 0.1x) and a learned background.
# python -m sparsecraft.run +experiment=colmap_custom data.root=/data/my_scene data.views=6
defaults:
  - override /data: colmap
  - override /system/lr_schedule: warmup_exponential
name: colmap_custom
data:
  views: 3
  max_test_views: 8
trainer:
  max_steps: 30000
  # Eight validation renders per run, as the DTU experiments have (each is a full test-size view).
  val_check_interval: 3750
callbacks:
  # 31 level steps end at ~78% of the run, as the DTU configs' 100 steps of 4000.
  progressive:
    sdf_levels: {update_steps: 750}
    background_levels: {update_steps: 1500}
  checkpoint:
    every_n_train_steps: 1000
