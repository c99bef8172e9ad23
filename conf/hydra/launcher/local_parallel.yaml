# Several jobs of a sweep at once on one machine, via hydra-joblib-launcher (pip install -e ".[cluster]").
#   python -m sparsecraft.run -m hydra/launcher=local_parallel hydra.launcher.n_jobs=4 +experiment=...
# Each job is a separate process: pick n_jobs so that n_jobs runs fit the GPU memory (trainer=gpu), or
# set trainer=cpu and export OMP_NUM_THREADS=<cores / n_jobs> on a CPU machine.
defaults:
  - joblib
  - _self_
n_jobs: 2
# Processes, not threads: each run has its own torch state.
backend: loky
