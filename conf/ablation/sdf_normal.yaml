# @package _global_
# Direct supervision: f(p) = 0 and grad f(p)/|grad f(p)| = n_MVS(p), no Taylor losses.
# Loss-ablation table of the paper (Table 4); weights ramp as in the full method.
system:
  losses:
    taylor_q: {start_value: 0.0, end_value: 0.0}
    taylor_p: {start_value: 0.0, end_value: 0.0}
    mvs_colour: {start_value: 0.0, end_value: 0.0}
    sdf_zero: {start_value: 0.001, end_value: 1.0}
    normal: {start_value: 0.001, end_value: 1.0}
