# @package _global_
# Paper Taylor-loss table (Taylor losses vs direct supervision: Chamfer) over the 15 reconstruction scans.
#   python -m sparsecraft.run -m +experiment=dtu_3view +table=ablation_taylor data.dataset_root=... \
#       evaluation.dtu_eval_dir=...
hydra:
  sweep:
    dir: multirun/table_ablation_taylor/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      ablation: sdf_loss,tay_p,tay_p_normal,tay_pq
      data.scan: 24,37,40,55,63,65,69,83,97,105,106,110,114,118,122
