"""The registered stages, in pipeline order. Only stages that really exist are listed."""

from __future__ import annotations

from ..runner import Stage
from . import adjustment_stage, import_stage, inner_orientation, matching_stage, products, report_stage

ORDER = ("import", "inner_orientation", "matching", "adjustment", "dg", "orthophoto", "report")


def registered() -> list[Stage]:
    """Every stage that exists, in pipeline order."""
    stages = sorted([import_stage.STAGE, inner_orientation.STAGE, matching_stage.STAGE, adjustment_stage.STAGE,
                     products.DG_STAGE,
                     products.ORTHO_STAGE],
                    key=lambda s: ORDER.index(s.name))
    return stages + [report_stage.make_stage(tuple(s.name for s in stages))]


def stage_configs() -> dict[str, type]:
    """Config class of each registered stage, by name (the project file's stage tables)."""
    return {s.name: s.config for s in registered()}
