defaults:
  - auto
accelerator: cpu
