"""Errors of the adjustment package. `AdjustmentError` is the root of every error the package raises on purpose
(strips, frames, inner orientation, stereo models, the bundle); all are ValueError subclasses, and every
message names the input and the fix."""

from __future__ import annotations


class AdjustmentError(ValueError):
    """Root of the adjustment package's errors: it cannot produce a meaningful result from these inputs."""


class AdjustmentInputError(AdjustmentError):
    """A block or an option is inconsistent (wrong shape, unknown name, missing approximate values)."""


class RankDefectError(AdjustmentError):
    """Some parameters are not determined by the observations (too little control, confounded groups)."""


class ConvergenceError(AdjustmentError):
    """The iterations did not converge within the allowed number of iterations."""
