# The paper's pipeline: COLMAP PatchMatch stereo and fusion through pycolmap (needs a CUDA build).
_target_: sparsecraft.mvs.colmap_backends.ColmapDenseConfig
min_points: 1000
cache_dir: ${paths.cache_dir}/mvs
radius: ${model.radius}
max_image_size: -1
geom_consistency: true
filter_min_ncc: 0.1
fusion_min_num_pixels: 5
fusion_max_reproj_error: 2.0
fusion_max_depth_error: 0.01
fusion_max_normal_error: 10.0
workspace: null
