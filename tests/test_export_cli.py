"""`filmtri export`: the adjusted block of a project as PAT-B and as a COLMAP model, read back."""

from __future__ import annotations

import numpy as np
import pycolmap

from pipeline.cli import main
from pipeline.exchange import read_patb


def test_export_colmap_and_patb(sim_project, small_sim):
    assert main(["-q", "export", str(sim_project), "--format", "colmap"]) == 0
    rec = pycolmap.Reconstruction(str(sim_project.parent / "work" / "exports" / "colmap"))
    b = small_sim.block
    assert rec.num_images() == len(b.image_ids) and rec.num_cameras() == 1
    assert rec.num_points3D() > 0.9 * len(set(b.observations.point_index.tolist()))
    assert main(["-q", "export", str(sim_project), "--format", "patb"]) == 0
    back = read_patb(sim_project.parent / "work" / "exports" / "patb", b.camera)
    assert sorted(back.image_ids) == sorted(b.image_ids)
    assert len(back.observations) == len(b.observations)
    key = {(b.point_ids[p], b.image_ids[i]): xy for p, i, xy in
           zip(b.observations.point_index, b.observations.image_index, b.observations.xy_film_mm)}
    for p, i, xy in zip(back.observations.point_index, back.observations.image_index, back.observations.xy_film_mm):
        assert np.abs(key[(back.point_ids[p], back.image_ids[i])] - xy).max() < 1e-4


def test_patb_is_written_in_the_project_crs_or_in_the_stated_local_frame(sim_project, small_sim):
    """Issue 18: PAT-B in the project CRS by default (a projected computation frame is the CRS shifted to an
    origin), in the local frame with --frame local; export_frame.json beside says which."""
    import csv
    import json

    out = sim_project.parent / "work" / "exports" / "patb"
    surveyed = {r["id"]: np.array([float(r["x_m"]), float(r["y_m"]), float(r["z_m"])])
                for r in csv.DictReader(open(sim_project.parent / "gcps.csv"))}
    for frame in ("crs", "local"):
        args = ["-q", "export", str(sim_project), "--format", "patb"] + (["--frame", frame] if frame == "local" else [])
        assert main(args) == 0
        back = read_patb(out, small_sim.block.camera)
        info = json.loads((out / "export_frame.json").read_text())
        assert info["export_frame"] == frame and info["kind"] == "projected"
        shift = np.zeros(3) if frame == "crs" else np.asarray(info["origin_m"])
        g = back.ground
        for p, xyz in zip(g.point_index, g.xyz_m):
            np.testing.assert_allclose(xyz, surveyed[back.point_ids[p]] - shift, atol=1e-3)
