# @package _global_
# Tanks and Temples, 24 of the scene's views (the paper's large-scale setting), from a COLMAP model of
# the scene (python -m sparsecraft.prepare images=DIR out=DIR, or the dataset's own reconstruction).
# The scene is normalised by its sparse points (95% inside radius 0.9) rather than by the cameras,
# which for T&T's walk-around captures do not all look at one point; the learned background covers
# the rest. With the MVSNet-preprocessed T&T (cams/, images/): data=mvsnet.
# python -m sparsecraft.run +experiment=tnt_24view data.root=/data/tnt/Barn
defaults:
  - colmap_custom
name: tnt_24view
data:
  views: 24
  scene_loader:
    normalisation: points
  max_test_views: 8
