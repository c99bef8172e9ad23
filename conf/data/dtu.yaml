# DTU in the IDR/NeuS layout: <root>/cameras_sphere.npz (or cameras.npz), image/, mask/.
defaults:
  - base
  - _self_

scene_loader:
  _target_: sparsecraft.scene.dtu.load_dtu
  _partial_: true
  cameras_file: cameras_sphere.npz
  load_masks: true
# data.root=DIR, or data.dataset_root=DIR data.scan=N for DIR/scanN.
root: null
max_test_views: null
