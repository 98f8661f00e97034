"""The MicMac reader (pipeline/foreign_micmac.py): conventions proved on MicMac's own Verif points, the Homol
files, the track building, and the real micmac-argentique-sat block (6 film frames + 2 satellite crops)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_data
from pipeline.errors import InputError
from pipeline.foreign_micmac import (
    _pair_files,
    build_tracks,
    micmac_residual_summary,
    modphgrstd_distortion,
    read_homol_dat,
    read_homol_pair,
    read_homol_txt,
    read_micmac,
    read_orientation,
)

DATA = ("micmac-argentique-sat",)
ORI = "Ori-Campari_Refined-SuperGlue"
FILM = "OIS-Reech_IGNF_PVA_1-0__1971-06-21__C2844-0141_1971_FR2117_"


def project_px(fb, image, ter_m: np.ndarray, distortion_px=None) -> np.ndarray:
    """Our projection of object points: our camera frame (x right, y up, z back), pinhole, the camera's
    distortion_px (or the one given)."""
    cam = fb.cameras[image.camera_id]
    distortion_px = distortion_px or cam.distortion_px
    p = (np.asarray(ter_m, float) - image.center_m) @ image.R_world_from_cam  # rows: R^T (X - C)
    depth = -p[:, 2]
    assert np.all(depth > 0), "points behind the camera"
    ideal = np.column_stack([cam.pp_px[0] + cam.focal_px * p[:, 0] / depth,
                             cam.pp_px[1] - cam.focal_px * p[:, 1] / depth])
    return distortion_px(ideal) if distortion_px is not None else ideal


# ----------------------------------------------------------------------------------------------------------
# 1. MicMac's Verif points: rotation, distortion and pixel conventions


@pytest.mark.shared_data
def test_verif_appuis_reproject():
    root = shared_data(*DATA)
    fb = read_micmac(root)
    by_name = {im.name: im for im in fb.images}
    worst, n = 0.0, 0
    for f in sorted((root / ORI).glob(f"Orientation-{FILM}*.xml")):
        o = read_orientation(f, root)
        assert o is not None and len(o.verif_im_px) >= 5
        im = by_name[Path(o.image).stem]
        cam_px = project_px(fb, im, o.verif_ter_m)
        A = o.affine_image_from_cam  # identity here; applied as MicMac does (after the distortion)
        image_px = cam_px @ A[:, :2].T + A[:, 2]
        err = np.abs(image_px - o.verif_im_px).max()
        worst, n = max(worst, err), n + len(image_px)
        assert err < 1e-3, f"{f.name}: {err:.3g} px"
        # the test discriminates: without the decentric and affine terms the points miss by > 0.1 px
        cam = fb.cameras[im.camera_id]
        d = cam.distortion
        radial_only = modphgrstd_distortion((d["cdist_x_px"], d["cdist_y_px"]),
                                            [d[k] for k in sorted(d) if k.startswith("coeff_r")])
        assert np.abs(project_px(fb, im, o.verif_ter_m, radial_only) - o.verif_im_px).max() > 0.1
    assert n == 60
    print(f"Verif: {n} Appuis of 6 frames reproject to {worst:.2e} px at most")


# ----------------------------------------------------------------------------------------------------------
# 2. Homol .dat and .txt


def write_dat(path: Path, rows) -> None:
    """A MicMac Homol .dat of (xA, yA, xB, yB) rows, weight 1."""
    rows = list(rows)
    b = struct.pack("<ii", 2, len(rows))
    for r in rows:
        b += struct.pack("<id4d", 2, 1.0, *r)
    path.write_bytes(b)


@pytest.mark.shared_data
def test_dat_equals_txt_and_truncated_dat(tmp_path):
    homol = shared_data(*DATA, "Homol-SG-All")
    n_files = 0
    for txt in sorted(homol.glob(f"Pastis{FILM}*/{FILM}*.txt")):
        t, d = read_homol_txt(txt), read_homol_dat(txt.with_suffix(".dat"))
        assert t.shape == d.shape
        # the .txt is the .dat written with 6 decimals
        assert np.abs(t - d).max() <= 5e-7 + 1e-9, txt.name
        assert np.array_equal(np.round(d[:, :4], 6), t[:, :4])
        n_files += 1
    assert n_files == 28  # 14 film-film pairs, both directions
    src = next(homol.glob(f"Pastis{FILM}1066.tif/{FILM}1067.tif.dat"))
    bad = tmp_path / "truncated.dat"
    bad.write_bytes(src.read_bytes()[:-10])
    with pytest.raises(InputError) as e:
        read_homol_pair(bad)
    assert e.value.path == bad and "truncated" in str(e.value)
    bad.write_bytes(struct.pack("<ii", 3, 0))
    with pytest.raises(InputError, match="dimension 3"):
        read_homol_dat(bad)


def test_dat_writer_round_trip(tmp_path):
    rows = [(1.5, 2.25, 3.125, 4.0), (10.0, 20.0, 30.0, 40.0)]
    write_dat(tmp_path / "a.dat", rows)
    got = read_homol_dat(tmp_path / "a.dat")
    assert np.array_equal(got[:, :4], np.array(rows)) and np.all(got[:, 4] == 1.0)


# ----------------------------------------------------------------------------------------------------------
# 3. tracks on a synthetic block

CALIB = """<?xml version="1.0" ?>
<ExportAPERO><CalibrationInternConique><KnownConv>eConvApero_DistM2C</KnownConv>
<PP>500 400</PP><F>1000</F><SzIm>1000 800</SzIm>
<CalibDistortion><ModPhgrStd><RadialePart><CDist>500 400</CDist><CoeffDist>1e-8</CoeffDist></RadialePart>
<P1>1e-7</P1><P2>0</P2><b1>1e-4</b1><b2>0</b2></ModPhgrStd></CalibDistortion>
</CalibrationInternConique></ExportAPERO>
"""


def orientation_xml(x: float, i00=(0.0, 0.0), centre: str | None = None) -> str:
    return f"""<?xml version="1.0" ?>
<ExportAPERO><OrientationConique>
<OrIntImaM2C><I00>{i00[0]} {i00[1]}</I00><V10>1 0</V10><V01>0 1</V01></OrIntImaM2C>
<TypeProj>eProjStenope</TypeProj>
<FileInterne>Ori-Test/AutoCal-Test.xml</FileInterne><RelativeNameFI>true</RelativeNameFI>
<Externe><KnownConv>eConvApero_DistM2C</KnownConv><Centre>{centre or f"{x} 0 1000"}</Centre>
<ParamRotation><CodageMatr><L1>1 0 0</L1><L2>0 -1 0</L2><L3>0 0 -1</L3></CodageMatr></ParamRotation></Externe>
<ConvOri><KnownConv>eConvApero_DistM2C</KnownConv></ConvOri>
</OrientationConique></ExportAPERO>
"""


def synthetic_block(root: Path) -> Path:
    """Images A, B, C (conic) and D (no orientation); C has a shifted OrIntImaM2C."""
    ori = root / "Ori-Test"
    ori.mkdir(parents=True)
    (ori / "AutoCal-Test.xml").write_text(CALIB)
    for name, x in (("A", 0.0), ("B", 100.0)):
        (ori / f"Orientation-{name}.tif.xml").write_text(orientation_xml(x))
    (ori / "Orientation-C.tif.xml").write_text(orientation_xml(200.0, i00=(5.0, -3.0)))
    pairs = {  # (imA, imB): rows xA yA xB yB
        ("A", "B"): [(10, 20, 30, 40), (100, 100, 200, 200), (500, 500, 600, 600)],
        ("B", "C"): [(30, 40, 50, 60), (200, 200, 300, 300)],
        ("A", "C"): [(101, 100, 300, 300)],  # joins A(100,100) and A(101,100) into one track: inconsistent
        ("A", "D"): [(1, 2, 3, 4)],
    }
    for (a, b), rows in pairs.items():
        for (p, q), rr in (((a, b), rows), ((b, a), [(r[2], r[3], r[0], r[1]) for r in rows])):
            d = root / "Homol" / f"Pastis{p}.tif"
            d.mkdir(parents=True, exist_ok=True)
            if {p, q} == {"A", "C"}:
                write_dat(d / f"{q}.tif.dat", rr)  # this pair only as .dat
            else:
                (d / f"{q}.tif.txt").write_text("".join(f"{r[0]:.6f} {r[1]:.6f} {r[2]:.6f} {r[3]:.6f} 1.000000\n"
                                                        for r in rr))
    return root


def test_tracks_synthetic(tmp_path):
    root = synthetic_block(tmp_path / "mm")
    fb = read_micmac(root)
    assert [im.name for im in fb.images] == ["A", "B", "C"]
    assert fb.crs is None and list(fb.cameras) == ["AutoCal-Test"]
    names = [im.name for im in fb.images]
    tracks = {}
    for k in range(len(fb.obs_point)):
        tracks.setdefault(int(fb.obs_point[k]), {})[names[fb.obs_image[k]]] = tuple(fb.obs_xy_px[k])
    assert sorted(tracks.values(), key=len, reverse=True) == [
        {"A": (10.0, 20.0), "B": (30.0, 40.0), "C": (45.0, 63.0)},  # C: OrIntImaM2C I00 (5, -3) removed
        {"A": (500.0, 500.0), "B": (600.0, 600.0)},
    ]
    text = "\n".join(fb.notes)
    assert "1 inconsistent tie point(s) dropped" in text and "'D.tif' left out" in text
    assert "(2 .txt, 1 .dat)" in text and "OrIntImaM2C" in text
    # the camera: ModPhgrStd at a point, by hand
    cam = fb.cameras["AutoCal-Test"]
    dx, dy = 100.0, 50.0
    r2 = dx * dx + dy * dy
    want = (500 + dx * (1 + 1e-8 * r2) + (2 * dx * dx + r2) * 1e-7 + 1e-4 * dx,
            400 + dy * (1 + 1e-8 * r2) + 2 * dx * dy * 1e-7)
    assert np.allclose(cam.distortion_px(np.array([[600.0, 450.0]]))[0], want, rtol=0, atol=1e-9)
    # nadir camera, MicMac's y down = our y up flipped: R_world_from_cam = identity
    assert np.allclose(fb.images[0].R_world_from_cam, np.eye(3))


def test_build_tracks_tolerance():
    m1 = np.array([[1.0, 2.0, 3.0, 4.0]])
    m2 = np.array([[3.0 + 4e-7, 4.0 - 4e-7, 5.0, 6.0]])  # the same point of image 1 to 1e-6
    m3 = np.array([[3.0 + 1e-4, 4.0, 7.0, 8.0]])  # a different point of image 1
    tr = build_tracks([(0, 1, m1), (1, 2, m2)])
    assert np.array_equal(tr.obs_point, [0, 0, 0]) and np.array_equal(tr.obs_image, [0, 1, 2])
    tr = build_tracks([(0, 1, m1), (1, 3, m3)])
    assert tr.obs_point.max() == 1 and tr.n_inconsistent == 0


def test_errors(tmp_path):
    root = synthetic_block(tmp_path / "mm")
    with pytest.raises(InputError, match="not a folder"):
        read_micmac(root / "nothing")
    (root / "Ori-Other").mkdir()
    with pytest.raises(InputError, match="Ori-Other, Ori-Test"):
        read_micmac(root)
    with pytest.raises(InputError, match="the orientation folders are: Ori-Other, Ori-Test"):
        read_micmac(root, ori="Ori-Missing")
    assert len(read_micmac(root, ori="Ori-Test", homol="Homol").images) == 3
    bad = root / "Ori-Test" / "Orientation-B.tif.xml"
    bad.write_text(orientation_xml(0.0, centre="1 2 abc"))
    with pytest.raises(InputError) as e:
        read_micmac(root, ori="Test")
    assert e.value.path == bad and "<Centre>" in str(e.value)
    bad.write_text("<ExportAPERO><OrientationConique>")
    with pytest.raises(InputError, match="not a readable XML"):
        read_micmac(root, ori="Test")
    bad.write_text(orientation_xml(0.0))
    (root / "Ori-Test" / "AutoCal-Test.xml").unlink()
    with pytest.raises(InputError, match="AutoCal-Test.xml"):
        read_micmac(root, ori="Test")
    (root / "Homol").rename(root / "NoHomol")
    with pytest.raises(InputError, match="no tie-point folder"):
        read_micmac(root, ori="Test")


# ----------------------------------------------------------------------------------------------------------
# 4. the real block


@pytest.mark.shared_data
def test_real_block():
    root = shared_data(*DATA)
    fb = read_micmac(root)
    assert fb.tool == "micmac" and fb.crs is None and fb.points_xyz_m is None
    assert [im.name[-4:] for im in fb.images] == ["1066", "1067", "1068", "1122", "1123", "1124"]
    assert all(im.name.startswith(FILM) for im in fb.images)
    cam = fb.cameras["AutoCal_Foc-50670_Cam-CAM1971-1971"]
    assert (cam.width_px, cam.height_px) == (3533, 3533) and abs(cam.focal_px - 2497.87242300816706) < 1e-9
    crops = [n for n in fb.notes if "Crop-IMG_PHR1A" in n and "left out" in n]
    assert len(crops) == 2
    for R in (im.R_world_from_cam for im in fb.images):
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        assert R[2, 2] > 0.99  # our z (back) points up: a vertical photograph
    counts = np.bincount(fb.obs_point)
    n_points, n_obs = len(counts), len(fb.obs_point)
    print(f"{n_points} tie points, {n_obs} observations, multiplicity {np.bincount(counts).tolist()}")
    assert counts.min() >= 2 and (counts >= 3).sum() > 50  # multi-image tracks, as MicMac's NbPtsMul says
    assert (n_points, n_obs) == (427, 955)
    # every film-film pair of the Homol folder shares tie points in the block
    files = _pair_files(root / "Homol-SG-All")
    film_pairs = {frozenset((Path(a).stem, Path(b).stem)) for a, b in files
                  if a.startswith(FILM) and b.startswith(FILM)}
    assert len(film_pairs) == 14
    names = [im.name for im in fb.images]
    seen = {}
    for p, i in zip(fb.obs_point, fb.obs_image):
        seen.setdefault(int(p), set()).add(names[i])
    for pair in film_pairs:
        assert any(pair <= s for s in seen.values()), sorted(pair)
    # the observations are inside the frames
    assert np.all((fb.obs_xy_px >= -0.5) & (fb.obs_xy_px <= 3533 - 0.5))


@pytest.mark.shared_data
def test_tracks_match_micmac_counts():
    """With the satellite crops included, our per-image point counts are MicMac's NbPts of Residus.xml."""
    root = shared_data(*DATA)
    files = _pair_files(root / "Homol-SG-All")
    names = sorted({a for a, _ in files})
    idx = {n: i for i, n in enumerate(names)}
    done, matches = set(), []
    for (a, b), f in sorted(files.items()):
        if frozenset((a, b)) not in done:
            done.add(frozenset((a, b)))
            matches.append((idx[a], idx[b], read_homol_pair(f)))
    tr = build_tracks(matches)
    assert tr.n_inconsistent == 0
    per_image = np.bincount(tr.obs_image, minlength=len(names))
    mult = np.bincount(tr.obs_point)[tr.obs_point]
    per_image_mul = np.bincount(tr.obs_image[mult >= 3], minlength=len(names))
    res = micmac_residual_summary(root / ORI / "Residus.xml")
    for n in names:
        if n.startswith(FILM):
            r = res["images"][Path(n).stem]
            assert per_image[idx[n]] == r["n_points"], n
            assert per_image_mul[idx[n]] >= r["n_points_mul"] > 0, n


@pytest.mark.shared_data
def test_residual_summary():
    res = micmac_residual_summary(shared_data(*DATA, ORI, "Residus.xml"))
    assert abs(res["average_residual_px"] - 1.13331933573486632) < 1e-12
    assert res["iteration"] == 24 and res["n_iterations"] == 25 and len(res["images"]) == 8
    r = res["images"][FILM + "1066"]
    assert r["n_points"] == 202 and abs(r["residual_px"] - 1.00741272489057643) < 1e-12
    assert abs(r["perc_ok"] - 97.0297029702970235) < 1e-9 and r["n_points_mul"] == 55
