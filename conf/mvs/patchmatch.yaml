# Our learning-free PatchMatch stereo in torch (CPU or GPU): the default where COLMAP has no CUDA.
# Every field of sparsecraft.mvs.patchmatch.PatchMatchConfig can be set here; the rest keep the
# dataclass defaults (measured on DTU scan 24, spot_dtu and the built-in scene, all view sets:
# experiments/results/mvs.md).
_target_: sparsecraft.mvs.patchmatch.PatchMatchConfig
min_points: 1000
cache_dir: ${paths.cache_dir}/mvs
radius: ${model.radius}
# Stereo only inside the object masks (with data.use_masks, e.g. protocol=masked).
use_masks: ${data.use_masks}
device: null
num_threads: null
