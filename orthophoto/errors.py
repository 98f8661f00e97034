"""Errors of the orthophoto package."""

from __future__ import annotations


class OrthophotoError(ValueError):
    """Root of the orthophoto package's errors; the message names the image or model and the fix."""
