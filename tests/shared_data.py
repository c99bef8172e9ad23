"""Where the shared real data lies: ``../shared`` beside the repository (absent on other machines, where
the tests that need it skip with a reason)."""

from pathlib import Path

SHARED = Path(__file__).resolve().parents[2] / "shared"
DTU_SCAN24 = SHARED / "data" / "dtu_scan24"
SPOT_DTU = SHARED / "data" / "spot_dtu"
SCORE_MESH = SHARED / "tools" / "score_mesh.py"
