# pycolmap known-pose triangulation of SIFT matches; normals by PCA. Few points: a fallback.
_target_: sparsecraft.mvs.colmap_backends.ColmapSparseConfig
min_points: 50
cache_dir: ${paths.cache_dir}/mvs
radius: ${model.radius}
max_num_features: 8192
init_min_tri_angle: 4.0
min_tri_angle: 1.5
ignore_two_view_tracks: false
normal_knn: 12
workspace: null
