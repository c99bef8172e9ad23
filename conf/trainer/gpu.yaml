defaults:
  - auto
accelerator: gpu
