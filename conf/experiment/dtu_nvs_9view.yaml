# @package _global_
# DTU novel view synthesis from 9 views (RegNeRF protocol at 400x300: training views are the first 9 of
# 25, 22, 28, 40, 44, 48, 0, 8, 13; the 25 test views are scored with their masks).
# python -m sparsecraft.run +experiment=dtu_nvs_9view data.root=/data/DTU/scan21   (1600x1200 images)
defaults:
  - override /data: dtu
name: dtu_nvs_9view
data:
  views: dtu_nvs_9
  downscale: 4
trainer:
  max_steps: 12000
system:
  lr_schedule:
    constant_steps: 6000
callbacks:
  progressive:
    sdf_levels: {update_steps: 300}
    background_levels: {update_steps: 600}
