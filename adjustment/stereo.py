"""Direct georeferencing and stereo models (WuCAPS function 2, seed section 3 item 2 and section 4.3).

* Exterior orientation from POS: ``X_S = X_A - R u`` (seed eq. 3) with ``R = R_IMU R_B`` (eq. 4, R_IMU from
  the IMU angles phi', omega', kappa' through eq. 2, R_B from the boresight angles), with a known calibration
  of lever arm u and boresight, or none.
* Space intersection of rays (least squares, the point nearest to all rays), in the object frame (m).
* Stereo models: consecutive images of a strip. The normalised (epipolar) frame of a model has x along the
  base (left to right perspective centre), z the mean viewing axis (up) made orthogonal to it, y = z cross x;
  normalised image coordinates are ``-f (v_x, v_y) / v_z`` with ``v`` a ray in that frame (film mm).
  The y-parallax (vertical parallax) of a point is ``y_left - y_right`` in normalised coordinates (um): zero
  for error-free orientations and measurements (seed section 4.3: DG models show large vertical parallax).

Frames and units as in ``adjustment/camera.py``: film mm, object frame m, R camera -> object. No file I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .block import Block
from .camera import Camera, ideal_from_film
from .errors import AdjustmentError
from .rotation import AngleConvention, rotation_from_angles


class StereoError(AdjustmentError):
    """Orientations, strips or observations from which stereo models cannot be built or evaluated."""


# ---------------------------------------------------------------------------------------------------------
# exterior orientation from POS


def eo_from_pos(antenna_xyz_m, imu_angles_rad, lever_arm_m=None, boresight_rad=None,
                convention: AngleConvention | str = AngleConvention.PHI_OMEGA_KAPPA
                ) -> tuple[np.ndarray, np.ndarray]:
    """Perspective centres (n, 3) m and rotations (n, 3, 3) camera -> object from GNSS/IMU (seed eqs. 3-5).

    ``antenna_xyz_m`` (n, 3) antenna phase centres X_A in the object frame; ``imu_angles_rad`` (n, 3) the IMU
    attitude (phi', omega', kappa') in ``convention``; ``lever_arm_m`` (3,) the antenna offset u in the camera
    frame; ``boresight_rad`` (3,) (phi_I, omega_I, kappa_I). None for either means "no calibration" (zero).
    """
    xa = np.asarray(antenna_xyz_m, float)
    ang = np.asarray(imu_angles_rad, float)
    if xa.ndim != 2 or xa.shape[1] != 3 or ang.shape != xa.shape:
        raise StereoError(f"POS positions {xa.shape} and angles {ang.shape} must both be (n, 3); "
                          "give one row per exposure")
    u = np.zeros(3) if lever_arm_m is None else np.asarray(lever_arm_m, float).reshape(3)
    b = np.zeros(3) if boresight_rad is None else np.asarray(boresight_rad, float).reshape(3)
    conv = AngleConvention(convention)
    r_imu = rotation_from_angles(ang[:, 0], ang[:, 1], ang[:, 2], conv=conv)
    r_b = rotation_from_angles(b[0], b[1], b[2], conv=conv)
    R = r_imu @ r_b
    return xa - R @ u, R


def eo_from_block_pos(block: Block, lever_arm_m=None, boresight_rad=None) -> tuple[np.ndarray, np.ndarray]:
    """Direct-georeferencing EO of every image of a block (n_images, 3) and (n_images, 3, 3); NaN without POS."""
    if block.pos is None:
        raise StereoError("the block has no POS observations; direct georeferencing needs pos.csv "
                          "([inputs] pos) or give the orientations explicitly")
    pos = block.pos
    c, R = eo_from_pos(pos.antenna_xyz_m, pos.angles_rad, lever_arm_m, boresight_rad, pos.convention)
    n = len(block.image_ids)
    centers = np.full((n, 3), np.nan)
    rots = np.full((n, 3, 3), np.nan)
    centers[pos.image_index] = c
    rots[pos.image_index] = R
    return centers, rots


# ---------------------------------------------------------------------------------------------------------
# space intersection


def intersect_rays(origins_m, directions, point_index, n_points: int | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares intersection (n_points, 3) m of rays (k, 3) grouped by point_index, and rays per point.

    Minimises the sum of squared perpendicular distances to the rays; points with fewer than two rays, or
    with (nearly) parallel rays, are NaN.
    """
    o = np.asarray(origins_m, float)
    d = np.asarray(directions, float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    pi = np.asarray(point_index, int)
    n = int(pi.max()) + 1 if n_points is None and pi.size else int(n_points or 0)
    m = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (k, 3, 3) projectors orthogonal to each ray
    a = np.zeros((n, 3, 3))
    rhs = np.zeros((n, 3))
    np.add.at(a, pi, m)
    np.add.at(rhs, pi, np.einsum("kij,kj->ki", m, o))
    count = np.bincount(pi, minlength=n)
    out = np.full((n, 3), np.nan)
    ok = count >= 2
    if ok.any():
        det = np.linalg.det(a[ok])
        scale = np.einsum("kii->k", a[ok]) ** 3
        good = np.abs(det) > 1e-12 * scale
        idx = np.flatnonzero(ok)[good]
        out[idx] = np.linalg.solve(a[idx], rhs[idx][..., None])[..., 0]
    return out, count


def rays_from_film(xy_film_mm, R, camera: Camera) -> np.ndarray:
    """Object-frame ray directions (k, 3), not normalised, of film points (k, 2) and their rotations (k, 3, 3)."""
    ideal = ideal_from_film(np.asarray(xy_film_mm, float), camera)
    v = np.concatenate([ideal, np.full(ideal.shape[:-1] + (1,), -camera.focal_mm)], axis=-1)
    return np.einsum("kij,kj->ki", np.asarray(R, float), v)


def space_intersection(block: Block, centers_m, R, images=None) -> tuple[np.ndarray, np.ndarray]:
    """Object coordinates (n_points, 3) m of every block point from its rays in ``images`` (default all)."""
    o = block.observations
    centers_m, R = np.asarray(centers_m, float), np.asarray(R, float)
    sel = np.ones(len(o), bool) if images is None else np.isin(o.image_index, np.asarray(images, int))
    sel &= np.all(np.isfinite(centers_m[o.image_index]), axis=1)
    ii, pi = o.image_index[sel], o.point_index[sel]
    d = rays_from_film(o.xy_film_mm[sel], R[ii], block.camera)
    return intersect_rays(centers_m[ii], d, pi, n_points=len(block.point_ids))


# ---------------------------------------------------------------------------------------------------------
# stereo models and y-parallax


@dataclass(frozen=True)
class StereoModel:
    """A stereo pair and its normalised (epipolar) frame; orientations in the object frame."""

    name: str  # "<left>+<right>"
    left: int  # image index (Block.image_ids)
    right: int
    R_normal: np.ndarray  # (3, 3) normalised frame -> object frame (columns: base, y, up)
    center_left_m: np.ndarray  # (3,)
    center_right_m: np.ndarray  # (3,)
    R_left: np.ndarray  # (3, 3) camera -> object of the left image
    R_right: np.ndarray  # (3, 3)

    @property
    def base_m(self) -> float:
        """Length of the base (m)."""
        return float(np.linalg.norm(self.center_right_m - self.center_left_m))

    def to_dict(self, image_ids: list[str] | None = None) -> dict:
        """The model geometry as plain lists (m, rotation matrices camera -> object), for a JSON file."""
        name = (lambda i: image_ids[i]) if image_ids is not None else (lambda i: int(i))
        return {"name": self.name, "left": name(self.left), "right": name(self.right),
                "base_m": self.base_m, "R_normal_to_object": self.R_normal.tolist(),
                "center_left_m": self.center_left_m.tolist(), "center_right_m": self.center_right_m.tolist(),
                "R_left_camera_to_object": self.R_left.tolist(), "R_right_camera_to_object": self.R_right.tolist()}


def normal_rotation(center_left_m, center_right_m, R_left, R_right) -> np.ndarray:
    """Rotation (3, 3) normalised frame -> object frame of a pair: x along the base, z the mean viewing axis."""
    base = np.asarray(center_right_m, float) - np.asarray(center_left_m, float)
    nb = np.linalg.norm(base)
    if not nb > 0:
        raise StereoError("the two perspective centres coincide; a stereo model needs a base")
    ex = base / nb
    z = np.asarray(R_left, float)[:, 2] + np.asarray(R_right, float)[:, 2]
    z = z - (z @ ex) * ex
    nz = np.linalg.norm(z)
    if not nz > 1e-9:
        raise StereoError("the viewing axes are parallel to the base; the pair is not a stereo model")
    ez = z / nz
    ey = np.cross(ez, ex)
    return np.column_stack([ex, ey, ez])


def make_model(left: int, right: int, centers_m, R, image_ids: list[str] | None = None) -> StereoModel:
    """The stereo model of images ``left`` and ``right`` under the given orientations."""
    c, R = np.asarray(centers_m, float), np.asarray(R, float)
    for i in (left, right):
        if not (np.all(np.isfinite(c[i])) and np.all(np.isfinite(R[i]))):
            who = image_ids[i] if image_ids else str(i)
            raise StereoError(f"image {who} has no orientation; give its POS row or adjusted EO")
    name = f"{image_ids[left]}+{image_ids[right]}" if image_ids else f"{left}+{right}"
    return StereoModel(name=name, left=int(left), right=int(right),
                       R_normal=normal_rotation(c[left], c[right], R[left], R[right]),
                       center_left_m=c[left].copy(), center_right_m=c[right].copy(),
                       R_left=R[left].copy(), R_right=R[right].copy())


def strips_from_pos(block: Block) -> list[list[int]]:
    """Image indices per strip in flight (time) order, from the block's POS strip numbers."""
    if block.pos is None:
        raise StereoError("the block has no POS; give the strips (lists of image indices in flight order)")
    pos = block.pos
    out = []
    for s in np.unique(pos.strip):
        k = np.flatnonzero(pos.strip == s)
        out.append([int(i) for i in pos.image_index[k[np.argsort(pos.time_s[k], kind="stable")]]])
    return out


def model_pairs(strips: list[list[int]]) -> list[tuple[int, int]]:
    """Consecutive image pairs (left, right) of each strip: the stereo models of a block."""
    return [(s[k], s[k + 1]) for s in strips for k in range(len(s) - 1)]


def normalized_from_film(xy_film_mm, R_image, R_normal, camera: Camera) -> np.ndarray:
    """Normalised image coordinates (k, 2) mm at the camera's focal length, of film points of one image."""
    d = rays_from_film(xy_film_mm, np.broadcast_to(R_image, (len(xy_film_mm), 3, 3)), camera)
    v = d @ np.asarray(R_normal, float)  # R_normal^T d, row-wise
    return -camera.focal_mm * v[:, :2] / v[:, 2:3]


def common_points(block: Block, left: int, right: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point indices seen in both images and the rows of their observations in the left and right image."""
    o = block.observations
    rows_l = np.flatnonzero(o.image_index == left)
    rows_r = np.flatnonzero(o.image_index == right)
    pts, il, ir = np.intersect1d(o.point_index[rows_l], o.point_index[rows_r], return_indices=True)
    return pts, rows_l[il], rows_r[ir]


@dataclass
class ModelEvaluation:
    """y-parallax at the tie points and intersected ground points of one stereo model."""

    model: StereoModel
    tie_points: np.ndarray  # (k,) point indices
    y_parallax_um: np.ndarray  # (k,) y_left - y_right in normalised coordinates, um
    x_parallax_mm: np.ndarray  # (k,) x_left - x_right, mm
    ground_points: np.ndarray  # (g,) point indices of the GCPs and check points seen by both images
    ground_is_check: np.ndarray  # (g,) bool
    ground_error_m: np.ndarray  # (g, 3) intersected minus surveyed, object frame, m

    @property
    def y_parallax_rms_um(self) -> float:
        """RMS y-parallax over the model's tie points (um); NaN without tie points."""
        return float(np.sqrt(np.mean(self.y_parallax_um**2))) if self.y_parallax_um.size else float("nan")


def evaluate_model(block: Block, model: StereoModel) -> ModelEvaluation:
    """y-parallax of the tie points and space intersection of the GCPs and check points of one model."""
    pts, rl, rr = common_points(block, model.left, model.right)
    o, cam = block.observations, block.camera
    g = block.ground
    is_ground = np.isin(pts, g.point_index)
    tie = ~is_ground if (~is_ground).any() else np.ones_like(is_ground)
    nl = normalized_from_film(o.xy_film_mm[rl], model.R_left, model.R_normal, cam)
    nr = normalized_from_film(o.xy_film_mm[rr], model.R_right, model.R_normal, cam)
    py_um = (nl[:, 1] - nr[:, 1]) * 1e3
    px_mm = nl[:, 0] - nr[:, 0]
    gp = pts[is_ground]
    if gp.size:
        dl = rays_from_film(o.xy_film_mm[rl[is_ground]], np.broadcast_to(model.R_left, (gp.size, 3, 3)), cam)
        dr = rays_from_film(o.xy_film_mm[rr[is_ground]], np.broadcast_to(model.R_right, (gp.size, 3, 3)), cam)
        k = np.arange(gp.size)
        xyz, _ = intersect_rays(np.vstack([np.broadcast_to(model.center_left_m, dl.shape),
                                           np.broadcast_to(model.center_right_m, dr.shape)]),
                                np.vstack([dl, dr]), np.concatenate([k, k]), n_points=gp.size)
        row = {int(p): j for j, p in enumerate(g.point_index)}
        gi = np.array([row[int(p)] for p in gp], int)
        err = xyz - g.xyz_m[gi]
        chk = g.is_check[gi].astype(bool)
    else:
        err, chk = np.zeros((0, 3)), np.zeros(0, bool)
    return ModelEvaluation(model=model, tie_points=pts[tie], y_parallax_um=py_um[tie], x_parallax_mm=px_mm[tie],
                           ground_points=gp, ground_is_check=chk, ground_error_m=err)


def evaluate_models(block: Block, centers_m, R, strips: list[list[int]] | None = None) -> list[ModelEvaluation]:
    """Every stereo model (consecutive images of each strip) of a block under the given orientations."""
    strips = strips_from_pos(block) if strips is None else strips
    pairs = model_pairs(strips)
    if not pairs:
        raise StereoError("no stereo models: every strip has fewer than two images")
    return [evaluate_model(block, make_model(a, b, centers_m, R, block.image_ids)) for a, b in pairs]


def _stats(err: np.ndarray) -> dict:
    """RMSE and maximum absolute error per axis (m) of (k, 3) errors."""
    if err.size == 0:
        return {"n": 0, "rmse_m": [float("nan")] * 3, "max_abs_m": [float("nan")] * 3,
                "rmse_xy_m": float("nan")}
    return {"n": int(err.shape[0]), "rmse_m": np.sqrt(np.mean(err**2, axis=0)).tolist(),
            "max_abs_m": np.abs(err).max(axis=0).tolist(),
            "rmse_xy_m": float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1))))}


def summarize_models(evals: list[ModelEvaluation]) -> dict:
    """Check-point RMSE / maxima (X, Y, Z, m), control-point errors and y-parallax RMS per model (um)."""
    chk = [e.ground_error_m[e.ground_is_check] for e in evals]
    ctl = [e.ground_error_m[~e.ground_is_check] for e in evals]
    py = np.concatenate([e.y_parallax_um for e in evals]) if evals else np.zeros(0)
    return {
        "n_models": len(evals),
        "check_points": _stats(np.vstack(chk) if chk else np.zeros((0, 3))),
        "control_points": _stats(np.vstack(ctl) if ctl else np.zeros((0, 3))),
        "y_parallax_rms_um": float(np.sqrt(np.mean(py**2))) if py.size else float("nan"),
        "y_parallax_max_abs_um": float(np.abs(py).max()) if py.size else float("nan"),
        "n_y_parallax": int(py.size),
        "y_parallax_rms_um_per_model": {e.model.name: e.y_parallax_rms_um for e in evals},
    }


def dg_comparison(block: Block, orientations: dict[str, tuple[np.ndarray, np.ndarray]],
                  strips: list[list[int]] | None = None) -> dict:
    """The DG-against-adjusted table: per orientation set (name -> (centers, R)), ``summarize_models``.

    Typical names: ``dg_uncalibrated`` (POS alone), ``dg_calibrated`` (known lever arm and boresight),
    ``adjusted``. The result is plain JSON (floats, lists, dicts) for a stage summary.
    """
    if not orientations:
        raise StereoError("no orientations to compare; give e.g. {'dg_uncalibrated': eo_from_block_pos(block)}")
    strips = strips_from_pos(block) if strips is None else strips
    table = {name: summarize_models(evaluate_models(block, c, R, strips)) for name, (c, R) in orientations.items()}
    models = [f"{block.image_ids[a]}+{block.image_ids[b]}" for a, b in model_pairs(strips)]
    return {"models": models, "orientations": table}


def intersection_sigma_m(xyz_m, centers_m, R, camera: Camera, sigma_mm: float, step_m: float = 0.01
                         ) -> np.ndarray:
    """Standard deviations (n, 3) m of points (n, 3) intersected from the images (k of them, centres (k, 3),
    rotations (k, 3, 3)) with film coordinates of sigma_mm each: sqrt(diag((A^T A)^-1)) sigma (seed eq. 9)."""
    from .camera import project

    p = np.asarray(xyz_m, float)
    c, Rm = np.asarray(centers_m, float), np.asarray(R, float)
    n = np.zeros((p.shape[0], 3, 3))
    for k in range(c.shape[0]):
        jac = np.empty((p.shape[0], 2, 3))
        for a in range(3):
            dp = np.zeros(3)
            dp[a] = step_m
            jac[:, :, a] = (project(p + dp, c[k], Rm[k], camera) - project(p - dp, c[k], Rm[k], camera)) / (2 * step_m)
        n += np.einsum("nia,nib->nab", jac, jac)
    cov = np.linalg.inv(n) * sigma_mm**2
    return np.sqrt(np.einsum("nii->ni", cov))
