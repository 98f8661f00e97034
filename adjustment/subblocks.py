"""Sub-blocks of a block, adjusted independently, and their rigorous merging (Helmert blocking).

`partition_images` splits the images of a block into sub-blocks (contiguous strips, polygons in the object
frame or explicit image lists); `adjust_subblocks` adjusts every sub-block on its own with the quality control
(`adjustment.quality.adjust_with_quality` on `adjustment.subset.subset_block`), optionally on an executor;
`merge_subblocks` computes the whole block's least-squares solution from the sub-blocks' normal equations.

The merge (Helmert blocking). The whole block's problem is set up once (`bundle._setup`: the same
collinearity, POS and AP model, weights, control and point selection as `bundle.adjust`), and its observations
are partitioned by sub-block: the image observations and POS rows by the sub-block of their image, the survey
(and point link) of an object point by the sub-block that sees it with the most rays, the priors, the
estimability constraints and the geodetic observations (which involve only global parameters) by sub-block 0.
Every sub-block linearises its observations with `bundle._linearize` and eliminates its interior unknowns (the
orientations of its images and the points seen only from them) from its normal equations, keeping the interface:
the seam points (points with weighted observations in several sub-blocks) and the free global parameters
(boresight, lever arm, POS shifts and drifts, APs). The interface systems are summed and solved, and the
solution is back-substituted into every sub-block. Gauss-Newton iterates from the sub-blocks' own solutions
(Levenberg-Marquardt damping as fallback, the bundle's convergence test). The estimability analysis of the
globals (minimal constraints, weak-direction priors; `adjustment.estimability`) runs on the global Schur
complement of the summed interface, which equals the whole block's, at the start and again at the solution, as
in `bundle.adjust`. The observations the sub-blocks' quality control rejected stay rejected (weight 0).

The orientations' covariances come from the merge too: Q_ee = S_ee^-1 + H Q_bb H^T per sub-block, with S_ee the
sub-block's orientation system after its interior points are eliminated, H = S_ee^-1 S_eb its coupling to the
interface and Q_bb the inverse of the summed interface system; the seam points and the globals get their sigmas
from Q_bb. The interior points' sigmas are not computed (NaN).

Pure maths: arrays and dataclasses in and out, no file I/O. The merge uses the bundle's private set-up,
linearisation and result assembly (`bundle._setup`, `_linearize`, `_results`) so that no second model exists.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg

from . import bundle
from .block import Block
from .bundle import AdjustmentOptions, AdjustmentResult, Reweighting
from .diagnosis import describe
from .errors import AdjustmentError, AdjustmentInputError, ConvergenceError, RankDefectError
from .estimability import REMEDY, Constraints, Context, Estimability, analyse, remove_datum
from .options import ControlPlan, OnRankDefect
from .posmodel import pos_groups
from .solver import Factor, Normals, aggregator, back_substitute, reduce, segment_sum
from .subset import SubBlock, subset_block
from .threads import blas_threads

__all__ = ["MergedBlock", "SeamDifferences", "SubBlockResult", "adjust_subblocks", "check_partition",
           "merge_subblocks", "partition_images", "rejection_reweighting"]

PARTITIONS = ("strips", "polygon", "images")
QC_GROUP_ROWS = ("image", "gnss", "imu", "gcp", "geodetic")  # groups whose rejections carry over to the merge


# ----------------------------------------------------------------------------------------------- partition
def check_partition(block: Block, parts) -> list[np.ndarray]:
    """The parts as sorted image-index arrays, checked: every image of the block in exactly one part."""
    n_img = len(block.image_ids)
    try:
        out = [np.unique(np.asarray(p, dtype=int).ravel()) for p in parts]
    except (TypeError, ValueError):
        raise AdjustmentInputError("sub-block parts must be sequences of image indices") from None
    if not out:
        raise AdjustmentInputError("no sub-block parts given")
    for k, p in enumerate(out):
        if p.size == 0:
            raise AdjustmentInputError(f"sub-block {k} has no image")
        if p.min() < 0 or p.max() >= n_img:
            raise AdjustmentInputError(f"sub-block {k} has image indices outside 0..{n_img - 1}")
    count = np.bincount(np.concatenate(out), minlength=n_img)
    if np.any(count > 1):
        i = int(np.flatnonzero(count > 1)[0])
        raise AdjustmentInputError(f"image {block.image_ids[i]!r} ({int(np.sum(count > 1))} image(s)) is in "
                                   f"several sub-blocks; every image must be in exactly one")
    if np.any(count == 0):
        i = int(np.flatnonzero(count == 0)[0])
        raise AdjustmentInputError(f"image {block.image_ids[i]!r} ({int(np.sum(count == 0))} image(s)) is in no "
                                   f"sub-block; every image must be in exactly one")
    return out


def partition_images(block: Block, by: str = "strips", n: int = 3, *, strips=None, polygon_m=None,
                     images=None) -> list[np.ndarray]:
    """Image-index arrays of the sub-blocks, every image in exactly one.

    ``by="strips"``: ``n`` parts of contiguous strips (ordered across the flight direction, balanced by their
    image counts); the strips are ``strips`` (lists of image indices) or the POS strip column.
    ``by="polygon"``: one part per polygon (``polygon_m``: one (k, 2) array of X, Y vertices in the object frame,
    or a list of them) with the images whose approximate projection centre lies inside (the first polygon that
    holds it), and a last part with the remaining images.
    ``by="images"``: ``images``, a list of image-index or image-id lists covering every image once.
    Images without a strip or a position join the part they share most tie points with.
    """
    if by not in PARTITIONS:
        raise AdjustmentInputError(f"partition_images(by={by!r}): choose one of {list(PARTITIONS)}")
    n_img = len(block.image_ids)
    if by == "images":
        if images is None:
            raise AdjustmentInputError("partition_images(by='images') needs images=[[...], ...]")
        where = {iid: i for i, iid in enumerate(block.image_ids)}
        parts = []
        for k, lst in enumerate(images):
            idx = []
            for v in lst:
                if isinstance(v, str):
                    if v not in where:
                        raise AdjustmentInputError(f"image list {k} names an unknown image {v!r}")
                    idx.append(where[v])
                else:
                    idx.append(int(v))
            parts.append(np.asarray(idx, int))
        return check_partition(block, parts)
    part_of = np.full(n_img, -1)
    if by == "strips":
        lists = _strips(block, strips)
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= len(lists):
            raise AdjustmentInputError(f"partition_images(by='strips', n={n!r}): n must be an integer in "
                                       f"1..{len(lists)} (the number of strips)")
        sizes = np.array([s.size for s in lists], float)
        cum = np.cumsum(sizes)
        cuts, prev = [], 0
        for k in range(1, n):
            cand = np.arange(prev + 1, len(lists) - (n - k) + 1)  # strips in the first k parts
            c = int(cand[np.argmin(np.abs(cum[cand - 1] - cum[-1] * k / n))])
            cuts.append(c)
            prev = c
        for k, (a, b) in enumerate(zip([0] + cuts, cuts + [len(lists)])):
            for s in lists[a:b]:
                free = s[part_of[s] < 0]
                part_of[free] = k
        n_parts = n
    else:
        polys = _polygons(polygon_m)
        xy = _image_positions(block)[:, :2]
        located = np.all(np.isfinite(xy), axis=1)
        for k, poly in enumerate(polys):
            inside = located & (part_of < 0) & _inside_polygon(np.where(located[:, None], xy, 0.0), poly)
            if not inside.any():
                raise AdjustmentInputError(f"polygon {k} holds no projection centre (of the images not in an "
                                           f"earlier polygon); check its coordinates (object frame, m)")
            part_of[inside] = k
        rest = located & (part_of < 0)
        n_parts = len(polys) + int(rest.any())
        part_of[rest] = len(polys)
    _attach_by_ties(block, part_of, n_parts)
    return check_partition(block, [np.flatnonzero(part_of == k) for k in range(n_parts)])


def _strips(block: Block, strips) -> list[np.ndarray]:
    """The strips as image-index arrays, ordered across the flight direction when the images have positions."""
    n_img = len(block.image_ids)
    if strips is not None:
        lists = [np.unique(np.asarray(s, int).ravel()) for s in strips]
        if any(s.size == 0 or s.min() < 0 or s.max() >= n_img for s in lists):
            raise AdjustmentInputError(f"strips must be non-empty lists of image indices in 0..{n_img - 1}")
    else:
        if block.pos is None:
            raise AdjustmentInputError("partition_images(by='strips') needs the POS strip column or "
                                       "strips=[[image indices], ...]")
        img, st = np.asarray(block.pos.image_index, int), np.asarray(block.pos.strip)
        lists = [np.unique(img[st == s]) for s in np.unique(st)]
    if not lists:
        raise AdjustmentInputError("the block has no strips")
    xy = _image_positions(block)[:, :2]
    means, angles = [], []
    for s in lists:
        q = xy[s][np.all(np.isfinite(xy[s]), axis=1)]
        if not len(q):
            return lists  # no positions: the strips' own order
        means.append(q.mean(axis=0))
        if len(q) >= 2:
            _, _, vt = np.linalg.svd(q - q.mean(axis=0), full_matrices=False)
            angles.append(np.arctan2(vt[0, 1], vt[0, 0]))
    axis = 0.5 * np.angle(np.mean(np.exp(2j * np.asarray(angles)))) if angles else 0.0
    across = np.array([-np.sin(axis) * m[0] + np.cos(axis) * m[1] for m in means])
    return [lists[i] for i in np.argsort(across, kind="stable")]


def _image_positions(block: Block) -> np.ndarray:
    """Approximate projection centres (n_images, 3): Block.approx_centers_m, else the GNSS antenna, else NaN."""
    n_img = len(block.image_ids)
    if block.approx_centers_m is not None:
        return np.asarray(block.approx_centers_m, float).reshape(n_img, 3)
    out = np.full((n_img, 3), np.nan)
    if block.pos is not None:
        out[np.asarray(block.pos.image_index, int)] = np.asarray(block.pos.antenna_xyz_m, float)
    return out


def _polygons(polygon_m) -> list[np.ndarray]:
    """The polygons as (k, 2) arrays (one polygon or a list of them), checked."""
    if polygon_m is None:
        raise AdjustmentInputError("partition_images(by='polygon') needs polygon_m=[[x, y], ...] (object frame, m)")
    try:
        one = np.asarray(polygon_m, float)
        polys = [one] if one.ndim == 2 else [np.asarray(p, float) for p in polygon_m]
    except (TypeError, ValueError):
        polys = [np.asarray(p, float) for p in polygon_m]
    for k, p in enumerate(polys):
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3 or not np.all(np.isfinite(p)):
            raise AdjustmentInputError(f"polygon {k} needs 3 or more finite (x, y) vertices, got shape {p.shape}")
    return polys


def _inside_polygon(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Whether every point (n, 2) lies inside the polygon (k, 2) (even-odd rule)."""
    x, y = xy[:, 0], xy[:, 1]
    inside = np.zeros(len(xy), bool)
    for i in range(len(poly)):
        (xi, yi), (xj, yj) = poly[i], poly[i - 1]
        if yi == yj:
            continue
        crosses = (yi > y) != (yj > y)
        inside ^= crosses & (x < (xj - xi) * (y - yi) / (yj - yi) + xi)
    return inside


def _attach_by_ties(block: Block, part_of: np.ndarray, n_parts: int) -> None:
    """Give every image without a part (part_of -1) the part it shares most tie points with, in place."""
    o = block.observations
    oi, op = np.asarray(o.image_index, int), np.asarray(o.point_index, int)
    n_pts = len(block.point_ids)
    while np.any(part_of < 0):
        seen = np.zeros((n_parts, n_pts), bool)
        known = part_of[oi] >= 0
        seen[part_of[oi[known]], op[known]] = True
        todo = np.flatnonzero(part_of < 0)
        share = np.zeros((todo.size, n_parts))
        where = -np.ones(len(part_of), int)
        where[todo] = np.arange(todo.size)
        rows = np.flatnonzero(where[oi] >= 0)
        np.add.at(share, where[oi[rows]], seen[:, op[rows]].T)
        best = np.argmax(share, axis=1)
        ok = share[np.arange(todo.size), best] > 0
        if not ok.any():
            raise AdjustmentInputError(f"image {block.image_ids[todo[0]]!r} ({todo.size} image(s)) has no strip or "
                                       f"position and shares no tie point with a sub-block; give the parts as "
                                       f"image lists")
        part_of[todo[ok]] = best[ok]


# ----------------------------------------------------------------------------------------------- sub-blocks
@dataclass
class SubBlockResult:
    """One sub-block adjusted on its own: its result, the maps back to the block and its rejections."""

    part: int
    image_index: np.ndarray  # (n_images,) block index of every image of the sub-block
    point_index: np.ndarray  # (n_points,) block index of every point of the sub-block
    observation_rows: np.ndarray  # block.observations row of every image observation of the sub-block
    pos_rows: np.ndarray  # block.pos row of every POS row
    ground_rows: np.ndarray  # block.ground row of every surveyed point
    geodetic_rows: np.ndarray  # block.geodetic row of every geodetic observation
    result: AdjustmentResult | None  # None when the adjustment failed (error says why)
    sigma0: float
    converged: bool
    rejected: dict = field(default_factory=dict)  # group -> block rows its quality control rejected
    error: str = ""
    time_s: float = 0.0

    @property
    def n_rejected(self) -> int:
        """Observations rejected by this sub-block's quality control."""
        return int(sum(len(v) for v in self.rejected.values()))


@dataclass
class _PartTask:
    """What one worker needs (picklable): the sub-block, its maps and the options."""

    part: int
    sub: SubBlock
    geodetic_rows: np.ndarray
    options: AdjustmentOptions


def _adjust_part(task: _PartTask) -> SubBlockResult:
    """Adjust one sub-block with the quality control; rejections mapped to block rows (worker function)."""
    from .quality import adjust_with_quality

    t0 = time.perf_counter()
    sub = task.sub
    maps = {"image": sub.observation_rows, "gnss": sub.pos_rows, "imu": sub.pos_rows, "gcp": sub.ground_rows,
            "geodetic": task.geodetic_rows}
    base = dict(part=task.part, image_index=sub.image_index, point_index=sub.point_index,
                observation_rows=sub.observation_rows, pos_rows=sub.pos_rows, ground_rows=sub.ground_rows,
                geodetic_rows=task.geodetic_rows)
    try:
        res = adjust_with_quality(sub.block, task.options)
    except (AdjustmentError, np.linalg.LinAlgError) as e:
        return SubBlockResult(**base, result=None, sigma0=float("nan"), converged=False,
                              rejected={g: np.zeros(0, int) for g in maps}, error=f"{type(e).__name__}: {e}",
                              time_s=time.perf_counter() - t0)
    rejected = {}
    for g, rows in maps.items():
        q = res.quality.groups.get(g) if res.quality is not None else None
        rejected[g] = np.asarray(rows, int)[np.flatnonzero(q.status == "rejected")] if q is not None and len(q) \
            else np.zeros(0, int)
    return SubBlockResult(**base, result=res, sigma0=float(res.sigma0), converged=bool(res.converged),
                          rejected=rejected, time_s=time.perf_counter() - t0)


def _geodetic_rows(block: Block, sub: SubBlock) -> np.ndarray:
    """block.geodetic rows that subset_block kept (both points in the sub-block), in its order."""
    geo = block.geodetic
    if geo is None or not len(geo):
        return np.zeros(0, int)
    new_pt = -np.ones(len(block.point_ids), int)
    new_pt[sub.point_index] = np.arange(sub.point_index.size)
    a, b = new_pt[np.asarray(geo.point_a, int)], new_pt[np.asarray(geo.point_b, int)]
    return np.flatnonzero((a >= 0) & (b >= 0))


def _block_control(block: Block, options: AdjustmentOptions) -> tuple[Block, AdjustmentOptions]:
    """The block with the whole block's control selection written into its ground table (the coordinates that do
    not control removed, the unused points marked as check) and control_plan "all": every sub-block then uses
    the control of the whole block, not a plan applied to its own extent."""
    plan = ControlPlan(options.control_plan)
    g = block.ground
    if plan in (ControlPlan.ALL, ControlPlan.NONE) or not len(g.point_index):
        return block, options
    comp = bundle._setup(block, options, Reweighting()).f_gcp > 0
    ctrl = comp.any(axis=1)
    xyz = np.where(comp | ~ctrl[:, None], np.asarray(g.xyz_m, float), np.nan)
    ground = replace(g, xyz_m=xyz, is_check=~ctrl)
    return replace(block, ground=ground), replace(options, control_plan=ControlPlan.ALL)


def adjust_subblocks(block: Block, parts, options: AdjustmentOptions | None = None, map_fn=map, *,
                     whole_block_control: bool = True) -> list[SubBlockResult]:
    """Every sub-block (subset_block of its images) adjusted on its own with the quality control of the options:
    its result, sigma0, converged flag and the rejected observations as block rows.

    ``map_fn(fn, tasks)`` runs the sub-blocks (the builtin map, or an executor's map such as
    concurrent.futures.ProcessPoolExecutor().map; the tasks and results are picklable). With
    ``whole_block_control`` the sub-blocks use the control points the whole block's control plan selects.
    """
    options = options or AdjustmentOptions()
    parts = check_partition(block, parts)
    src, opts = _block_control(block, options) if whole_block_control else (block, options)
    tasks = []
    for k, p in enumerate(parts):
        sub = subset_block(src, p)
        tasks.append(_PartTask(k, sub, _geodetic_rows(src, sub), opts))
    out = list(map_fn(_adjust_part, tasks))
    if len(out) != len(parts) or not all(isinstance(r, SubBlockResult) for r in out):
        raise AdjustmentInputError("map_fn must return one SubBlockResult per task, in order (like map)")
    return out


def rejection_reweighting(block: Block, sub_results: list[SubBlockResult]) -> Reweighting:
    """Reweighting factors (0: rejected) of the block's rows that any sub-block's quality control rejected."""
    m = len(block.pos.image_index) if block.pos is not None else 0
    k = len(block.ground.point_index)
    n_geo = len(block.geodetic) if block.geodetic is not None else 0
    f = {"image": np.ones(len(block.observations)), "gnss": np.ones((m, 3)), "imu": np.ones((m, 3)),
         "gcp": np.ones((k, 3)), "geodetic": np.ones(n_geo)}
    for r in sub_results:
        for g in QC_GROUP_ROWS:
            rows = np.asarray(r.rejected.get(g, np.zeros(0, int)), int)
            if rows.size:
                f[g][rows] = 0.0
    return Reweighting(image=f["image"], gnss=f["gnss"], imu=f["imu"], gcp=f["gcp"],
                       geodetic=f["geodetic"] if n_geo else None)


# ----------------------------------------------------------------------------------------------- merge
@dataclass
class SeamDifferences:
    """Sub-block solution minus merged solution of the seam points, one row per (seam point, sub-block).

    A sub-block whose own datum was not determined (no control in it: its common GNSS shift fixed by a minimal
    constraint) sits wherever its constraints put it; d_datum_m takes that effect out (the not-estimable modes
    that move the block, fitted to the seam differences: adjustment.estimability.remove_datum). z = d_datum /
    sqrt(sigma_part^2 - sigma_merged^2): the difference in units of its own sigma (the merged solution holds the
    sub-block's information; NaN where the sigmas do not allow it)."""

    point_index: np.ndarray  # (n,) block point index
    point_ids: list[str]
    part: np.ndarray  # (n,)
    d_m: np.ndarray  # (n, 3) sub-block - merged
    d_datum_m: np.ndarray  # (n, 3) the same with the sub-block's undetermined datum removed (= d_m where none)
    datum_removed: np.ndarray  # (n,) whether a datum was removed
    sigma_part_m: np.ndarray  # (n, 3) the sub-block's sigma
    sigma_merged_m: np.ndarray  # (n, 3)
    z: np.ndarray  # (n, 3)
    part_datum: list = field(default_factory=list)  # per sub-block: the fitted datum modes (None when none)


@dataclass
class MergedBlock:
    """The merged (Helmert-blocked) adjustment of the whole block and how the sub-blocks agree with it."""

    result: AdjustmentResult  # the whole block (block numbering); sigmas of orientations, globals, seam points
    parts: list[np.ndarray]
    part_sigma0: np.ndarray  # (n_parts,) the sub-blocks' own sigma0 (NaN when one failed)
    part_converged: np.ndarray  # (n_parts,)
    part_n_rejected: np.ndarray  # (n_parts,)
    seam_point_index: np.ndarray  # (n_seam,) block index of every seam point
    seam_parts: np.ndarray  # (n_seam, n_parts) the sub-blocks with weighted observations of each seam point
    seam_v_rms_um: np.ndarray  # (n_seam,) RMS of the merged image residuals of every seam point's rays, film um
    seams: SeamDifferences
    global_differences: list[dict]  # per (global, sub-block): value_part, value_merged, d, sigmas, z
    reweighting: Reweighting  # the rejections carried over (for a whole-block adjustment of the same data)
    n_interface: int  # unknowns of the summed interface system (globals + 3 per seam point)
    iterations: int
    converged: bool
    log: list[dict] = field(default_factory=list)
    timing_s: dict = field(default_factory=dict)

    @property
    def sigma0(self) -> float:
        """A-posteriori sigma of unit weight of the merged block."""
        return float(self.result.sigma0)

    @property
    def n_rejected(self) -> int:
        """Observations (image points, GNSS or IMU exposures, GCPs, geodetic) left out as rejected."""
        rw = self.reweighting
        n = int(np.sum(np.asarray(rw.image) == 0))
        for f in (rw.gnss, rw.imu, rw.gcp):
            if f is not None and np.size(f):
                n += int(np.sum(np.any(np.asarray(f) == 0, axis=1)))
        return n + (int(np.sum(np.asarray(rw.geodetic) == 0)) if rw.geodetic is not None else 0)

    def summary(self) -> dict:
        """JSON-serialisable figures of the merge: sigma0s, sizes, seam and global agreement, timing."""
        s = self.seams
        z = np.abs(s.z[np.isfinite(s.z)])
        gz = np.array([abs(d["z"]) for d in self.global_differences if np.isfinite(d["z"]) and not d["datum"]])
        return {
            "sigma0": float(self.result.sigma0), "iterations": int(self.iterations), "converged": bool(self.converged),
            "n_parts": len(self.parts), "part_images": [int(p.size) for p in self.parts],
            "part_sigma0": [float(v) for v in self.part_sigma0],
            "part_converged": [bool(v) for v in self.part_converged],
            "part_n_rejected": [int(v) for v in self.part_n_rejected],
            "n_rejected": self.n_rejected,
            "n_seam_points": int(self.seam_point_index.size), "n_interface": int(self.n_interface),
            "seam_max_abs_d_m": float(np.nanmax(np.abs(s.d_m))) if s.d_m.size else None,
            "seam_rms_d_m": float(np.sqrt(np.nanmean(s.d_m**2))) if s.d_m.size else None,
            "seam_max_abs_d_datum_m": float(np.nanmax(np.abs(s.d_datum_m))) if s.d_m.size else None,
            "seam_rms_d_datum_m": float(np.sqrt(np.nanmean(s.d_datum_m**2))) if s.d_m.size else None,
            "parts_datum_removed": [int(k) for k in np.unique(s.part[s.datum_removed])],
            "seam_max_abs_z": float(z.max()) if z.size else None,
            "seam_rms_z": float(np.sqrt(np.mean(z**2))) if z.size else None,
            "seam_v_rms_um": float(np.sqrt(np.nanmean(self.seam_v_rms_um**2))) if self.seam_v_rms_um.size else None,
            "globals_max_abs_z": float(gz.max()) if gz.size else None,
            "timing_s": {k: float(v) for k, v in self.timing_s.items()},
        }


def merge_subblocks(block: Block, parts, sub_results: list[SubBlockResult], options: AdjustmentOptions | None = None
                    ) -> MergedBlock:
    """The whole block's least-squares solution from the sub-blocks' normal equations (Helmert blocking), with
    the sub-blocks' rejections, iterated from their solutions; and the sub-blocks' agreement with it."""
    options = options or AdjustmentOptions()
    parts = check_partition(block, parts)
    if len(sub_results) != len(parts):
        raise AdjustmentInputError(f"{len(sub_results)} sub-block results for {len(parts)} parts")
    for k, (p, r) in enumerate(zip(parts, sub_results)):
        if not isinstance(r, SubBlockResult) or not np.array_equal(np.asarray(r.image_index, int), p):
            raise AdjustmentInputError(f"sub-block result {k} does not belong to part {k} (other images); pass "
                                       f"the parts and the results of adjust_subblocks in the same order")
    with blas_threads(options.blas_threads):
        return _Merge(block, parts, sub_results, options).run()


@dataclass
class _Lin:
    """One sub-block's linearisation: its normals, residuals, and the normals split into interior and interface."""

    ne: Normals
    res: dict
    split: Normals  # the interior points stay points, the seam points join the globals (the interface)


DENSE_EO_MAX = 3000  # a sub-block's orientation system up to this size is factored dense (500 images)


class _EoFactor:
    """Factor of a sub-block's orientation system S_ee: dense Cholesky up to DENSE_EO_MAX unknowns (many
    right-hand sides: the interface columns), else the solver's sparse Factor; Jacobi-scaled, pivots in (0, 1]."""

    def __init__(self, A, what: str):
        n = A.shape[0]
        if n > DENSE_EO_MAX:
            self.sparse = Factor(A, what)
            self.min_pivot = self.sparse.min_pivot
            return
        self.sparse = None
        d = A.diagonal()
        if np.any(d <= 0):
            raise RankDefectError(f"unknown {int(np.flatnonzero(d <= 0)[0])} of the {what} has no observation")
        self.scale = 1.0 / np.sqrt(d)
        M = A.toarray() * self.scale[:, None] * self.scale[None, :]
        try:
            self.chol = scipy.linalg.cho_factor(M, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            raise RankDefectError(f"the {what} is singular: some orientations are not determined") from None
        self.min_pivot = float(np.min(np.diag(self.chol[0]))) ** 2 if n else 1.0

    def left(self, b: np.ndarray) -> np.ndarray:
        """L^-1 D b with A = D^-1 L L^T D^-1 (dense); A^-1 b (sparse): A^-1 = right(left(.)) either way."""
        if self.sparse is not None:
            return self.sparse.solve(b)
        s = self.scale if b.ndim == 1 else self.scale[:, None]
        return scipy.linalg.solve_triangular(self.chol[0], s * b, lower=True, check_finite=False)

    def right(self, z: np.ndarray) -> np.ndarray:
        """D L^-T z (dense); z itself (sparse)."""
        if self.sparse is not None:
            return z
        s = self.scale if z.ndim == 1 else self.scale[:, None]
        return s * scipy.linalg.solve_triangular(self.chol[0], z, lower=True, trans="T", check_finite=False)

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x = A^-1 b for b (n,) or (n, k)."""
        return self.right(self.left(b))


@dataclass
class _Reduced:
    """One sub-block's interface system after eliminating its interior, and what back-substitution needs."""

    red: object  # solver.Reduced of the split normals (interior points eliminated)
    fac: _EoFactor  # of the sub-block's orientation block S_ee
    Z: np.ndarray  # (6 n_img, n_b) fac.left(S_eb): S_ee^-1 S_eb = fac.right(Z)
    w: np.ndarray  # (6 n_img,) fac.left(rhs_e)
    A: np.ndarray  # (n_b, n_b) interface normal matrix
    c: np.ndarray  # (n_b,) interface right-hand side

    def orientations(self, xb: np.ndarray) -> np.ndarray:
        """The orientation corrections S_ee^-1 (rhs_e - S_eb xb) for interface corrections xb."""
        return self.fac.right(self.w - self.Z @ xb)

    def response(self, xb: np.ndarray) -> np.ndarray:
        """-S_ee^-1 S_eb xb: the orientations' response to the interface alone."""
        return -self.fac.right(self.Z @ xb)


class _Part:
    """The observations and unknowns of one sub-block within the whole block's problem."""

    def __init__(self, k: int, P, images: np.ndarray, part_of_image: np.ndarray, local: np.ndarray,
                 owner: np.ndarray, seam: np.ndarray, seam_pos: np.ndarray):
        self.k = k
        self.images = images
        n_u = local.shape[0]
        self.loc_img = -np.ones(P.n_img, int)
        self.loc_img[images] = np.arange(images.size)
        self.u = np.flatnonzero(local[:, k])  # whole-block unknown-point index of every local point
        self.loc_u = -np.ones(n_u, int)
        self.loc_u[self.u] = np.arange(self.u.size)
        self.rows = np.flatnonzero(part_of_image[P.obs_img] == k)  # rows of P's image observations
        ou = P.obs_unknown[self.rows]
        is_local = (ou >= 0) & (self.loc_u[np.maximum(ou, 0)] >= 0)
        self.foreign = np.flatnonzero((ou >= 0) & ~is_local)  # (weight-0) rays of points living elsewhere
        self.foreign_u = ou[self.foreign]
        self.obs_unknown = np.where(is_local, self.loc_u[np.maximum(ou, 0)], -1)
        self.gnss = np.flatnonzero(part_of_image[P.pos_img[P.gnss_rows]] == k) if P.gnss_rows.size \
            else np.zeros(0, int)
        self.imu = np.flatnonzero(part_of_image[P.pos_img[P.imu_rows]] == k) if P.imu_rows.size else np.zeros(0, int)
        self.gcp = np.flatnonzero(owner[P.gcp_unknown] == k) if P.gcp_unknown.size else np.zeros(0, int)
        self.link = np.flatnonzero(owner[P.link_unknown] == k) if P.link_unknown.size else np.zeros(0, int)
        is_seam = seam[self.u]
        self.seam_local = np.flatnonzero(is_seam)  # local indices of the seam points
        self.interior_local = np.flatnonzero(~is_seam)
        self.int_pos = -np.ones(self.u.size, int)
        self.int_pos[self.interior_local] = np.arange(self.interior_local.size)
        self.seam_slot = -np.ones(self.u.size, int)
        self.seam_slot[self.seam_local] = np.arange(self.seam_local.size)
        self.seam_if = seam_pos[self.u[self.seam_local]]  # their index among the block's seam points
        self.plan = None

    def problem(self, P, X: np.ndarray):
        """This sub-block's observations as a bundle problem (local numbering, the block's layout)."""
        fixed = P.obs_fixed_xyz[self.rows].copy()
        fixed[self.foreign] = X[self.foreign_u]
        first = self.k == 0  # the observations of the globals alone enter once, with sub-block 0
        empty = np.zeros(0, int)
        geo = {} if first else dict(geo_rows=empty, geo_kind=np.zeros(0, object), geo_a=empty, geo_b=empty,
                                    geo_a_xyz=np.zeros((0, 3)), geo_b_xyz=np.zeros((0, 3)), geo_obs=np.zeros(0),
                                    geo_w=np.zeros(0))
        pos_img = self.loc_img[P.pos_img]  # -1 for the other sub-blocks' exposures (never indexed here)
        return replace(P, n_img=self.images.size, obs_rows=P.obs_rows[self.rows],
                       obs_img=self.loc_img[P.obs_img[self.rows]], obs_unknown=self.obs_unknown, obs_fixed_xyz=fixed,
                       obs_xy=P.obs_xy[self.rows], obs_w=P.obs_w[self.rows], unknown_points=P.unknown_points[self.u],
                       gnss_rows=P.gnss_rows[self.gnss], gnss_obs=P.gnss_obs[self.gnss], gnss_w=P.gnss_w[self.gnss],
                       imu_rows=P.imu_rows[self.imu], imu_obs=P.imu_obs[self.imu], imu_w=P.imu_w[self.imu],
                       pos_img=pos_img, gcp_unknown=self.loc_u[P.gcp_unknown[self.gcp]], gcp_xyz=P.gcp_xyz[self.gcp],
                       gcp_w=P.gcp_w[self.gcp], gcp_rows=P.gcp_rows[self.gcp],
                       prior_factor=P.prior_factor if first else np.zeros_like(P.prior_factor),
                       constraints=P.constraints if first else Constraints(),
                       link_unknown=self.loc_u[P.link_unknown[self.link]], link_idx=P.link_idx[self.link], **geo)

    def state(self, s):
        """The sub-block's part of a whole-block state."""
        return bundle._State(s.C[self.images], s.ang[self.images], s.X[self.u], s.g)

    def split(self, ne: Normals) -> Normals:
        """The normals with the seam points moved among the globals: the interior unknowns (orientations, interior
        points) to eliminate, and the interface (free globals, then 3 coordinates per seam point)."""
        n_k, n_g = ne.n_img, ne.n_g
        s, i = self.seam_local, self.interior_local
        n_s = s.size
        n_b = n_g + 3 * n_s
        obs_seam = self.seam_slot[ne.obs_pt] >= 0
        Neg = np.zeros((n_k, 6, n_b))
        Neg[:, :, :n_g] = ne.Neg
        Ngg = np.zeros((n_b, n_b))
        Ngg[:n_g, :n_g] = ne.Ngg
        if n_s:
            key = ne.obs_img[obs_seam] * n_s + self.seam_slot[ne.obs_pt[obs_seam]]
            Nes = segment_sum(aggregator(key, n_k * n_s), ne.Nep[obs_seam]).reshape(n_k, n_s, 6, 3)
            Neg[:, :, n_g:] = Nes.transpose(0, 2, 1, 3).reshape(n_k, 6, 3 * n_s)
            r = n_g + 3 * np.arange(n_s)[:, None, None] + np.arange(3)[None, :, None]
            c = n_g + 3 * np.arange(n_s)[:, None, None] + np.arange(3)[None, None, :]
            Ngg[r, c] = ne.Npp[s]
            if ne.pg_cols.size:
                rows = (n_g + 3 * np.arange(n_s)[:, None] + np.arange(3)[None, :]).ravel()
                Nsg = ne.Npg[s].reshape(3 * n_s, -1)
                np.add.at(Ngg, (rows[:, None], ne.pg_cols[None, :]), Nsg)
                np.add.at(Ngg, (ne.pg_cols[:, None], rows[None, :]), Nsg.T)
        bg = np.concatenate([ne.bg, ne.bp[s].ravel()])
        keep = ~obs_seam
        return Normals(n_k, i.size, n_b, ne.Nee, ne.be, ne.Npp[i], ne.bp[i], ne.obs_img[keep],
                       self.int_pos[ne.obs_pt[keep]], ne.Nep[keep], Neg, Ngg, bg, ne.Npg[i], ne.pg_cols, ne.cost)

    def reduce(self, split: Normals, lam: float) -> _Reduced:
        """Eliminate the interior (the interior points, then the orientations) from the split normals."""
        red = reduce(split, lam, self.plan)
        self.plan = red.plan
        n_e = 6 * split.n_img
        S = red.S
        fac = _EoFactor(S[:n_e, :n_e], f"exterior-orientation normal matrix of sub-block {self.k}")
        if fac.min_pivot < 1e-12:
            raise RankDefectError(f"the orientations of sub-block {self.k} are not determined by its observations "
                                  f"with its seam points and the global parameters held (pivot {fac.min_pivot:.1e}); "
                                  f"join weakly connected images to a neighbouring sub-block")
        Seb = S[:n_e, n_e:].toarray()
        Z, w = fac.left(Seb), fac.left(red.rhs[:n_e])
        if fac.sparse is None:  # S_eb^T S_ee^-1 S_eb = Z^T Z with Z = L^-1 D S_eb
            A, c = S[n_e:, n_e:].toarray() - Z.T @ Z, red.rhs[n_e:] - Z.T @ w
        else:
            A, c = S[n_e:, n_e:].toarray() - Seb.T @ Z, red.rhs[n_e:] - Seb.T @ w
        return _Reduced(red, fac, Z, w, 0.5 * (A + A.T), c)


@dataclass
class _System:
    """The summed interface system, its factor and the sub-blocks' reductions."""

    reds: list[_Reduced]
    A: np.ndarray
    c: np.ndarray
    scale: np.ndarray
    chol: tuple


class _Merge:
    """One merge: the whole block's problem, its partition into sub-blocks and the Gauss-Newton iterations."""

    def __init__(self, block: Block, parts: list[np.ndarray], subs: list[SubBlockResult], options: AdjustmentOptions):
        self.t0 = time.perf_counter()
        self.block, self.parts, self.subs, self.options = block, parts, subs, options
        bundle._check_block(block)
        self.rw = rejection_reweighting(block, subs)
        # the whole block's problem: the bundle's observations, weights, point roles and approximations
        self.S = bundle._setup(block, options, self.rw)
        P = self.P = self.S.P
        self.part_of_image = -np.ones(P.n_img, int)
        for k, p in enumerate(parts):
            self.part_of_image[p] = k
        n_u, K = len(P.unknown_points), len(parts)
        weighted = (P.obs_w > 0) & (P.obs_unknown >= 0)
        rays = np.zeros((n_u, K), int)
        np.add.at(rays, (P.obs_unknown[weighted], self.part_of_image[P.obs_img[weighted]]), 1)
        self.owner = np.argmax(rays, axis=1)  # the survey and link of a point go with its most rays (0: none)
        local = rays > 0
        local[np.arange(n_u), self.owner] = True
        self.local = local
        self.seam = local.sum(axis=1) >= 2
        self.seam_u = np.flatnonzero(self.seam)
        seam_pos = -np.ones(n_u, int)
        seam_pos[self.seam_u] = np.arange(self.seam_u.size)
        self.part = [_Part(k, P, p, self.part_of_image, local, self.owner, self.seam, seam_pos)
                     for k, p in enumerate(parts)]
        self.log: list[dict] = []

    # ------------------------------------------------------------------ normal equations
    def linearize(self, state) -> list[_Lin]:
        """Every sub-block's linearisation at a whole-block state."""
        out = []
        for q in self.part:
            ne, res, _ = bundle._linearize(q.problem(self.P, state.X), q.state(state))
            out.append(_Lin(ne, res, q.split(ne)))
        return out

    def interface_index(self, q: _Part) -> np.ndarray:
        """Positions of a sub-block's interface unknowns in the summed interface system."""
        n_g = self.P.layout.n_free
        return np.concatenate([np.arange(n_g), (n_g + 3 * q.seam_if[:, None] + np.arange(3)[None, :]).ravel()])

    def combine(self, lins: list[_Lin], lam: float, factor: bool = True) -> _System:
        """Eliminate every sub-block's interior and sum the interface systems; factor the sum (``factor``)."""
        n_g = self.P.layout.n_free
        n_b = n_g + 3 * self.seam_u.size
        A = np.zeros((n_b, n_b))
        c = np.zeros(n_b)
        reds = []
        for q, lin in zip(self.part, lins):
            r = q.reduce(lin.split, lam)
            idx = self.interface_index(q)
            A[np.ix_(idx, idx)] += r.A
            c[idx] += r.c
            reds.append(r)
        if not factor:
            return _System(reds, A, c, np.ones(0), ())
        d = np.diag(A).copy()
        if np.any(d <= 0):
            raise RankDefectError(f"the interface unknown {self._interface_name(int(np.flatnonzero(d <= 0)[0]))} has "
                                  f"no observation; fix it or add observations")
        scale = 1.0 / np.sqrt(d)
        try:
            chol = scipy.linalg.cho_factor(A * scale[:, None] * scale[None, :], lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            raise RankDefectError("the merged interface system (seam points and global parameters) is singular: "
                                  "the block has a datum defect or undetermined parameters") from None
        return _System(reds, A, c, scale, chol)

    def _interface_name(self, j: int) -> str:
        """The name of an unknown of the interface system."""
        L = self.P.layout
        n_g = L.n_free
        if j < n_g:
            return [n for n, f in zip(L.names, L.free) if f][j]
        p = self.P.unknown_points[self.seam_u[(j - n_g) // 3]]
        return f"{'XYZ'[(j - n_g) % 3]} of seam point {self.block.point_ids[p]}"

    def solve(self, sys: _System, lins: list[_Lin]):
        """Whole-block corrections (dr = orientations then free globals, dp of the unknown points)."""
        P = self.P
        n_g = P.layout.n_free
        xb = sys.scale * scipy.linalg.cho_solve(sys.chol, sys.scale * sys.c, check_finite=False)
        de = np.zeros((P.n_img, 6))
        dp = np.zeros((len(P.unknown_points), 3))
        dp[self.seam_u] = xb[n_g:].reshape(-1, 3)
        for q, lin, r in zip(self.part, lins, sys.reds):
            xk = xb[self.interface_index(q)]
            xe = r.orientations(xk)
            de[q.images] = xe.reshape(-1, 6)
            dp[q.u[q.interior_local]] = back_substitute(lin.split, r.red, np.concatenate([xe, xk]))
        return np.concatenate([de.ravel(), xb[:n_g]]), dp

    def totals(self, lins: list[_Lin]):
        """Whole-block diagonals and right-hand sides of N (orientations, points, globals) and the cost."""
        P = self.P
        n_u = len(P.unknown_points)
        de, be = np.zeros((P.n_img, 6)), np.zeros((P.n_img, 6))
        dp, bp = np.zeros((n_u, 3)), np.zeros((n_u, 3))
        dg, bg = np.zeros(P.layout.n_free), np.zeros(P.layout.n_free)
        cost = 0.0
        for q, lin in zip(self.part, lins):
            ne = lin.ne
            e_, p_, g_ = ne.diagonal()
            de[q.images], be[q.images] = e_, ne.be
            np.add.at(dp, q.u, p_)
            np.add.at(bp, q.u, ne.bp)
            dg += g_
            bg += ne.bg
            cost += ne.cost
        return de, dp, dg, be, bp, bg, cost

    # ------------------------------------------------------------------ estimability
    def context(self) -> Context:
        """The words' context of the estimability analysis, as bundle._solve builds it."""
        S, P, o = self.S, self.P, self.options
        status, gi, f_gcp = S.roles.status, S.gi, S.f_gcp
        ctrl_kind = np.isin(status, ["control", "fixed"])
        ctl = ctrl_kind[gi][:, None] & (f_gcp > 0) if len(gi) else np.zeros((0, 3), bool)
        h_axis = 0.5 * float(np.angle(np.mean(np.exp(2j * (0.5 * np.pi - S.heading)))))
        return Context(n_control_xy=int(np.sum(ctl[:, 0] & ctl[:, 1])), n_control_z=int(np.sum(ctl[:, 2])),
                       n_geodetic=int(np.sum(P.geo_w > 0)), centers_m=S.C0, flight_heading_rad=h_axis,
                       weak_mode=str(o.weak_parameters), null_sigma_ratio=o.null_sigma_ratio,
                       weak_sigma_ratio=o.weak_sigma_ratio)

    def diagnose(self, lins: list[_Lin]) -> tuple[list[dict], Estimability]:
        """bundle._diagnose on the merged system: the globals' Schur complement G from the summed interface
        (seam points eliminated), the centres' response through the sub-blocks' back-substitution."""
        P, options = self.P, self.options
        L = P.layout
        if L.n_free == 0:
            return [], Estimability()
        n_g = L.n_free
        sys = self.combine(lins, 0.0, factor=False)  # singular where a combination is not estimable
        A = sys.A
        Ass, Asg = A[n_g:, n_g:], A[n_g:, :n_g]
        if Ass.size:
            ds = 1.0 / np.sqrt(np.diag(Ass))
            try:
                ch = scipy.linalg.cho_factor(Ass * ds[:, None] * ds[None, :], lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                raise RankDefectError("the seam points of the merged system are not determined") from None
            W = ds[:, None] * scipy.linalg.cho_solve(ch, ds[:, None] * Asg, check_finite=False)  # A_ss^-1 A_sg
            G = A[:n_g, :n_g] - Asg.T @ W
        else:
            W, G = np.zeros((0, n_g)), A[:n_g, :n_g].copy()
        G = 0.5 * (G + G.T)
        free_idx = np.flatnonzero(L.free)
        pos = L.free_position()
        diag_raw = sum(np.diag(lin.ne.Ngg) for lin in lins)
        out = []
        lost = diag_raw <= 0.0
        if lost.any():
            idx = free_idx[lost]
            names = [L.names[i] for i in idx]
            kinds = sorted({L.kinds[i] for i in idx})
            reason = "no observation involves it (e.g. a drift of a strip whose exposures share one time)"
            remedy = "; ".join(f"{k}: {REMEDY[k]}" for k in kinds if k in REMEDY)
            msg = f"not estimable: {describe(names)}: {reason}; remedy: {remedy}"
            if options.on_rank_defect == OnRankDefect.RAISE:
                raise RankDefectError(msg)
            L.fix(idx, "dropped")
            out.append({"kind": "not estimable", "combination": describe(names), "parameters": names,
                        "composition": [], "sigma_ratio": None, "effect": "", "reason": reason,
                        "action": "fixed at its approximate value", "remedy": remedy, "message": msg,
                        "dropped": True})
            G = G[np.ix_(~lost, ~lost)]
            free_idx = free_idx[~lost]
        nominal = bundle.nominal_magnitudes(L, free_idx, options)
        own = np.isfinite(L.prior_sigma[free_idx]) | (np.asarray(L.kinds, dtype=object)[free_idx] == "geodetic_point")
        ana = ~own
        if own.any() and ana.any():
            lift = -np.linalg.solve(G[np.ix_(own, own)], G[np.ix_(own, ana)])
            G_ana = G[np.ix_(ana, ana)] + G[np.ix_(ana, own)] @ lift
        else:
            lift, G_ana = np.zeros((int(own.sum()), int(ana.sum()))), G[np.ix_(ana, ana)]

        def centre_response(dg: np.ndarray) -> np.ndarray:
            """Projection-centre response (n_img, 3) to a change dg of the analysed free globals."""
            full = np.zeros(n_g)
            full[pos[free_idx[ana]]] = dg
            full[pos[free_idx[own]]] = lift @ dg
            xb = np.concatenate([full, -W @ full])
            C = np.zeros((P.n_img, 3))
            for q, r in zip(self.part, sys.reds):
                C[q.images] = r.response(xb[self.interface_index(q)]).reshape(-1, 6)[:, :3]
            return C

        if not ana.any():
            return out, Estimability()
        est = analyse(G_ana, L, free_idx[ana], nominal[ana], bundle._group_headings(P, self.S.heading),
                      self.context(), centre_response)
        nulls = est.fixed_modes()
        if nulls and options.on_rank_defect == OnRankDefect.RAISE:
            m = nulls[0]
            raise RankDefectError(f"not estimable: {m.label} ({describe(m.parameters)}): {m.reason}; remedy: "
                                  f"{m.remedy}")
        out += [m.entry() for m in est.modes]
        return out, est

    # ------------------------------------------------------------------ iterations
    def start(self):
        """The whole-block state from the sub-blocks' solutions (the bundle's approximations where none)."""
        P, L = self.P, self.P.layout
        s0 = self.S.state
        C, ang, X, g = s0.C.copy(), s0.ang.copy(), s0.X.copy(), s0.g.copy()
        unk_of_point = -np.ones(len(self.block.point_ids), int)
        unk_of_point[P.unknown_points] = np.arange(len(P.unknown_points))
        num, den = np.zeros(X.shape), np.zeros(X.shape)
        for r in self.subs:
            if r.result is None:
                continue
            C[r.image_index] = r.result.centers_m
            ang[r.image_index] = r.result.angles_rad
            u = unk_of_point[r.point_index]
            xyz = np.asarray(r.result.points_m, float)
            ok = (u >= 0) & np.all(np.isfinite(xyz), axis=1)
            sig = np.asarray(r.result.sigma_points_m, float)[ok]
            w = np.where(np.isfinite(sig) & (sig > 0), 1.0 / np.maximum(sig, 1e-12) ** 2, 1e-12)
            np.add.at(num, u[ok], w * xyz[ok])
            np.add.at(den, u[ok], w)
        have = den > 0
        X[have] = num[have] / den[have]
        values = self.part_globals()
        for i in np.flatnonzero(L.free):
            est = [(v, s) for v, s in (d.get(L.names[i], (np.nan, np.nan)) for d in values) if np.isfinite(v)]
            if est:
                w = np.array([1.0 / s**2 if np.isfinite(s) and s > 0 else 1e-12 for _, s in est])
                g[i] = float(np.sum(w * np.array([v for v, _ in est])) / np.sum(w))
        return bundle._State(C, ang, X, g)

    def part_globals(self) -> list[dict]:
        """Per sub-block: name -> (value, sigma) of the globals it estimated, its shifts referred to the whole
        block's reference times (a shift + drift (t - t0) with the sub-block's t0 moved to the block's)."""
        P, L = self.P, self.P.layout
        out = []
        for r in self.subs:
            d = {}
            if r.result is not None:
                res = r.result
                for n, v, s, st in zip(res.global_names, res.global_values, res.global_sigmas, res.global_status):
                    if st == "estimated" and n in L.names:
                        d[n] = (float(v), float(s))
                pos = self.block.pos
                for shift, drift in (("gnss_shift", "gnss_drift"), ("imu_shift", "imu_drift")):
                    gs, gd = P.groups.get(shift), P.groups.get(drift)
                    if gs is None or gd is None or not gs.n or gs.labels != gd.labels or not len(r.pos_rows):
                        continue
                    rows = np.asarray(r.pos_rows, int)
                    sub_pos = replace(pos, image_index=np.asarray(pos.image_index)[rows],
                                      time_s=np.asarray(pos.time_s, float)[rows], strip=np.asarray(pos.strip)[rows])
                    groups = pos_groups(sub_pos, gd.grouping)
                    t0_part = dict(zip(groups.labels, groups.t0_s))
                    i_shift, i_drift = getattr(L, f"{shift}_idx"), getattr(L, f"{drift}_idx")
                    for j, label in enumerate(gd.labels):
                        if label not in t0_part:
                            continue
                        for c in range(3):
                            ns, nd = L.names[i_shift[j, c]], L.names[i_drift[j, c]]
                            if ns in d and nd in d:
                                d[ns] = (d[ns][0] + d[nd][0] * (gd.t0_s[j] - t0_part[label]), d[ns][1])
            out.append(d)
        return out

    def iterate(self, state, lins: list[_Lin], redundancy: int):
        """Gauss-Newton with Levenberg-Marquardt damping as fallback until the corrections are below
        tolerance_sigma (bundle._iterate's test), the steps from the merged system."""
        o, P = self.options, self.P
        lam, it, converged = 0.0, 0, False
        it0 = len(self.log)
        for it in range(1, o.max_iterations + 1):
            de_d, dp_d, dg_d, be, bp, bg, cost = self.totals(lins)
            while True:
                sys = self.combine(lins, lam)
                dr, dp = self.solve(sys, lins)
                trial = bundle._apply_step(P, state, dr, dp)
                lins_t = self.linearize(trial)
                cost_t = sum(lin.ne.cost for lin in lins_t)
                n_e = 6 * P.n_img
                ratio = max(bundle._max_ratio(dr[:n_e], de_d.ravel()), bundle._max_ratio(dp.ravel(), dp_d.ravel()),
                            bundle._max_ratio(dr[n_e:], dg_d))
                decrement = float(dr @ np.concatenate([be.ravel(), bg]) + dp.ravel() @ bp.ravel())
                moved = float(np.sqrt(max(decrement, 0.0)))
                scale = max(1.0, float(np.sqrt(cost / max(redundancy, 1))))
                done = ratio < o.tolerance_sigma * scale or moved < o.tolerance_sigma * scale
                if cost_t <= cost * (1 + 1e-10) or done:
                    break
                lam = 1e-4 if lam == 0 else lam * 10.0
                if lam > 1e8:
                    raise ConvergenceError(f"the merge diverged: no step reduces the weighted residuals "
                                                  f"(sigma0 {np.sqrt(cost / redundancy):.3g})")
            step_e = dr[: 6 * P.n_img].reshape(P.n_img, 6)
            self.log.append({"iteration": it0 + it, "sigma0": float(np.sqrt(cost_t / redundancy)),
                             "max_correction_sigma": float(ratio), "step_sigma": moved,
                             "max_d_center_m": float(np.abs(step_e[:, :3]).max()),
                             "max_d_angle_rad": float(np.abs(step_e[:, 3:]).max()),
                             "max_d_point_m": float(np.abs(dp).max()) if dp.size else 0.0, "damping": float(lam)})
            state, lins = trial, lins_t
            lam = 0.0 if lam <= 1e-3 else lam / 10.0
            if done:
                converged = True
                break
        if not converged:
            raise ConvergenceError(f"the merge did not converge in {o.max_iterations} iterations (last max "
                                          f"correction {self.log[-1]['max_correction_sigma']:.3g} sigma)")
        return state, lins, it

    def run(self) -> MergedBlock:
        P, L, o = self.P, self.P.layout, self.options
        state = self.start()
        t_start = time.perf_counter()
        lins = self.linearize(state)
        n_free = L.n_free
        found, est = self.diagnose(lins)
        if L.n_free != n_free or len(est.constraints):
            P.constraints = est.constraints
            lins = self.linearize(state)
        n_unk = 6 * P.n_img + 3 * len(P.unknown_points) + L.n_free
        redundancy = bundle._count_observations(P) - n_unk
        if redundancy <= 0:
            raise RankDefectError(f"the block has {redundancy + n_unk} observations for {n_unk} unknowns")
        state, lins, it = self.iterate(state, lins, redundancy)
        if any(m.klass == "weak" for m in est.modes):
            # the weak directions at the solution, and the iterations continued when they moved (bundle._solve)
            P.constraints = Constraints()
            found2, est2 = self.diagnose(self.linearize(state))
            moved = not bundle._same_constraints(est.constraints, est2.constraints)
            est, found = est2, [d for d in found if d.get("dropped")] + found2
            P.constraints = est.constraints
            lins = self.linearize(state)
            n_unk = 6 * P.n_img + 3 * len(P.unknown_points) + L.n_free
            redundancy = bundle._count_observations(P) - n_unk
            if moved:
                state, lins, it2 = self.iterate(state, lins, redundancy)
                it += it2
        t_iter = time.perf_counter()
        cost = sum(lin.ne.cost for lin in lins)
        sigma0 = float(np.sqrt(cost / redundancy))
        s2 = sigma0**2 if o.posterior_scaling else 1.0
        result = self.results(state, lins, est, sigma0, s2, redundancy + n_unk, n_unk, it, list(self.S.diagnosis) +
                              found)
        n_b = L.n_free + 3 * self.seam_u.size
        if o.covariance:
            self.covariances(result, lins, s2)
        t_end = time.perf_counter()
        result.timing_s = {"setup": t_start - self.t0, "iterations": t_iter - t_start, "covariance": t_end - t_iter,
                           "total": t_end - self.t0}
        seams, v_rms = self.seam_report(result)
        return MergedBlock(
            result=result, parts=self.parts, part_sigma0=np.array([r.sigma0 for r in self.subs]),
            part_converged=np.array([r.converged for r in self.subs]),
            part_n_rejected=np.array([r.n_rejected for r in self.subs]),
            seam_point_index=P.unknown_points[self.seam_u], seam_parts=self.local[self.seam_u],
            seam_v_rms_um=v_rms, seams=seams, global_differences=self.global_report(result), reweighting=self.rw,
            n_interface=n_b, iterations=it, converged=True, log=self.log, timing_s=dict(result.timing_s))

    # ------------------------------------------------------------------ results
    def results(self, state, lins, est, sigma0, s2, n_obs, n_unk, it, diagnosis) -> AdjustmentResult:
        """The merged AdjustmentResult from the sub-blocks' residuals (bundle._results, covariances apart)."""
        P = self.P
        res = {"image": np.zeros((P.obs_rows.size, 2))}
        if P.gnss_rows.size:
            res["gnss"] = np.zeros((P.gnss_rows.size, 3))
        if P.imu_rows.size:
            res["imu"] = np.zeros((P.imu_rows.size, 3))
        geodetic = None
        for q, lin in zip(self.part, lins):
            res["image"][q.rows] = lin.res["image"]
            if "gnss" in res and q.gnss.size:
                res["gnss"][q.gnss] = lin.res["gnss"]
            if "imu" in res and q.imu.size:
                res["imu"][q.imu] = lin.res["imu"]
            if q.k == 0 and "geodetic" in lin.res:
                geodetic = lin.res["geodetic"]
        sol = bundle._Solved(state=state, ne=None, res=res, est=est, sigma0=sigma0, s2=s2, n_obs=n_obs, n_unk=n_unk,
                             iterations=it, converged=True, log=list(self.log), diagnosis=diagnosis, plan=None)
        result, _, _ = bundle._results(self.block, P, self.S.roles, sol, replace(self.options, covariance=False))
        result.options = self.options
        result.estimability = est
        if self.S.geo_status:
            v = np.full(len(self.S.geo_status), np.nan)
            if geodetic is not None:
                v[P.geo_rows] = -geodetic[:, 0]
            result.v_geodetic_m, result.geodetic_status = v, self.S.geo_status
        return result

    def covariances(self, result: AdjustmentResult, lins: list[_Lin], s2: float) -> None:
        """Orientation covariances (n_img, 6, 6), the globals' and seam points' sigmas from the merged system."""
        P, L = self.P, self.P.layout
        n_g = L.n_free
        sys = self.combine(lins, 0.0)
        n_b = sys.A.shape[0]
        Q = sys.scale[:, None] * scipy.linalg.cho_solve(sys.chol, np.diag(sys.scale), check_finite=False)
        Q = 0.5 * (Q + Q.T)
        eo = np.zeros((P.n_img, 6, 6))
        for q, r in zip(self.part, sys.reds):
            n_k = q.images.size
            n_e = 6 * n_k
            blocks = np.zeros((n_k, 6, 6))
            step = max(1, 600 // 6)
            for j0 in range(0, n_k, step):
                j1 = min(n_k, j0 + step)
                cols = np.arange(6 * j0, 6 * j1)
                E = np.zeros((n_e, cols.size))
                E[cols, np.arange(cols.size)] = 1.0
                Xs = r.fac.solve(E)
                imgs = np.arange(j0, j1)
                blocks[imgs] = Xs[(6 * imgs)[:, None, None] + np.arange(6)[None, :, None],
                                  (6 * (imgs - j0))[:, None, None] + np.arange(6)[None, None, :]]
            idx = self.interface_index(q)
            H = r.fac.right(r.Z)  # S_ee^-1 S_eb
            H3 = H.reshape(n_k, 6, -1)
            HQ = (H @ Q[np.ix_(idx, idx)]).reshape(n_k, 6, -1)
            eo[q.images] = blocks + np.einsum("iak,ibk->iab", HQ, H3)
        eo = s2 * 0.5 * (eo + eo.transpose(0, 2, 1))
        result.eo_covariance = eo
        d = np.sqrt(np.maximum(np.einsum("nii->ni", eo), 0.0))
        result.sigma_centers_m, result.sigma_angles_rad = d[:, :3], d[:, 3:]
        if n_g:
            Qgg = Q[:n_g, :n_g]
            dg = np.sqrt(np.diag(Qgg))
            g_sig = np.zeros(len(L))
            g_sig[L.free] = np.sqrt(s2) * dg
            result.global_sigmas = g_sig
            result.global_correlation = Qgg / np.outer(dg, dg)
        if n_b > n_g:
            sig = np.sqrt(s2 * np.diag(Q)[n_g:]).reshape(-1, 3)
            result.sigma_points_m[P.unknown_points[self.seam_u]] = sig

    def seam_report(self, result: AdjustmentResult) -> tuple[SeamDifferences, np.ndarray]:
        """The sub-blocks' seam points against the merged ones (raw, and with the datum a sub-block's minimal
        constraints left open taken out: estimability.remove_datum), and the merged residuals of their rays."""
        P = self.P
        seam_pts = P.unknown_points[self.seam_u]
        where = -np.ones(len(self.block.point_ids), int)
        where[seam_pts] = np.arange(seam_pts.size)
        cols: dict[str, list] = {k: [] for k in ("p", "part", "d", "dd", "removed", "sp", "sm")}
        datum = []
        for r in self.subs:
            if r.result is None:
                datum.append(None)
                continue
            k = np.flatnonzero(where[r.point_index] >= 0)
            xyz = np.asarray(r.result.points_m, float)[k]
            ok = np.all(np.isfinite(xyz), axis=1)
            k, xyz = k[ok], xyz[ok]
            p = np.asarray(r.point_index, int)[k]
            d = xyz - result.points_m[p]
            est = r.result.estimability
            fit = remove_datum(est.modes, r.result.centers_m, xyz, d) if est is not None else None
            datum.append(fit["modes"] if fit is not None else None)
            cols["p"].append(p)
            cols["part"].append(np.full(p.size, r.part))
            cols["d"].append(d)
            cols["dd"].append(fit["delta_m"] if fit is not None else d)
            cols["removed"].append(np.full(p.size, fit is not None))
            cols["sp"].append(np.asarray(r.result.sigma_points_m, float)[k])
            cols["sm"].append(result.sigma_points_m[p])
        shapes = {"p": (0,), "part": (0,), "removed": (0,)}
        c = {k: np.concatenate(v) if v else np.zeros(shapes.get(k, (0, 3))) for k, v in cols.items()}
        with np.errstate(invalid="ignore"):
            var = c["sp"] ** 2 - c["sm"] ** 2
            z = np.where(var > 0, c["dd"] / np.sqrt(np.where(var > 0, var, 1.0)), np.nan)
        pi = c["p"].astype(int)
        seams = SeamDifferences(point_index=pi, point_ids=[self.block.point_ids[p] for p in pi],
                                part=c["part"].astype(int), d_m=c["d"], d_datum_m=c["dd"],
                                datum_removed=c["removed"].astype(bool), sigma_part_m=c["sp"], sigma_merged_m=c["sm"],
                                z=z, part_datum=datum)
        op = np.asarray(self.block.observations.point_index, int)
        v = result.v_image_mm
        sel = (where[op] >= 0) & np.all(np.isfinite(v), axis=1)
        sel[P.obs_rows[P.obs_w == 0]] = False  # rejected rays apart
        ss = np.bincount(where[op[sel]], weights=np.sum(v[sel] ** 2, axis=1), minlength=seam_pts.size)
        nn = np.bincount(where[op[sel]], minlength=seam_pts.size)
        with np.errstate(invalid="ignore", divide="ignore"):
            v_rms = np.sqrt(ss / (2 * nn)) * 1e3
        return seams, v_rms

    def global_report(self, result: AdjustmentResult) -> list[dict]:
        """The globals of every sub-block against the merged ones (value, d, sigmas, z); "datum" marks the
        parameters of a combination the sub-block could not estimate (fixed by a minimal constraint there)."""
        L = self.P.layout
        out = []
        values = self.part_globals()
        n_parts = {}
        for dct in values:
            for n in dct:
                n_parts[n] = n_parts.get(n, 0) + 1
        for k, dct in enumerate(values):
            est = self.subs[k].result.estimability if self.subs[k].result is not None else None
            fixed = {n for m in (est.fixed_modes() if est is not None else []) for n in m.parameters}
            for n, (v, s) in dct.items():
                i = L.names.index(n)
                if not L.free[i]:
                    continue
                vm, sm = float(result.global_values[i]), float(result.global_sigmas[i])
                var = s**2 - sm**2
                out.append({"name": n, "part": k, "shared": n_parts[n] > 1, "datum": n in fixed, "value_part": v,
                            "value_merged": vm, "d": v - vm, "sigma_part": s, "sigma_merged": sm,
                            "z": (v - vm) / np.sqrt(var) if np.isfinite(var) and var > 0 else float("nan")})
        return out
