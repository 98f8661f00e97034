"""Calibration readers (pipeline/calibration_report.py) on the real hipp/HISTORY files in ../shared/data and on
transcriptions of the USGS reports that came with them (the PDFs are scanned images without a text layer;
the numbers below were read off the page images of Report_OSL_1785.pdf and calibration_report.pdf)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from pipeline.calibration_report import (
    camera_toml_text,
    fiducial_differences,
    intrinsics_csv_to_toml,
    parse_usgs_report_text,
    read_intrinsics_csv,
    read_usgs_report_text,
    scan_pixel_um_from_intrinsics_csv,
)
from pipeline.errors import InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
NAGAP = DATA / "nagap-94v3" / "camera_model_intrinsics.csv"
CASA = DATA / "history-casagrande-iceland" / "casa_grande" / "aerial_images" / "1978_09_06" / "camera_model_intrinsics.csv"
ICELAND = DATA / "history-casagrande-iceland" / "iceland" / "aerial_images" / "1980_08_22" / "camera_model_intrinsics.csv"
KH9_PC = DATA / "history-casagrande-iceland" / "casa_grande" / "kh9_pc_images" / "1978_03_25" / "camera_model_intrinsics.csv"


def need(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"shared data not available: {path}")
    return path


# USGS Report No. OSL/1785 (18 Aug 1992), Jena LMK 1000, sections I, II, VII, VIII, as pdftotext would lay
# them out.
OSL_1785 = """\
                                            USGS Report No. OSL/1785
                         REPORT OF CALIBRATION
                       of Aerial Mapping Camera              August 18, 1992

Camera type:  Jena LMK 1000*                 Camera serial No.:  266613B
Lens type:    Jena Lamegon PI/C              Lens serial No.:    7384525C
Nominal focal length:  153 mm                Maximum aperture:   f/4.5

I.  Calibrated Focal Length:  152.299 mm

This measurement is considered accurate within 0.005 mm

II.  Radial Distortion

 Field       D̄c                  Dc for azimuth angle
 angle                  0° A-C    90° A-D    180° B-D    270° B-C
degrees      um          um         um          um          um
   7.5        3           3          2           3           3
  15          4           4          4           4           5
  22.7        1           0          1           2           1
  30         -3          -4         -3          -2          -4
  35         -4          -2         -4          -3          -6
  40          3           4          2           3           4

The radial distortion is measured for each of four radii of the focal plane
separated by 90° in azimuth.

VII.  Principal Points and Fiducial Coordinates

                                                    X coordinate   Y coordinate
Indicated principal point, corner fiducials           0.006 mm      -0.006 mm
Indicated principal point, midside fiducials          0.007         -0.002
Principal point of autocollimation                    0.0            0.0
Calibrated principal point (point of symmetry)        0.006         -0.010

               Fiducial Marks

                    1                               -109.990 mm   -110.002 mm
                    2                                110.010       109.999
                    3                               -109.989       109.995
                    4                                109.998      -110.002
                    5                               -111.998        -0.004
                    6                                112.004         0.000
                    7                                  0.014       111.993
                    8                                  0.000      -112.002

VIII.  Distances Between Fiducial Marks

Corner fiducials (diagonals)
        1-2:  311.128 mm             3-4:  311.116 mm
Lines joining these markers intersect at an angle of  89° 59' 55"
Midside fiducials
        5-6:  224.002 mm             7-8:  223.996 mm
Corner fiducials (perimeter)
        1-3:  219.997 mm             2-3:  220.000 mm
        1-4:  219.988 mm             2-4:  220.001 mm
The method of measuring these distances is considered accurate within 0.005 mm.
"""

# USGS Report No. RT-R/427 (6 Jun 1978), Wild RC10 no. 1945 (the Casa Grande camera), sections I and VII.
RT_R_427 = """\
Camera type  Wild Heerbrugg RC10           Camera serial no.  1945
Lens type  Wild Universal Aviogon I        Lens serial no.  UAg I 6020
I.  Calibrated Focal Length:  152.865 mm
II.  Radial Distortion:
  7.5   -4   -5   -4   -4   -4
  15    -7   -6   -8   -7   -7
  22.5  -5   -7   -3   -7   -2
  30     2    0    3    0    4
  35     4    2    6    0    6
  40     1   -2    4    0    3

VII.  Principal Point and Fiducial Coordinates
Calibrated principal point (point of symmetry)   -0.030   -0.001
Fiducial Marks
   1   -105.983 mm   -106.005 mm
   2    105.996       106.006
   3   -105.998       105.985
   4    106.001      -106.005
   5   -110.004        -0.009
   6    110.013         0.024
   7     -0.003       109.999
   8      0.009      -109.992
VIII.  Distances Between Fiducial Marks
   1-2 299.805 mm     3-4 299.805 mm
   5-6 220.017 mm     7-8 219.991 mm
"""


# ------------------------------------------------------------------------------------------------ USGS text


def test_usgs_report_osl_1785():
    cam = parse_usgs_report_text(OSL_1785, "Report_OSL_1785.txt")
    c = cam["camera"]
    assert c["focal_length_mm"] == 152.299
    assert c["ppa_mm"] == [0.0, 0.0] and c["ppbs_mm"] == [0.006, -0.010]
    assert c["name"] == "Jena LMK 1000 no. 266613B lens Jena Lamegon PI/C"
    f = cam["fiducials"]
    assert f["ids"] == ["1", "2", "3", "4", "5", "6", "7", "8"]
    assert f["xy_mm"][0] == [-109.990, -110.002] and f["xy_mm"][6] == [0.014, 111.993]
    d = cam["distortion"]
    assert d["distortion_um"] == [3.0, 4.0, 1.0, -3.0, -4.0, 3.0]  # the mean column D̄c, not an azimuth
    assert abs(d["radius_mm"][0] - 152.299 * math.tan(math.radians(7.5))) < 1e-4  # 20.050 mm
    assert abs(d["radius_mm"][-1] - 127.794) < 1e-3  # 40 deg


def test_usgs_report_rt_r_427_and_file(tmp_path):
    p = tmp_path / "rt_r_427.txt"
    p.write_text(RT_R_427, encoding="utf-8")
    cam = read_usgs_report_text(p, format_mm=(230.0, 230.0))
    assert cam["camera"]["focal_length_mm"] == 152.865 and cam["camera"]["ppbs_mm"] == [-0.030, -0.001]
    assert "ppa_mm" not in cam["camera"] and cam["camera"]["format_mm"] == [230.0, 230.0]
    assert cam["camera"]["name"].startswith("Wild Heerbrugg RC10 no. 1945")
    assert cam["distortion"]["distortion_um"] == [-4.0, -7.0, -5.0, 2.0, 4.0, 1.0]
    assert dict(zip(cam["fiducials"]["ids"], cam["fiducials"]["xy_mm"]))["6"] == [110.013, 0.024]


def test_usgs_report_mistyped_fiducial_is_caught_by_the_distances():
    bad = OSL_1785.replace("-109.989       109.995", "-109.989       109.959")
    with pytest.raises(InputError, match=r"Report_OSL_1785.txt:\d+: .*fiducials 3 and 4.*mistyped") as e:
        parse_usgs_report_text(bad, "Report_OSL_1785.txt")
    assert e.value.line == OSL_1785.splitlines().index("        1-2:  311.128 mm             3-4:  311.116 mm") + 1


def test_usgs_report_errors():
    with pytest.raises(InputError, match="focal length is missing"):
        parse_usgs_report_text("Fiducial Marks\n1 1.0 1.0\n2 2.0 2.0\n3 3.0 3.0\n", "r.txt")
    with pytest.raises(InputError, match=r"r.txt:1: .*not in mm"):
        parse_usgs_report_text("Calibrated Focal Length: 0.152 mm\n", "r.txt")
    with pytest.raises(InputError, match="no 'Fiducial Marks' table"):
        parse_usgs_report_text("Calibrated Focal Length: 152.3 mm\n", "r.txt")
    dup = OSL_1785.replace("                    8  ", "                    7  ")
    with pytest.raises(InputError, match="fiducial 7 is listed twice"):
        parse_usgs_report_text(dup, "r.txt")
    with pytest.raises(InputError, match="cannot read"):
        read_usgs_report_text(Path("/nonexistent/report.txt"))


# ------------------------------------------------------------------------------------------------ real CSVs


def test_nagap_intrinsics_against_report_osl_1785():
    cam = read_intrinsics_csv(need(NAGAP), ids="usgs")
    assert cam["camera"]["focal_length_mm"] == 152.299  # report section I
    assert cam["camera"]["ppbs_mm"] == [0.006, -0.010]  # calibrated principal point (point of symmetry)
    assert scan_pixel_um_from_intrinsics_csv(NAGAP) == 20.0  # info94Roll3.txt: "Resolution: 20.0 [microns]"
    xy = dict(zip(cam["fiducials"]["ids"], cam["fiducials"]["xy_mm"]))
    assert xy["5"] == [-111.998, -0.004] and xy["1"] == [-109.990, -110.002]
    # the hipp CSV disagrees with the report in two places: fiducial 7's x sign and a typo in 3's y
    report = parse_usgs_report_text(OSL_1785, "OSL_1785")
    assert sorted(fiducial_differences(cam, report)) == ["fiducial 3 y: 109.9995 vs 109.995 mm",
                                                         "fiducial 7 x: -0.014 vs 0.014 mm"]


def test_casa_grande_intrinsics_against_report_rt_r_427():
    cam = read_intrinsics_csv(need(CASA), ids="usgs")
    assert cam["camera"]["focal_length_mm"] == 152.865 and cam["camera"]["ppbs_mm"] == [-0.030, -0.001]
    assert scan_pixel_um_from_intrinsics_csv(CASA) == 25.0
    assert fiducial_differences(cam, parse_usgs_report_text(RT_R_427, "RT-R/427")) == []
    pos = read_intrinsics_csv(CASA)  # default ids: the CSV's position names
    assert dict(zip(pos["fiducials"]["ids"], pos["fiducials"]["xy_mm"]))["corner_top_left"] == [-105.998, 105.985]


def test_iceland_intrinsics_against_wild_certificate():
    """Wild certificate of 15 UAG I no. 6056 (8 Jul 1977), page 3, 'seen on image plane frame' (y down):
    1 (-106.000, 106.004), 2 (-106.001, -106.004), 3 (106.003, -106.007), 4 (105.993, 105.997),
    S (.008, .006), PPA (.003, -.002); CFL 151.78 mm."""
    cam = read_intrinsics_csv(need(ICELAND))
    assert cam["camera"]["focal_length_mm"] == 151.78
    xy = dict(zip(cam["fiducials"]["ids"], cam["fiducials"]["xy_mm"]))
    assert sorted(xy) == ["corner_bottom_left", "corner_bottom_right", "corner_top_left", "corner_top_right"]
    certificate = {"corner_bottom_left": (-106.000, 106.004), "corner_top_left": (-106.001, -106.004),
                   "corner_top_right": (106.003, -106.007), "corner_bottom_right": (105.993, 105.997)}
    for p, (x, y) in certificate.items():
        assert xy[p] == [x, -y]  # the CSV flips the certificate's y axis to point up ...
    assert cam["camera"]["ppbs_mm"] == [0.008, 0.006]  # ... but keeps S's y unflipped: one of them is off
    assert scan_pixel_um_from_intrinsics_csv(ICELAND) == 20.0


def test_kh9_intrinsics_without_fiducials():
    cam = read_intrinsics_csv(need(KH9_PC))
    assert cam["camera"]["focal_length_mm"] == 1524.0 and "fiducials" not in cam
    assert scan_pixel_um_from_intrinsics_csv(KH9_PC) == 7.0
    assert "no fiducial coordinates" in intrinsics_csv_to_toml(KH9_PC)


def test_csv_errors(tmp_path):
    header = "focal_length,pixel_pitch,corner_top_left_x_mm,corner_top_left_y_mm"
    cases = {
        "abc,0.02,-110,110": r"bad.csv:2: column 'focal_length': 'abc' is not a number",
        "0.152,0.02,-110,110": r"bad.csv:2: .*0.152 is not in mm",
        "152.3,0.02,-110,": r"bad.csv:2: fiducial corner_top_left: .* both be given",
        "152.3,0.02,-110,110\n152.3,0.02,-110,110": r"bad.csv:3: 2 lines of values",
        "152.3,0.02,-110": r"bad.csv:2: 3 values for 4 header columns",
    }
    p = tmp_path / "bad.csv"
    for row, msg in cases.items():
        p.write_text(header + "\n" + row + "\n")
        with pytest.raises(InputError, match=msg):
            read_intrinsics_csv(p)
    p.write_text("focal_length,lens\n152.3,x\n")
    with pytest.raises(InputError, match=r"bad.csv:1: unknown column\(s\) 'lens'"):
        read_intrinsics_csv(p)
    p.write_text(header + "\n152.3,20,-110,110\n")
    with pytest.raises(InputError, match=r"pixel_pitch.*not a scan pixel size in mm"):
        scan_pixel_um_from_intrinsics_csv(p)


# ------------------------------------------------------------------------------------------------ TOML


def test_toml_writer_round_trip():
    cam = parse_usgs_report_text(OSL_1785, "OSL_1785", format_mm=(230.0, 230.0),
                                 mark={"shape": "dot", "diameter_mm": 1.0, "polarity": "bright"})
    cam["camera"]["name"] = 'tricky "name" \\ with\ttab'
    cam["extra"] = {"flag": True, "count": np.int64(3), "array": np.array([1.5, 2.5]), "tiny": 1e-12,
                    "key with space": "x"}
    text = camera_toml_text(cam, comments=["from OSL/1785", ""])
    assert text.startswith("# from OSL/1785\n#\n")
    back = tomllib.loads(text)
    assert back["camera"] == cam["camera"] and back["fiducials"] == cam["fiducials"]
    assert back["distortion"] == cam["distortion"]
    assert back["extra"] == {"flag": True, "count": 3, "array": [1.5, 2.5], "tiny": 1e-12, "key with space": "x"}
    with pytest.raises(ValueError, match="cannot write"):
        camera_toml_text({"camera": {"when": object()}})


def test_toml_is_a_valid_camera_file(tmp_path):
    """The written text passes the pipeline's camera reader (with a mark and the film format added)."""
    from pipeline.readers import read_camera

    cam = read_intrinsics_csv(need(NAGAP), ids="usgs", format_mm=(230.0, 230.0),
                              mark={"shape": "dot", "diameter_mm": 1.0, "polarity": "bright"})
    report = parse_usgs_report_text(OSL_1785, "OSL_1785")
    cam["distortion"] = report["distortion"]
    p = tmp_path / "camera.toml"
    p.write_text(camera_toml_text(cam), encoding="utf-8")
    cf = read_camera(p)
    assert cf.camera.focal_mm == 152.299 and cf.camera.pp_mm == (0.006, -0.010)
    assert cf.camera.fiducial_ids[:2] == ("5", "7")
    assert np.allclose(cf.camera.fiducials_mm[0], [-111.998, -0.004])
    assert cf.camera.radial_k != (0.0, 0.0, 0.0)


def test_intrinsics_csv_to_toml_comments():
    text = intrinsics_csv_to_toml(need(NAGAP))
    assert "# from camera_model_intrinsics.csv" in text and "# scan pixel size 20 um" in text
    assert "add [fiducials] mark" in text
    assert tomllib.loads(text)["camera"]["focal_length_mm"] == 152.299
