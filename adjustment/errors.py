"""Errors of the adjustment maths. All are ValueError subclasses; every message names the input and the fix."""

from __future__ import annotations


class AdjustmentError(ValueError):
    """The adjustment cannot produce a meaningful result from these inputs."""


class AdjustmentInputError(AdjustmentError):
    """A block or an option is inconsistent (wrong shape, unknown name, missing approximate values)."""


class RankDefectError(AdjustmentError):
    """Some parameters are not determined by the observations (too little control, confounded groups)."""


class ConvergenceError(AdjustmentError):
    """The iterations did not converge within the allowed number of iterations."""
