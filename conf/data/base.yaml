# Keys shared by every data config (not a scene by itself: pick synthetic, dtu, blender or colmap).
_target_: sparsecraft.data.datamodule.SceneDataModule
root: null
views: dtu_recon_set0
test_view_spec: null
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
