# @package _global_
# NeRF-synthetic (Blender) scene from 3 views: training views 26, 86, 2 of transforms_train.json (the
# first three of DietNeRF's few-shot list), scored on 25 views spread over transforms_test.json.
# The renders are RGBA on a transparent background: trained on the alpha masks over white, no
# background field. python -m sparsecraft.run +experiment=blender_3view data.root=/data/nerf_synthetic/lego
defaults:
  - override /data: blender
  - override /mvs: patchmatch
name: blender_3view
data:
  views: [26, 86, 2]
  use_masks: true
  mask_background: 1.0
  max_test_views: 25
  downscale: 2
  test_scene_loader:
    _target_: sparsecraft.scene.blender.load_blender
    _partial_: true
    split: test
model:
  background_field: null
system:
  random_background: false
  losses:
    mask: {value: 0.1}
trainer:
  max_steps: 4000
callbacks:
  progressive:
    sdf_levels: {update_steps: 100}
    background_levels: null
