# @package _global_
# The built-in demo: the synthetic "primitives" scene, 3 views on a DTU-like arc (positions 23, 24, 33),
# the full method, sized for a 2-core CPU: smaller images, hash grid, sample budget and step count than
# the DTU configs, with the same schedule shapes (progressive levels through ~70% of the run, Taylor
# weights 0.001 -> 1 and colour 0.001 -> 0.5 over the run). Unlike the DTU configs it trains on the
# object masks with a constant black background (data.use_masks, no background field): a CPU budget of
# a few hundred steps is too short for the learned background to separate from the object.
defaults:
  - override /data: synthetic
name: demo
data:
  views: dtu_recon_set0
  max_test_views: 4
  use_masks: true
  mask_background: 0.0
  scene_loader:
    width: 160
    height: 120
model:
  num_samples_per_ray: 192
  background_samples: 16
  sdf_field:
    n_levels: 12
    log2_hashmap_size: 16
    base_resolution: 16
    finest_resolution: 512
  background_field: null
  occupancy_grid:
    resolution: 64
    # Faster forgetting than nerfacc's 0.95: cells freed within ~200 steps, not ~2000.
    ema_decay: 0.6
system:
  random_background: false
  losses:
    # Masked training: the opacity must follow the mask, or dark skirts grow on the black background.
    mask: {value: 0.1}
  eikonal_uniform_points: 512
  taylor_pairs: 512
  lr_schedule:
    constant_steps: 300
  rays:
    initial_rays: 256
    max_rays: 1024
    target_samples: 3500
# Cues from the whole images, as before protocol=masked existed: with mvs.use_masks (13.6k points
# instead of 15.2k) one demo run measured test PSNR 19.6 dB against 20.7.
mvs:
  use_masks: false
trainer:
  max_steps: 600
  val_check_interval: 200
callbacks:
  progressive:
    sdf_levels: {update_steps: 36}
    background_levels: null
  checkpoint:
    every_n_train_steps: 100
  mesh_export:
    resolution: 160
    coarse_resolution: 80
