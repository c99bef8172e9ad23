# @package _global_
# No MVS regularisation: no cues are computed and the cue losses are off.
defaults:
  - override /mvs: none
system:
  losses:
    taylor_q: {start_value: 0.0, end_value: 0.0}
    taylor_p: {start_value: 0.0, end_value: 0.0}
    mvs_colour: {start_value: 0.0, end_value: 0.0}
