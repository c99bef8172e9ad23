"""Lightning callbacks: they orchestrate schedules, occupancy updates, exports and images."""

from __future__ import annotations

from sparsecraft.callbacks.checkpoint_io import AtomicCheckpointIO
from sparsecraft.callbacks.mesh_export import MeshExport
from sparsecraft.callbacks.occupancy import OccupancyUpdate
from sparsecraft.callbacks.progress import ProgressBar, StageProgress
from sparsecraft.callbacks.progressive import ProgressiveSchedule
from sparsecraft.callbacks.viewer import LiveViewer
from sparsecraft.callbacks.visuals import TestRenders, ValidationImages

__all__ = [
    "AtomicCheckpointIO",
    "LiveViewer",
    "MeshExport",
    "OccupancyUpdate",
    "ProgressBar",
    "ProgressiveSchedule",
    "StageProgress",
    "TestRenders",
    "ValidationImages",
]
