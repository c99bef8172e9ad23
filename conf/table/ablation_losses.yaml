# @package _global_
# Paper Table 4 (which MVS losses: Chamfer, PSNR, LPIPS; its baseline column is the method without
# progressive encoding and MVS losses), over the 15 reconstruction scans, view set 0
# (the paper averages "one of the two sets").
#   python -m sparsecraft.run -m +experiment=dtu_3view +table=ablation_losses data.dataset_root=... \
#       evaluation.dtu_eval_dir=...
#   python -m sparsecraft.report multirun/table_ablation_losses --table ablation_losses
hydra:
  sweep:
    dir: multirun/table_ablation_losses/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      ablation: full,tay_pq,tay_p_col,tay_p,tay_q,col,no_progressive_none
      data.scan: 24,37,40,55,63,65,69,83,97,105,106,110,114,118,122
