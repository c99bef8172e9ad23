# @package _global_
# Paper Table 3 (progressive encoding x MVS losses: Chamfer, PSNR) over the 15 reconstruction scans.
#   python -m sparsecraft.run -m +experiment=dtu_3view +table=ablation_progressive data.dataset_root=... \
#       evaluation.dtu_eval_dir=...
hydra:
  sweep:
    dir: multirun/table_ablation_progressive/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      ablation: no_progressive_none,no_progressive,none,full
      data.scan: 24,37,40,55,63,65,69,83,97,105,106,110,114,118,122
