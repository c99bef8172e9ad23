# Each job of a sweep is one Slurm job (an array when the sweep is large), via hydra-submitit-launcher:
#   pip install -e ".[cluster]"
#   python -m sparsecraft.run -m hydra/launcher=slurm hydra.launcher.partition=gpu +experiment=... +table=...
# One GPU per run (a run never uses more); the other values are starting points to adjust per cluster.
defaults:
  - submitit_slurm
  - _self_
timeout_min: 120
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 8
mem_gb: 32
array_parallelism: 16
# Logs of each job land beside its run folder's .submitit/ directory.
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
