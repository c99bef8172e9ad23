# Blender / instant-ngp: <root>/transforms_train.json (or transforms.json) and its images.
defaults:
  - base
  - _self_

scene_loader:
  _target_: sparsecraft.scene.blender.load_blender
  _partial_: true
  split: train
root: ???
views: 3
