"""Exchange formats: PAT-B and BINGO text files, and COLMAP text models (docs/formats.md, "Exchange formats").

PAT-B (Ackermann / Inpho) and BINGO-F number their photos and points; our ids are strings. Every export writes
``id_map.csv`` beside the files (kind, number, id, and the a-priori sigmas these formats do not carry), and
every reader uses it when it is there; without it the numbers become the ids.

Frames and units as written:

* image coordinates: the film frame (x right, y up, origin at the fiducial centre), mm by default (``um``
  on request), not corrected for distortion, exactly as ``ImageObservations.xy_film_mm``;
* ground coordinates and projection centres: the block's object frame, metres, as given;
* PAT-B orientations: omega, phi, kappa in gon of ``R = Rx(omega) Ry(phi) Rz(kappa)`` (R camera -> object);
* COLMAP: pixels at a stated pixel size, camera x right, y down, z forward, pose world -> camera.

Ground points whose planimetry or height is not controlled carry NaN coordinates and an infinite sigma in
those components (planimetric control: Z; height control: X and Y). PAT-B gives the class as a code after
X Y Z (3 full, 1 planimetric, 2 height) and keeps check points in a file of their own; BINGO's geoin.dat uses
CONT / HORI / VERT / CHCK records. No writer wiring here: the pipeline stages call these functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adjustment.block import Block, GroundPoints, ImageObservations
from adjustment.camera import Camera
from adjustment.rotation import AngleConvention, angles_from_rotation, rotation_from_angles

from .atomic import write_text_atomic
from .errors import InputError
from .readers import read_table

GON_RAD = math.pi / 200.0
TERMINATOR = "-99"
IMAGE_UNITS = {"mm": 1.0, "um": 1000.0}  # file units per mm
IMAGE_DECIMALS = {"mm": 4, "um": 1}  # 0.1 um either way
XYZ_DECIMALS = 4  # 0.1 mm
GON_DECIMALS = 8  # 1e-8 gon = 1.6e-10 rad
DEFAULT_SIGMA_UM = 6.0  # image coordinates without a sigma (as read_film_points)
MAX_NUMBER = 99_999_999

# PAT-B control classes, BINGO control record keywords
PATB_CLASS = {"full": 3, "planimetric": 1, "height": 2}
BINGO_CONTROL = {"full": "CONT", "planimetric": "HORI", "height": "VERT"}
BINGO_CHECK = "CHCK"
ID_MAP_COLUMNS = ["kind", "number", "id", "sigma_um", "sigma_x_m", "sigma_y_m", "sigma_z_m"]


# ----------------------------------------------------------------------------------------------------------
# numbering and the id map


def numeric_ids(ids: list[str]) -> list[int]:
    """Numbers for string ids: the ids themselves when all are plain integers 1..99999999, else 1..n."""
    try:
        nums = [int(s) for s in ids]
    except ValueError:
        nums = None
    if (nums is not None and all(str(n) == s for n, s in zip(nums, ids)) and len(set(nums)) == len(nums)
            and all(1 <= n <= MAX_NUMBER for n in nums)):
        return nums
    if len(ids) > MAX_NUMBER:
        raise ValueError(f"{len(ids)} ids do not fit the formats' 8-digit numbers")
    return list(range(1, len(ids) + 1))


def _ground_class(xyz: np.ndarray, sigma: np.ndarray) -> str:
    """'full', 'planimetric' or 'height' from which components are finite (coordinate and sigma)."""
    ok = np.isfinite(xyz) & np.isfinite(sigma)
    if ok[0] != ok[1]:
        raise ValueError(f"a ground point controls X but not Y (or Y but not X): xyz {xyz}, sigma {sigma}")
    if ok.all():
        return "full"
    if ok[0]:
        return "planimetric"
    if ok[2]:
        return "height"
    raise ValueError(f"a ground point controls no coordinate: xyz {xyz}, sigma {sigma}")


def _fmt(v: float, decimals: int) -> str:
    return f"{float(v):.{decimals}f}"


def _write_id_map(path: Path, block: Block, img_nums: list[int], pt_nums: list[int]) -> None:
    o, g = block.observations, block.ground
    sig_um = np.asarray(o.sigma_mm, float) * 1e3
    pi = np.asarray(o.point_index, int)
    n_pts = len(block.point_ids)
    count = np.bincount(pi, minlength=n_pts)
    rms = np.sqrt(np.bincount(pi, weights=sig_um**2, minlength=n_pts) / np.maximum(count, 1))
    ground_sigma = {int(p): np.asarray(g.sigma_xyz_m[k], float) for k, p in enumerate(g.point_index)}
    lines = [",".join(ID_MAP_COLUMNS)]
    for num, im in zip(img_nums, block.image_ids):
        lines.append(f"image,{num},{_csv(im)},,,,")
    for p, (num, pid) in enumerate(zip(pt_nums, block.point_ids)):
        s = f"{rms[p]:.6g}" if count[p] else ""
        gs = ground_sigma.get(p)
        comps = ["" if gs is None or not np.isfinite(v) else f"{v:.6g}" for v in (gs if gs is not None else [0] * 3)]
        lines.append(f"point,{num},{_csv(pid)},{s},{','.join(comps)}")
    write_text_atomic(path, "\n".join(lines) + "\n")


def _csv(s: str) -> str:
    if any(c in s for c in ',"\n') or s != s.strip():
        return '"' + s.replace('"', '""') + '"'
    return s


@dataclass
class IdMap:
    """An id map as read: number -> id per kind (in file order), with the sigmas of the points."""

    path: Path | None = None
    images: dict[int, str] = field(default_factory=dict)
    points: dict[int, str] = field(default_factory=dict)
    sigma_um: dict[int, float] = field(default_factory=dict)  # point number -> image sigma
    sigma_xyz_m: dict[int, np.ndarray] = field(default_factory=dict)  # point number -> (3,), NaN if unknown


def read_id_map(path: Path) -> IdMap:
    """Read an id_map.csv (kind, number, id and optional sigmas); raise InputError on a bad row."""
    t = read_table(path, ["kind", "number", "id"])
    out = IdMap(path=t.path)
    kinds, ids, nums = t.text("kind"), t.text("id"), t.integers("number")
    s_um = t.numbers("sigma_um", math.nan) if t.has("sigma_um") else np.full(len(t), math.nan)
    s_xyz = np.column_stack([t.numbers(c, math.nan) if t.has(c) else np.full(len(t), math.nan)
                             for c in ("sigma_x_m", "sigma_y_m", "sigma_z_m")])
    seen_ids: dict[tuple[str, str], int] = {}
    for i, (kind, num, pid) in enumerate(zip(kinds, nums, ids)):
        line = t.line_of(i)
        if kind not in ("image", "point"):
            raise InputError(f"kind must be 'image' or 'point', got {kind!r}", t.path, line)
        table = out.images if kind == "image" else out.points
        if num in table:
            raise InputError(f"{kind} number {num} appears twice", t.path, line)
        if (kind, pid) in seen_ids:
            raise InputError(f"{kind} id {pid!r} appears twice (first on line {seen_ids[(kind, pid)]})", t.path, line)
        seen_ids[(kind, pid)] = line
        if not 1 <= num <= MAX_NUMBER:
            raise InputError(f"number {num} is outside 1..{MAX_NUMBER}", t.path, line)
        if np.any(np.nan_to_num(s_xyz[i], nan=0.0) < 0) or (np.isfinite(s_um[i]) and s_um[i] <= 0):
            raise InputError("sigmas must be positive (sigma_um) or >= 0 (sigma_*_m)", t.path, line)
        table[int(num)] = pid
        if kind == "point":
            if np.isfinite(s_um[i]):
                out.sigma_um[int(num)] = float(s_um[i])
            out.sigma_xyz_m[int(num)] = s_xyz[i].copy()
    return out


# ----------------------------------------------------------------------------------------------------------
# low-level text parsing


def _records(path: Path, comment_tokens: tuple[str, ...] = ()):
    """(line number, tokens) of the non-empty lines; '#' and '*' start comments, and so do comment_tokens."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"not a text file ({e.reason})", path) from None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s[0] in "#*":
            continue
        toks = s.split()
        if toks[0] in comment_tokens:
            continue
        yield lineno, toks


def _int(tok: str, what: str, path: Path, line: int) -> int:
    try:
        v = int(tok)
    except ValueError:
        raise InputError(f"{what} {tok!r} is not an integer", path, line) from None
    if not 1 <= v <= MAX_NUMBER:
        raise InputError(f"{what} {v} is outside 1..{MAX_NUMBER}", path, line)
    return v


def _float(tok: str, what: str, path: Path, line: int) -> float:
    try:
        v = float(tok.replace("D", "E").replace("d", "e"))
    except ValueError:
        raise InputError(f"{what} {tok!r} is not a number", path, line) from None
    if not math.isfinite(v):
        raise InputError(f"{what} {tok!r} is not a finite number", path, line)
    return v


@dataclass
class _Photo:
    number: int
    line: int
    header: list[str]


@dataclass
class _Parsed:
    """What the files of one export hold, in numbers (not yet our ids)."""

    photos: list[_Photo] = field(default_factory=list)
    obs: list[tuple[int, int, float, float, int]] = field(default_factory=list)  # photo, point, x_mm, y_mm, line
    # point, xyz (NaN where not controlled), class, is_check, file, line
    ground: list[tuple[int, np.ndarray, str, bool, Path, int]] = field(default_factory=list)
    eo: dict[int, tuple[np.ndarray, np.ndarray, int]] = field(default_factory=dict)  # photo -> xyz, opk rad, line
    eo_path: Path | None = None


def _read_photo_blocks(path: Path, unit: str, parsed: _Parsed, header_len: tuple[int, int]) -> None:
    """Image coordinates: per photo a header record, point records 'number x y', a -99 record."""
    scale = IMAGE_UNITS[unit]
    current: _Photo | None = None
    last_line = 0
    seen_photos: dict[int, int] = {}
    seen_obs: dict[tuple[int, int], int] = {}
    for line, toks in _records(path):
        last_line = line
        if current is None:
            if toks[0] == TERMINATOR:
                if len(toks) > 1:
                    raise InputError(f"a {TERMINATOR} record has nothing after it", path, line)
                continue  # an end-of-file record after the last photo (or an empty photo's)
            if not header_len[0] <= len(toks) <= header_len[1]:
                raise InputError(f"a photo header has {header_len[0]} to {header_len[1]} fields (photo number "
                                 f"first), got {len(toks)}: {' '.join(toks)}", path, line)
            num = _int(toks[0], "photo number", path, line)
            if num in seen_photos:
                raise InputError(f"photo {num} appears twice (first on line {seen_photos[num]})", path, line)
            seen_photos[num] = line
            current = _Photo(num, line, toks[1:])
            parsed.photos.append(current)
            continue
        if toks[0] == TERMINATOR:
            if len(toks) > 1:
                raise InputError(f"a {TERMINATOR} record has nothing after it", path, line)
            current = None
            continue
        if len(toks) != 3:
            raise InputError(f"an image point record is 'point x y' (3 fields), got {len(toks)}: {' '.join(toks)}; "
                             f"did photo {current.number} (line {current.line}) miss its {TERMINATOR} record?",
                             path, line)
        pt = _int(toks[0], "point number", path, line)
        x = _float(toks[1], f"x ({unit})", path, line) / scale
        y = _float(toks[2], f"y ({unit})", path, line) / scale
        key = (current.number, pt)
        if key in seen_obs:
            raise InputError(f"point {pt} is measured twice on photo {current.number} (first on line "
                             f"{seen_obs[key]})", path, line)
        seen_obs[key] = line
        parsed.obs.append((current.number, pt, x, y, line))
    if current is not None:
        raise InputError(f"photo {current.number} (line {current.line}) has no {TERMINATOR} record: the file ends "
                         "inside it (truncated?)", path, last_line)


def _add_ground(parsed: _Parsed, seen: dict[int, tuple[Path, int]], pt: int, xyz, cls: str, check: bool,
                path: Path, line: int) -> None:
    if pt in seen:
        p, ln = seen[pt]
        raise InputError(f"ground point {pt} appears twice (first in {p.name} line {ln})", path, line)
    seen[pt] = (path, line)
    parsed.ground.append((pt, np.asarray(xyz, float), cls, check, path, line))


# ----------------------------------------------------------------------------------------------------------
# from numbers to a Block, and back


def _assemble(parsed: _Parsed, camera: Camera, id_map: IdMap, sigma_um: float | None,
              control_sigma_m, convention: AngleConvention, source: Path) -> Block:
    image_ids: list[str] = []
    img_index: dict[int, int] = {}
    taken_img: dict[str, int] = {}

    def add(numbers: dict[int, int], ids: list[str], taken: dict[str, int], num: int, known: dict[int, str],
            kind: str, path: Path, line: int | None) -> None:
        if num in numbers:
            return
        pid = known.get(num, str(num))
        if pid in taken:
            raise InputError(f"{kind} number {num} reads as id {pid!r}, which the id map gives to number "
                             f"{taken[pid]}; renumber it", path, line)
        taken[pid] = num
        numbers[num] = len(ids)
        ids.append(pid)

    for num in id_map.images:
        add(img_index, image_ids, taken_img, num, id_map.images, "photo", id_map.path, None)
    for ph in parsed.photos:
        add(img_index, image_ids, taken_img, ph.number, id_map.images, "photo", source, ph.line)
    for num, (_, _, line) in parsed.eo.items():
        add(img_index, image_ids, taken_img, num, id_map.images, "photo", parsed.eo_path, line)

    point_ids: list[str] = []
    pt_index: dict[int, int] = {}
    taken_pt: dict[str, int] = {}
    for num in id_map.points:
        add(pt_index, point_ids, taken_pt, num, id_map.points, "point", id_map.path, None)
    for _, pt, _, _, line in parsed.obs:
        add(pt_index, point_ids, taken_pt, pt, id_map.points, "point", source, line)
    for pt, _, _, _, path, line in parsed.ground:
        add(pt_index, point_ids, taken_pt, pt, id_map.points, "point", path, line)

    n_obs = len(parsed.obs)
    sig = np.empty(n_obs)
    for k, (_, pt, _, _, _) in enumerate(parsed.obs):
        sig[k] = sigma_um if sigma_um is not None else id_map.sigma_um.get(pt, DEFAULT_SIGMA_UM)
    obs = ImageObservations(
        image_index=np.array([img_index[o[0]] for o in parsed.obs], int).reshape(n_obs),
        point_index=np.array([pt_index[o[1]] for o in parsed.obs], int).reshape(n_obs),
        xy_film_mm=np.array([[o[2], o[3]] for o in parsed.obs], float).reshape(n_obs, 2),
        sigma_mm=sig * 1e-3)

    k = len(parsed.ground)
    xyz = np.full((k, 3), np.nan)
    sxyz = np.zeros((k, 3))
    for i, (pt, c, cls, _, _, _) in enumerate(parsed.ground):
        given = (np.asarray(control_sigma_m, float) if control_sigma_m is not None
                 else np.nan_to_num(id_map.sigma_xyz_m.get(pt, np.zeros(3)), nan=0.0))
        sxyz[i] = given
        xyz[i] = c
        if cls == "planimetric":
            xyz[i, 2], sxyz[i, 2] = np.nan, np.inf
        elif cls == "height":
            xyz[i, :2], sxyz[i, :2] = np.nan, np.inf
    ground = GroundPoints(point_index=np.array([pt_index[g[0]] for g in parsed.ground], int).reshape(k),
                          xyz_m=xyz, sigma_xyz_m=sxyz, is_check=np.array([g[3] for g in parsed.ground], bool))

    centers = angles = None
    if parsed.eo:
        missing = [image_ids[i] for num, i in img_index.items() if num not in parsed.eo]
        if missing:
            raise InputError(f"no orientation for {len(missing)} photo(s) ({', '.join(missing[:5])}"
                             f"{', ...' if len(missing) > 5 else ''}); give every photo one or remove the file",
                             parsed.eo_path)
        centers = np.zeros((len(image_ids), 3))
        opk = np.zeros((len(image_ids), 3))  # (omega, phi, kappa)
        for num, (c, a, _) in parsed.eo.items():
            centers[img_index[num]], opk[img_index[num]] = c, a
        R = rotation_from_angles(opk[:, 1], opk[:, 0], opk[:, 2], conv=AngleConvention.OMEGA_PHI_KAPPA)
        angles = np.stack(angles_from_rotation(R, conv=convention), axis=-1)
    return Block(camera=camera, image_ids=image_ids, point_ids=point_ids, observations=obs, ground=ground,
                 convention=convention, approx_centers_m=centers, approx_angles_rad=angles,
                 meta={"source": str(source)})


def _eo_arrays(block: Block, centers_m, angles_rad, convention) -> tuple[np.ndarray, np.ndarray] | None:
    """Centres (n, 3) and (omega, phi, kappa) rad of R = Rx Ry Rz, or None when there is no orientation."""
    if centers_m is None and angles_rad is None:
        if block.approx_centers_m is None or block.approx_angles_rad is None:
            return None
        centers_m, angles_rad, convention = block.approx_centers_m, block.approx_angles_rad, block.convention
    if centers_m is None or angles_rad is None:
        raise ValueError("give both centers_m and angles_rad (or neither)")
    n = len(block.image_ids)
    c = np.asarray(centers_m, float)
    a = np.asarray(angles_rad, float)
    if c.shape != (n, 3) or a.shape != (n, 3):
        raise ValueError(f"centers_m and angles_rad need shape ({n}, 3), got {c.shape} and {a.shape}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(a))):
        bad = np.flatnonzero(~np.all(np.isfinite(np.hstack([c, a])), axis=1))
        raise ValueError(f"orientation of image {block.image_ids[bad[0]]!r} is not finite")
    conv = AngleConvention(convention if convention is not None else block.convention)
    R = rotation_from_angles(*a.T, conv=conv)
    phi, omega, kappa = angles_from_rotation(R, conv=AngleConvention.OMEGA_PHI_KAPPA)
    return c, np.stack([omega, phi, kappa], axis=-1)


def _image_records(block: Block, img_nums: list[int], pt_nums: list[int], unit: str, header) -> str:
    """Photo blocks: header, 'point x y' per measurement (block order), -99."""
    if unit not in IMAGE_UNITS:
        raise ValueError(f"image_unit must be one of {', '.join(IMAGE_UNITS)}, got {unit!r}")
    scale, dec = IMAGE_UNITS[unit], IMAGE_DECIMALS[unit]
    o = block.observations
    ii, pi = np.asarray(o.image_index, int), np.asarray(o.point_index, int)
    xy = np.asarray(o.xy_film_mm, float) * scale
    if not np.all(np.isfinite(xy)):
        raise ValueError("observations.xy_film_mm has non-finite values")
    out = []
    for i in range(len(block.image_ids)):
        rows = np.flatnonzero(ii == i)
        if rows.size == 0:
            continue
        out.append(header(img_nums[i]))
        for k in rows:
            out.append(f"{pt_nums[pi[k]]:>10d} {_fmt(xy[k, 0], dec):>13} {_fmt(xy[k, 1], dec):>13}")
        out.append(f"{TERMINATOR:>10}")
    return "\n".join(out) + "\n" if out else ""


def _ground_rows(block: Block):
    """(point index, xyz, class, is_check) per ground point, in block order."""
    g = block.ground
    for k, p in enumerate(np.asarray(g.point_index, int)):
        xyz = np.asarray(g.xyz_m[k], float)
        yield int(p), xyz, _ground_class(xyz, np.asarray(g.sigma_xyz_m[k], float)), bool(g.is_check[k])


def _xyz_text(xyz: np.ndarray) -> list[str]:
    v = np.where(np.isfinite(xyz), xyz, 0.0)
    return [f"{_fmt(v[0], XYZ_DECIMALS):>15}", f"{_fmt(v[1], XYZ_DECIMALS):>15}", f"{_fmt(v[2], XYZ_DECIMALS):>12}"]


# ----------------------------------------------------------------------------------------------------------
# PAT-B


def patb_paths(folder: Path, stem: str = "block") -> dict[str, Path]:
    """The files of a PAT-B export in folder: image (.im), control (.con), check (_check.con), orientation
    (.ori) and the id map."""
    folder = Path(folder)
    return {"image": folder / f"{stem}.im", "control": folder / f"{stem}.con",
            "check": folder / f"{stem}_check.con", "orientation": folder / f"{stem}.ori",
            "id_map": folder / "id_map.csv"}


def export_patb(folder: Path, block: Block, centers_m=None, angles_rad=None,
                convention: AngleConvention | str | None = None, *, image_unit: str = "mm",
                stem: str = "block") -> dict[str, Path]:
    """Write a block as PAT-B files (image coordinates, control, check points, orientations) plus id_map.csv.

    Image coordinates are film-frame mm (or um); ground points and centres are in the block's object frame, m.
    centers_m, angles_rad (n_images, 3) are e.g. the adjusted EO, angles (phi, omega, kappa) rad in
    `convention` (default the block's); without them the block's approximate EO is written, if any.
    Returns the paths written, by kind.
    """
    paths = patb_paths(folder, stem)
    Path(folder).mkdir(parents=True, exist_ok=True)
    img_nums, pt_nums = numeric_ids(block.image_ids), numeric_ids(block.point_ids)
    dec = IMAGE_DECIMALS.get(image_unit, 0)
    focal = _fmt(block.camera.focal_mm * IMAGE_UNITS.get(image_unit, 1.0), dec + 1)
    written = {}
    write_text_atomic(paths["image"], _image_records(block, img_nums, pt_nums, image_unit,
                                                     lambda n: f"{n:>10d} {focal:>13}"))
    written["image"] = paths["image"]
    control, check = [], []
    for p, xyz, cls, is_check in _ground_rows(block):
        row = f"{pt_nums[p]:>10d} " + " ".join(_xyz_text(xyz)) + f" {PATB_CLASS[cls]:>2d}"
        (check if is_check else control).append(row)
    for kind, rows in (("control", control), ("check", check)):
        if rows:
            write_text_atomic(paths[kind], "\n".join(rows) + "\n")
            written[kind] = paths[kind]
        else:
            paths[kind].unlink(missing_ok=True)
    eo = _eo_arrays(block, centers_m, angles_rad, convention)
    if eo is not None:
        c, opk = eo
        gon = opk / GON_RAD
        rows = [f"{img_nums[i]:>10d} " + " ".join(_xyz_text(c[i])) + " "
                + " ".join(f"{_fmt(v, GON_DECIMALS):>15}" for v in gon[i]) for i in range(len(block.image_ids))]
        write_text_atomic(paths["orientation"], "\n".join(rows) + "\n")
        written["orientation"] = paths["orientation"]
    else:
        paths["orientation"].unlink(missing_ok=True)
    _write_id_map(paths["id_map"], block, img_nums, pt_nums)
    written["id_map"] = paths["id_map"]
    return written


def _read_patb_ground(path: Path, check: bool, parsed: _Parsed, seen: dict) -> None:
    codes = {v: k for k, v in PATB_CLASS.items()}
    for line, toks in _records(path):
        if toks[0] == TERMINATOR:
            break
        if len(toks) not in (4, 5):
            raise InputError(f"a control record is 'point X Y Z [class]' (4 or 5 fields), got {len(toks)}", path, line)
        pt = _int(toks[0], "point number", path, line)
        xyz = [_float(t, n, path, line) for t, n in zip(toks[1:4], ("X", "Y", "Z"))]
        code = _int(toks[4], "class", path, line) if len(toks) == 5 else PATB_CLASS["full"]
        if code not in codes:
            raise InputError(f"class {code} is not one of 3 (full), 1 (planimetric), 2 (height)", path, line)
        _add_ground(parsed, seen, pt, xyz, codes[code], check, path, line)


def _read_patb_orientation(path: Path, parsed: _Parsed) -> None:
    parsed.eo_path = path
    for line, toks in _records(path):
        if toks[0] == TERMINATOR:
            break
        if len(toks) != 7:
            raise InputError(f"an orientation record is 'photo X0 Y0 Z0 omega phi kappa' (7 fields, angles in gon), "
                             f"got {len(toks)}", path, line)
        ph = _int(toks[0], "photo number", path, line)
        if ph in parsed.eo:
            raise InputError(f"photo {ph} has two orientations (first on line {parsed.eo[ph][2]})", path, line)
        vals = [_float(t, n, path, line) for t, n in zip(toks[1:], ("X0", "Y0", "Z0", "omega", "phi", "kappa"))]
        parsed.eo[ph] = (np.array(vals[:3]), np.array(vals[3:]) * GON_RAD, line)


def read_patb(folder: Path, camera: Camera, *, convention: AngleConvention | str = AngleConvention.PHI_OMEGA_KAPPA,
              image_unit: str = "mm", stem: str = "block", sigma_um: float | None = None,
              control_sigma_m=None) -> Block:
    """Read a PAT-B export (export_patb's files; the orientation, check and id-map files are optional).

    Ids come from id_map.csv when present (else the numbers); sigma_um / control_sigma_m override its sigmas
    (defaults without it: 6 um, and 0 = fixed control). Orientations become the block's approximate EO, angles
    (phi, omega, kappa) rad in `convention`. Bad records raise InputError with the file and line.
    """
    if image_unit not in IMAGE_UNITS:
        raise ValueError(f"image_unit must be one of {', '.join(IMAGE_UNITS)}, got {image_unit!r}")
    paths = patb_paths(folder, stem)
    id_map = read_id_map(paths["id_map"]) if paths["id_map"].is_file() else IdMap()
    parsed = _Parsed()
    _read_photo_blocks(paths["image"], image_unit, parsed, (1, 2))
    scale = IMAGE_UNITS[image_unit]
    for ph in parsed.photos:
        if ph.header:
            c = _float(ph.header[0], f"camera constant ({image_unit})", paths["image"], ph.line) / scale
            if abs(c - camera.focal_mm) > 1e-3:
                raise InputError(f"photo {ph.number} gives camera constant {c:.4f} mm but the camera has "
                                 f"{camera.focal_mm:.4f} mm: is this the right camera?", paths["image"], ph.line)
    seen: dict = {}
    if paths["control"].is_file():
        _read_patb_ground(paths["control"], False, parsed, seen)
    if paths["check"].is_file():
        _read_patb_ground(paths["check"], True, parsed, seen)
    if paths["orientation"].is_file():
        _read_patb_orientation(paths["orientation"], parsed)
    return _assemble(parsed, camera, id_map, sigma_um, control_sigma_m, AngleConvention(convention), paths["image"])


# ----------------------------------------------------------------------------------------------------------
# BINGO


def bingo_paths(folder: Path) -> dict[str, Path]:
    """The files of a BINGO export in folder: image.dat, geoin.dat and the id map."""
    folder = Path(folder)
    return {"image": folder / "image.dat", "control": folder / "geoin.dat", "id_map": folder / "id_map.csv"}


def _camera_token(camera: Camera) -> str:
    s = "_".join(str(camera.name).split())
    return s or "camera"


def export_bingo(folder: Path, block: Block, *, image_unit: str = "mm") -> dict[str, Path]:
    """Write a block as BINGO-F files: image.dat (image coordinates, film mm) and geoin.dat (control and check
    points, CONT/HORI/VERT/CHCK records, object frame m), plus id_map.csv. Returns the paths by kind."""
    paths = bingo_paths(folder)
    Path(folder).mkdir(parents=True, exist_ok=True)
    img_nums, pt_nums = numeric_ids(block.image_ids), numeric_ids(block.point_ids)
    cam = _camera_token(block.camera)
    write_text_atomic(paths["image"], _image_records(block, img_nums, pt_nums, image_unit,
                                                     lambda n: f"{n:>10d} {cam}"))
    rows = []
    for p, xyz, cls, is_check in _ground_rows(block):
        if is_check and cls != "full":
            raise ValueError(f"check point {block.point_ids[p]!r} is {cls} only; BINGO's CHCK records need X, Y, Z")
        x, y, z = _xyz_text(xyz)
        key = BINGO_CHECK if is_check else BINGO_CONTROL[cls]
        vals = {"full": [x, y, z], "planimetric": [x, y], "height": [z]}[cls]
        rows.append(f"{key} {pt_nums[p]:>10d} " + " ".join(vals))
    write_text_atomic(paths["control"], "\n".join(rows) + "\n" if rows else "")
    _write_id_map(paths["id_map"], block, img_nums, pt_nums)
    return dict(paths)


def _read_geoin(path: Path, parsed: _Parsed) -> None:
    fields = {"CONT": ("full", 3), "CHCK": ("full", 3), "HORI": ("planimetric", 2), "VERT": ("height", 1)}
    seen: dict = {}
    for line, toks in _records(path, comment_tokens=("C",)):
        key = toks[0].upper()
        if key not in fields:
            if toks[0][0].isalpha():
                continue  # another BINGO record (camera, eccentricity, ...): not ours to read
            raise InputError(f"expected a keyword record (CONT, HORI, VERT, CHCK, ...), got {' '.join(toks)}",
                             path, line)
        cls, n = fields[key]
        if len(toks) != 2 + n:
            names = {3: "X Y Z", 2: "X Y", 1: "Z"}[n]
            raise InputError(f"a {key} record is '{key} point {names}' ({2 + n} fields), got {len(toks)}", path, line)
        pt = _int(toks[1], "point number", path, line)
        v = [_float(t, "coordinate", path, line) for t in toks[2:]]
        if cls == "full":
            xyz = v
        elif cls == "planimetric":
            xyz = [v[0], v[1], math.nan]
        else:
            xyz = [math.nan, math.nan, v[0]]
        _add_ground(parsed, seen, pt, xyz, cls, key == BINGO_CHECK, path, line)


def read_bingo(folder: Path, camera: Camera, *, image_unit: str = "mm", sigma_um: float | None = None,
               control_sigma_m=None) -> Block:
    """Read a BINGO export (image.dat, optional geoin.dat and id_map.csv) into a Block; as read_patb."""
    if image_unit not in IMAGE_UNITS:
        raise ValueError(f"image_unit must be one of {', '.join(IMAGE_UNITS)}, got {image_unit!r}")
    paths = bingo_paths(folder)
    id_map = read_id_map(paths["id_map"]) if paths["id_map"].is_file() else IdMap()
    parsed = _Parsed()
    _read_photo_blocks(paths["image"], image_unit, parsed, (1, 2))
    if paths["control"].is_file():
        _read_geoin(paths["control"], parsed)
    return _assemble(parsed, camera, id_map, sigma_um, control_sigma_m, AngleConvention.PHI_OMEGA_KAPPA,
                     paths["image"])


# ----------------------------------------------------------------------------------------------------------
# COLMAP

# our camera frame (x right, y up, z back) -> COLMAP's (x right, y down, z forward)
COLMAP_FROM_OURS = np.diag([1.0, -1.0, -1.0])


def colmap_px_from_film(xy_film_mm: np.ndarray, camera: Camera, pixel_um: float) -> np.ndarray:
    """COLMAP pixel coordinates (n, 2) of film coordinates (n, 2) mm: image corner (0, 0) at the film's top left
    (x = -format/2, y = +format/2), u right, v down, pixel_um per pixel (the centre of the first pixel is 0.5)."""
    p = pixel_um * 1e-3
    xy = np.asarray(xy_film_mm, float)
    w, h = camera.format_mm
    return np.stack([(xy[..., 0] + 0.5 * w) / p, (0.5 * h - xy[..., 1]) / p], axis=-1)


def colmap_camera_params(camera: Camera, pixel_um: float) -> tuple[str, list[float], int, int]:
    """(model, params, width, height) of the COLMAP camera equivalent to ours at pixel_um per pixel.

    PINHOLE without distortion, else OPENCV (k3 = 0) or FULL_OPENCV. Our Brown coefficients act on ideal
    film mm with y up; COLMAP's on normalised coordinates with y down: k_i' = k_i f^(2i), p1' = -p2 f, p2' = p1 f.
    """
    if not pixel_um > 0:
        raise ValueError(f"pixel_um must be positive, got {pixel_um}")
    p = pixel_um * 1e-3
    f = camera.focal_mm
    fpx = f / p
    cx, cy = colmap_px_from_film(np.asarray(camera.pp_mm, float), camera, pixel_um)
    width, height = (int(round(v / p)) for v in camera.format_mm)
    k1, k2, k3 = camera.radial_k
    p1, p2 = camera.decentering_p
    kn = [k1 * f**2, k2 * f**4, k3 * f**6]
    pn = [-p2 * f, p1 * f]
    base = [fpx, fpx, float(cx), float(cy)]
    if not any(camera.radial_k) and not any(camera.decentering_p):
        return "PINHOLE", base, width, height
    if k3 == 0:
        return "OPENCV", base + [kn[0], kn[1], pn[0], pn[1]], width, height
    return "FULL_OPENCV", base + [kn[0], kn[1], pn[0], pn[1], kn[2], 0.0, 0.0, 0.0], width, height


def colmap_pose(center_m: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP cam_from_world (rotation (3, 3), translation (3,)) from our centre and R camera -> object."""
    Rcw = COLMAP_FROM_OURS @ np.asarray(R, float).T
    return Rcw, -Rcw @ np.asarray(center_m, float)


def colmap_scan_camera(camera: Camera, pixel_film: np.ndarray, width: int, height: int
                       ) -> tuple[str, list[float], np.ndarray, np.ndarray, float]:
    """The COLMAP camera of one scan: (model, params, Q, P_px, skew) for the scan's pixel grid.

    ``pixel_film`` (2, 3) maps scan pixels (col, row; first pixel's centre at 0, 0) to film mm. With P = its
    inverse (film -> pixel), an ideal point of normalised COLMAP coordinates (u right, v down) lies at pixel
    P diag(f, -f) (u, v) + P pp: that 2 x 2 matrix is split as U Q (RQ: U upper triangular with a positive
    diagonal, Q a rotation), U gives fx, fy and Q turns the camera about its axis (folded into the image's
    pose by the caller). U's skew (the scan's shear) is left out, COLMAP has none: the last value returned is
    the largest displacement that makes, px at the format's edge. Returns also Q (2, 2) and the film -> COLMAP
    pixel affine (2, 3) of the keypoints (COLMAP's first pixel centre is 0.5, 0.5). The tangential distortion
    is not turned with Q (the scans' rotation is a fraction of a degree)."""
    A = np.asarray(pixel_film, float).reshape(2, 3)
    P = np.linalg.inv(A[:, :2])
    p0 = -P @ A[:, 2]
    f = camera.focal_mm
    K = P @ np.diag([f, -f])
    # RQ of a 2 x 2 matrix: K = U Q
    a, b, c, d = K[0, 0], K[0, 1], K[1, 0], K[1, 1]
    r = np.hypot(c, d)
    Q = np.array([[d, -c], [c, d]]) / r
    U = K @ Q.T
    if U[0, 0] < 0:
        raise ValueError("the scan is mirrored (its pixel -> film transformation reverses orientation): a COLMAP "
                         "camera cannot represent it")
    fx, fy = float(U[0, 0]), float(U[1, 1])
    # the skew left out moves a point by skew * v px: at most at the format's edge (v = y / f)
    v_max = (0.5 * camera.format_mm[1] + abs(camera.pp_mm[1])) / f
    skew = float(abs(U[0, 1]) * v_max)
    cx, cy = P @ np.asarray(camera.pp_mm, float) + p0 + 0.5
    model, params, _, _ = colmap_camera_params(camera, 10.0)
    params = [fx, fy, float(cx), float(cy)] + list(params[4:])
    del a, b
    return model, params, Q, np.column_stack([P, p0 + 0.5]), skew


def export_colmap(folder: Path, block: Block, centers_m, angles_rad, points_m, pixel_um: float = 10.0,
                  convention: AngleConvention | str | None = None, scan_grids: dict | None = None,
                  used: np.ndarray | None = None) -> Path:
    """Write adjusted orientations and points as a COLMAP text model (cameras, rigs, frames, images, points3D)
    in folder, plus id_map.csv (image_id and point3D_id -> our ids). Returns folder.

    With ``scan_grids`` ({image: (pixel -> film (2, 3), width, height)}, e.g. the inner orientation of the
    scans) every image gets its own camera on its scan's pixel grid (colmap_scan_camera), so the model goes
    with the real images; without, the film frame at pixel_um per pixel (colmap_camera_params). ``used`` (per
    observation) keeps the accepted observations only. Centres and points in the block's object frame, m;
    angles (phi, omega, kappa) rad in `convention` (default the block's). Points with non-finite coordinates
    or no observation are left out; their measurements stay as unlinked 2-D points. Each point's error is
    its mean reprojection error (px).
    """
    import pycolmap

    folder = Path(folder)
    n_img, n_pts = len(block.image_ids), len(block.point_ids)
    c = np.asarray(centers_m, float)
    a = np.asarray(angles_rad, float)
    X = np.asarray(points_m, float)
    if c.shape != (n_img, 3) or a.shape != (n_img, 3) or X.shape != (n_pts, 3):
        raise ValueError(f"centers_m, angles_rad need shape ({n_img}, 3) and points_m ({n_pts}, 3); got "
                         f"{c.shape}, {a.shape}, {X.shape}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(a))):
        raise ValueError("every image needs a finite orientation for the COLMAP model")
    conv = AngleConvention(convention if convention is not None else block.convention)
    R = rotation_from_angles(*a.T, conv=conv)
    rec = pycolmap.Reconstruction()
    o = block.observations
    keep = np.ones(len(o), bool) if used is None else np.asarray(used, bool)
    ii, pi = np.asarray(o.image_index, int), np.asarray(o.point_index, int)
    kp = colmap_px_from_film(o.xy_film_mm, block.camera, pixel_um)
    grids = dict(scan_grids or {})
    scan_cameras = {}
    for name, (pixel_film, width, height) in list(grids.items()):
        try:
            scan_cameras[name] = colmap_scan_camera(block.camera, pixel_film, int(width), int(height))
        except ValueError:  # a mirrored scan: on the film grid instead (exchange.film_grid_images says which)
            del grids[name]
    if len(grids) < n_img:
        model, params, width, height = colmap_camera_params(block.camera, pixel_um)
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=width, height=height, params=params,
                                                        camera_id=1))
    tracks: dict[int, list[tuple[int, int]]] = {}
    for i, name in enumerate(block.image_ids):
        rows = np.flatnonzero((ii == i) & keep)
        Rcw, t = colmap_pose(c[i], R[i])
        cam_id, keypoints = 1, kp[rows]
        if name in grids:
            pixel_film, width, height = grids[name]
            model, params, Q, film_px, _ = scan_cameras[name]
            cam_id = n_img + i + 1  # (1 is the film-grid camera of images without a scan)
            rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=int(width), height=int(height),
                                                            params=params, camera_id=cam_id))
            keypoints = o.xy_film_mm[rows] @ film_px[:, :2].T + film_px[:, 2]
            Q3 = np.eye(3)
            Q3[:2, :2] = Q
            Rcw, t = Q3 @ Rcw, Q3 @ t
        image = pycolmap.Image(name=name, keypoints=np.asarray(keypoints, float).reshape(-1, 2), camera_id=cam_id,
                               image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(Rcw), t))
        for j, k in enumerate(rows):
            tracks.setdefault(int(pi[k]), []).append((i + 1, j))
    point_rows = []
    for p in range(n_pts):
        if p not in tracks or not np.all(np.isfinite(X[p])):
            continue
        track = pycolmap.Track()
        for image_id, idx in tracks[p]:
            track.add_element(image_id, idx)
        pid = rec.add_point3D(X[p], track)
        point_rows.append(f"point,{pid},{_csv(block.point_ids[p])}")
    rec.update_point_3d_errors()
    folder.mkdir(parents=True, exist_ok=True)
    rec.write_text(str(folder))
    lines = ["kind,number,id"] + [f"image,{i + 1},{_csv(n)}" for i, n in enumerate(block.image_ids)] + point_rows
    lines += [f"film_grid_image,{i + 1},{_csv(n)}" for i, n in enumerate(block.image_ids)
              if scan_grids and n not in grids]
    if grids:  # how far the scans' shear, which COLMAP cannot hold, moves points at the format's edge
        notes = ["image,camera_id,max_skew_px"] + [f"{_csv(n)},{n_img + i + 1},{scan_cameras[n][4]:.4f}"
                                                   for i, n in enumerate(block.image_ids) if n in grids]
        write_text_atomic(folder / "scan_cameras.csv", "\n".join(notes) + "\n")
    write_text_atomic(folder / "id_map.csv", "\n".join(lines) + "\n")
    return folder
