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
  # Evaluation renders march at twice the training density: on dtu_scan24 25,22,28 (protocol=masked)
  # the same weights give masked PSNR 20.33 dB against 20.18 at 256 (1024 adds nothing: 20.57 against
  # 20.55 on an earlier checkpoint). Since evaluation skips the background behind opaque rays and makes
  # cache-sized field calls, this fits the 15 minutes the preset is sized for (speed.md, preset rows).
  eval_num_samples_per_ray: 512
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
  # The system's uniform eikonal points (4096) and Taylor pairs (5000) are not cut: the uniform points
  # are the eikonal term's only hold on space no training ray samples (~40% of its mean beside the
  # preset's ~6000 ray samples; cut to 512, ~8%), and the pairs carry the cues. On dtu_scan24 25,22,28
  # (protocol=masked) the cut counts (512 / 1024) gave masked PSNR 20.38 / 20.53 dB against 21.11 /
  # 20.63 (seeds 42 / 1) for 0.52-0.55x the fit time (quality.md, twentieth stop).
  rays:
    initial_rays: 256
    max_rays: 1024
    target_samples: 6000
