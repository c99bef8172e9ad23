# Our learning-free plane-sweep stereo in torch (CPU or GPU): the default where COLMAP has no CUDA.
# Every field of sparsecraft.mvs.planesweep.PlaneSweepConfig can be set here; the rest keep the
# dataclass defaults (tuned on the synthetic scenes and DTU scan 24).
_target_: sparsecraft.mvs.planesweep.PlaneSweepConfig
min_points: 1000
cache_dir: ${paths.cache_dir}/mvs
radius: ${model.radius}
num_sources: 2
window: 7
min_ncc: 0.5
# Stereo only inside the object masks (with data.use_masks, e.g. protocol=masked).
use_masks: ${data.use_masks}
device: null
num_threads: null
