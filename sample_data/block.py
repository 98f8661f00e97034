"""In-memory simulation of an aerial block with known truth (no images, no files).

The geometry follows the seed paper's experiment: strips of frame photographs with forward and side
overlap, POS observations built from the true exterior orientation with a GNSS lever arm (seed eq. 3), an
IMU boresight misalignment (eqs. 4-5) and per-strip shift plus linear drift with time (eqs. 7-8), and white
noise on every observation. The object frame is a flat local Cartesian frame (X east, Y north, Z up, m).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from adjustment.block import Block, GroundPoints, ImageObservations, PosObservations
from adjustment.camera import Camera, project
from adjustment.rotation import AngleConvention, angles_from_rotation, rotation_from_angles

DEG = np.pi / 180.0


@dataclass(frozen=True, kw_only=True)
class BlockParams:
    """Flight plan, camera, terrain and error model of a simulated block (units in the names)."""

    seed: int = 1
    # camera (Leica RC-30 like, seed Table 1)
    focal_mm: float = 153.84
    format_mm: float = 230.0
    pp_mm: tuple[float, float] = (0.008, -0.011)
    radial_k: tuple[float, float, float] = (-2.0e-9, 1.0e-13, 0.0)  # ~ -3 um at r = 110 mm
    decentering_p: tuple[float, float] = (0.0, 0.0)
    # flight
    photo_scale: float = 2500.0
    forward_overlap: float = 0.61
    side_overlap: float = 0.32
    n_strips: int = 9
    images_per_strip: int = 21
    alternate_directions: bool = True
    ground_speed_m_s: float = 60.0
    turn_time_s: float = 240.0
    origin_m: tuple[float, float] = (0.0, 0.0)  # block's south-west corner in the local frame
    attitude_sigma_deg: float = 1.0  # random tilts and crab about the ideal nadir attitude
    position_sigma_m: tuple[float, float, float] = (3.0, 3.0, 5.0)
    # terrain
    terrain_mean_m: float = 50.0
    terrain_relief_m: float = 38.0  # peak-to-peak
    # points
    points_per_footprint: int = 7  # tie-point grid: this many points along each side of a footprint
    min_tie_rays: int = 2  # tie points seen in fewer images are not measured (3: an automatic AT's multi-ray set)
    frame_margin_mm: float = 8.0  # points closer than this to the frame edge are not measured
    n_check: int = 60
    # observation noise
    image_sigma_um: float = 6.0
    gcp_sigma_xy_m: float = 0.02
    gcp_sigma_z_m: float = 0.03
    gnss_sigma_m: float = 0.05
    imu_sigma_deg: float = 0.005
    # POS systematic errors (truth)
    lever_arm_m: tuple[float, float, float] = (0.303, -0.110, 2.029)  # antenna in the camera frame
    boresight_deg: tuple[float, float, float] = (0.12, -0.08, 0.25)  # (phi_I, omega_I, kappa_I)
    gnss_block_shift_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # common to every strip (datum, antenna)
    gnss_shift_sigma_m: float = 0.15  # per-strip shift a_X, a_Y, a_Z (seed eq. 7)
    gnss_drift_sigma_m_s: float = 0.001  # per-strip drift b_X, b_Y, b_Z
    imu_shift_sigma_deg: float = 0.004  # per-strip attitude shift (seed eq. 8)
    imu_drift_sigma_deg_s: float = 2.0e-5  # per-strip attitude drift

    @classmethod
    def from_dict(cls, values: dict) -> "BlockParams":
        """Parameters from a TOML table; unknown keys are an error that lists the known ones."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown block parameter(s) {unknown}; known: {sorted(known)}")
        conv = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        return replace(cls(), **conv)


TEST1 = BlockParams()  # the seed's Test 1 layout (9 strips x 21 images, 1:2500, flat)
TEST2 = BlockParams(  # the seed's Test 2 layout (9 strips x 20 images, 1:32,000, 723 m relief)
    focal_mm=154.06, photo_scale=32000.0, forward_overlap=0.64, side_overlap=0.33, images_per_strip=20,
    terrain_mean_m=1500.0, terrain_relief_m=723.4, ground_speed_m_s=70.0, n_check=34,
    lever_arm_m=(-2.015, -0.030, 3.102), gcp_sigma_xy_m=0.3, gcp_sigma_z_m=0.5, gnss_sigma_m=0.1,
    gnss_shift_sigma_m=0.3, position_sigma_m=(10.0, 10.0, 20.0),
)


@dataclass(frozen=True)
class Terrain:
    """A smooth terrain z(X, Y) in m: a sum of seeded Gaussian hills scaled to the given relief."""

    mean_m: float
    relief_m: float
    centers: np.ndarray  # (k, 2)
    widths: np.ndarray  # (k,)
    amplitudes: np.ndarray  # (k,)
    offset: float
    scale: float

    @classmethod
    def random(cls, rng: np.random.Generator, extent_m: tuple[float, float, float, float],
               mean_m: float, relief_m: float, n_hills: int = 24) -> "Terrain":
        """Seeded terrain over the extent (xmin, ymin, xmax, ymax)."""
        x0, y0, x1, y1 = extent_m
        size = max(x1 - x0, y1 - y0)
        centers = np.column_stack([rng.uniform(x0, x1, n_hills), rng.uniform(y0, y1, n_hills)])
        widths = rng.uniform(0.08, 0.3, n_hills) * size
        amplitudes = rng.normal(0.0, 1.0, n_hills)
        t = cls(mean_m, relief_m, centers, widths, amplitudes, 0.0, 1.0)
        gx, gy = np.meshgrid(np.linspace(x0, x1, 120), np.linspace(y0, y1, 120))
        raw = t._raw(gx, gy)
        scale = relief_m / max(float(raw.max() - raw.min()), 1e-9)
        offset = -0.5 * (raw.max() + raw.min())
        return cls(mean_m, relief_m, centers, widths, amplitudes, float(offset), float(scale))

    def _raw(self, x, y):
        x = np.asarray(x, float)[..., None]
        y = np.asarray(y, float)[..., None]
        d2 = (x - self.centers[:, 0]) ** 2 + (y - self.centers[:, 1]) ** 2
        return np.sum(self.amplitudes * np.exp(-0.5 * d2 / self.widths**2), axis=-1)

    def height(self, x, y) -> np.ndarray:
        """Terrain height (m) at local X, Y (m)."""
        return self.mean_m + self.scale * (self._raw(x, y) + self.offset)


@dataclass
class Truth:
    """Every true value of a simulated block."""

    centers_m: np.ndarray  # (n_images, 3) perspective centres
    angles_rad: np.ndarray  # (n_images, 3) (phi, omega, kappa), seed convention
    points_m: np.ndarray  # (n_points, 3)
    lever_arm_m: np.ndarray  # (3,)
    boresight_rad: np.ndarray  # (3,) (phi_I, omega_I, kappa_I)
    gnss_shift_m: np.ndarray  # (n_strips, 3)
    gnss_drift_m_s: np.ndarray  # (n_strips, 3)
    imu_shift_rad: np.ndarray  # (n_strips, 3)
    imu_drift_rad_s: np.ndarray  # (n_strips, 3)
    strip_t0_s: np.ndarray  # (n_strips,)
    ideal_xy_film_mm: np.ndarray  # (n_obs, 2) noise-free image coordinates of block.observations
    true_antenna_m: np.ndarray  # (n_images, 3) antenna positions without POS errors
    true_imu_angles_rad: np.ndarray  # (n_images, 3) angles of R R_B^T without POS errors


@dataclass
class SimBlock:
    """A simulated block: the observed `Block` and its `Truth`."""

    params: BlockParams
    block: Block
    truth: Truth
    terrain: Terrain
    strips: list[list[int]] = field(default_factory=list)
    extent_m: tuple[float, float, float, float] = (0, 0, 0, 0)


def make_camera(p: BlockParams) -> Camera:
    """The simulated metric camera with 8 fiducials (4 corner, 4 side-midpoint marks)."""
    h = 0.5 * p.format_mm - 3.0
    fid = np.array([[-h, h], [h, h], [h, -h], [-h, -h], [0, h + 1.5], [h + 1.5, 0], [0, -h - 1.5],
                    [-h - 1.5, 0]], float)
    ids = tuple(str(i + 1) for i in range(8))
    return Camera(name="RC30-sim", focal_mm=p.focal_mm, pp_mm=tuple(p.pp_mm), radial_k=tuple(p.radial_k),
                  decentering_p=tuple(p.decentering_p), format_mm=(p.format_mm, p.format_mm),
                  fiducial_ids=ids, fiducials_mm=fid)


def imu_angles(R: np.ndarray, boresight_rad: np.ndarray,
               conv: AngleConvention = AngleConvention.PHI_OMEGA_KAPPA) -> np.ndarray:
    """Attitude the IMU reports for camera rotations R: angles of R R_B^T (seed eqs. 4-5)."""
    RB = rotation_from_angles(*boresight_rad, conv=conv)
    return np.stack(angles_from_rotation(R @ RB.T, conv=conv), axis=-1)


def multi_ray(ii: np.ndarray, pp: np.ndarray, xy: np.ndarray, n_points: int, min_rays=2):
    """Measurements of the points seen in `min_rays` or more images (a number or one per point), point indices
    renumbered; and the kept-point mask."""
    keep = np.bincount(pp, minlength=n_points) >= np.maximum(np.asarray(min_rays), 2)
    remap = -np.ones(n_points, int)
    remap[keep] = np.arange(keep.sum())
    sel = keep[pp]
    return ii[sel], remap[pp[sel]], xy[sel], keep


@dataclass(frozen=True)
class FlightLayout:
    """Ground sizes of a flight plan (m): footprint of a frame, air base, strip spacing, flying height above
    the mean terrain, and the length and width between the first and last exposure centres."""

    footprint_m: float
    base_m: float
    spacing_m: float
    height_m: float
    length_m: float
    width_m: float

    def extent_m(self, origin_m: tuple[float, float] = (0.0, 0.0)) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) covered by the frames of a block whose first exposure is at origin_m."""
        ox, oy, half = origin_m[0], origin_m[1], 0.5 * self.footprint_m
        return (ox - half, oy - half, ox + self.length_m + half, oy + self.width_m + half)


def flight_layout(p: BlockParams) -> FlightLayout:
    """The flight plan's ground sizes from the photo scale, format, focal length and overlaps."""
    footprint = p.format_mm * 1e-3 * p.photo_scale
    base = (1.0 - p.forward_overlap) * footprint
    spacing = (1.0 - p.side_overlap) * footprint
    return FlightLayout(footprint, base, spacing, p.focal_mm * 1e-3 * p.photo_scale,
                        base * (p.images_per_strip - 1), spacing * (p.n_strips - 1))


def simulate_block(p: BlockParams = TEST1) -> SimBlock:
    """Simulate a block with known truth and noisy observations (image, GNSS, IMU, GCP)."""
    rng = np.random.default_rng(p.seed)
    camera = make_camera(p)
    lay = flight_layout(p)
    footprint, base, spacing, height = lay.footprint_m, lay.base_m, lay.spacing_m, lay.height_m
    length, width = lay.length_m, lay.width_m
    ox, oy = p.origin_m
    extent = lay.extent_m(p.origin_m)
    terrain = Terrain.random(rng, extent, p.terrain_mean_m, p.terrain_relief_m)

    # exposures: strips along X, alternating direction, times along the flight
    centers, angles, times, strip_of, strips, t0 = [], [], [], [], [], []
    t = 0.0
    for s in range(p.n_strips):
        forward = (s % 2 == 0) or not p.alternate_directions
        xs = ox + base * np.arange(p.images_per_strip)
        if not forward:
            xs = xs[::-1]
        strips.append([])
        t0.append(t)
        for x in xs:
            strips[-1].append(len(centers))
            y = oy + spacing * s
            centers.append([x, y, p.terrain_mean_m + height])
            kappa = 0.0 if forward else np.pi
            angles.append([0.0, 0.0, kappa])
            times.append(t)
            strip_of.append(s)
            t += base / p.ground_speed_m_s
        t += p.turn_time_s
    centers = np.asarray(centers) + rng.normal(0.0, 1.0, (len(centers), 3)) * np.asarray(p.position_sigma_m)
    angles = np.asarray(angles) + rng.normal(0.0, p.attitude_sigma_deg * DEG, (len(centers), 3))
    angles[:, 2] = np.angle(np.exp(1j * angles[:, 2]))
    times = np.asarray(times)
    strip_of = np.asarray(strip_of)
    R = rotation_from_angles(angles[:, 0], angles[:, 1], angles[:, 2])
    n_img = len(centers)

    # tie points on a jittered grid; surveyed points (control candidates and check points)
    step = footprint / p.points_per_footprint
    gx = np.arange(extent[0] + 0.5 * step, extent[2], step)
    gy = np.arange(extent[1] + 0.5 * step, extent[3], step)
    X, Y = np.meshgrid(gx, gy)
    xy = np.column_stack([X.ravel(), Y.ravel()]) + rng.uniform(-0.3, 0.3, (X.size, 2)) * step
    names = [f"T{i:05d}" for i in range(len(xy))]
    # control candidates at the corners of the area covered by two strips, and one at the centre
    inset_x, inset_y = 0.15 * footprint, 0.15 * footprint
    cx0, cx1 = ox + inset_x, ox + length - inset_x
    cy0, cy1 = oy + inset_y, oy + width - inset_y
    gcp_xy = np.array([[cx0, cy1], [cx1, cy1], [cx0, cy0], [cx1, cy0], [ox + 0.5 * length, oy + 0.5 * width]])
    gcp_names = ["GCP_NW", "GCP_NE", "GCP_SW", "GCP_SE", "GCP_C"]
    n_side = int(np.ceil(np.sqrt(p.n_check)))
    cxs = np.linspace(ox, ox + length, n_side + 2)[1:-1]
    cys = np.linspace(oy, oy + width, n_side + 2)[1:-1]
    CX, CY = np.meshgrid(cxs, cys)
    chk_xy = np.column_stack([CX.ravel(), CY.ravel()])[: p.n_check]
    chk_xy = chk_xy + rng.uniform(-0.2, 0.2, chk_xy.shape) * np.array([length / n_side, max(width, 1) / n_side])
    chk_names = [f"CHK{i:03d}" for i in range(len(chk_xy))]
    all_xy = np.vstack([xy, gcp_xy, chk_xy])
    all_names = names + gcp_names + chk_names
    points = np.column_stack([all_xy, terrain.height(all_xy[:, 0], all_xy[:, 1])])

    # visibility and ideal measurements
    half = 0.5 * p.format_mm - p.frame_margin_mm
    ii, pp = np.meshgrid(np.arange(n_img), np.arange(len(points)), indexing="ij")
    ii, pp = ii.ravel(), pp.ravel()
    xy_ideal = project(points[pp], centers[ii], R[ii], camera)
    inside = np.all(np.abs(xy_ideal) < half, axis=1)
    ii, pp, xy_ideal = ii[inside], pp[inside], xy_ideal[inside]
    min_rays = np.where([n.startswith("T") for n in all_names], p.min_tie_rays, 2)
    ii, pp, xy_ideal, keep_pt = multi_ray(ii, pp, xy_ideal, len(points), min_rays)
    points = points[keep_pt]
    point_ids = [n for n, k in zip(all_names, keep_pt) if k]
    order = np.lexsort((ii, pp))
    ii, pp, xy_ideal = ii[order], pp[order], xy_ideal[order]
    sigma_mm = p.image_sigma_um * 1e-3
    xy_obs = xy_ideal + rng.normal(0.0, sigma_mm, xy_ideal.shape)

    # ground points
    surveyed = np.array([i for i, n in enumerate(point_ids) if n.startswith(("GCP_", "CHK"))], int)
    is_check = np.array([point_ids[i].startswith("CHK") for i in surveyed])
    sig_g = np.tile([p.gcp_sigma_xy_m, p.gcp_sigma_xy_m, p.gcp_sigma_z_m], (len(surveyed), 1))
    ground_xyz = points[surveyed] + rng.normal(0.0, 1.0, sig_g.shape) * sig_g

    # POS with systematic errors (seed eqs. 3-5, 7-8)
    lever = np.asarray(p.lever_arm_m, float)
    bore = np.asarray(p.boresight_deg, float) * DEG
    gshift = rng.normal(0.0, p.gnss_shift_sigma_m, (p.n_strips, 3)) + np.asarray(p.gnss_block_shift_m, float)
    gdrift = rng.normal(0.0, p.gnss_drift_sigma_m_s, (p.n_strips, 3))
    ishift = rng.normal(0.0, p.imu_shift_sigma_deg * DEG, (p.n_strips, 3))
    idrift = rng.normal(0.0, p.imu_drift_sigma_deg_s * DEG, (p.n_strips, 3))
    t0 = np.asarray(t0)
    dt = (times - t0[strip_of])[:, None]
    antenna_true = centers + np.einsum("nij,j->ni", R, lever)
    imu_true = imu_angles(R, bore)
    antenna_obs = antenna_true + gshift[strip_of] + dt * gdrift[strip_of] + rng.normal(0.0, p.gnss_sigma_m,
                                                                                       (n_img, 3))
    imu_obs = imu_true + ishift[strip_of] + dt * idrift[strip_of] + rng.normal(0.0, p.imu_sigma_deg * DEG,
                                                                                (n_img, 3))
    imu_obs[:, 2] = np.angle(np.exp(1j * imu_obs[:, 2]))

    image_ids = [f"s{strip_of[i] + 1:02d}_{i:04d}" for i in range(n_img)]
    pos = PosObservations(
        image_index=np.arange(n_img), time_s=times, strip=strip_of, antenna_xyz_m=antenna_obs,
        angles_rad=imu_obs, sigma_xyz_m=np.full((n_img, 3), p.gnss_sigma_m),
        sigma_angles_rad=np.full((n_img, 3), p.imu_sigma_deg * DEG))
    block = Block(
        camera=camera, image_ids=image_ids, point_ids=point_ids,
        observations=ImageObservations(image_index=ii, point_index=pp, xy_film_mm=xy_obs,
                                       sigma_mm=np.full(len(ii), sigma_mm)),
        ground=GroundPoints(point_index=surveyed, xyz_m=ground_xyz, sigma_xyz_m=sig_g, is_check=is_check),
        pos=pos)
    truth = Truth(centers_m=centers, angles_rad=angles, points_m=points, lever_arm_m=lever, boresight_rad=bore,
                  gnss_shift_m=gshift, gnss_drift_m_s=gdrift, imu_shift_rad=ishift, imu_drift_rad_s=idrift,
                  strip_t0_s=t0, ideal_xy_film_mm=xy_ideal, true_antenna_m=antenna_true,
                  true_imu_angles_rad=imu_true)
    return SimBlock(params=p, block=block, truth=truth, terrain=terrain, strips=strips, extent_m=extent)
