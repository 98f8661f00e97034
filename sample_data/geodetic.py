"""A simulated block placed on the real earth (issue 7's end-to-end check), exported as a survey would
deliver it.

`simulate_block` works in a flat Cartesian frame. Here that frame is read as what it geometrically is, a
local East-North-Up frame at a geodetic origin (`EarthPlacement`): every simulated ray stays straight, so the
block is a consistent description of a scene on the WGS 84 ellipsoid. The export then writes what a GNSS/IMU
system and a ground survey deliver (docs/formats.md):

* POS: antenna positions as lat_deg, lon_deg, h_m (ellipsoidal) with roll/pitch/heading from true north
  (docs/frames.md, navigation frame), or as UTM x_m, y_m with the ellipsoidal height as z_m and grid
  phi/omega/kappa (the camera's angles in the grid frame at the exposure);
* GCPs and check points: UTM (EPSG:32632 by default) x_m, y_m with ORTHOMETRIC heights H = h - N for a
  constant geoid undulation N, declared in the project as [import] geoid_undulation_m.

The truth stays in the simulator's frame; `transfer_points` / `transfer_rotation` carry it into whatever
local frame the import stage builds (its origin is the block's bounding-box centre, not the simulator's
origin), through geodetic coordinates, so that errors are measured in one frame. `MapFrame` is the import's
naive "projected" frame (the map plane shifted to an origin, heights as given) and its way back to the truth.

`compare_frames` runs the three adjustments of the check (flat, topocentric import, naive projected import)
and measures every check point against the truth in the simulator's frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adjustment.frames import LocalFrame
from adjustment.rotation import angles_from_rotation, rotation_from_angles

from .block import SimBlock

DEG = math.pi / 180.0


@dataclass(frozen=True, kw_only=True)
class EarthPlacement:
    """Where the simulator's local frame sits on the earth, and the datum of the delivered survey."""

    crs: str = "EPSG:32632"  # project CRS of the projected POS and of the GCPs (UTM zone 32 N, CM 9 E)
    # geodetic origin (deg, Greenwich; ellipsoidal m) of the simulator's frame, i.e. of its (0, 0, 0), the
    # first exposure near the block's south-west corner. TEST2's exposures then span 41.80-42.15 N,
    # 10.20-10.81 E, 1.2-1.8 deg east of the central meridian: grid convergence 0.77-1.24 deg, scale factor
    # 0.99971-0.99989. The simulator's frame is the tangent plane there, so its flight lines and terrain rise
    # over the ellipsoid by d^2 / 2R away from the origin (exposures at h = 6405-6769 m): a real, if unusual,
    # flight; every ray stays straight.
    lat0_deg: float = 41.8
    lon0_deg: float = 10.2
    h0_m: float = 0.0
    geoid_undulation_m: float = 47.3  # N (m), h = H + N; GCP heights are written orthometric

    def sim_frame(self) -> LocalFrame:
        """The simulator's flat frame as a topocentric ENU frame on the ellipsoid of the CRS's datum."""
        return LocalFrame.from_origin_deg(self.crs, self.lat0_deg, self.lon0_deg, self.h0_m)


def transfer_points(src: LocalFrame, dst: LocalFrame, xyz_src_m) -> np.ndarray:
    """Coordinates (..., 3) in m of points given in local frame `src`, expressed in local frame `dst`
    (through geodetic latitude, longitude and ellipsoidal height; both frames on the same datum)."""
    return dst.local_from_geodetic(*src.geodetic_from_local(np.asarray(xyz_src_m, float)))


def transfer_rotation(src: LocalFrame, dst: LocalFrame) -> np.ndarray:
    """Rotation (3, 3) taking vector components in local frame `src` to local frame `dst`:
    R_dst_from_camera = transfer_rotation(src, dst) @ R_src_from_camera."""
    return dst.rotation_local_from_enu(src.lat0_rad, src.lon0_rad)


def transfer_angles(src: LocalFrame, dst: LocalFrame, angles_rad, conv="phi_omega_kappa") -> np.ndarray:
    """Camera angles (n, 3) (phi, omega, kappa) in rad of frame `src`, expressed in frame `dst`."""
    a = np.asarray(angles_rad, float).reshape(-1, 3)
    R = transfer_rotation(src, dst) @ rotation_from_angles(a[:, 0], a[:, 1], a[:, 2], conv)
    return np.column_stack(angles_from_rotation(R, conv))


@dataclass(frozen=True)
class MapFrame:
    """The import's naive 'projected' frame: map x, y minus an origin (CRS units), z as given in the files.

    `height_offset_m` is what was not applied to the frame's z to make it ellipsoidal: N when orthometric
    heights were taken as they are (the naive run), 0 when the import applied the geoid."""

    frame: LocalFrame  # any local frame on the CRS (only its CRS and ellipsoid are used)
    origin_m: np.ndarray  # (3,) the import's origin_m (frame.json)
    height_offset_m: float

    def sim_from_map(self, sim_frame: LocalFrame, xyz_map_m) -> np.ndarray:
        """Coordinates (n, 3) in the simulator's frame of points given in this map frame."""
        xyz = np.asarray(xyz_map_m, float).reshape(-1, 3) + np.asarray(self.origin_m, float)
        lat, lon = self.frame.geodetic_from_projected(xyz[:, 0], xyz[:, 1])
        return sim_frame.local_from_geodetic(lat, lon, xyz[:, 2] + self.height_offset_m)

    def map_from_sim(self, sim_frame: LocalFrame, xyz_sim_m) -> np.ndarray:
        """Coordinates (n, 3) in this map frame of points given in the simulator's frame."""
        lat, lon, h = sim_frame.geodetic_from_local(np.asarray(xyz_sim_m, float).reshape(-1, 3))
        x, y = self.frame.projected_from_geodetic(lat, lon)
        return np.column_stack([x, y, h - self.height_offset_m]) - np.asarray(self.origin_m, float)


# ------------------------------------------------------------------------------------------------ export


@dataclass
class GeodeticExport:
    """The delivered tables of a simulated block placed on the earth (values as written, units in names)."""

    placement: EarthPlacement
    pos_format: str  # "geodetic" (lat/lon/h, roll/pitch/heading) or "projected" (x/y/z, grid phi/omega/kappa)
    pos_header: list[str]
    pos_rows: list[list]
    gcp_header: list[str] = field(default_factory=lambda: ["id", "x_m", "y_m", "z_m", "sigma_x_m", "sigma_y_m",
                                                           "sigma_z_m", "role"])
    gcp_rows: list[list] = field(default_factory=list)


def export_block(sim: SimBlock, placement: EarthPlacement = EarthPlacement(),
                 pos_format: str = "geodetic") -> GeodeticExport:
    """The POS and ground-point tables of a simulated block placed on the earth (see the module docstring)."""
    if pos_format not in ("geodetic", "projected"):
        raise ValueError(f"pos_format must be 'geodetic' or 'projected', got {pos_format!r}")
    frame = placement.sim_frame()
    b = sim.block
    pos = b.pos
    lat, lon, h = frame.geodetic_from_local(pos.antenna_xyz_m)
    a = pos.angles_rad
    conv = pos.convention
    sig_xyz = pos.sigma_xyz_m[:, 0]
    sig_ang_deg = pos.sigma_angles_rad[:, 0] / DEG
    if pos_format == "geodetic":
        roll, pitch, heading = frame.navigation_from_local_angles(lat, lon, a[:, 0], a[:, 1], a[:, 2], conv=conv)
        header = ["image", "time_s", "lat_deg", "lon_deg", "h_m", "roll_deg", "pitch_deg", "heading_deg", "strip",
                  "sigma_xyz_m", "sigma_angle_deg"]
        cols = (lat / DEG, lon / DEG, h, roll / DEG, pitch / DEG, heading / DEG)
    else:
        x, y = frame.projected_from_geodetic(lat, lon)
        phi, omega, kappa = frame.grid_from_local_angles(lat, lon, a[:, 0], a[:, 1], a[:, 2], conv)
        header = ["image", "time_s", "x_m", "y_m", "z_m", "phi_deg", "omega_deg", "kappa_deg", "strip",
                  "sigma_xyz_m", "sigma_angle_deg"]
        cols = (x, y, h, phi / DEG, omega / DEG, kappa / DEG)
    rows = [[im, float(pos.time_s[i]), *(float(c[i]) for c in cols), int(pos.strip[i]) + 1, float(sig_xyz[i]),
             float(sig_ang_deg[i])] for i, im in enumerate(b.image_ids)]
    g = b.ground
    glat, glon, gh = frame.geodetic_from_local(g.xyz_m)
    gx, gy = frame.projected_from_geodetic(glat, glon)
    H = gh - placement.geoid_undulation_m
    gcp_rows = [[b.point_ids[p], float(gx[k]), float(gy[k]), float(H[k]), *map(float, g.sigma_xyz_m[k]),
                 "check" if g.is_check[k] else "control"] for k, p in enumerate(g.point_index)]
    return GeodeticExport(placement=placement, pos_format=pos_format, pos_header=header, pos_rows=rows,
                          gcp_rows=gcp_rows)


def _csv_text(header: list[str], rows: list[list]) -> str:
    lines = [",".join(header)]
    lines += [",".join(repr(v) if isinstance(v, float) else str(v) for v in r) for r in rows]
    return "\n".join(lines) + "\n"


def write_geodetic_project(folder: Path, sim: SimBlock, placement: EarthPlacement = EarthPlacement(), *,
                           pos_format: str = "geodetic", local_frame: str = "topocentric", apply_geoid: bool = True,
                           work_dir: Path | None = None, name: str = "geodetic") -> Path:
    """Write camera.toml, pos.csv, gcps.csv, observations_film.csv and project.toml; returns project.toml.

    local_frame "topocentric" (with apply_geoid: [import] geoid_undulation_m = N, GCP heights orthometric)
    is the correct import; local_frame "projected" with apply_geoid=False is the naive one: the map plane,
    and the orthometric GCP heights taken as they are ([import] gcp_heights = "ellipsoidal", no geoid)."""
    if local_frame not in ("topocentric", "projected"):
        raise ValueError(f"local_frame must be 'topocentric' or 'projected', got {local_frame!r}")
    if local_frame == "projected" and pos_format != "projected":
        raise ValueError("the import's projected frame needs a projected POS: pass pos_format='projected'")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    exp = export_block(sim, placement, pos_format)
    b = sim.block
    cam = b.camera
    fid = ", ".join(f"[{float(x)!r}, {float(y)!r}]" for x, y in cam.fiducials_mm)
    (folder / "camera.toml").write_text(f"""[camera]
name = "{cam.name}"
kind = "film"
focal_length_mm = {float(cam.focal_mm)!r}
ppa_mm = [{float(cam.pp_mm[0])!r}, {float(cam.pp_mm[1])!r}]
format_mm = [{float(cam.format_mm[0])!r}, {float(cam.format_mm[1])!r}]

[distortion]
radial_k = [{", ".join(repr(float(k)) for k in cam.radial_k)}]
decentering_p = [{", ".join(repr(float(p)) for p in cam.decentering_p)}]

[fiducials]
ids = [{", ".join(f'"{i}"' for i in cam.fiducial_ids)}]
xy_mm = [{fid}]
mark = {{ shape = "dot_ring", diameter_mm = 1.6, line_mm = 0.15, polarity = "bright" }}
""")
    (folder / "pos.csv").write_text(_csv_text(exp.pos_header, exp.pos_rows))
    (folder / "gcps.csv").write_text(
        f"# UTM x/y, orthometric heights (geoid undulation N = {placement.geoid_undulation_m:g} m)\n"
        + _csv_text(exp.gcp_header, exp.gcp_rows))
    o = b.observations
    obs_rows = [[b.point_ids[o.point_index[k]], b.image_ids[o.image_index[k]], float(o.xy_film_mm[k, 0]),
                 float(o.xy_film_mm[k, 1]), float(o.sigma_mm[k]) * 1e3] for k in range(len(o))]
    (folder / "observations_film.csv").write_text(_csv_text(["point", "image", "x_mm", "y_mm", "sigma_um"],
                                                            obs_rows))
    if apply_geoid:
        heights = f'gcp_heights = "orthometric"\ngeoid_undulation_m = {float(placement.geoid_undulation_m)!r}\n'
    else:
        heights = '# naive: orthometric GCP heights taken as they are, no geoid\ngcp_heights = "ellipsoidal"\n'
    wd = Path(work_dir) if work_dir is not None else folder / "work"
    (folder / "project.toml").write_text(f"""[project]
name = "{name}"
crs = "{placement.crs}"
work_dir = "{wd.as_posix()}"

[inputs]
camera = "camera.toml"
pos = "pos.csv"
gcps = "gcps.csv"
film_points = "observations_film.csv"

[executor]
kind = "serial"

[import]
local_frame = "{local_frame}"
pos_heights = "ellipsoidal"
{heights}""")
    return folder / "project.toml"


# ------------------------------------------------------------------------------------------- the check


def import_project(project_toml: Path):
    """Run the pipeline's import stage only; returns (the adjustment Block, the import's frame.json dict)."""
    from pipeline.artifacts.imported import block_from_film_points, load_normalized
    from pipeline.project import load_project
    from pipeline.runner import Runner
    from pipeline.stages import registered, stage_configs

    project = load_project(project_toml, stage_configs())
    Runner(project, registered(), quiet=True).run(only="import")
    norm = load_normalized(project.stage_dir("import"), project.path.parent)
    return block_from_film_points(norm), norm.frame


def sim_from_import(frame_json: dict, placement: EarthPlacement, xyz_m) -> np.ndarray:
    """Coordinates (n, 3) in the simulator's frame of points given in the import's local frame (frame.json):
    through geodetic coordinates (topocentric), or through the map projection and the height convention
    the naive projected import used (orthometric heights taken as they are when no geoid was declared)."""
    sim_frame = placement.sim_frame()
    if frame_json["kind"] == "topocentric":
        return transfer_points(LocalFrame.from_dict(frame_json["local_frame"]), sim_frame, xyz_m)
    offset = placement.geoid_undulation_m if frame_json["geoid"].startswith("none") else 0.0
    return MapFrame(sim_frame, np.asarray(frame_json["origin_m"], float), offset).sim_from_map(sim_frame, xyz_m)


@dataclass
class FrameRun:
    """One adjustment of the check: its summary (its own frame) and its check-point errors against the truth."""

    name: str
    summary: dict  # AdjustmentResult.summary(): check_rmse_* against the surveyed coordinates, own frame
    check_ids: list[str]
    error_m: np.ndarray  # (n_check, 3) adjusted - true check-point coordinates in the simulator's frame, m
    frame: dict = field(default_factory=dict)  # the import's frame.json ({} for the flat run)

    @property
    def rmse_m(self) -> np.ndarray:
        """RMSE (3,) in m of the check-point errors against the truth: x (east), y (north), z (up)."""
        return np.sqrt(np.mean(self.error_m**2, axis=0))

    @property
    def rmse_xy_m(self) -> float:
        """Planimetric RMSE in m, sqrt(rmse_x^2 + rmse_y^2) (seed eq. 11)."""
        return float(np.hypot(*self.rmse_m[:2]))


def _run(name: str, sim: SimBlock, block, options, to_sim, frame: dict) -> FrameRun:
    from adjustment.bundle import adjust

    result = adjust(block, options)
    if not result.converged:
        raise RuntimeError(f"the {name} adjustment did not converge in {result.iterations} iterations")
    truth = {p: sim.truth.points_m[i] for i, p in enumerate(sim.block.point_ids)}
    idx = [result.point_ids.index(p) for p in result.check_ids]
    adjusted = to_sim(result.points_m[idx])
    err = adjusted - np.array([truth[p] for p in result.check_ids]).reshape(-1, 3)
    return FrameRun(name=name, summary=result.summary(), check_ids=list(result.check_ids), error_m=err,
                    frame=frame)


RUNS = ("flat", "topocentric", "projected")


def compare_frames(sim: SimBlock, folder: Path, options, placement: EarthPlacement = EarthPlacement(),
                   pos_format: str = "geodetic", runs: tuple[str, ...] = RUNS) -> dict[str, FrameRun]:
    """Adjust one simulated block three ways and measure every check point against the truth (sim frame, m):

    * "flat": the SimBlock in its own flat frame, no export at all;
    * "topocentric": exported on the earth (`pos_format` POS, UTM GCPs with orthometric heights), imported
      with local_frame = "topocentric" and the geoid declared;
    * "projected": the naive run, exported with a UTM POS and grid angles, imported with local_frame =
      "projected" and the orthometric GCP heights taken as they are.

    `runs` selects some of them (names above), `options` are the AdjustmentOptions of all of them.
    """
    unknown = sorted(set(runs) - set(RUNS))
    if unknown:
        raise ValueError(f"unknown run(s) {unknown}; choose from {list(RUNS)}")
    folder = Path(folder)
    out: dict[str, FrameRun] = {}
    for name in RUNS:
        if name not in runs:
            continue
        if name == "flat":
            out[name] = _run(name, sim, sim.block, options, lambda xyz: xyz, {})
            continue
        project = write_geodetic_project(folder / name, sim, placement,
                                         pos_format=pos_format if name == "topocentric" else "projected",
                                         local_frame=name, apply_geoid=name == "topocentric")
        block, frame = import_project(project)
        out[name] = _run(name, sim, block, options, lambda xyz, f=frame: sim_from_import(f, placement, xyz), frame)
    return out
