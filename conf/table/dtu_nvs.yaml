# @package _global_
# Paper Table 2 (DTU novel view synthesis, object PSNR / SSIM / LPIPS / average at 3, 6, 9 views): the 15
# RegNeRF test scans; sweep the three experiments on the command line.
#   python -m sparsecraft.run -m +experiment=dtu_nvs_3view,dtu_nvs_6view,dtu_nvs_9view +table=dtu_nvs \
#       data.dataset_root=/data/DTU_nvs
#   python -m sparsecraft.report multirun/table_dtu_nvs --table dtu_nvs
hydra:
  sweep:
    dir: multirun/table_dtu_nvs/${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      data.scan: 8,21,30,31,34,38,40,41,45,55,63,82,103,110,114
