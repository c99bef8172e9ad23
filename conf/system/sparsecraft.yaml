# Losses, optimiser and ray budget of the official DTU 3-view configs (method.md s4, s5).
defaults:
  # The learning-rate schedule: constant_exponential (DTU) | warmup_exponential (custom data).
  - lr_schedule: constant_exponential
  - _self_
_target_: sparsecraft.system.SparseCraftSystem
taylor_form: projection
taylor_pairs: 5000
eikonal_uniform_points: 4096
cos_anneal_steps: null
random_background: true
# A step whose loss or gradient is NaN/inf is skipped; this many in a row stop the run (last good
# checkpoint kept; a non-finite checkpoint is never written).
max_nonfinite_steps: 20
# Every random draw of a training step comes from a generator seeded by (seed, step): a run resumed from
# a checkpoint makes the same draws as one never stopped.
seed: ${seed}
losses:
  _target_: sparsecraft.system.LossWeights
  rgb: {_target_: sparsecraft.schedules.ConstantSchedule, value: 1.0}
  eikonal: {_target_: sparsecraft.schedules.ConstantSchedule, value: 0.1}
  specular:
    _target_: sparsecraft.schedules.LinearSchedule
    start_step: 1500
    start_value: 0.01
    end_value: 0.0
    end_step: ${trainer.max_steps}
  taylor_q:
    _target_: sparsecraft.schedules.LinearSchedule
    start_step: 0
    start_value: 0.001
    end_value: 1.0
    end_step: ${trainer.max_steps}
  taylor_p:
    _target_: sparsecraft.schedules.LinearSchedule
    start_step: 0
    start_value: 0.001
    end_value: 1.0
    end_step: ${trainer.max_steps}
  mvs_colour:
    _target_: sparsecraft.schedules.LinearSchedule
    start_step: 0
    start_value: 0.001
    end_value: 0.5
    end_step: ${trainer.max_steps}
  # Opacity vs object mask (BCE), used only with data.use_masks (the official DTU setup has no masks).
  mask: {_target_: sparsecraft.schedules.ConstantSchedule, value: 0.0}
  # Direct-supervision baselines of the paper's ablation (off here; see conf/ablation/).
  sdf_zero:
    _target_: sparsecraft.schedules.LinearSchedule
    start_step: 0
    start_value: 0.0
    end_value: 0.0
    end_step: ${trainer.max_steps}
  normal:
    _target_: sparsecraft.schedules.LinearSchedule
    start_step: 0
    start_value: 0.0
    end_value: 0.0
    end_step: ${trainer.max_steps}
optimizer:
  _target_: sparsecraft.system.OptimizerSettings
  lr: 0.01
  variance_lr: 0.001
  betas: [0.9, 0.99]
  eps: 1.0e-15
  weight_decay: 0.01
  variance_weight_decay: 0.01
  # torch's fused AdamW kernel; null: wherever it exists (float parameters on the CPU or CUDA).
  fused: null
rays:
  _target_: sparsecraft.system.RayBudget
  initial_rays: 256
  max_rays: 1024
  target_samples: null
  dynamic: true
