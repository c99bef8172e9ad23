# No MVS cues: the method without stereo regularisation.
