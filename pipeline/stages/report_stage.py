"""Stage `report`: the self-contained HTML report and report/summary.json (every stage's figures)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..artifacts import SUMMARY, read_manifest
from ..artifacts.products import write_report
from ..project import Project
from ..report import build_report
from ..runner import Stage, StageContext


@dataclass(frozen=True, kw_only=True)
class ReportConf:
    """The report has no options yet (a table is still accepted so that users can add them later)."""


def _experiment(project: Project) -> Path:
    return project.work_dir / "experiments" / "control-plans" / SUMMARY


def run(ctx: StageContext) -> dict:
    """Write report.html and return the gathered summary."""
    dirs = {u: ctx.upstream_dir(u) for u in ctx.stage.upstream}
    manifests = {u: m for u, d in dirs.items() if (m := read_manifest(d)) is not None}
    exp = _experiment(ctx.project)
    experiment = json.loads(exp.read_text()) if exp.is_file() else None
    doc, summary = build_report(ctx.project, dirs, manifests, experiment)
    write_report(ctx, doc)
    return summary


def _inputs(project: Project, conf: ReportConf) -> dict[str, Path]:
    """The control-plan experiment's table, when `experiment control-plans` has written one."""
    exp = _experiment(project)
    return {"control_plans": exp} if exp.is_file() else {}


def make_stage(upstream: tuple[str, ...]) -> Stage:
    """The report stage depending on every other registered stage."""
    return Stage(name="report", config=ReportConf, upstream=upstream, run=run, inputs=_inputs, version="2",
                 description="HTML report and gathered summary")
