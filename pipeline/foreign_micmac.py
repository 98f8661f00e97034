"""MicMac (IGN) blocks as a ForeignBlock: the conic orientations of an ``Ori-*`` folder, their camera files and
the tie points of a ``Homol*`` folder (docs of the layout: the MicMac documentation, DocMicMac.pdf).

What is read, and MicMac's conventions (each checked numerically against the ``<Verif><Appuis>`` image/ground
pairs MicMac writes into every orientation file: tests/test_foreign_micmac.py reproduces them to < 1e-3 px):

* ``Ori-X/Orientation-<image>.xml``: ``<OrientationConique>`` with ``<TypeProj>eProjStenope`` and
  ``<KnownConv>eConvApero_DistM2C``. ``<Externe><Centre>`` is the projection centre; ``<ParamRotation>
  <CodageMatr>`` L1..L3 are the rows of the rotation *camera -> world* (X_world = Centre + R x_cam) with
  MicMac's camera frame x right, y down, z forward (the Verif points have z > 0 and reproject with R^T; with R
  they miss by 15-36 px). Ours (x right, y up, z back): R_world_from_cam = R @ diag(1, -1, -1).
* the camera (``<FileInterne>``, relative to the block's root when ``<RelativeNameFI>`` is true, or an inline
  ``<Interne>``): ``<CalibrationInternConique>`` with PP, F (pixels) and SzIm. Projection: ideal ("monde")
  pixel = PP + F (x/z, y/z); measured ("camera") pixel = DistM2C(ideal); image pixel = OrIntImaM2C(measured)
  (ElCamera::DComplM2C in MicMac's src/photogram/phgr_basic.cpp applies mGlobOrImaM2C after the distortion).
* the distortion ``<ModPhgrStd>`` ("Fraser"; cDistModStdPhpgr::Direct and ElDistRadiale::Direct in MicMac's
  src/photogram/phgr_dist.cpp), with d = p - CDist, r2 = |d|^2 (pixels, CDist = PP here):
      radial:  p_rad = CDist + d (1 + sum_i CoeffDist_i r2^i)          (CoeffDist: r^2, r^4, r^6, ...)
      x += (2 dx^2 + r2) P1 + 2 dx dy P2 + b1 dx + b2 dy
      y += (2 dy^2 + r2) P2 + 2 dx dy P1
  (decentric and affine terms on the offsets from the *radial* centre CDist; the affine terms act on x only).
  MicMac replaces the radial polynomial by its tangent beyond an RMax (at least the distance from CDist to the
  image's farthest corner): identical inside the image; this reader keeps the polynomial everywhere.
  ``<ModRad>`` (radial only) and ``<ModNoDist>`` are read too; other models (ModUnif, grids) are refused.
* ``<OrIntImaM2C>`` (I00, V10, V01: image = I00 + V10 x + V01 y) is per image, ForeignCamera per camera: the
  tie points of an image whose map is not the identity are mapped back through its inverse into the camera's
  pixels (a note says which images), so that ``distortion_px`` of the shared camera predicts them.
* pixels: taken as ours (x = column right, y = row down, the centre of the top-left pixel at (0, 0)) and kept
  unchanged. Evidence: MMVII's image interpolation (MMVII/src/ImagesBase/cIm2d_Interpolators.cpp) weights
  pixel [i, j] by W(x - i, y - j), i.e. pixel centres at integer coordinates; MicMac V1 (which wrote these
  files) is assumed to index its images the same way. No documented statement was found, and the Verif test
  cannot tell (MicMac computes Im and Ter in its own convention): a 0.5 px error here would shift only the
  principal point, which a self-calibration absorbs.
* ``Homol*/Pastis<imA>/<imB>.txt`` (lines ``xA yA xB yB [weight]``, pixels, 6 decimals) or ``.dat`` (MicMac's
  binary form, little-endian: int32 dimension 2, int32 count, then per record int32 nb = 2, float64 weight,
  4 float64 xA yA xB yB: the same values as the .txt, not rounded). Each unordered pair is read once (the .txt
  when there is one, else the .dat; the direction imA < imB first). Weights are not kept (a note says so when
  they are not all 1). Multi-image tie points (tracks) join the measurements that are the same point of an
  image (equal to ``TIE_TOLERANCE_PX``) across pairs; a track with two different points of one image is
  dropped (counted in the notes).
* images: ours are the file names without the extension; only images with a conic ``Orientation-*.xml`` enter
  (satellite crops with RPC / polynomial sensor models, ``GB-Orientation-*.xml``, are left out with a note).
* CRS: MicMac's orientation files do not say which CRS the centres are in: ``crs`` is None, the caller gives it
  (the micmac-argentique-sat block is in Lambert-93, EPSG:2154).

``micmac_residual_summary`` reads a ``Residus.xml`` (MicMac's residuals per iteration) for comparisons.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .foreign import ForeignBlock, ForeignCamera, ForeignImage

TOOL = "micmac"
TIE_TOLERANCE_PX = 1e-6  # two measurements of one image closer than this (each coordinate) are the same point
IMAGE_SUFFIXES = (".tif", ".tiff", ".jpg", ".jpeg", ".png", ".cr2", ".nef", ".dng", ".raw", ".bmp", ".jp2")
FLIP = np.diag([1.0, -1.0, -1.0])
DAT_HEADER_BYTES = 8
DAT_RECORD = np.dtype([("nb", "<i4"), ("weight", "<f8"), ("xy", "<f8", (4,))])


def image_id(micmac_name: str) -> str:
    """Our image id of a MicMac image name: the file name without folders and its image extension."""
    name = Path(micmac_name.replace("\\", "/")).name
    p = Path(name)
    return p.stem if p.suffix.lower() in IMAGE_SUFFIXES else name


# ----------------------------------------------------------------------------------------------------------
# XML helpers


def _parse_xml(path: Path) -> ET.Element:
    if not path.is_file():
        raise InputError("file not found; check the MicMac folder (or the name it is given in)", path)
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as e:
        raise InputError(f"not a readable XML file ({e}); re-export it from MicMac", path) from None


def _child(elem: ET.Element, tag: str, path: Path) -> ET.Element:
    c = elem.find(tag)
    if c is None:
        raise InputError(f"no <{tag}> in <{elem.tag}>; not a MicMac file of the expected kind (or a damaged one)",
                         path)
    return c


def _numbers(elem: ET.Element, tag: str, n: int | None, path: Path) -> np.ndarray:
    """The n floats of a child element's text (n None: one or more)."""
    c = _child(elem, tag, path)
    try:
        v = np.array([float(t) for t in (c.text or "").split()], float)
    except ValueError:
        raise InputError(f"<{tag}> in <{elem.tag}> is {c.text!r}: expected numbers", path) from None
    if (n is not None and v.size != n) or v.size == 0 or not np.all(np.isfinite(v)):
        raise InputError(f"<{tag}> in <{elem.tag}> is {c.text!r}: expected {n or 'one or more'} finite number(s)",
                         path)
    return v


def _number(elem: ET.Element, tag: str, path: Path) -> float:
    return float(_numbers(elem, tag, 1, path)[0])


def _flag(elem: ET.Element, tag: str, default: bool) -> bool:
    c = elem.find(tag)
    if c is None or c.text is None:
        return default
    return c.text.strip().lower() in ("true", "1")


# ----------------------------------------------------------------------------------------------------------
# the camera


def modphgrstd_distortion(cdist_px, coeff_r2n, p1: float = 0.0, p2: float = 0.0, b1: float = 0.0,
                          b2: float = 0.0) -> Callable[[np.ndarray], np.ndarray]:
    """MicMac's ModPhgrStd ("Fraser") DistM2C as a vectorised ideal px (N, 2) -> measured px (N, 2) function."""
    c = np.asarray(cdist_px, float).reshape(2)
    k = tuple(float(v) for v in coeff_r2n)
    p1, p2, b1, b2 = float(p1), float(p2), float(b1), float(b2)

    def distortion_px(ideal_px: np.ndarray) -> np.ndarray:
        q = np.asarray(ideal_px, float)
        if q.shape[-1] != 2:
            raise ValueError(f"pixels must be (..., 2), got shape {q.shape}")
        dx, dy = q[..., 0] - c[0], q[..., 1] - c[1]
        r2 = dx * dx + dy * dy
        radial = np.zeros_like(r2)
        r2n = np.ones_like(r2)
        for kk in k:
            r2n = r2n * r2
            radial = radial + kk * r2n
        x = c[0] + dx * (1.0 + radial) + (2.0 * dx * dx + r2) * p1 + 2.0 * dx * dy * p2 + b1 * dx + b2 * dy
        y = c[1] + dy * (1.0 + radial) + (2.0 * dy * dy + r2) * p2 + 2.0 * dx * dy * p1
        return np.stack([x, y], axis=-1)

    return distortion_px


def _radial_part(elem: ET.Element, path: Path) -> tuple[np.ndarray, list[float]]:
    cdist = _numbers(elem, "CDist", 2, path)
    coeffs = []
    for c in elem.findall("CoeffDist"):
        try:
            coeffs.append(float(c.text))
        except (TypeError, ValueError):
            raise InputError(f"<CoeffDist> in <{elem.tag}> is {c.text!r}: expected a number", path) from None
    return cdist, coeffs


def _distortion(calib: ET.Element, path: Path) -> tuple[str, dict[str, float], Callable | None]:
    """(model name, coefficients, distortion_px) of a <CalibrationInternConique>'s <CalibDistortion>."""
    dists = calib.findall("CalibDistortion")
    models = [(d, list(d)) for d in dists]
    real = [(d, ch) for d, ch in models if not (len(ch) == 1 and ch[0].tag == "ModNoDist")]
    if not real:
        return "ModNoDist", {}, None
    if len(real) > 1:
        raise InputError(f"{len(real)} composed <CalibDistortion> models; only one (ModPhgrStd, ModRad or "
                         f"ModNoDist) is read: export the calibration with a single model", path)
    d, ch = real[0]
    if len(ch) != 1:
        raise InputError("<CalibDistortion> must hold exactly one model element", path)
    m = ch[0]
    if m.tag == "ModPhgrStd":
        cdist, coeffs = _radial_part(_child(m, "RadialePart", path), path)
        p1, p2, b1, b2 = (_number(m, t, path) if m.find(t) is not None else 0.0 for t in ("P1", "P2", "b1", "b2"))
    elif m.tag == "ModRad":
        cdist, coeffs = _radial_part(m, path)
        p1 = p2 = b1 = b2 = 0.0
    else:
        raise InputError(f"distortion model <{m.tag}> is not supported (ModPhgrStd, ModRad and ModNoDist are); "
                         f"convert the calibration to one of them in MicMac (e.g. Tapas Fraser or RadialStd)", path)
    coef = {"cdist_x_px": float(cdist[0]), "cdist_y_px": float(cdist[1])}
    coef.update({f"coeff_r{2 * (i + 1)}": float(v) for i, v in enumerate(coeffs)})
    coef.update({"p1": p1, "p2": p2, "b1": b1, "b2": b2})
    return m.tag, coef, modphgrstd_distortion(cdist, coeffs, p1, p2, b1, b2)


def read_calibration(path: Path, camera_id: str | None = None, elem: ET.Element | None = None) -> ForeignCamera:
    """A MicMac <CalibrationInternConique> (an AutoCal / camera file, or ``elem`` inline) as a ForeignCamera."""
    path = Path(path)
    if elem is None:
        root = _parse_xml(path)
        elem = root if root.tag == "CalibrationInternConique" else root.find(".//CalibrationInternConique")
        if elem is None:
            raise InputError("no <CalibrationInternConique>: not a MicMac conic camera file", path)
    conv = elem.findtext("KnownConv")
    if conv is not None and conv.strip() != "eConvApero_DistM2C":
        raise InputError(f"camera convention <KnownConv>{conv.strip()}: only eConvApero_DistM2C (MicMac's own) is "
                         f"read", path)
    pp = _numbers(elem, "PP", 2, path)
    f = _number(elem, "F", path)
    size = _numbers(elem, "SzIm", 2, path)
    if not f > 0 or np.any(size <= 0) or np.any(size != np.round(size)):
        raise InputError(f"F = {f} and SzIm = {size.tolist()}: expected a positive focal length and a positive "
                         f"integer image size (pixels)", path)
    model, coef, fn = _distortion(elem, path)
    return ForeignCamera(id=camera_id or path.stem, width_px=int(size[0]), height_px=int(size[1]), focal_px=f,
                         pp_px=(float(pp[0]), float(pp[1])), model=model, distortion=coef, distortion_px=fn)


# ----------------------------------------------------------------------------------------------------------
# an orientation


@dataclass
class MicMacOrientation:
    """One ``Orientation-<image>.xml`` as MicMac writes it (MicMac's frames)."""

    path: Path
    image: str  # MicMac's image name (with its extension)
    center_m: np.ndarray  # (3,)
    R_world_from_micmac_cam: np.ndarray  # (3, 3) CodageMatr: MicMac's camera (x right, y down, z forward) -> world
    calibration: Path | None  # the camera file, or None for an inline <Interne>
    affine_image_from_cam: np.ndarray  # (2, 3) OrIntImaM2C: image px = A @ [x, y, 1] of the camera's px
    interne: ET.Element | None = None
    verif_im_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # <Verif><Appuis> <Im>
    verif_ter_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # ... <Ter>

    @property
    def R_world_from_cam(self) -> np.ndarray:
        """The rotation from our camera frame (x right, y up, z back) to the world."""
        return self.R_world_from_micmac_cam @ FLIP


def read_orientation(path: Path, root: Path) -> MicMacOrientation | None:
    """An ``Orientation-*.xml`` (camera file names relative to ``root``); None when it is not a conic
    (pinhole) orientation."""
    path = Path(path)
    xml = _parse_xml(path)
    oc = xml if xml.tag == "OrientationConique" else xml.find("OrientationConique")
    if oc is None:
        return None
    proj = (oc.findtext("TypeProj") or "eProjStenope").strip()
    if proj != "eProjStenope":
        return None
    for conv in (oc.findtext("Externe/KnownConv"), oc.findtext("ConvOri/KnownConv")):
        if conv is not None and conv.strip() != "eConvApero_DistM2C":
            raise InputError(f"orientation convention {conv.strip()}: only eConvApero_DistM2C (MicMac's own) is "
                             f"read; re-export the orientation with MicMac's default convention", path)
    ext = _child(oc, "Externe", path)
    center = _numbers(ext, "Centre", 3, path)
    rot = _child(ext, "ParamRotation", path)
    mat = rot.find("CodageMatr")
    if mat is None:
        have = ", ".join(c.tag for c in rot) or "nothing"
        raise InputError(f"<ParamRotation> holds {have}: only <CodageMatr> (a rotation matrix) is read; export "
                         f"the orientation with a matrix (MicMac's default)", path)
    R = np.array([_numbers(mat, t, 3, path) for t in ("L1", "L2", "L3")])
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise InputError(f"<CodageMatr> is not a rotation matrix (R R^T - I up to "
                         f"{np.abs(R @ R.T - np.eye(3)).max():.2g}, det {np.linalg.det(R):.6f})", path)
    A = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    aff = oc.find("OrIntImaM2C")
    if aff is not None:
        i00, v10, v01 = (_numbers(aff, t, 2, path) for t in ("I00", "V10", "V01"))
        A = np.column_stack([v10, v01, i00])
        if abs(np.linalg.det(A[:, :2])) < 1e-12:
            raise InputError(f"<OrIntImaM2C> is singular (V10 {v10.tolist()}, V01 {v01.tolist()})", path)
    calib = None
    interne = oc.find("Interne")
    if interne is None:
        fi = oc.findtext("FileInterne")
        if fi is None or not fi.strip():
            raise InputError("neither <FileInterne> nor <Interne>: the orientation names no camera", path)
        fi = fi.strip()
        calib = (Path(root) / fi) if _flag(oc, "RelativeNameFI", False) else Path(fi)
        if not calib.is_file():
            raise InputError(f"its camera file <FileInterne>{fi} is not at {calib}; copy the calibration there "
                             f"(relative to the block's root when <RelativeNameFI> is true)", path)
    im, ter = [], []
    for ap in oc.findall("Verif/Appuis"):
        im.append(_numbers(ap, "Im", 2, path))
        ter.append(_numbers(ap, "Ter", 3, path))
    name = path.name[len("Orientation-"):-len(".xml")] if path.name.startswith("Orientation-") else path.stem
    return MicMacOrientation(path=path, image=name, center_m=center, R_world_from_micmac_cam=R, calibration=calib,
                             affine_image_from_cam=A, interne=interne,
                             verif_im_px=np.array(im).reshape(-1, 2), verif_ter_m=np.array(ter).reshape(-1, 3))


# ----------------------------------------------------------------------------------------------------------
# tie points


def read_homol_txt(path: Path) -> np.ndarray:
    """A Homol .txt (``xA yA xB yB [weight]`` per line) as (N, 5) floats (weight 1 where it is missing)."""
    path = Path(path)
    rows = []
    with open(path, encoding="utf-8", errors="replace") as f:
        for line_no, line in enumerate(f, start=1):
            parts = line.split()
            if not parts:
                continue
            try:
                v = [float(t) for t in parts]
            except ValueError:
                v = []
            if len(v) not in (4, 5) or not all(np.isfinite(v)):
                raise InputError(f"expected 'xA yA xB yB [weight]' (4 or 5 numbers), got {line.strip()[:80]!r}; "
                                 f"fix or delete the line (or the file, MicMac reads the .dat beside it)", path,
                                 line_no)
            rows.append(v if len(v) == 5 else v + [1.0])
    return np.array(rows, float).reshape(-1, 5)


def read_homol_dat(path: Path) -> np.ndarray:
    """A Homol .dat (MicMac's binary tie points of an image pair) as (N, 5) floats xA yA xB yB weight."""
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) < DAT_HEADER_BYTES:
        raise InputError(f"{len(raw)} bytes: too short for a MicMac Homol .dat (an 8-byte header: dimension, "
                         f"count); re-run the tie-point export or delete the file", path)
    dim, count = (int(v) for v in np.frombuffer(raw[:DAT_HEADER_BYTES], "<i4"))
    want = DAT_HEADER_BYTES + count * DAT_RECORD.itemsize
    if dim != 2 or count < 0:
        raise InputError(f"header (dimension {dim}, count {count}) is not a MicMac Homol .dat of an image pair "
                         f"(dimension 2); re-run the tie-point export or delete the file", path)
    if len(raw) != want:
        raise InputError(f"{len(raw)} bytes, but its header announces {count} records of {DAT_RECORD.itemsize} "
                         f"bytes ({want} bytes): truncated or damaged; re-run the tie-point export (or give a "
                         f".txt beside it)", path)
    rec = np.frombuffer(raw[DAT_HEADER_BYTES:], DAT_RECORD)
    bad = np.flatnonzero(rec["nb"] != 2)
    if bad.size:
        raise InputError(f"record {int(bad[0])} has {int(rec['nb'][bad[0]])} points (2 expected): not a MicMac "
                         f"Homol .dat of an image pair", path)
    out = np.column_stack([rec["xy"], rec["weight"]]).astype(float)
    if not np.all(np.isfinite(out)):
        raise InputError("non-finite coordinates or weights: a damaged file; re-run the tie-point export", path)
    return out


def read_homol_pair(path: Path) -> np.ndarray:
    """A Homol pair file (.txt or .dat by its suffix) as (N, 5): xA yA xB yB weight (pixels)."""
    path = Path(path)
    if path.suffix == ".dat":
        return read_homol_dat(path)
    return read_homol_txt(path)


def _pair_files(homol: Path) -> dict[tuple[str, str], Path]:
    """{(imA, imB): the file to read} per ordered pair of MicMac image names (.txt preferred over .dat)."""
    out: dict[tuple[str, str], Path] = {}
    for d in sorted(homol.iterdir()):
        if not (d.is_dir() and d.name.startswith("Pastis")):
            continue
        a = d.name[len("Pastis"):]
        for f in sorted(d.iterdir()):
            if f.suffix not in (".txt", ".dat") or not f.is_file():
                continue
            key = (a, f.name[:-4])
            if key not in out or f.suffix == ".txt":
                out[key] = f
    return out


def _same_point_edges(img: np.ndarray, xy: np.ndarray, tol: float) -> np.ndarray:
    """(E, 2) index pairs of measurements of one image within ``tol`` in x and in y."""
    order = np.lexsort((xy[:, 1], xy[:, 0], img))
    im_s, xy_s = img[order], xy[order]
    edges = []
    n = len(order)
    for k in range(1, n):
        same = (im_s[k:] == im_s[:-k]) & (xy_s[k:, 0] - xy_s[:-k, 0] <= tol)
        if not same.any():
            break
        hit = same & (np.abs(xy_s[k:, 1] - xy_s[:-k, 1]) <= tol)
        i = np.flatnonzero(hit)
        edges.append(np.column_stack([order[i], order[i + k]]))
    return np.concatenate(edges) if edges else np.zeros((0, 2), int)


def _components(n: int, edges: np.ndarray) -> np.ndarray:
    """Connected-component labels (the smallest member index) of n nodes joined by (E, 2) edges."""
    label = np.arange(n)
    if len(edges) == 0:
        return label
    a, b = edges[:, 0], edges[:, 1]
    while True:
        m = np.minimum(label[a], label[b])
        new = label.copy()
        np.minimum.at(new, a, m)
        np.minimum.at(new, b, m)
        new = new[new]  # pointer jumping
        while True:
            nxt = new[new]
            if np.array_equal(nxt, new):
                break
            new = nxt
        if np.array_equal(new, label):
            return label
        label = new


@dataclass
class Tracks:
    """Multi-image tie points built from pairwise matches."""

    obs_image: np.ndarray  # (N,) image index
    obs_point: np.ndarray  # (N,) track number 0..n_points-1
    obs_xy_px: np.ndarray  # (N, 2)
    n_inconsistent: int  # tracks dropped: two different points of one image
    n_inconsistent_measurements: int  # the distinct measurements in those tracks


def build_tracks(matches: list[tuple[int, int, np.ndarray]], tol_px: float = TIE_TOLERANCE_PX) -> Tracks:
    """Tracks from pairwise matches [(image a, image b, (N, >=4) xA yA xB yB)]: measurements equal to ``tol_px``
    in one image are one point, matches join points; tracks with two points of one image are dropped."""
    imgs, xys = [], []
    for ia, ib, m in matches:
        m = np.asarray(m, float)
        if m.size == 0:
            continue
        if m.ndim != 2 or m.shape[1] < 4:
            raise ValueError(f"matches must be (N, >=4) xA yA xB yB, got shape {m.shape}")
        n = len(m)
        imgs.append(np.repeat(np.array([[ia, ib]]), n, axis=0).reshape(-1))
        xys.append(m[:, :4].reshape(-1, 2))  # rows: A0, B0, A1, B1, ...
    if not imgs:
        z = np.zeros(0, int)
        return Tracks(z, z.copy(), np.zeros((0, 2)), 0, 0)
    img = np.concatenate(imgs).astype(int)
    xy = np.concatenate(xys)
    M = len(img)
    same = _same_point_edges(img, xy, tol_px)
    point = _components(M, same)  # the image point of each measurement
    match = np.column_stack([np.arange(0, M, 2), np.arange(1, M, 2)])
    track = _components(M, np.concatenate([same, match]))
    # one row per distinct image point: (track, point, image)
    pts, first = np.unique(point, return_index=True)
    p_track, p_img = track[first], img[first]
    n_pts_per_track = np.bincount(p_track, minlength=M)
    ti = np.unique(np.column_stack([p_track, p_img]), axis=0)
    n_img_per_track = np.bincount(ti[:, 0], minlength=M)
    bad_track = n_pts_per_track > n_img_per_track
    keep = ~bad_track[p_track]
    n_bad = int(np.count_nonzero(bad_track))
    n_bad_meas = int(np.count_nonzero(~keep))
    k_track, k_img, k_xy = p_track[keep], p_img[keep], xy[first[keep]]
    # number the tracks in the order of their first measurement; rows sorted by track, then image
    uniq, number = np.unique(k_track, return_inverse=True)
    order = np.lexsort((k_img, number))
    return Tracks(k_img[order], number[order], k_xy[order], n_bad, n_bad_meas)


# ----------------------------------------------------------------------------------------------------------
# the block


def _only_folder(root: Path, prefix: str, name: str | None, what: str, option: str) -> Path:
    found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith(prefix))
    if name is not None:
        for cand in (name, prefix + name if not name.startswith(prefix) else None):
            if cand and (root / cand).is_dir():
                return root / cand
        raise InputError(f"no {what} folder {name!r} here; the {what} folders are: {', '.join(found) or 'none'}",
                         root)
    if not found:
        raise InputError(f"no {what} folder ({prefix}*) in the MicMac block's folder; give the folder that holds "
                         f"the Ori-* and Homol* folders", root)
    if len(found) > 1:
        raise InputError(f"{len(found)} {what} folders: {', '.join(found)}; choose one ({option}=...)", root)
    return root / found[0]


def read_micmac(root: Path, ori: str | None = None, homol: str | None = None) -> ForeignBlock:
    """A MicMac block folder (``Ori-*`` conic orientations + cameras, ``Homol*`` tie points) as a ForeignBlock."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("not a folder: give the MicMac block's folder (the one with Ori-* and Homol*)", root)
    ori_dir = _only_folder(root, "Ori-", ori, "orientation", "ori")
    homol_dir = _only_folder(root, "Homol", homol, "tie-point", "homol")
    notes: list[str] = []

    # orientations and cameras
    orients: dict[str, MicMacOrientation] = {}
    non_conic: list[str] = []
    for f in sorted(ori_dir.glob("Orientation-*.xml")):
        o = read_orientation(f, root)
        if o is None:
            non_conic.append(f.name)
            continue
        orients[o.image] = o
    if not orients:
        raise InputError("no conic Orientation-<image>.xml here: nothing to import (MicMac's Ori folder of a "
                         "pinhole block holds one per image)", ori_dir)
    cameras: dict[str, ForeignCamera] = {}
    cam_of_file: dict[Path, str] = {}
    images: list[ForeignImage] = []
    index: dict[str, int] = {}
    ids: dict[str, str] = {}
    for name in sorted(orients, key=image_id):
        o = orients[name]
        iid = image_id(name)
        if iid in ids:
            raise InputError(f"images {ids[iid]!r} and {name!r} have the same id {iid!r} (file name without the "
                             f"extension); rename one", ori_dir)
        ids[iid] = name
        if o.calibration is not None:
            key = o.calibration.resolve()
            if key not in cam_of_file:
                cid = o.calibration.stem
                if cid in cameras:
                    cid = f"{cid}@{len(cameras)}"
                cameras[cid] = read_calibration(o.calibration, cid)
                cam_of_file[key] = cid
            cid = cam_of_file[key]
        else:
            cid = f"Interne-{iid}"
            cameras[cid] = read_calibration(o.path, cid, elem=o.interne)
        index[name] = len(images)
        images.append(ForeignImage(name=iid, camera_id=cid, center_m=o.center_m.copy(),
                                   R_world_from_cam=o.R_world_from_cam))
    if non_conic:
        notes.append(f"{len(non_conic)} orientation file(s) without a conic (pinhole) orientation left out: "
                     f"{', '.join(non_conic)}")

    # tie points of the oriented images, each unordered pair once
    files = _pair_files(homol_dir)
    homol_images = sorted({a for a, _ in files} | {b for _, b in files})
    left_out = [n for n in homol_images if n not in orients]
    for n in left_out:
        models = sorted(p.name for p in ori_dir.glob(f"*{n}*") if p.is_file())
        why = (f"its sensor model ({', '.join(models)}) is not a conic Orientation-{n}.xml (e.g. an RPC / "
               f"polynomial satellite model)" if models else f"no Orientation-{n}.xml in {ori_dir.name}")
        notes.append(f"image {n!r} left out (its tie points too): {why}")
    no_ties = [image_id(n) for n in orients if n not in homol_images]
    if no_ties:
        notes.append(f"{len(no_ties)} oriented image(s) without tie points in {homol_dir.name}: {', '.join(no_ties)}")
    matches = []
    n_txt = n_dat = 0
    weights_one = True
    done: set[frozenset] = set()
    for (a, b) in sorted(files, key=lambda k: (k[0] > k[1], k)):
        key = frozenset((a, b))
        if a == b or key in done or a not in orients or b not in orients:
            continue
        f = files[(a, b)]
        rev = files.get((b, a))
        if f.suffix == ".dat" and rev is not None and rev.suffix == ".txt":
            m = read_homol_txt(rev)[:, [2, 3, 0, 1, 4]]
            f = rev
        else:
            m = read_homol_pair(f)
        done.add(key)
        n_txt += f.suffix == ".txt"
        n_dat += f.suffix == ".dat"
        weights_one &= bool(np.all(m[:, 4] == 1.0))
        matches.append((index[a], index[b], m))
    tr = build_tracks(matches)
    n_matches = sum(len(m) for _, _, m in matches)
    notes.append(f"{len(matches)} image pairs read ({n_txt} .txt, {n_dat} .dat), {n_matches} matches -> "
                 f"{int(tr.obs_point.max(initial=-1)) + 1} tie points, {len(tr.obs_image)} observations")
    if tr.n_inconsistent:
        notes.append(f"{tr.n_inconsistent} inconsistent tie point(s) dropped (two different points of one image "
                     f"joined by the matches; {tr.n_inconsistent_measurements} image points)")
    if not weights_one:
        notes.append("the tie points' weights (not all 1) are not kept: every observation gets the import's sigma")

    # OrIntImaM2C: observations into the camera's pixels
    xy = tr.obs_xy_px.copy()
    moved = []
    for name, o in orients.items():
        A = o.affine_image_from_cam
        if np.allclose(A, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), atol=0.0):
            continue
        sel = tr.obs_image == index[name]
        xy[sel] = (xy[sel] - A[:, 2]) @ np.linalg.inv(A[:, :2]).T
        moved.append(image_id(name))
    if moved:
        notes.append(f"{len(moved)} image(s) with an OrIntImaM2C other than the identity (their tie points mapped "
                     f"into the camera's pixels): {', '.join(sorted(moved))}")
    return ForeignBlock(tool=TOOL, source=str(root), cameras=cameras, images=images, obs_image=tr.obs_image,
                        obs_point=tr.obs_point, obs_xy_px=xy, points_xyz_m=None, crs=None, notes=notes)


# ----------------------------------------------------------------------------------------------------------
# MicMac's residuals


def micmac_residual_summary(path_residus_xml: Path) -> dict:
    """The last iteration of a MicMac Residus.xml: average and per-image residual (px), NbPts, PercOk."""
    path = Path(path_residus_xml)
    root = _parse_xml(path)
    iters = root.findall("Iters")
    if not iters:
        raise InputError("no <Iters> in it: not a MicMac Residus.xml (Campari / Tapas write one per Ori folder)",
                         path)
    last = iters[-1]
    images = {}
    for one in last.findall("OneIm"):
        name = (one.findtext("Name") or "").strip()
        if not name:
            raise InputError("a <OneIm> without <Name>", path)
        images[image_id(name)] = {
            "micmac_name": name,
            "residual_px": _number(one, "Residual", path),
            "n_points": int(_number(one, "NbPts", path)),
            "perc_ok": _number(one, "PercOk", path),
            "n_points_mul": int(_number(one, "NbPtsMul", path)) if one.find("NbPtsMul") is not None else None,
        }
    return {"average_residual_px": _number(last, "AverageResidual", path),
            "iteration": int(_number(last, "NumIter", path)) if last.find("NumIter") is not None else len(iters) - 1,
            "n_iterations": len(iters), "images": images}
