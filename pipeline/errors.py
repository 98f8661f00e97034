"""The error tree of the pipeline. Every message names the file, line or image and says how to fix it."""

from __future__ import annotations

from pathlib import Path


class PipelineError(Exception):
    """Base class of every error the pipeline raises on purpose."""


class InputError(PipelineError, ValueError):
    """Bad user input: a project file, a table row, a scan. `where` is 'file:line' or 'file'."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else Path(path)
        self.line = line
        self.problem = message
        where = ""
        if path is not None:
            where = f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(f"{where}{message}")


class ConfigError(InputError):
    """A project or stage option is unknown or has a wrong value."""


class StageError(PipelineError):
    """A stage failed for a reason that is not bad input (a bug, or a failed computation)."""


class AdjustmentError(PipelineError):
    """The adjustment cannot produce a meaningful result (rank defect, divergence)."""
