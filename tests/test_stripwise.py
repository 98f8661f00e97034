"""Strip-wise adjustment (issue 20): every strip of the simulated Test 1 block adjusted alone finds a 1 m GNSS
blunder in the strip that holds it, and only there; the adjustment stage writes strips.csv."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import pipeline_cli

from adjustment.errors import AdjustmentError
from adjustment.options import AdjustmentOptions
from adjustment.stripwise import adjust_strips
from sample_data.block import TEST1, simulate_block


@pytest.fixture(scope="module")
def seed_block():
    return simulate_block(TEST1)


@pytest.mark.parametrize("component,strip", [(2, 4), (0, 7)])
def test_a_1m_gnss_blunder_is_found_in_its_strip_alone(seed_block, component, strip):
    b = seed_block.block
    victim = seed_block.strips[strip][10]
    row = int(np.flatnonzero(b.pos.image_index == victim)[0])
    xyz = np.array(b.pos.antenna_xyz_m, float)
    xyz[row, component] += 1.0
    block = dataclasses.replace(b, pos=dataclasses.replace(b.pos, antenna_xyz_m=xyz))
    results = adjust_strips(block, AdjustmentOptions())
    assert len(results) == len(seed_block.strips)
    strip_no = int(b.pos.strip[row])
    found, others = None, []
    for r in results:
        assert r.converged and not r.error, (r.strip, r.error)
        for x in r.rejected:
            if x["group"] != "gnss":
                continue
            if r.strip == strip_no and (x["observation"], x["component"]) == (b.image_ids[victim], "xyz"[component]):
                found = x
            else:
                others.append((r.strip, x))
        # each strip's sigma0 near the simulated image noise (6 um)
        assert 4.5 < r.sigma0_um < 7.5, (r.strip, r.sigma0_um)
    assert found is not None and abs(found["v"]) > 0.5  # in its strip, most of the metre in the residual
    # 567 GNSS w-tests at alpha 0.001: a marginal false alarm or two elsewhere (|w| just above 3.29), far below
    # the blunder's
    elsewhere = [(s, x["observation"], round(x["w"], 2)) for s, x in others]
    print(f"\nblunder w {found['w']:.1f}; other GNSS rejections: {elsewhere}")
    assert all(abs(x["w"]) < 4.5 < abs(found["w"]) for _, x in others)
    assert len(others) <= 3


def test_strips_need_a_pos(seed_block):
    with pytest.raises(AdjustmentError, match="POS"):
        adjust_strips(dataclasses.replace(seed_block.block, pos=None))


def test_the_adjustment_stage_writes_strips_csv(sim_project):
    out = json.loads(pipeline_cli("--json", "run", str(sim_project), "--until", "adjustment").stdout)
    folder = Path(out["work_dir"]) / "adjustment"
    with open(folder / "strips.csv") as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    summary = json.loads((folder / "summary.json").read_text())
    assert len(rows) == len(summary["strips"]) == 3
    assert all(r["converged"] == "True" and float(r["sigma0_um"]) > 0 for r in rows)
    assert (folder / "strip_rejections.csv").is_file()


def test_the_report_lists_the_strips(sim_project):
    pipeline_cli("-q", "report", str(sim_project))
    text = (sim_project.parent / "work" / "report" / "report.html").read_text()
    assert "Strip-wise adjustment" in text and "GNSS drift X m/min" in text
