"""Quality control of the bundle adjustment (seed section 3, WuCAPS features 6, 8 and 9): redundancy numbers,
Baarda data snooping with an iterative reweighting (Danish method) before it when there are many blunders,
internal and external reliability, variance component estimation per observation group, and the significance
and correlations of the additional parameters. `adjust_with_quality(block, options)` runs it all.

An *observation* is one row of a block table with its coordinates: an image point (x, y film, mm), a GNSS
antenna position (X, Y, Z, m), an IMU attitude (phi, omega, kappa, rad), a GCP (X, Y, Z, m) or the prior of a
global parameter (its unit). Each coordinate is tested; the observation is rejected as a whole. A rejected
observation stays in the adjustment with weight 0, so its residual is still computed, and it is reported with
its w-values and the reason. Fiducial marks are snooped in the inner orientation (adjustment/interior.py).

Redundancy numbers r_i = (Q_vv P)_ii = 1 - p_i a_i^T Q_xx a_i. The terms a_i^T Q_xx a_i come from the blocks of
Q_xx that the Schur complement on the points gives, never from a dense Q_vv: Q_rr of the reduced unknowns
(orientations e, globals g) from the selected inverse of the reduced system, and per point j and image k
observing it

    Q_pe(j, k) = -N_pp^-1 (sum_k' N_pe(j, k') Q_ee(k', k) + N_pg Q_ge(k)),
    Q_pg(j)    = -N_pp^-1 (sum_k' N_pe(j, k') Q_eg(k') + N_pg Q_gg),
    Q_pp(j)    = N_pp^-1 - (sum_k Q_pe(j, k) N_ep(k, j) + Q_pg N_gp) N_pp^-1,

which need Q_ee only for the image pairs that share a point (as the point covariances do); the cross terms
a_a^T Q_xx a_b between rays of one point come from the same blocks.

Test statistics (a-priori sigma of unit weight 1): w_i = v_i sqrt(p0_i) / sqrt(s_i) with p0_i the weight the
observation has when accepted, f_i the factor applied (1 accepted, 0 rejected, in (0, 1) while reweighted) and
s_i = 1 + p0 h (1 - 2 f) - f (1 - f) (p0 h)^2, h = a_i^T Q_xx a_i: Baarda's w-test for f = 1 (s = r). For a
rejected observation the w-values it would have if re-admitted (`readmission_w`, exact for its 2 or 3
coordinates). Minimal detectable blunder (internal reliability) nabla0_i = delta0 sigma_i / sqrt(r_i), delta0 =
z(1 - alpha/2) + z(beta0); its effect on the object point(s) (external reliability) |Q_px a_i p_i nabla0_i| in m
(the own point for image points and GCPs, the worst point of the image for GNSS and IMU), and Baarda's factor
delta0_bar = delta0 sqrt((1 - r_i) / r_i).

The procedure (`_QC.run`):

1. adjustment with the a-priori weights; the variance components are corrected at once where the robust
   estimate (1.4826 x the median |w| of the group) says they are grossly wrong;
2. Danish method (`danish` "auto": when many observations fail): weights of image points and GNSS positions
   (not the GNSS when no ground control holds the datum: it is the datum then)
   times exp(1 - (w_D / c)^2) above c, w_D = v sqrt(p0) / sqrt(r0) with the r0 of step 1, re-adjusting until
   the weights settle; what ends below weight 0.01 is rejected;
3. data snooping: the failing observation with the largest joint test of its coordinates is rejected in every
   neighbourhood (observations sharing an image or a point; one per round for the GNSS, the IMU and the
   control: GCPs with the rays of control points), together with the rays of its point whose w-test it cannot
   be told from (correlation above snooping_max_correlation); re-adjust; repeat;
4. once nothing fails: rejected observations whose w would now pass are re-admitted (once), then Foerstner's
   variance components (sigma_g^2 = v_g^T P_g v_g / r_g, iterated; at convergence the iterated Helmert/BIQUE
   estimate) become the weights, and 3-4 repeat until nothing changes;
5. AP t-tests and correlations; with drop_aps the worst AP is fixed and 3-5 repeat;
6. the final adjustment with covariances.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .block import Block
from .bundle import AdjustmentResult, Internals, Reweighting, adjust_internal
from .errors import AdjustmentError, ConvergenceError
from .influence import Influence, compute_influence
from .options import AdjustmentOptions, DanishMode, SnoopingMode
from .quality_prescreen import prescreen_two_ray_points
from .quality_report import QualityReport, _Reporting
from .quality_snooping import _Snooping
from .quality_stats import (AP_KINDS, DEG, GroupQuality, _Failing, _Rows, _scatter, _Stats, danish_weight, joint_test,
                            observation_statistics, readmission_w)
from .quality_vce import _Vce
from .threads import blas_threads

__all__ = ["GroupQuality", "Influence", "QualityReport", "adjust_with_quality", "compute_influence",
           "danish_weight", "joint_test", "observation_statistics", "readmission_w"]


def adjust_with_quality(block: Block, options: AdjustmentOptions | None = None) -> AdjustmentResult:
    """The adjustment with the quality control of the options: VCE, Danish reweighting, data snooping, AP
    tests; returns the final AdjustmentResult with ``quality`` (a QualityReport) and every rejection kept."""
    options = options or AdjustmentOptions()
    with blas_threads(options.blas_threads):
        return _QC(block, options).run()


class _QC(_Snooping, _Vce, _Reporting):
    """State of one quality-controlled adjustment (rows, factors, rejections) and its steps: the adjustments,
    rows and statistics and the snooping / VCE loop here; the snooping steps in quality_snooping.py, the
    variance components in quality_vce.py, the AP tests and the report in quality_report.py, the influence
    of the observations in influence.py and the groups' statistics in quality_stats.py."""

    def __init__(self, block: Block, options: AdjustmentOptions):
        self.block, self.options = block, options
        self.fast = replace(options, covariance=False)
        from scipy import stats  # here, not at the top: it adds 0.6 s to every command's start
        self.k = float(stats.norm.ppf(1.0 - options.snooping_alpha / 2.0))
        self.delta0 = self.k + float(stats.norm.ppf(options.reliability_power))
        self.rejected: list[dict] = []
        self._partner: dict = {}  # (group, row) -> (label of the observation it cannot be told from, correlation)
        self.readmitted: dict = {}  # (group, row) -> its rejection record, with the predicted |w| that passed
        self.stopped = False
        self.fixed: dict[str, str] = {}
        self.log: list[dict] = []
        self.round = 0
        self.vce_iterations = 0
        self.vce_converged = False
        self.danish_info: dict = {"ran": False}
        self.estimability = None
        self.prescreen_info: dict | None = None
        self.never_readmit: set = set()  # (group, row) of the pre-screened gross errors

    def _reweighting(self, start: AdjustmentResult | None) -> Reweighting:
        g = self.rows
        fac = {}
        for name, R in g.items():
            var = np.where(R.vce >= 0, self.vce_var[np.maximum(R.vce, 0)], 1.0)
            fac[name] = R.danish * R.accepted / var
        prior = {self.global_names[i]: float(fac["prior"][i]) for i in range(g["prior"].n)
                 if fac["prior"][i] != 1.0}
        return Reweighting(image=fac["image"], gnss=np.repeat(fac["gnss"][:, None], 3, 1),
                           imu=np.repeat(fac["imu"][:, None], 3, 1), gcp=np.repeat(fac["gcp"][:, None], 3, 1),
                           geodetic=fac["geodetic"] if g["geodetic"].n else None, prior=prior, start=start,
                           fixed=dict(self.fixed), estimability=self.estimability)

    def adjust(self, final: bool = False, influence: bool = True):
        """Re-adjust from the last solution with the current factors; computes the statistics (with the
        residuals of this adjustment and, without ``influence``, the redundancy of the previous one)."""
        opts = self.options if final else self.fast
        rw = self._reweighting(self.result)
        self.internals = None  # free the last linearisation before the next
        if influence:
            self.influence = None
        try:
            try:
                self.result, self.internals = adjust_internal(self.block, opts, rw)
            except ConvergenceError as first_failure:
                # gross two-ray tie points (once per block): left out, and the adjustment again
                pre = prescreen_two_ray_points(self.block, opts, rw) if self.prescreen_info is None else None
                if pre is None or not len(pre.rows):
                    raise
                saved = (self.prescreen_info, [(R.accepted.copy(), R.base.copy()) for R in self.rows.values()],
                         list(self.rejected), set(self.never_readmit))
                self.prescreen_info = pre.summary()
                self._record_prescreen(pre)
                try:
                    self.result, self.internals = adjust_internal(self.block, opts, self._reweighting(pre.start))
                except (AdjustmentError, np.linalg.LinAlgError):
                    # the pre-screening did not help: undone, and the first failure is the one to report
                    self.prescreen_info, accepted, self.rejected, self.never_readmit = saved
                    for R, (a, b) in zip(self.rows.values(), accepted):
                        R.accepted[:], R.base[:] = a, b
                    raise first_failure from None
                self._log("pre-screening of two-ray tie points", len(pre.rows))
        except AdjustmentError as e:  # say where in the quality control it failed
            last = self.log[-1]["action"] if self.log else "the first adjustment"
            msg = (f"in quality-control round {self.round} (after: {last}; {len(self.rejected)} observation(s) "
                   f"rejected so far): {e}")
            try:
                err = type(e)(msg)
            except TypeError:
                err = AdjustmentError(msg)
            raise err from None
        if influence:
            self.influence = compute_influence(self.internals, opts.covariance_method)
            self.stats = self._statistics()
        else:
            self._update_residuals()

    def run(self) -> AdjustmentResult:
        t0 = time.perf_counter()
        o = self.options
        self.result = None
        first, internals, pre = self._first_adjustment()
        # the estimability analysis of the first adjustment holds for every re-adjustment (its constraints
        # stay the same while observations are rejected and reweighted; bundle re-analyses if they no longer
        # make the block regular)
        self.estimability = internals.estimability
        self._init_rows(first, internals)
        if pre is not None:
            self._record_prescreen(pre)
        self.result, self.internals = first, internals
        self.influence = compute_influence(internals, self.fast.covariance_method)
        self.stats = self._statistics()
        self._log("adjustment", 0)
        self.first_rows = {n: s.in_problem.copy() for n, s in self.stats.items()}
        if o.vce and self.vce_labels:
            est = self._robust_estimates()
            if np.any(self._grossly_off(est)):
                self._apply_vce(np.where(self._grossly_off(est), est, 1.0))
                self.round += 1
                self.adjust()
                self._log("vce (robust start)", int(self.vce_estimated.sum()), factors=self._vce_factors())
        if o.snooping and o.danish != DanishMode.OFF:
            n_fail = self._failing().total
            n_tested = sum(int(np.sum(self.rows[g].accepted & self.stats[g].in_problem)) for g in o.snooping_groups)
            if o.danish == DanishMode.ON or n_fail > max(o.danish_auto_min, o.danish_auto_fraction * n_tested):
                self._danish(n_fail, n_tested)
            else:
                self.danish_info = {"ran": False, "n_failing_first_test": n_fail, "n_tested": n_tested}
        while True:
            self._snoop_and_vce()
            if not (o.drop_aps and self._drop_one_ap()):
                break
        self.adjust(final=True)
        if o.vce:
            self.vce_final = self._vce_estimates()
        self._log("final", 0)
        res = self.result
        res.quality = self._report()
        res.timing_s = dict(res.timing_s, quality=time.perf_counter() - t0)
        return res

    def _first_adjustment(self):
        """The adjustment with the a-priori weights; when it does not converge, again without the gross two-ray
        tie points (adjustment.quality_prescreen), from the multi-ray solution."""
        try:
            return (*adjust_internal(self.block, self.fast, Reweighting()), None)
        except ConvergenceError as e:
            pre = prescreen_two_ray_points(self.block, self.fast)
            if pre is None or not len(pre.rows):
                raise
            f = np.ones(len(self.block.observations))
            f[pre.rows] = 0.0
            try:
                first, internals = adjust_internal(self.block, self.fast, Reweighting(image=f, start=pre.start))
            except (AdjustmentError, np.linalg.LinAlgError):
                raise e from None  # the pre-screening did not help: the first failure is the one to report
            self.prescreen_info = pre.summary()
            return first, internals, pre

    def _record_prescreen(self, pre) -> None:
        """The two-ray points the pre-screening left out, as rejections of round 0 (never re-admitted)."""
        R = self.rows["image"]
        sig = np.asarray(self.block.observations.sigma_mm, float)
        for k, i in enumerate(pre.rows):
            R.base[i] = 1.0 / sig[i] ** 2
            R.accepted[i] = False
            c = int(np.argmax(np.abs(pre.v_mm[k]))) if np.all(np.isfinite(pre.v_mm[k])) else 0
            self.rejected.append({"group": "image", "row": int(i), "observation": R.labels[i],
                                  "point": self.block.point_ids[R.point[i]], "image": self.block.image_ids[R.image[i]],
                                  "component": R.comps[c], "round": 0,
                                  "reason": f"two-ray tie point whose rays miss by {pre.normalised[k]:.0f} sigma in "
                                            f"the multi-ray solution (pre-screening: the first adjustment did not "
                                            f"converge)",
                                  "w_at_rejection": float("nan"), "v_at_rejection": float(pre.v_mm[k, c] * R.scale),
                                  "unit": R.unit})
            self.never_readmit.add(("image", int(i)))  # a gross error

    def _init_rows(self, res: AdjustmentResult, I: Internals) -> None:
        b, P, o = self.block, I.problem, self.options
        obs = b.observations
        oi, op = np.asarray(obs.image_index, int), np.asarray(obs.point_index, int)
        n = len(obs)
        m = len(b.pos.image_index) if b.pos is not None else 0
        gi = np.asarray(b.ground.point_index, int)
        L = P.layout
        self.global_names = list(L.names)
        self.control_ray = np.isin(op, np.flatnonzero(np.isin(res.point_status, ["control", "fixed"])))
        self.has_control = bool(np.isin(res.point_status, ["control", "fixed"]).any())
        self.global_kinds = list(L.kinds)
        strip_of_image = -np.ones(len(b.image_ids), int)
        if b.pos is not None:
            strip_of_image[np.asarray(b.pos.image_index, int)] = np.asarray(b.pos.strip, int)

        def base(n_rows, c, rows, w):
            a = np.zeros((n_rows, c))
            if rows.size:
                a[rows] = np.broadcast_to(np.asarray(w, float).reshape(rows.size, -1), (rows.size, c))
            return a

        lin = I.lin
        pos_img = np.asarray(b.pos.image_index, int) if b.pos is not None else np.zeros(0, int)
        geo = b.geodetic
        n_geo = len(geo) if geo is not None else 0
        geo_labels = [geo.label(i, b.point_ids) for i in range(n_geo)]
        geo_point = np.asarray(geo.point_a, int) if n_geo else np.zeros(0, int)  # its neighbourhood: the station
        self.rows = {
            "image": _Rows("image", ("x", "y"), "um", 1e3,
                           [f"{b.point_ids[p]} @ {b.image_ids[i]}" for p, i in zip(op, oi)], op, oi,
                           base(n, 2, P.obs_rows, P.obs_w), -np.ones(n, int), np.ones(n, bool), np.ones(n)),
            "gnss": _Rows("gnss", ("x", "y", "z"), "m", 1.0, [b.image_ids[i] for i in pos_img], -np.ones(m, int),
                          pos_img, base(m, 3, P.gnss_rows, P.gnss_w), -np.ones(m, int), np.ones(m, bool),
                          np.ones(m)),
            "imu": _Rows("imu", ("phi", "omega", "kappa"), "deg", DEG, [b.image_ids[i] for i in pos_img],
                         -np.ones(m, int), pos_img, base(m, 3, P.imu_rows, P.imu_w), -np.ones(m, int),
                         np.ones(m, bool), np.ones(m)),
            "gcp": _Rows("gcp", ("x", "y", "z"), "m", 1.0, [b.point_ids[p] for p in gi], gi, -np.ones(gi.size, int),
                         base(gi.size, 3, P.gcp_rows, P.gcp_w), -np.ones(gi.size, int), np.ones(gi.size, bool),
                         np.ones(gi.size)),
            "geodetic": _Rows("geodetic", ("value",), "m", 1.0, geo_labels, geo_point, -np.ones(n_geo, int),
                              base(n_geo, 1, P.geo_rows, P.geo_w), -np.ones(n_geo, int), np.ones(n_geo, bool),
                              np.ones(n_geo)),
            "prior": _Rows("prior", ("value",), "parameter unit", 1.0, list(L.names), -np.ones(len(L), int),
                           -np.ones(len(L), int), base(len(L), 1, lin["prior_index"], lin["prior_w"]),
                           -np.ones(len(L), int), np.ones(len(L), bool), np.ones(len(L))),
        }
        # variance components
        labels: list[str] = []

        def assign(R: _Rows, names: np.ndarray):
            for nm in np.unique(names):
                if nm == "":
                    continue
                if nm not in labels:
                    labels.append(nm)
                R.vce[names == nm] = labels.index(nm)

        def strip_suffix(img):
            if not o.vce_per_strip:
                return np.full(img.size, "", dtype=object)
            s = strip_of_image[img]
            return np.array([f" strip {v}" if v >= 0 else "" for v in s], dtype=object)

        R = self.rows["image"]
        if "image" in o.vce_groups:
            sig = np.round(1e3 / np.sqrt(np.maximum(R.base[:, 0], 1e-300)), 3)
            used = R.base[:, 0] > 0
            classes = np.unique(sig[used])
            nm = np.full(R.n, "", dtype=object)
            if o.vce_image_by_sigma and classes.size > 1:
                nm[used] = np.array([f"image {s:g}um" for s in sig[used]], dtype=object)
            else:
                nm[used] = "image"
            ctrl = np.zeros(R.n, bool)
            if o.vce_image_control:
                ctrl = used & self.control_ray
                nm[ctrl] = nm[ctrl] + " control"
            tie = used & ~ctrl  # (a few dozen manual rays split per strip would never reach vce_min_redundancy)
            nm[tie] = nm[tie] + strip_suffix(oi[tie])
            assign(R, nm)
        for g in ("gnss", "imu"):
            R = self.rows[g]
            if g in o.vce_groups and R.n:
                used = R.base[:, 0] > 0
                nm = np.full(R.n, "", dtype=object)
                nm[used] = g
                nm[used] = nm[used] + strip_suffix(R.image[used])
                assign(R, nm)
        R = self.rows["gcp"]
        if "gcp" in o.vce_groups and R.n:
            assign(R, np.where(np.any(R.base > 0, axis=1), "gcp", "").astype(object))
        R = self.rows["geodetic"]
        if "geodetic" in o.vce_groups and R.n:
            assign(R, np.where(R.base[:, 0] > 0, "geodetic", "").astype(object))
        R = self.rows["prior"]
        if R.n:
            kinds = np.array(self.global_kinds, dtype=object)
            nm = np.where(np.isin(kinds, AP_KINDS), "ap", "pos_prior").astype(object)
            nm[R.base[:, 0] <= 0] = ""
            for g in ("ap", "pos_prior"):
                if g not in o.vce_groups:
                    nm[nm == g] = ""
            assign(R, nm)
        self.vce_labels = labels
        self.vce_count = np.zeros(len(labels))
        for R in self.rows.values():
            ok = R.vce >= 0
            np.add.at(self.vce_count, R.vce[ok], (R.base[ok] > 0).sum(axis=1))
        self.vce_var = np.ones(len(labels))
        self.vce_estimated = np.zeros(len(labels), bool)
        self.vce_redundancy = np.zeros(len(labels))
        self.vce_final = None

    def _statistics(self) -> dict[str, _Stats]:
        I, infl = self.internals, self.influence
        P, lin = I.problem, I.lin
        out = {}
        spec = {
            "image": (P.obs_rows, -lin["image"], np.repeat(P.obs_w[:, None], 2, 1), infl.image_h, infl.image_effect),
            "gnss": (P.gnss_rows, -lin["gnss"] if "gnss" in lin else np.zeros((0, 3)), P.gnss_w, infl.gnss_h,
                     infl.gnss_effect),
            "imu": (P.imu_rows, -lin["imu"] if "imu" in lin else np.zeros((0, 3)), P.imu_w, infl.imu_h,
                    infl.imu_effect),
            "gcp": (P.gcp_rows, -lin["gcp"], P.gcp_w, infl.gcp_h, infl.gcp_effect),
            "geodetic": (P.geo_rows, -lin["geodetic"] if "geodetic" in lin else np.zeros((0, 1)), P.geo_w[:, None],
                         infl.geodetic_h, infl.geodetic_effect),
            "prior": (np.asarray(lin["prior_index"], int), -lin["prior"][:, None], lin["prior_w"][:, None],
                      infl.prior_h[:, None], np.zeros((infl.prior_h.size, 1))),
        }
        for name, (rows, v, p, h, eff) in spec.items():
            R = self.rows[name]
            c = len(R.comps)
            full = lambda a, fill=np.nan: _scatter(R.n, c, rows, a, fill)  # noqa: E731
            inp = np.zeros(R.n, bool)
            inp[rows] = True
            var = np.where(R.vce >= 0, self.vce_var[np.maximum(R.vce, 0)], 1.0)
            p0 = R.base / var[:, None]
            f = (R.danish * R.accepted)[:, None] * np.ones((1, c))
            V, Pw, Hh, Ef = full(v), full(p, 0.0), full(h), full(eff)
            r, w, mdb, ext, dbar = observation_statistics(V, Pw, np.where(inp[:, None], p0, 0.0), f, Hh, Ef,
                                                          self.delta0)
            rank = np.full(R.n, np.nan)
            Hb = infl.blocks.get(name)
            rej = inp & (f[:, 0] == 0) & (p0[:, 0] > 0)
            if Hb is not None and rej.any():
                where = -np.ones(R.n, int)
                where[rows] = np.arange(len(rows))
                w[rej] = readmission_w(V[rej], p0[rej], Hb[where[rej]])
            if Hb is not None and np.size(rows):
                rank[rows] = joint_test(np.asarray(v, float).reshape(len(rows), c), np.asarray(p, float).reshape(
                    len(rows), c), Hb)
            out[name] = _Stats(inp, V, Pw, p0, Hh, r, w, mdb, ext, dbar, rank)
        return out

    def _update_residuals(self) -> None:
        """Only the residuals of the last adjustment into the statistics (rows must not have changed)."""
        P, lin = self.internals.problem, self.internals.lin
        for name, rows, v in (("image", P.obs_rows, -lin["image"]), ("gnss", P.gnss_rows, -lin.get("gnss", 0)),
                              ("imu", P.imu_rows, -lin.get("imu", 0)), ("gcp", P.gcp_rows, -lin["gcp"]),
                              ("geodetic", P.geo_rows, -lin.get("geodetic", 0))):
            st = self.stats[name]
            inp = np.zeros(st.in_problem.size, bool)
            inp[rows] = True
            if not np.array_equal(inp, st.in_problem):
                raise RuntimeError(f"the observations in the adjustment changed during the reweighting ({name}: "
                                   f"{int(inp.sum())} now, {int(st.in_problem.sum())} before)")
            if np.size(rows):
                st.v[rows] = np.asarray(v, float).reshape(len(rows), -1)

    def _log(self, action: str, n: int, **kw) -> None:
        self.log.append({"round": self.round, "action": action, "n": int(n),
                         "sigma0": float(self.result.sigma0), **kw})

    def _snoop_and_vce(self) -> None:
        """Snooping, VCE and re-admission until the variance factors are 1 and nothing fails or comes back.

        While observations fail, the components are corrected only when the robust estimate (median |w|) says
        they are more than 10 % off; else the failing observations are rejected. Foerstner's estimate, which
        blunders would inflate, runs once nothing fails. Then every rejected observation is re-tested with its
        predicted residual under the final weights and re-admitted (once) when it passes.
        """
        o = self.options
        vce_run = 0
        while True:
            fail = self._failing() if o.snooping else _Failing({}, 0)
            if fail.total and self._snoop_rounds() >= o.max_rejection_rounds:
                self._log("snooping stopped: max_rejection_rounds reached", fail.total)
                self.stopped = True
                fail = _Failing({}, 0)
            if fail.total:
                if o.vce and self.vce_labels and vce_run < o.vce_max_iterations:
                    est = self._robust_estimates()
                    if np.any(self._grossly_off(est)):
                        self._apply_vce(np.where(self._grossly_off(est), est, 1.0))
                        vce_run += 1
                        self.round += 1
                        self.adjust()
                        self._log("vce (robust)", int(self.vce_estimated.sum()), factors=self._vce_factors())
                        continue
                n = self._reject(self._select(fail, local=o.snooping_mode == SnoopingMode.LOCAL), "w-test")
                vce_run = 0
                self.round += 1
                self.adjust()
                self._log("w-test rejections", n)
                continue
            if not self.stopped and self._readmit():
                continue
            if o.vce and self.vce_labels and vce_run < o.vce_max_iterations:
                est = self._vce_estimates()
                if np.any(np.abs(est - 1.0) > self._vce_tolerance()):
                    self._apply_vce(est)
                    vce_run += 1
                    self.round += 1
                    self.adjust()
                    self._log("vce", int(self.vce_estimated.sum()), factors=self._vce_factors())
                    continue
                self.vce_converged = True
            return

    def _snoop_rounds(self) -> int:
        return sum(1 for e in self.log if e["action"] == "w-test rejections")
