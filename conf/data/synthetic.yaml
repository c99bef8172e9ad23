# Built-in procedural scene with exact ground truth: no download needed.
defaults:
  - base
  - _self_

scene_loader:
  _target_: sparsecraft.scene.synthetic.make_synthetic_scene
  _partial_: true
  name: primitives
  num_views: 49
  width: 400
  height: 300
  seed: 0
  cache_dir: ${paths.cache_dir}/scenes
