"""The error tree of the pipeline. Every message names the file, line or image and says how to fix it.

The maths packages have their own roots (adjustment.errors.AdjustmentError, matching.MatchingError,
orthophoto.OrthophotoError); the runner turns those, and any unexpected exception, into a StageError that
names the stage (and the image or pair of the job that failed), so that the CLI prints one line: exit code 2
for an InputError (bad input), 1 for every other failure.
"""

from __future__ import annotations

from pathlib import Path


class PipelineError(Exception):
    """Base class of every error the pipeline raises on purpose. The runner sets `stage` (the stage that
    failed) and `item` (the image, pair or model of the failing job) where they are known."""

    stage: str | None = None
    item: str | None = None

    def where(self) -> str:
        """'stage X: image Y: ' (the parts that are known)."""
        return "".join(f"{p}: " for p in (f"stage {self.stage}" if self.stage else None, self.item) if p)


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


def missing_file(path: str | Path) -> InputError:
    """The error for an input path that is not a readable file: a folder, a dangling link, or nothing."""
    import os

    path = Path(path)
    if path.is_dir():
        return InputError("is a folder, not a file; give the file's path in the project file", path)
    if path.is_symlink():
        return InputError(f"is a link to {os.readlink(path)!r}, which does not exist; fix the link or the path",
                          path)
    return InputError("file not found; check the path in the project file", path)


def os_failure(e: OSError) -> InputError | None:
    """The one-line error for a file-system failure a user can fix (permissions, a read-only or full disk), or
    None for any other OSError."""
    import errno

    path = e.filename if e.filename is not None else None
    fixes = {
        errno.EACCES: "permission denied; make it readable (inputs) or writable (the work folder and its parent) "
                      "for this user, or set [project] work_dir to a folder you can write",
        errno.EPERM: "operation not permitted (an immutable or protected file?); fix its permissions or set "
                     "[project] work_dir to a folder you can write",
        errno.EROFS: "the file system is read-only; set [project] work_dir to a folder on a writable disk",
        errno.ENOSPC: "no space left on the device; free some space or set [project] work_dir to another disk",
        errno.EDQUOT: "disk quota exceeded; free some space or set [project] work_dir to another disk",
    }
    fix = fixes.get(e.errno)
    if fix is None:
        return None
    return InputError(fix, path)


class ConfigError(InputError):
    """A project or stage option is unknown or has a wrong value."""


class StageError(PipelineError):
    """A stage failed for a reason that is not bad input (a failed computation, or a bug)."""


MATHS_ROOTS: tuple[type[BaseException], ...] = ()


def maths_roots() -> tuple[type[BaseException], ...]:
    """The root errors of the maths packages (imported on first use)."""
    global MATHS_ROOTS
    if not MATHS_ROOTS:
        from adjustment.errors import AdjustmentError
        from matching import MatchingError
        from orthophoto.errors import OrthophotoError

        MATHS_ROOTS = (AdjustmentError, MatchingError, OrthophotoError)
    return MATHS_ROOTS


def stage_failure(stage: str, e: Exception) -> PipelineError:
    """The error a failed stage reports: pipeline errors keep their class (and gain the stage name), the maths
    packages' errors become StageErrors with their message, anything else an internal StageError."""
    item = getattr(e, "filmtri_item", None)
    if isinstance(e, PipelineError):
        out = e
    elif isinstance(e, OSError) and os_failure(e) is not None:
        out = os_failure(e)
    elif isinstance(e, maths_roots()):
        out = StageError(str(e))
    else:
        out = StageError(f"internal error ({type(e).__name__}: {e}); rerun with --debug for the traceback and "
                         f"report it")
    out.stage = out.stage or stage
    out.item = out.item or item
    return out
