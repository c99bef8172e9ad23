# @package _global_
# DTU surface reconstruction from 3 views (SparseNeuS protocol, set 0 = views 23, 24, 33; set 1 with
# data.views=dtu_recon_set1). Official settings: 4000 steps, one hash level every 100 steps.
# python -m sparsecraft.run +experiment=dtu_3view data.root=/data/DTU/scan24
defaults:
  - override /data: dtu
name: dtu_3view
data:
  views: dtu_recon_set0
  # Rendered views are scored on RegNeRF's 25 NVS test views (not all 46 held-out ones).
  test_view_spec: dtu_nvs_test
  downscale: 1
trainer:
  max_steps: 4000
callbacks:
  progressive:
    sdf_levels: {update_steps: 100}
    background_levels: {update_steps: 200}
