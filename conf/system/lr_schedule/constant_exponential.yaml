# The official DTU schedule (method.md s5): constant for constant_steps, then exponential decay to
# final_factor x at the last step.
_target_: sparsecraft.schedules.ConstantThenExponentialLR
constant_steps: 2000
max_steps: ${trainer.max_steps}
final_factor: 0.1
