# A COLMAP model: <root>/sparse (or sparse/0) with cameras/images .bin or .txt, and <root>/images.
defaults:
  - base
  - _self_

scene_loader:
  _target_: sparsecraft.scene.colmap.load_colmap
  _partial_: true
  images_dir: images
  sparse_dir: sparse
  normalisation: lookat
root: ???
views: 3
