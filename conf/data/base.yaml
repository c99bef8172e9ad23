# Keys shared by every data config (not a scene by itself: pick synthetic, dtu, blender or colmap).
_target_: sparsecraft.data.datamodule.SceneDataModule
root: null
# Alternatively <dataset_root>/scan<scan> (DTU's layout; a sweep over data.scan needs no paths).
dataset_root: null
scan: null
views: dtu_recon_set0
test_view_spec: null
# A loader for test views kept in their own files (Blender's transforms_test.json); null: held-out views.
test_scene_loader: null
max_val_views: 1
max_test_views: 8
downscale: 1
use_masks: false
mask_background: 0.0
queries_per_point: null
radius: ${model.radius}
cue_output_dir: ${paths.output_dir}/mvs
lpips_weights: null
seed: ${seed}
