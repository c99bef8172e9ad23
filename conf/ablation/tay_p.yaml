# @package _global_
# L_tay(p) alone.
# Loss-ablation table of the paper (Table 4); weights ramp as in the full method.
system:
  losses:
    taylor_q: {start_value: 0.0, end_value: 0.0}
    taylor_p: {start_value: 0.001, end_value: 1.0}
    mvs_colour: {start_value: 0.0, end_value: 0.0}
    sdf_zero: {start_value: 0.0, end_value: 0.0}
    normal: {start_value: 0.0, end_value: 0.0}
