# @package _global_
# Full method without the progressive encoding: every hash level (and the finest FD step) from step 0.
callbacks:
  progressive:
    sdf_levels:
      start_level: ${model.sdf_field.n_levels}
