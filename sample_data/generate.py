"""Write a complete sample project (docs/formats.md) from a simulated block, with its truth.

    python -m sample_data.generate --config sample_data/sample.toml --out DIR [--layout test1|test2]
                                   [--no-scans] [--work-dir PATH]

The project is written into a temporary folder beside DIR and renamed into place at the end, so a killed
run never leaves a half-written project. Ground coordinates are the simulator's local coordinates plus a
projected origin offset (recorded in truth/truth.json); heights are unchanged.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import os
import shutil
import sys
import time
import tomllib
import warnings
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from adjustment.rotation import rotation_from_angles

from .block import TEST1, TEST2, BlockParams, SimBlock, simulate_block
from .render import (FilmStyle, ScanGeometry, ScanParams, fiducials_px, ground_from_film, render_scan,
                     scan_geometry)
from .texture import TextureParams, make_texture

log = logging.getLogger("sample_data.generate")
REPO = Path(__file__).resolve().parents[1]
DEG = np.pi / 180.0
LAYOUTS = {"test1": TEST1, "test2": TEST2}


class GenerateError(ValueError):
    """Bad generator configuration or output folder."""


@dataclass(frozen=True, kw_only=True)
class GenerateParams:
    """Options of the generator itself (the [generate] table of the config)."""

    name: str = "sample"
    crs: str = "EPSG:32632"
    origin_offset_m: tuple[float, float] = (400000.0, 5380000.0)  # projected = local + offset (X, Y)
    seed: int = 5  # scan placement, scan noise, manual measurement noise
    texel_per_gsd: float = 1.0  # ground texture texel / ground sample distance of the scans
    manual_sigma_px: float = 0.3  # noise of the manual GCP / check point measurements in scan pixels
    turned_deg: dict | None = None  # image index (as a string) -> scanner rotation code 90 / 180 / 270
    mirrored: tuple[int, ...] = ()  # image indices scanned emulsion down
    mark: dict | None = None  # the fiducial mark description written to camera.toml

    @classmethod
    def from_dict(cls, values: dict) -> "GenerateParams":
        """Options from the [generate] table; unknown keys are an error that lists the known ones."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise GenerateError(f"[generate] unknown key(s) {unknown}; known: {sorted(known)}")
        return replace(cls(), **{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


@dataclass(frozen=True)
class Config:
    """Everything sample.toml sets."""

    block: BlockParams
    texture: TextureParams
    film: FilmStyle
    scan: ScanParams
    generate: GenerateParams


CONFIG_TABLES = ("block", "texture", "film", "scan", "generate")


def load_config(path: Path) -> Config:
    """Read the generator config (TOML): [block] [texture] [film] [scan] [generate], all optional."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise GenerateError(f"{path}: config file not found; pass --config sample_data/sample.toml") from None
    except tomllib.TOMLDecodeError as e:
        raise GenerateError(f"{path}: not valid TOML ({e}); fix the syntax") from None
    unknown = sorted(set(data) - set(CONFIG_TABLES))
    if unknown:
        raise GenerateError(f"{path}: unknown table(s) {unknown}; known: {list(CONFIG_TABLES)}")
    try:
        return Config(block=BlockParams.from_dict(data.get("block", {})),
                      texture=TextureParams.from_dict(data.get("texture", {})),
                      film=FilmStyle.from_dict(data.get("film", {})),
                      scan=ScanParams.from_dict(data.get("scan", {})),
                      generate=GenerateParams.from_dict(data.get("generate", {})))
    except ValueError as e:
        raise GenerateError(f"{path}: {e}") from None


def scan_layout(gen: GenerateParams, n_images: int) -> tuple[list[int], list[bool]]:
    """Scanner rotation code and mirror flag per image from the [generate] table."""
    rot = [0] * n_images
    for key, value in (gen.turned_deg or {}).items():
        try:
            i = int(key)
        except ValueError:
            raise GenerateError(f"[generate] turned_deg key {key!r} is not an image index") from None
        if not 0 <= i < n_images:
            raise GenerateError(f"[generate] turned_deg: image index {i} is out of range 0..{n_images - 1}")
        if value not in (0, 90, 180, 270):
            raise GenerateError(f"[generate] turned_deg[{key}] = {value!r}; use 0, 90, 180 or 270")
        rot[i] = int(value)
    mir = [False] * n_images
    for i in gen.mirrored:
        if not 0 <= int(i) < n_images:
            raise GenerateError(f"[generate] mirrored: image index {i} is out of range 0..{n_images - 1}")
        mir[int(i)] = True
    return rot, mir


# --- small writers ----------------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def _write_toml(path: Path, tables: dict[str, dict], header: str = "") -> None:
    lines = [f"# {h}" for h in header.splitlines()] + ([""] if header else [])
    for name, table in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    path.write_text("\n".join(lines))


def _write_toml_flat(path: Path, values: dict, header: str = "") -> None:
    lines = [f"# {h}" for h in header.splitlines()] + ([""] if header else [])
    lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n")


def _write_csv(path: Path, header: list[str], rows, comment: str = "") -> None:
    with open(path, "w", newline="") as f:
        if comment:
            for c in comment.splitlines():
                f.write(f"# {c}\n")
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)


def _write_scan_tif(path: Path, image: np.ndarray) -> None:
    import rasterio
    from rasterio.errors import NotGeoreferencedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        with rasterio.open(path, "w", driver="GTiff", width=image.shape[1], height=image.shape[0], count=1,
                           dtype="uint8", tiled=True, blockxsize=256, blockysize=256, compress="deflate",
                           predictor=2, num_threads="ALL_CPUS") as ds:
            ds.write(image, 1)


def _f(v: float, digits: int) -> str:
    return f"{v:.{digits}f}"


# --- the project ------------------------------------------------------------------------------------

def ground_extent_m(sim: SimBlock, margin_mm: float = 2.0) -> tuple[float, float, float, float]:
    """Local extent (xmin, ymin, xmax, ymax) m covered by every image's picture area on the terrain."""
    cam = sim.block.camera
    hx, hy = 0.5 * cam.format_mm[0] + margin_mm, 0.5 * cam.format_mm[1] + margin_mm
    edge = np.linspace(-1.0, 1.0, 9)
    ring = np.vstack([np.column_stack([edge * hx, np.full(9, hy)]), np.column_stack([edge * hx, np.full(9, -hy)]),
                      np.column_stack([np.full(9, hx), edge * hy]), np.column_stack([np.full(9, -hx), edge * hy])])
    pts = []
    for i in range(len(sim.block.image_ids)):
        R = rotation_from_angles(*sim.truth.angles_rad[i])
        pts.append(ground_from_film(ring, sim.truth.centers_m[i], R, cam, sim.terrain)[:, :2])
    pts = np.vstack(pts)
    return (*pts.min(0), *pts.max(0))


def _camera_toml(sim: SimBlock, gen: GenerateParams, film: FilmStyle) -> dict:
    cam = sim.block.camera
    mark = gen.mark or {"shape": "dot_ring", "diameter_mm": film.mark_diameter_mm, "line_mm": film.mark_line_mm,
                        "dot_mm": 2.0 * film.mark_line_mm, "polarity": "bright"}
    return {
        "camera": {"name": cam.name, "kind": "film", "focal_length_mm": cam.focal_mm, "ppa_mm": list(cam.pp_mm),
                   "ppbs_mm": list(cam.pp_mm), "format_mm": list(cam.format_mm)},
        "distortion": {"radial_k": list(cam.radial_k), "decentering_p": list(cam.decentering_p)},
        "fiducials": {"ids": list(cam.fiducial_ids), "xy_mm": [list(map(float, r)) for r in cam.fiducials_mm],
                      "mark": mark,
                      "data_strip_mm": [*map(float, film.data_strip_x_mm), *map(float, film.data_strip_y_mm)]},
    }


def write_project(out: Path, cfg: Config, *, layout: str | None = None, scans: bool = True,
                  work_dir: Path | None = None) -> Path:
    """Simulate, render and write the project into `out` atomically; returns `out`."""
    t_start = time.perf_counter()
    out = Path(out).resolve()
    if layout is not None and layout not in LAYOUTS:
        raise GenerateError(f"unknown layout {layout!r}; choose one of {sorted(LAYOUTS)}")
    if out.exists() and not (out / "truth" / "truth.json").is_file() and any(out.iterdir()):
        raise GenerateError(f"{out} exists and is not a generated sample project; remove it or choose another --out")
    p = LAYOUTS[layout] if layout else cfg.block
    gen = cfg.generate
    name = layout or gen.name
    scans = scans and layout is None  # the big layouts have observations only
    sim = simulate_block(p)
    n_img = len(sim.block.image_ids)
    log.info("simulated %s: %d images, %d points, %d image observations", name, n_img, len(sim.block.point_ids),
             len(sim.block.observations))
    work = Path(work_dir).resolve() if work_dir is not None else REPO / "work" / name

    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(out)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    try:
        _write_all(tmp, sim, cfg, name=name, scans=scans, work_rel=os.path.relpath(work, out))
        if out.exists():
            out.rename(old)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not out.exists():
            old.rename(out)  # put the previous project back
        raise
    shutil.rmtree(old, ignore_errors=True)
    log.info("wrote %s in %.1f s", out, time.perf_counter() - t_start)
    return out


def _remove_stale(out: Path) -> None:
    """Remove the temporary folders of earlier runs into `out` that were killed (their process is gone)."""
    for q in list(out.parent.glob(f".{out.name}.partial-*")) + list(out.parent.glob(f".{out.name}.old-*")):
        try:
            pid = int(q.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        try:
            os.kill(pid, 0)
            alive = pid != os.getpid()
        except ProcessLookupError:
            alive = False
        except PermissionError:
            alive = True
        if not alive:
            log.info("removing %s, left by a killed run", q)
            shutil.rmtree(q, ignore_errors=True)


def _write_all(d: Path, sim: SimBlock, cfg: Config, *, name: str, scans: bool, work_rel: str) -> None:
    p, gen, bk, tr = sim.params, cfg.generate, sim.block, sim.truth
    off = np.array([gen.origin_offset_m[0], gen.origin_offset_m[1], 0.0])
    ids, pids = bk.image_ids, bk.point_ids
    n_img = len(ids)
    strip_of = bk.pos.strip
    rng = np.random.default_rng(gen.seed)

    # project.toml and camera.toml
    inputs = {"camera": "camera.toml"}
    if scans:
        inputs["scans"] = "scans"
    inputs.update({"pos": "pos.csv", "gcps": "gcps.csv"})
    if scans:
        inputs["image_points"] = "gcp_image_px.csv"
    inputs["film_points"] = "observations_film.csv"
    _write_toml(d / "project.toml", {"project": {"name": name, "crs": gen.crs, "work_dir": work_rel},
                                     "inputs": inputs,
                                     # simulated in a flat map plane: the naive projected frame is exact here
                                     "import": {"pos_angles": "phi_omega_kappa", "local_frame": "projected",
                                                "gcp_heights": "ellipsoidal"},
                                     # the antenna offset as surveyed on installation; boresight, shifts and
                                     # drifts are self-calibrated (pos_calibration.toml holds their truth for
                                     # pos_mode = "calibrated")
                                     **({"inner_orientation": {"scan_pixel_um": float(cfg.scan.pixel_um)}}
                                        if scans else {}),
                                     # with scans, the adjustment uses the matched tie points and the scan
                                     # measurements of the GCPs (observations_film.csv serves the no-scan case)
                                     "adjustment": {**({"observations": "scans"} if scans else {}),
                                                    "lever_arm_m": [float(v) for v in sim.truth.lever_arm_m],
                                                    "calibration": "pos_calibration.toml"},
                                     # a 2 m orthophoto cell keeps `make run` quick (the scans' ground pixel
                                     # is about 0.5 m; leave cell_m out for full resolution); the orthophotos
                                     # rectified onto the dense-matching DSM (dsm.tif, about 1.9 m cells)
                                     **({"orthophoto": {"cell_m": 2.0, "surface": "dense"}} if scans else {})},
                header="Simulated sample project written by sample_data/generate.py; the truth is in truth/.")
    _write_toml(d / "camera.toml", _camera_toml(sim, gen, cfg.film),
                header="Simulated RC-30-like metric camera (sample_data/block.py make_camera).")

    # the known POS calibration (here the simulated truth), for the adjustment's pos_mode = "calibrated"
    deg = np.rad2deg
    _write_toml_flat(d / "pos_calibration.toml", {
        "lever_arm_m": [float(v) for v in tr.lever_arm_m], "boresight_deg": [float(v) for v in deg(tr.boresight_rad)],
        "grouping": "strip", "gnss_shift_m": tr.gnss_shift_m.tolist(), "gnss_drift_m_s": tr.gnss_drift_m_s.tolist(),
        "imu_shift_deg": deg(tr.imu_shift_rad).tolist(), "imu_drift_deg_s": deg(tr.imu_drift_rad_s).tolist()},
        header="Known POS calibration of the simulated block (its truth), one row per strip in strip order; "
               "used with [adjustment] pos_mode = \"calibrated\" and calibration = \"pos_calibration.toml\".")

    # POS: observed antenna positions and IMU attitudes
    ant = bk.pos.antenna_xyz_m + off
    ang = np.rad2deg(bk.pos.angles_rad)
    _write_csv(d / "pos.csv", ["image", "time_s", "x_m", "y_m", "z_m", "phi_deg", "omega_deg", "kappa_deg",
                               "strip", "sigma_xyz_m", "sigma_angle_deg"],
               [[ids[i], _f(bk.pos.time_s[i], 3), _f(ant[i, 0], 4), _f(ant[i, 1], 4), _f(ant[i, 2], 4),
                 _f(ang[i, 0], 7), _f(ang[i, 1], 7), _f(ang[i, 2], 7), int(strip_of[i]) + 1, p.gnss_sigma_m,
                 p.imu_sigma_deg] for i in range(n_img)],
               comment="GNSS antenna and IMU attitude (phi_omega_kappa, seed eq. 2) per exposure")

    # surveyed ground points
    g = bk.ground
    gxyz = g.xyz_m + off
    _write_csv(d / "gcps.csv", ["id", "x_m", "y_m", "z_m", "sigma_x_m", "sigma_y_m", "sigma_z_m", "role"],
               [[pids[k], _f(gxyz[j, 0], 4), _f(gxyz[j, 1], 4), _f(gxyz[j, 2], 4), g.sigma_xyz_m[j, 0],
                 g.sigma_xyz_m[j, 1], g.sigma_xyz_m[j, 2], "check" if g.is_check[j] else "control"]
                for j, k in enumerate(g.point_index)])

    # image observations in film mm (simulated noise); with scans, the GCPs and check points are measured in
    # the scans (gcp_image_px.csv) and reach the film frame through the inner orientation, so the film file
    # then holds the tie points only
    o = bk.observations
    surveyed_set = set(int(k) for k in g.point_index)
    rows_film = [j for j in range(len(o)) if not (scans and int(o.point_index[j]) in surveyed_set)]
    _write_csv(d / "observations_film.csv", ["point", "image", "x_mm", "y_mm", "sigma_um"],
               [[pids[o.point_index[j]], ids[o.image_index[j]], _f(o.xy_film_mm[j, 0], 6),
                 _f(o.xy_film_mm[j, 1], 6), _f(o.sigma_mm[j] * 1e3, 3)] for j in rows_film])

    # truth
    td = d / "truth"
    td.mkdir()
    c = tr.centers_m + off
    a = np.rad2deg(tr.angles_rad)
    ta = tr.true_antenna_m + off
    ti = np.rad2deg(tr.true_imu_angles_rad)
    _write_csv(td / "truth_eo.csv", ["image", "time_s", "strip", "x_m", "y_m", "z_m", "phi_deg", "omega_deg",
                                     "kappa_deg", "antenna_x_m", "antenna_y_m", "antenna_z_m", "imu_phi_deg",
                                     "imu_omega_deg", "imu_kappa_deg"],
               [[ids[i], _f(bk.pos.time_s[i], 3), int(strip_of[i]) + 1, *(_f(v, 6) for v in c[i]),
                 *(_f(v, 10) for v in a[i]), *(_f(v, 6) for v in ta[i]), *(_f(v, 10) for v in ti[i])]
                for i in range(n_img)],
               comment="true perspective centres and angles (phi_omega_kappa, seed eq. 2); antenna and IMU "
                       "without POS errors (eqs. 3-5)")
    role = {k: ("check" if chk else "control") for k, chk in zip(g.point_index, g.is_check)}
    pts = tr.points_m + off
    _write_csv(td / "truth_points.csv", ["point", "x_m", "y_m", "z_m", "role"],
               [[pids[k], *(_f(v, 6) for v in pts[k]), role.get(k, "tie")] for k in range(len(pids))])
    _write_csv(td / "truth_observations_film.csv", ["point", "image", "x_mm", "y_mm"],
               [[pids[o.point_index[j]], ids[o.image_index[j]], _f(tr.ideal_xy_film_mm[j, 0], 8),
                 _f(tr.ideal_xy_film_mm[j, 1], 8)] for j in range(len(o))],
               comment="noise-free film coordinates of every simulated observation")

    scan_rows, fid_rows, manual_rows = [], [], []
    if scans:
        (d / "scans").mkdir()
        t0 = time.perf_counter()
        gsd_m = cfg.scan.pixel_um * 1e-6 * p.photo_scale
        surveyed = g.point_index
        texture = make_texture(ground_extent_m(sim), gen.texel_per_gsd * gsd_m, cfg.texture,
                               targets_xy_m=tr.points_m[surveyed, :2])
        log.info("ground texture %d x %d texels of %.3f m in %.1f s", texture.image.shape[1],
                 texture.image.shape[0], texture.texel_m, time.perf_counter() - t0)
        rot, mir = scan_layout(gen, n_img)
        is_surveyed = np.zeros(len(pids), bool)
        is_surveyed[surveyed] = True
        for i in range(n_img):
            t1 = time.perf_counter()
            geo = scan_geometry(ids[i], rng, cfg.scan, rotation_deg=rot[i], mirrored=mir[i])
            image = render_scan(sim, i, texture, geo, rng, cfg.film, cfg.scan)
            fname = f"{ids[i]}.tif"
            _write_scan_tif(d / "scans" / fname, image)
            scan_rows.append(_scan_row(geo, fname))
            for fid, cr in zip(bk.camera.fiducial_ids, fiducials_px(geo, bk.camera)):
                fxy = geo.film_from_pixel_xy(cr[None])[0]
                fid_rows.append([ids[i], fid, _f(cr[0], 6), _f(cr[1], 6), _f(fxy[0], 6), _f(fxy[1], 6)])
            sel = np.flatnonzero((o.image_index == i) & is_surveyed[o.point_index])
            cr = geo.pixel_from_film_xy(tr.ideal_xy_film_mm[sel])
            cr_obs = cr + rng.normal(0.0, gen.manual_sigma_px, cr.shape)
            manual_rows += [[pids[o.point_index[j]], ids[i], _f(cr_obs[k, 0], 3), _f(cr_obs[k, 1], 3),
                             gen.manual_sigma_px] for k, j in enumerate(sel)]
            log.info("scan %2d/%d %s: %d x %d px, turned %3d, mirrored %-5s (%.2f s)", i + 1, n_img, ids[i],
                     geo.shape_px[1], geo.shape_px[0], geo.rotation_deg, geo.mirrored, time.perf_counter() - t1)
        _write_csv(d / "gcp_image_px.csv", ["point", "image", "col_px", "row_px", "sigma_px"], manual_rows,
                   comment="manual measurements of the surveyed points in the scans")
        _write_csv(td / "truth_scans.csv", list(SCAN_COLUMNS), scan_rows,
                   comment="exact scan pixel -> film mm affine: x_mm = x0_mm + x_col_mm * col_px + x_row_mm * "
                           "row_px, y_mm likewise")
        _write_csv(td / "truth_fiducials.csv", ["image", "fiducial", "col_px", "row_px", "x_mm", "y_mm"],
                   fid_rows, comment="true scan pixel positions of the fiducial marks")

    truth = {
        "name": name, "crs": gen.crs, "origin_offset_m": [float(off[0]), float(off[1]), 0.0],
        "note": "projected X, Y = local simulator X, Y + origin_offset_m; heights unchanged",
        "angle_convention": "phi_omega_kappa (seed eq. 2): R = R_phi(Y) R_omega(X) R_kappa(Z), camera -> object",
        "block_params": _jsonable(asdict(p)),
        "texture_params": _jsonable(asdict(cfg.texture)) if scans else None,
        "film_style": _jsonable(asdict(cfg.film)) if scans else None,
        "scan_params": _jsonable(asdict(cfg.scan)) if scans else None,
        "generate_params": _jsonable(asdict(gen)),
        "camera": {"focal_mm": bk.camera.focal_mm, "pp_mm": list(bk.camera.pp_mm),
                   "radial_k": list(bk.camera.radial_k), "decentering_p": list(bk.camera.decentering_p),
                   "format_mm": list(bk.camera.format_mm), "fiducial_ids": list(bk.camera.fiducial_ids),
                   "fiducials_mm": bk.camera.fiducials_mm.tolist()},
        "lever_arm_m": tr.lever_arm_m.tolist(),
        "boresight_deg": np.rad2deg(tr.boresight_rad).tolist(),
        "strips": [{"strip": s + 1, "t0_s": float(tr.strip_t0_s[s]), "images": [ids[i] for i in sim.strips[s]],
                    "gnss_shift_m": tr.gnss_shift_m[s].tolist(), "gnss_drift_m_s": tr.gnss_drift_m_s[s].tolist(),
                    "imu_shift_deg": np.rad2deg(tr.imu_shift_rad[s]).tolist(),
                    "imu_drift_deg_s": np.rad2deg(tr.imu_drift_rad_s[s]).tolist()}
                   for s in range(len(sim.strips))],
        "pos_error_model": "antenna = X_S + R lever (eq. 3) + shift + (t - t0) drift (eq. 7) + noise; "
                           "imu = angles(R R_B^T) (eqs. 4-5) + shift + (t - t0) drift (eq. 8) + noise",
        "local_extent_m": list(map(float, sim.extent_m)),
        "scan_affine": "x_mm = x0_mm + x_col_mm * col_px + x_row_mm * row_px; y_mm = y0_mm + y_col_mm * col_px "
                       "+ y_row_mm * row_px; col right, row down, centre of the top-left pixel at (0, 0); "
                       "rotation_deg: the upright film (data strip left) turned counter-clockwise; mirrored: "
                       "scanned emulsion down (mirrored left-right before the turn)",
        "files": sorted(str(q.relative_to(d)) for q in d.rglob("*") if q.is_file()) + ["truth/truth.json"],
    }
    (td / "truth.json").write_text(json.dumps(truth, indent=1))


SCAN_COLUMNS = ("image", "file", "rows_px", "cols_px", "x0_mm", "x_col_mm", "x_row_mm", "y0_mm", "y_col_mm",
                "y_row_mm", "rotation_deg", "mirrored", "small_rotation_deg", "film_scale_x", "film_scale_y",
                "film_shear", "offset_x_mm", "offset_y_mm", "pixel_um")


def _scan_row(geo: ScanGeometry, fname: str) -> list:
    a = geo.affine_params()
    return [geo.image_id, f"scans/{fname}", geo.shape_px[0], geo.shape_px[1],
            *(repr(a[k]) for k in ("x0_mm", "x_col_mm", "x_row_mm", "y0_mm", "y_col_mm", "y_row_mm")),
            geo.rotation_deg, int(geo.mirrored), repr(geo.small_rotation_deg), repr(geo.film_scale[0]),
            repr(geo.film_scale[1]), repr(geo.film_shear), repr(geo.offset_mm[0]), repr(geo.offset_mm[1]),
            geo.pixel_um]


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def main(argv: list[str] | None = None) -> int:
    """Command line: write the sample project (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python -m sample_data.generate", description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, required=True, help="generator config, e.g. sample_data/sample.toml")
    ap.add_argument("--out", type=Path, required=True, help="project folder to write (replaced atomically)")
    ap.add_argument("--layout", choices=sorted(LAYOUTS), help="the seed's big Test 1 / Test 2 block (no scans)")
    ap.add_argument("--no-scans", action="store_true", help="write observations only, no rendered scans")
    ap.add_argument("--work-dir", type=Path, help="the project's work folder (default <repo>/work/<name>)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S")
    try:
        write_project(args.out, load_config(args.config), layout=args.layout, scans=not args.no_scans,
                      work_dir=args.work_dir)
    except GenerateError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
