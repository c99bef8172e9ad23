# @package _global_
# BlendedMVS scene from 3 views, in BlendedMVS' own layout (cams/*_cam.txt, blended_images/): the
# scene frame comes from the cameras' depth ranges. The paper uses BlendedMVS qualitatively (no GT
# surface): the run exports the mesh and renders the held-out views. Views default to 3 spread over the
# scan; pick overlapping ones with data.views=[i,j,k]. For the NeuS-preprocessed copies (cameras_sphere.npz,
# image/, mask/): data=dtu. The DTU 3-view settings otherwise (4000 steps, one level every 100 steps).
# python -m sparsecraft.run +experiment=blendedmvs_3view data.root=/data/BlendedMVS/5a4a38dad38c8a075495b5d2
defaults:
  - override /data: mvsnet
name: blendedmvs_3view
data:
  views: 3
  max_test_views: 8
trainer:
  max_steps: 4000
callbacks:
  progressive:
    sdf_levels: {update_steps: 100}
    background_levels: {update_steps: 200}
