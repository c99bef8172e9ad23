# sparsecraft: the primary config. Choose an experiment with +experiment=NAME (conf/experiment/).
defaults:
  - data: synthetic
  - mvs: patchmatch
  - model: sparsecraft
  - system: sparsecraft
  - trainer: auto
  - logger: tensorboard
  - callbacks: default
  - paths: default
  - hydra: default
  - ablation: full
  - debug: null
  # Training on object masks: protocol=masked (conf/protocol/); default: the paper's, without masks.
  - protocol: null
  # Sizes for the machine at hand, applied on top of the experiment: preset=cpu (conf/preset/).
  - preset: null
  - _self_

# Names the output folder outputs/<name>/<overrides>.
name: default
seed: 42
# torch CPU threads for the whole run; null: torch's default capped to the cores idle at start
# (measured over 0.3 s from /proc/stat), since oversubscribed threads made the demo 3.6x slower on a
# shared machine.
num_threads: null
# Resume from <run dir>/checkpoints/last.ckpt when it exists (the same command continues a killed run).
resume: true
fit: true
# Serve the browser viewer (callbacks.viewer: host, port, render size) while the run trains.
viewer: false
test: true
export_mesh: true
# Resolution of the mesh used for Chamfer metrics on synthetic scenes (the exported mesh's own
# resolution is callbacks.mesh_export.resolution).
chamfer_samples: 100000
evaluation:
  # A folder with DTU's official evaluation files (stl###_total.ply, ObsMask###_10.mat, Plane###.mat):
  # when set, the mesh is cleaned with the training masks and scored in millimetres (dtu/* metrics).
  dtu_eval_dir: null
  # The cleaning's visibility cull: faces (each face's centroid is tested, so every seen face is kept)
  # | pixels (the official script: faces hit by one ray per mask pixel, which at 400x300 drops most
  # faces of a 512^3 mesh, seen or not).
  face_test: faces
  # Ray casting of face_test=pixels: auto (embree when installed) | embree | raster.
  ray_backend: auto
