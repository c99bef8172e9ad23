# The official custom-data schedule (method.md s5): linear warm-up from start_factor over warmup_steps,
# then exponential decay to final_factor x at the last step.
_target_: sparsecraft.schedules.WarmupThenExponentialLR
warmup_steps: 1000
max_steps: ${trainer.max_steps}
start_factor: 0.01
final_factor: 0.1
