"""The DBAT SXB block (5 aerial frames over Strasbourg): our adjustment reproduces DBAT's published result.

DBAT (Börlin & Grussenmeyer) result file: script/sxb/result/report.txt. Its rotation is
Rx(omega) Ry(phi) Rz(kappa) camera -> object (our "omega_phi_kappa"); its "sigma0 in pixels" is sigma0 times
the 0.5 px prior. Control: sxb-control.txt minus ids 351 and 410 (check points, whose rays DBAT uses as tie
points). Prior sigmas: 0.5 px for the manual marks, 1 px for the SmartPoints, the control file's sigmas.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from adjustment.block import Block, GroundPoints, ImageObservations
from adjustment.bundle import AdjustmentOptions, adjust
from adjustment.camera import Camera
from adjustment.rotation import AngleConvention

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "dbat-sxb"
PIXEL_MM = 0.006
SENSOR_PX = (8858, 12996)
FOCAL_MM = 123.9392
PP_CORNER_MM = (26.5770, 38.8110)  # principal point from the upper-left corner (DBAT sxb.xml)
CHECK_IDS = (351, 410)

pytestmark = pytest.mark.shared_data


def _table(path: Path) -> list[list[str]]:
    rows = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            rows.append([c.strip() for c in line.split(",")])
    return rows


def _film_from_pixel(col_row: np.ndarray) -> np.ndarray:
    """Film mm with the origin at the sensor centre, x right, y up (DBAT: x_mm = col*0.006 - px, ...)."""
    w_mm, h_mm = SENSOR_PX[0] * PIXEL_MM, SENSOR_PX[1] * PIXEL_MM
    return np.column_stack([col_row[:, 0] * PIXEL_MM - 0.5 * w_mm, 0.5 * h_mm - col_row[:, 1] * PIXEL_MM])


def read_dbat_report(path: Path) -> dict:
    """The parts of a DBAT result file the test compares: sigma0, EO values/deviations, check deltas."""
    text = path.read_text()
    out = {"sigma0": float(re.search(r"Sigma0:\s+([0-9.]+)", text).group(1)),
           "sigma0_px": float(re.search(r"Sigma0 \(pixels\):\s+([0-9.]+)", text).group(1)),
           "redundancy": int(re.search(r"Redundancy\s+([0-9]+)", text).group(1)), "eo": {}}
    for m in re.finditer(r"Photo \d+: (\S+)\n(.*?)(?=\n\s+Photo \d+:|\n\s+Quality)", text, re.S):
        name, body = m.group(1), m.group(2)
        vals = {}
        for key in ("Omega", "Phi", "Kappa", "Xc", "Yc", "Zc"):
            mm = re.search(key + r":\s+Value:\s+(-?[0-9.]+).*?\n\s+Deviation:\s+([0-9.]+)", body, re.S)
            vals[key] = (float(mm.group(1)), float(mm.group(2)))
        out["eo"][name] = vals
    chk = text[text.index("Check measurements"):]
    diff = chk[chk.index("Diff"):]
    out["check"] = {}
    for line in diff.splitlines()[2:]:
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 5 or not parts[0].isdigit():
            break
        out["check"][int(parts[0])] = np.array([float(p) for p in parts[1:4]])
    return out


def sxb_block() -> Block:
    """The SXB block from DBAT's files: digital frame camera, film mm, control and check points."""
    base = DATA / "script" / "sxb"
    images = _table(base / "images" / "images.txt")
    image_ids = [Path(r[1]).name for r in images]
    image_of = {int(r[0]): k for k, r in enumerate(images)}
    marks = _table(base / "measurements" / "markpts.txt")
    smart = _table(base / "measurements" / "smartpts.txt")
    ctrl = _table(base / "reference" / "sxb-control.txt")
    rows = [(int(r[0]), image_of[int(r[1])], float(r[2]), float(r[3]), 0.5) for r in marks] + \
           [(int(r[0]), image_of[int(r[1])], float(r[2]), float(r[3]), 1.0) for r in smart]
    pids = sorted({r[0] for r in rows})
    pindex = {p: k for k, p in enumerate(pids)}
    cr = np.array([[r[2], r[3]] for r in rows])
    w_mm, h_mm = SENSOR_PX[0] * PIXEL_MM, SENSOR_PX[1] * PIXEL_MM
    camera = Camera(name="SXB (DBAT)", focal_mm=FOCAL_MM,
                    pp_mm=(PP_CORNER_MM[0] - 0.5 * w_mm, 0.5 * h_mm - PP_CORNER_MM[1]),
                    format_mm=(w_mm, h_mm), pixel_pitch_um=PIXEL_MM * 1e3, sensor_px=SENSOR_PX)
    obs = ImageObservations(image_index=np.array([r[1] for r in rows]),
                            point_index=np.array([pindex[r[0]] for r in rows]), xy_film_mm=_film_from_pixel(cr),
                            sigma_mm=np.array([r[4] for r in rows]) * PIXEL_MM)
    ground = GroundPoints(point_index=np.array([pindex[int(r[0])] for r in ctrl]),
                          xyz_m=np.array([[float(v) for v in r[2:5]] for r in ctrl]),
                          sigma_xyz_m=np.array([[float(v) for v in r[5:8]] for r in ctrl]),
                          is_check=np.array([int(r[0]) in CHECK_IDS for r in ctrl]))
    return Block(camera=camera, image_ids=image_ids, point_ids=[str(p) for p in pids], observations=obs,
                 ground=ground, convention=AngleConvention.OMEGA_PHI_KAPPA)


@pytest.fixture(scope="module")
def sxb():
    if not DATA.is_dir():
        pytest.skip(f"shared data not found at {DATA}")
    block = sxb_block()
    result = adjust(block, AdjustmentOptions(angle_convention="omega_phi_kappa", check_rays="tie", pos_mode="none"))
    return block, result, read_dbat_report(DATA / "script" / "sxb" / "result" / "report.txt")


def test_sigma0_and_redundancy_match_dbat(sxb):
    block, res, ref = sxb
    assert res.redundancy == ref["redundancy"]
    assert abs(res.sigma0 / ref["sigma0"] - 1) < 0.01
    # DBAT's "sigma0 in pixels" is sigma0 x the 0.5 px prior of the marks
    assert abs(res.sigma0 * 0.5 / ref["sigma0_px"] - 1) < 0.01


def test_exterior_orientation_matches_dbat_within_a_tenth_of_its_sigma(sxb):
    block, res, ref = sxb
    deg = np.degrees
    for i, name in enumerate(block.image_ids):
        eo = ref["eo"][name]
        phi, omega, kappa = (deg(a) for a in res.angles_rad[i])
        ours = {"Omega": (omega, deg(res.sigma_angles_rad[i, 1])), "Phi": (phi, deg(res.sigma_angles_rad[i, 0])),
                "Kappa": (kappa, deg(res.sigma_angles_rad[i, 2])),
                "Xc": (res.centers_m[i, 0], res.sigma_centers_m[i, 0]),
                "Yc": (res.centers_m[i, 1], res.sigma_centers_m[i, 1]),
                "Zc": (res.centers_m[i, 2], res.sigma_centers_m[i, 2])}
        for key, (value, dev) in eo.items():
            v, s = ours[key]
            assert abs(v - value) <= 0.1 * dev, (name, key, v, value, dev)
            # the deviations themselves agree to the report's 3 significant digits
            assert abs(s / dev - 1) < 0.01, (name, key, s, dev)


def test_check_point_deltas_match_dbat_within_1_cm(sxb):
    block, res, ref = sxb
    for pid, delta in ref["check"].items():
        k = res.check_ids.index(str(pid))
        np.testing.assert_allclose(res.check_delta_m[k], delta, atol=0.01)
