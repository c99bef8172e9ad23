# SparseCraft's networks as in the official DTU configs (method.md s1, s2).
_target_: sparsecraft.model.SparseCraftModel
radius: 1.0
# Opacity model: neus (cos-annealed discrete alpha, the official code) or hfneus (transparency
# sigmoid(s f), the paper's Sec. 3.1).
opacity: neus
num_samples_per_ray: 1024
background_samples: 64
background_far: 10.0
variance_init: 0.3
# Evaluation renders: rays marched at once, and the most samples one call of the fields shades (7 SDF
# points each with finite differences): the second bounds the memory, whatever the samples per ray.
# null: 16,384 on a CPU (the activations stay in cache: 1.5x faster views than at 262,144), 262,144
# on a GPU.
eval_chunk: 8192
eval_max_samples: null
# Evaluation renders (validation, test views) stop a ray once its transmittance is below this: a pixel
# changes by at most this much, the samples behind the surface are never shaded. null: shade all.
eval_termination: 1.0e-4
# ... checked after every this many samples of a ray (smaller: fewer samples shaded behind the surface,
# more passes over the chunk).
eval_wave_samples: 4
# Evaluation renders march with this many samples per ray (the training step otherwise: null). Finer
# than training is worth it where training marches coarsely (preset=cpu); the weights do not change.
eval_num_samples_per_ray: null
# true: occupancy cells deep inside the object are skipped too (same image, far fewer samples on a CPU);
# false: the official grid, where the interior stays occupied.
occupancy_skips_interior: true
sdf_field:
  _target_: sparsecraft.fields.sdf.SDFField
  radius: ${model.radius}
  n_levels: 32
  n_features_per_level: 2
  log2_hashmap_size: 19
  base_resolution: 4
  finest_resolution: 2048
  # auto: tcnn on CUDA when tinycudann imports, else the fused encoder, else torch; the run records the
  # backend it resolved in its config.yaml, and a checkpoint loads into any of them.
  backend: auto
  # tcnn only: the SDF's normals are finite differences of the features over ~1e-3, so its grid stays in
  # float32 (tcnn's default half would put its rounding into the eikonal loss). Keep
  # trainer.precision=32-true for the same reason.
  tcnn_dtype: float32
  hidden_dim: 64
  n_hidden_layers: 1
  feature_dim: 13
  sphere_init_radius: 0.5
  # spread: equal-norm first-layer directions (a round sphere); random: the official N(0, 2/h) draw.
  sphere_init_mode: spread
  weight_norm: true
  # Softplus(beta=100) is the activation whenever the sphere init is used (decision 0.5).
  softplus_beta: 100.0
  include_xyz: true
  gradient_mode: finite_difference
radiance_field:
  _target_: sparsecraft.fields.radiance.RadianceField
  feature_dim: 16
  sh_degree: 4
  hidden_dim: 64
  n_hidden_layers: 3
background_field:
  _target_: sparsecraft.fields.background.BackgroundField
  radius: ${model.radius}
  n_levels: 16
  n_features_per_level: 2
  log2_hashmap_size: 19
  base_resolution: 4
  finest_resolution: 64
  backend: auto
  # tcnn only: null is tcnn's default (half on most GPUs); nothing differentiates these features.
  tcnn_dtype: null
  density_hidden_dim: 64
occupancy_grid:
  _target_: sparsecraft.render.occupancy.OccupancyGrid
  resolution: 128
  radius: ${model.radius}
  ema_decay: 0.95
  occ_threshold: 0.001
