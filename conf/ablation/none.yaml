# @package _global_
# No MVS regularisation: no cues are computed and every cue loss is off.
defaults:
  - override /mvs: none
system:
  losses:
    taylor_q: {start_value: 0.0, end_value: 0.0}
    taylor_p: {start_value: 0.0, end_value: 0.0}
    mvs_colour: {start_value: 0.0, end_value: 0.0}
    sdf_zero: {start_value: 0.0, end_value: 0.0}
    normal: {start_value: 0.0, end_value: 0.0}
