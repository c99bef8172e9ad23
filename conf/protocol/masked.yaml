# @package _global_
# protocol=masked: train on the object masks, as IDR / NeuS "with mask" do, for scenes that have them
# (DTU's mask/ folder): the target is black outside the mask, the foreground opacity follows the mask
# (BCE, weight 0.1 as in NeuS), no background field, and the stereo cues are kept inside the masks.
# Applied on top of the experiment and before a preset; values given on the command line win.
# The default (no protocol) is the paper's: no masks, a learned background.
data:
  use_masks: true
  mask_background: 0.0
model:
  background_field: null
system:
  random_background: false
  losses:
    mask: {value: 0.1}
callbacks:
  progressive:
    background_levels: null
