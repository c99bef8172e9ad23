# @package _global_
# The full method: Taylor losses at q and p and the MVS diffuse-colour loss (system defaults).
