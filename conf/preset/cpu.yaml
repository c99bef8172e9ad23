# @package _global_
# preset=cpu: any DTU / Blender / COLMAP experiment sized for a 2-core CPU, applied on top of the
# experiment (python -m sparsecraft.run +experiment=dtu_3view preset=cpu data.root=...). It changes
# sizes, never the method: the networks and sample budget below, and the step count, to which every
# step-valued schedule setting of the experiment is rescaled (progressive levels, learning-rate
# phases, loss ramps, occupancy warm-up, pool refresh, validation and checkpoint intervals), so the
# schedule keeps its shape. Values given on the command line win over the preset.
trainer:
  max_steps: 2000
model:
  num_samples_per_ray: 256
  # Evaluation renders march at the training density. model.eval_num_samples_per_ray=512 renders
  # sharper (dtu_scan24 25,22,28, protocol=masked: masked PSNR 20.37 -> 20.55 dB, the same weights) at
  # 1.6x the time per view; both dtu_scan24 preset runs then measured 16.5 and 15.9 min on 2 cores
  # (11.0 and 12.0 at 256), past the 15 minutes this preset is sized for.
  background_samples: 16
  sdf_field:
    n_levels: 16
    log2_hashmap_size: 17
    base_resolution: 16
    finest_resolution: 1024
  background_field:
    n_levels: 8
    log2_hashmap_size: 15
    finest_resolution: 32
  occupancy_grid:
    resolution: 64
    # Faster forgetting than nerfacc's 0.95: cells are freed within ~200 steps of a short run.
    ema_decay: 0.6
system:
  eikonal_uniform_points: 512
  taylor_pairs: 1024
  rays:
    initial_rays: 256
    max_rays: 1024
    target_samples: 6000
