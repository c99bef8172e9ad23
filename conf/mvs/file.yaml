# A user point cloud (PLY in the data's world frame: COLMAP fused.ply, CasMVSNet output, ...).
# python -m sparsecraft.run ... mvs=file mvs.path=/data/scan24/fused.ply
_target_: sparsecraft.mvs.file_backend.FileConfig
path: ???
min_points: 100
cache_dir: ${paths.cache_dir}/mvs
radius: ${model.radius}
normal_knn: 16
recompute_normals: false
recompute_colours: false
