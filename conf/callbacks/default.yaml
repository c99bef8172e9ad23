stage_progress:
  # One line per update across the stages (cues, training, mesh, test views) with their ETAs. First, so
  # that the training stage ends before the mesh export (at the end of training) begins.
  _target_: sparsecraft.callbacks.StageProgress
progressive:
  _target_: sparsecraft.callbacks.ProgressiveSchedule
  sdf_levels:
    _target_: sparsecraft.schedules.ProgressiveLevels
    n_levels: ${model.sdf_field.n_levels}
    update_steps: 100
    start_level: 1
    start_step: 0
  background_levels:
    _target_: sparsecraft.schedules.ProgressiveLevels
    n_levels: ${model.background_field.n_levels}
    update_steps: 200
    start_level: 1
    start_step: 0
  base_resolution: ${model.sdf_field.base_resolution}
  finest_resolution: ${model.sdf_field.finest_resolution}
  radius: ${model.radius}
  fd_eps: progressive
  sigma_factor: 0.5
  pool_every_n_steps: 500
occupancy:
  _target_: sparsecraft.callbacks.OccupancyUpdate
  every_n_steps: 16
  warmup_steps: 256
checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  save_last: true
  save_top_k: 0
  # resume=false overwrites last.ckpt: with Lightning's counter it would train into last-v1.ckpt, and
  # the next resume would start from the old last.ckpt.
  enable_version_counter: false
  every_n_train_steps: 200
mesh_export:
  _target_: sparsecraft.callbacks.MeshExport
  output_dir: ${paths.output_dir}/mesh
  resolution: 512
  coarse_resolution: null
  every_n_steps: 0
  preview_resolution: 64
  # Also write mesh/mesh_*_clean.ply: the surface the training views see (inside their masks when the
  # scene has them), pieces under min_component_faces faces dropped (DTU's cleaning; the raw mesh stays).
  clean: true
  min_component_faces: 500
  # Extract the surface only where the training views constrain it: hull (the masks' visual hull) |
  # seen (inside at least one training image) | auto (hull when trained on masks, else seen) | none.
  carve: auto
validation_images:
  _target_: sparsecraft.callbacks.ValidationImages
test_renders:
  _target_: sparsecraft.callbacks.TestRenders
  output_dir: ${paths.output_dir}/renders
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
progress_bar:
  _target_: sparsecraft.callbacks.ProgressBar
  # Steps between redraws. Lightning's default of 1 redraws the bar after every step, which took 14% of
  # the demo's training time on 2 cores.
  refresh_rate: 4
  # Steps between reads of the logged metrics (each read is a host sync per metric on CUDA).
  metrics_every_n_steps: ${trainer.log_every_n_steps}
viewer:
  # Used when viewer=true: the browser viewer of sparsecraft.view, serving while the run trains.
  _target_: sparsecraft.callbacks.LiveViewer
  host: 127.0.0.1
  port: 8080
  render_height: 120
  mesh_resolution: 96
  loss_every_n_steps: 10
