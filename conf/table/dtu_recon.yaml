# @package _global_
# Paper Table 1 (DTU surface reconstruction, 3 views, Chamfer mm): the 15 SparseNeuS test scans, both
# view sets. Runs <dataset_root>/scan<N>; needs DTU's evaluation files for the dtu/* scores.
#   python -m sparsecraft.run -m +experiment=dtu_3view +table=dtu_recon \
#       data.dataset_root=/data/sparsecraft_data/reconstruction/mvs_data/set0 evaluation.dtu_eval_dir=/data/DTU_eval
#   python -m sparsecraft.report multirun/table_dtu_recon --table dtu_recon
hydra:
  sweep:
    dir: multirun/table_dtu_recon/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      data.scan: 24,37,40,55,63,65,69,83,97,105,106,110,114,118,122
      data.views: dtu_recon_set0,dtu_recon_set1
