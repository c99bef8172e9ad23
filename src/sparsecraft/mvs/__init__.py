"""Multi-view-stereo cues: oriented, coloured point clouds in the scene frame from a few posed views.

Backends: ``patchmatch`` (built-in learning-free PatchMatch stereo in torch, CPU or GPU; the default),
``planesweep`` (built-in fronto-parallel sweep + slanted refinement), ``colmap_sparse`` (pycolmap
known-pose SIFT triangulation), ``colmap_dense`` (COLMAP PatchMatch + fusion, CUDA builds of pycolmap only)
and ``file`` (a user's PLY). Entry point: :func:`extract_cues`.
"""

from __future__ import annotations

from sparsecraft.mvs.cloud import MVSCues
from sparsecraft.mvs.colmap_backends import ColmapDenseConfig, ColmapSparseConfig
from sparsecraft.mvs.cues import BACKEND_CONFIGS, BACKENDS, MVSConfig, extract_cues, make_config
from sparsecraft.mvs.file_backend import FileConfig
from sparsecraft.mvs.patchmatch import PatchMatchConfig
from sparsecraft.mvs.planesweep import PlaneSweepConfig
from sparsecraft.mvs.ply import PlyCloud, read_ply, write_ply

__all__ = [
    "BACKEND_CONFIGS",
    "BACKENDS",
    "ColmapDenseConfig",
    "ColmapSparseConfig",
    "FileConfig",
    "MVSConfig",
    "MVSCues",
    "PatchMatchConfig",
    "PlaneSweepConfig",
    "PlyCloud",
    "extract_cues",
    "make_config",
    "read_ply",
    "write_ply",
]
