# The MVSNet camera layout (raw BlendedMVS, MVSNet-preprocessed Tanks and Temples): <root>/cams/<id>_cam.txt
# and <root>/blended_images/ (BlendedMVS) or <root>/images/ (T&T), optional <root>/masks/.
defaults:
  - base
  - _self_

scene_loader:
  _target_: sparsecraft.scene.mvsnet.load_mvsnet
  _partial_: true
  images_dir: auto
  cams_dir: cams
  # depth_range: the look-at point, scaled so the DEPTH_MIN..DEPTH_MAX ranges fit in target_radius;
  # cameras | lookat: the COLMAP reader's rules.
  normalisation: depth_range
  target_radius: 1.0
  load_masks: true
  masks_dir: masks
root: ???
views: 3
