"""Typed errors of sparsecraft. Library code raises these; only ``run.py`` turns them into an exit status."""

from __future__ import annotations


def error_line(error: object, command: str = "sparsecraft") -> str:
    """The one line an entry point prints for an error before it exits (``command``: the entry point, as
    ``sparsecraft.export``; the message's own line breaks become spaces)."""
    return f"{command}: error: {error}".replace("\n", " ")


class SparseCraftError(Exception):
    """Base class: every error the package raises on purpose derives from it."""


class SceneError(SparseCraftError):
    """A scene cannot be read: a missing folder or file, unreadable image, inconsistent cameras."""


class CameraError(SceneError):
    """A camera is degenerate (singular projection, non-positive focal length, NaN entries)."""


class ViewSelectionError(SceneError):
    """A view index is out of range or a named split is unknown."""


class MVSError(SparseCraftError):
    """Multi-view-stereo cue extraction failed or produced too few points."""


class ConfigError(SparseCraftError):
    """A configuration key is missing, misspelled or has an invalid value."""


class OutputError(SparseCraftError):
    """An output file or folder cannot be written (no space left on the device, no permission)."""


class CheckpointError(SparseCraftError):
    """A checkpoint or run directory cannot be read."""


class EvaluationError(SparseCraftError):
    """Evaluation inputs (ground-truth files, meshes) are missing or malformed."""


class NonFiniteError(SparseCraftError):
    """Training went non-finite (NaN or infinite loss, gradients or parameters) and cannot go on."""


class Interrupted(SparseCraftError):
    """The run was stopped by SIGTERM or SIGINT; ``exit_code`` is the shell's 128 + signal number."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code
