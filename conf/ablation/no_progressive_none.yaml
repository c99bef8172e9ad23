# @package _global_
# Neither progressive encoding nor MVS regularisation: the baseline of the paper's Table 3.
defaults:
  - override /mvs: none
callbacks:
  progressive:
    sdf_levels:
      start_level: ${model.sdf_field.n_levels}
system:
  losses:
    taylor_q: {start_value: 0.0, end_value: 0.0}
    taylor_p: {start_value: 0.0, end_value: 0.0}
    mvs_colour: {start_value: 0.0, end_value: 0.0}
    sdf_zero: {start_value: 0.0, end_value: 0.0}
    normal: {start_value: 0.0, end_value: 0.0}
