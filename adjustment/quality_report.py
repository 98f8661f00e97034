"""The quality report: per group counts and reliability, rejections, variance components and the tests of
the additional parameters."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .intersection import intersect_points
from .jacobians import image_model
from .quality_stats import AP_KINDS, UNCONTROLLED, GroupQuality
from .rotation import rotation_derivatives, rotation_from_angles


@dataclass
class QualityReport:
    """Everything the quality control found: per-group figures, rejections, variance components, AP tests."""

    alpha: float
    critical_w: float
    delta0: float
    groups: dict[str, GroupQuality]
    rejected: list[dict]  # one per rejected (or dropped) observation, in rejection order
    variance_components: list[dict]
    additional_parameters: list[dict]
    t_critical: float
    high_correlations: list[dict]
    redundancy_sum: float  # sum of the redundancy numbers of the weighted observations (= n - u)
    log: list[dict] = field(default_factory=list)
    settings: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-serialisable counts per group, variance components, AP tests and the worst reliabilities."""
        groups = {}
        worst = []
        for name, g in self.groups.items():
            if len(g) == 0:
                continue
            used = g.status == "used"
            r = g.redundancy[used]
            w = np.abs(g.w[used])
            ext = g.ext_point_m[used]
            mdb = g.mdb[used]
            groups[name] = {
                "unit": g.unit, "n": len(g), "n_used": int(used.sum()),
                "n_rejected": int(np.sum(g.status == "rejected")),
                "n_dropped": int(np.sum(g.status == "dropped")),
                "n_not_used": int(np.sum(~np.isin(g.status, ["used", "rejected", "dropped"]))),
                "redundancy": _f(np.nansum(r)), "mean_redundancy": _f(np.nanmean(r)) if r.size else None,
                "min_redundancy": _f(np.nanmin(r)) if np.isfinite(r).any() else None,
                "n_uncontrolled": int(np.sum(np.nanmin(np.where(np.isfinite(r), r, 1.0), axis=1) < UNCONTROLLED))
                if r.size else 0,
                "max_abs_w": _f(np.nanmax(w)) if np.isfinite(w).any() else None,
                "mean_mdb": _f(np.nanmean(mdb)) if np.isfinite(mdb).any() else None,
                "max_mdb": _f(np.nanmax(mdb)) if np.isfinite(mdb).any() else None,
                "max_ext_point_m": _f(np.nanmax(ext)) if np.isfinite(ext).any() else None,
            }
            if name == "prior":
                if not np.isin(g.status, ["used", "rejected"]).any():
                    del groups[name]  # no prior on any estimated parameter
                continue
            e = np.where(np.isfinite(g.ext_point_m), g.ext_point_m, -1.0).max(axis=1)
            for i in np.argsort(-e)[:10]:
                if e[i] > 0:
                    c = int(np.nanargmax(g.ext_point_m[i]))
                    worst.append({"group": name, "observation": g.labels[i], "component": g.components[c],
                                  "redundancy": _f(g.redundancy[i, c]), "mdb": _f(g.mdb[i, c]), "unit": g.unit,
                                  "ext_point_m": _f(g.ext_point_m[i, c])})
        worst.sort(key=lambda d: -d["ext_point_m"])
        return {
            "settings": self.settings,
            "critical_w": _f(self.critical_w), "delta0": _f(self.delta0),
            "fiducials": "snooped in the inner_orientation stage (its fiducials.csv), not in the adjustment",
            "groups": groups,
            "n_rejected": sum(1 for d in self.rejected if d["reason"] != "point lost its rays"),
            "n_dropped": sum(1 for d in self.rejected if d["reason"] == "point lost its rays"),
            "rejected": [{k: (_f(v) if isinstance(v, (float, np.floating)) else v) for k, v in d.items()}
                         for d in self.rejected[:50]],
            "variance_components": self.variance_components,
            "additional_parameters": self.additional_parameters, "t_critical": _f(self.t_critical),
            "high_correlations": self.high_correlations,
            "redundancy_sum": _f(self.redundancy_sum),
            "worst_external_reliability": worst[:10],
            "log": self.log,
        }


def _f(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None



class _Reporting:
    """The additional-parameter tests and the report of adjust_with_quality (mixed into quality._QC)."""

    def _ap_tests(self) -> tuple[list[dict], list[dict], float, np.ndarray]:
        res, L = self.result, self.internals.problem.layout
        free = np.flatnonzero(L.free)
        Qgg = self.influence.Qgg
        s2 = res.sigma0**2 if self.options.posterior_scaling else 1.0
        sig = np.sqrt(s2 * np.maximum(np.diag(Qgg), 0.0)) if free.size else np.zeros(0)
        df = max(res.redundancy, 1)
        from scipy import stats  # here, not at the top: it adds 0.6 s to every command's start
        tcrit = float(stats.t.ppf(1.0 - self.options.ap_alpha / 2.0, df))
        aps = []
        for c, i in enumerate(free):
            if L.kinds[i] in AP_KINDS:
                t = abs(float(res.global_values[i])) / sig[c] if sig[c] > 0 else np.inf
                aps.append({"name": L.names[i], "value": float(res.global_values[i]), "sigma": float(sig[c]),
                            "t": float(t), "significant": bool(t > tcrit), "status": "estimated", "column": c})
        for name, st in self.fixed.items():
            i = L.names.index(name)
            aps.append({"name": name, "value": float(res.global_values[i]), "sigma": 0.0, "t": None,
                        "significant": False, "status": st, "column": -1})
        corr = []
        if free.size:
            d = np.sqrt(np.maximum(np.diag(Qgg), 1e-300))
            C = Qgg / np.outer(d, d)
            a, b = np.nonzero(np.triu(np.abs(C) > self.options.ap_max_correlation, 1))
            for x, y in zip(a, b):
                corr.append({"a": L.names[free[x]], "b": L.names[free[y]], "correlation": float(C[x, y]),
                             "involves_ap": bool(L.kinds[free[x]] in AP_KINDS or L.kinds[free[y]] in AP_KINDS)})
        return aps, corr, tcrit, free

    def _drop_one_ap(self) -> bool:
        """Fix the most over-correlated AP, else the least significant one; False when every AP passes."""
        aps, corr, tcrit, _ = self._ap_tests()
        t_of = {a["name"]: a["t"] for a in aps if a["status"] == "estimated"}
        bad = [c for c in corr if c["a"] in t_of or c["b"] in t_of]
        if bad:
            c = max(bad, key=lambda c: abs(c["correlation"]))
            pair = [n for n in (c["a"], c["b"]) if n in t_of]
            name = min(pair, key=lambda n: t_of[n])
            self.fixed[name] = "correlated"
            why = f"|correlation| {abs(c['correlation']):.3f} with {c['b'] if name == c['a'] else c['a']}"
        else:
            weak = [a for a in aps if a["status"] == "estimated" and not a["significant"]]
            if not weak:
                return False
            a = min(weak, key=lambda a: a["t"])
            name = a["name"]
            self.fixed[name] = "insignificant"
            why = f"t = {a['t']:.2f} <= {tcrit:.2f}"
        self.round += 1
        self.adjust()
        self._log(f"fixed {name} ({why})", 1)
        return True

    def _report(self) -> QualityReport:
        b = self.block
        groups = {}
        dropped_now = []
        for name, R in self.rows.items():
            s = self.stats[name]
            first = self.first_rows[name]
            status = np.full(R.n, "not used", dtype=object)
            status[s.in_problem & R.accepted] = "used"
            status[~R.accepted] = "rejected"
            lost = first & ~s.in_problem & R.accepted
            status[lost] = "dropped"
            ps = self.result.point_status
            if name == "image":
                chk = np.isin(np.asarray(b.observations.point_index, int), np.flatnonzero(ps == "check"))
                status[chk & (status == "not used")] = "check ray"
            if name == "gcp" and R.n:
                role = ps[R.point]
                status[(role == "check") & (status == "not used")] = "check point"
                status[(role == "fixed") & (status == "not used")] = "fixed control"
            if name == "geodetic" and R.n:
                role = np.asarray(self.result.geodetic_status, dtype=object)
                off = (status == "not used") & ~np.isin(role, ["used", "rejected"])
                status[off] = role[off]
            for i in np.flatnonzero(lost):
                dropped_now.append({"group": name, "row": int(i), "observation": R.labels[i],
                                    "point": b.point_ids[R.point[i]] if R.point[i] >= 0 else "",
                                    "image": b.image_ids[R.image[i]] if R.image[i] >= 0 else "", "component": "",
                                    "reason": "point lost its rays", "round": None, "w_at_rejection": None,
                                    "v_at_rejection": None, "unit": R.unit})
            var = np.where(R.vce >= 0, self.vce_var[np.maximum(R.vce, 0)], 1.0)
            with np.errstate(divide="ignore"):
                sigma = np.where(s.p0 > 0, 1.0 / np.sqrt(np.where(s.p0 > 0, s.p0, 1.0)), np.nan) * R.scale
            wf = np.where(R.base[:, 0] > 0, R.accepted / var, 0.0)
            scale = R.scale
            groups[name] = GroupQuality(
                name=name, unit=R.unit, components=R.comps, labels=list(R.labels),
                point=[b.point_ids[p] if p >= 0 else "" for p in R.point],
                image=[b.image_ids[i] if i >= 0 else "" for i in R.image], status=status.astype(str),
                sigma=sigma, v=s.v * scale, redundancy=np.where(status[:, None] == "used", s.r, np.nan),
                w=np.where(s.in_problem[:, None], s.w, np.nan), mdb=s.mdb * scale, ext_point_m=s.ext,
                ext_factor=s.dbar, weight_factor=wf,
                vce_group=[self.vce_labels[g] if g >= 0 else "" for g in R.vce])
        self._residuals_of_lost_points(groups["image"])
        # final residuals and w of the rejected observations
        for d in self.rejected:
            g = groups[d["group"]]
            c = g.components.index(d["component"])
            d["v_final"] = float(g.v[d["row"], c])
            d["w_final"] = float(self.stats[d["group"]].w[d["row"], c])
            d["sigma"] = float(self.rows[d["group"]].scale / np.sqrt(self.stats[d["group"]].p0[d["row"], c])) \
                if self.stats[d["group"]].p0[d["row"], c] > 0 else None
        rejected = self.rejected + dropped_now
        for d in dropped_now:
            d.update(v_final=None, w_final=None, sigma=None)
        # variance components
        vc = []
        est = self.vce_final if self.vce_final is not None else np.ones(len(self.vce_labels))
        for gi_, lb in enumerate(self.vce_labels):
            n_obs, unit, sig0 = self._component_info(gi_)
            r = float(self.vce_redundancy[gi_])
            vc.append({"group": lb, "unit": unit, "n": n_obs, "redundancy": r,
                       "sigma_apriori": sig0, "sigma_estimated": sig0 * float(np.sqrt(self.vce_var[gi_])),
                       "factor": float(np.sqrt(self.vce_var[gi_])),
                       "last_estimate": float(est[gi_]),
                       "relative_precision": float(np.sqrt(1.0 / (2.0 * r))) if r > 0 else None,
                       "estimated": bool(self.vce_estimated[gi_]),
                       "note": "" if self.vce_estimated[gi_] else
                       f"redundancy {r:.1f} < vce_min_redundancy {self.options.vce_min_redundancy:g}: a-priori "
                       f"sigma kept"})
        aps, corr, tcrit, _ = self._ap_tests()
        for a in aps:
            a.pop("column", None)
        red_sum = 0.0
        for name in self.rows:
            s = self.stats[name]
            red_sum += float(np.nansum(np.where(s.p > 0, s.r, 0.0)))
        # the minimal constraints and weak-direction priors (not tested: they define the datum)
        cw = self.internals.lin.get("constraint_w", np.zeros(0))
        red_sum += float(np.sum(1.0 - cw * self.influence.constraint_h)) if cw.size else 0.0
        o = self.options
        settings = {"snooping": o.snooping, "alpha": o.snooping_alpha, "mode": str(o.snooping_mode),
                    "groups": list(o.snooping_groups), "danish": str(o.danish), "danish_run": self.danish_info,
                    "prescreen": self.prescreen_info,
                    "vce": o.vce, "vce_groups": list(o.vce_groups), "vce_iterations": self.vce_iterations,
                    "vce_converged": bool(self.vce_converged) if o.vce else None,
                    "reliability_power": o.reliability_power, "drop_aps": o.drop_aps, "rounds": self.round}
        return QualityReport(alpha=o.snooping_alpha, critical_w=self.k, delta0=self.delta0, groups=groups,
                             rejected=rejected, variance_components=vc, additional_parameters=aps,
                             t_critical=tcrit, high_correlations=corr, redundancy_sum=red_sum, log=self.log,
                             settings=settings)

    def _residuals_of_lost_points(self, G: GroupQuality) -> None:
        """Residuals (um) of the rejected and dropped rays whose point left the adjustment, against the point
        intersected from all its rays with the final orientations (no w-value: nothing tests them)."""
        b, res, P = self.block, self.result, self.internals.problem
        obs = b.observations
        rows = np.flatnonzero(np.isin(G.status, ["rejected", "dropped"]) & ~np.all(np.isfinite(G.v), axis=1))
        if rows.size == 0:
            return
        pts = np.unique(np.asarray(obs.point_index, int)[rows])
        sel = np.flatnonzero(np.isin(obs.point_index, pts))
        L = P.layout
        ap = res.global_values[L.ap_idx] if L.ap_idx.size else np.zeros(0)
        interior = res.global_values[L.interior_idx] if L.interior_idx is not None else np.zeros(3)
        oi, op = np.asarray(obs.image_index, int)[sel], np.asarray(obs.point_index, int)[sel]
        X, _ = intersect_points(oi, op, obs.xy_film_mm[sel], obs.sigma_mm[sel], len(b.point_ids), res.centers_m,
                                res.angles_rad, res.convention, P.camera, P.aps, ap, interior)
        R = rotation_from_angles(*res.angles_rad.T, conv=res.convention)
        dR = rotation_derivatives(*res.angles_rad.T, conv=res.convention)
        k = np.flatnonzero(np.isin(sel, rows))
        ok = np.all(np.isfinite(X[op[k]]), axis=1)
        k = k[ok]
        if k.size == 0:
            return
        J = image_model(P.camera, P.aps, ap, interior, res.centers_m[oi[k]], R[oi[k]],
                        tuple(d[oi[k]] for d in dR), X[op[k]])
        G.v[sel[k]] = (J.xy_film_mm - obs.xy_film_mm[sel[k]]) * 1e3

    def _component_info(self, g: int) -> tuple[int, str, float]:
        """(number of observations, unit, median a-priori sigma in the unit) of a variance component."""
        n, sig, unit = 0, [], ""
        for name, R in self.rows.items():
            sel = (R.vce == g) & (R.base[:, 0] > 0)
            if sel.any():
                n += int(sel.sum())
                sig.append(R.scale / np.sqrt(R.base[sel, 0]))
                unit = R.unit if name != "prior" else "prior sigma"
        s = float(np.median(np.concatenate(sig))) if sig else float("nan")
        return n, unit, s
