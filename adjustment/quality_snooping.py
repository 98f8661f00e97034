"""Data snooping (Baarda) and the Danish reweighting of the quality control: which observations fail, which
are rejected in a round, which are readmitted."""

from __future__ import annotations

import numpy as np

from .quality_stats import (DANISH_REJECT, DANISH_SETTLED, DANISH_STABLE, GLOBAL_KEY, MIN_TESTABLE, _Failing,
                            danish_weight)


class _Snooping:
    """The snooping steps of adjust_with_quality (mixed into quality._QC)."""

    def _failing(self, est: np.ndarray | None = None, groups=None) -> "_Failing":
        """Mask per snooped group of the accepted observations whose |w| exceeds the critical value (with the
        w-values scaled to variance factors ``est`` about to be applied)."""
        out, ws = {}, {}
        for g in (self.options.snooping_groups if groups is None else groups):
            s, R = self.stats[g], self.rows[g]
            wmax = s.obs_w()
            if est is not None and est.size:
                wmax = wmax / np.sqrt(np.where(R.vce >= 0, est[np.maximum(R.vce, 0)], 1.0))
            out[g] = R.accepted & s.in_problem & np.isfinite(wmax) & (wmax > self.k)
            ws[g] = np.where(np.isfinite(s.rank), s.rank, 0.0) if s.rank is not None else wmax
        return _Failing(out, sum(int(m.sum()) for m in out.values()), ws)

    def _danish(self, n_fail: int, n_tested: int) -> None:
        """Iterative reweighting (Danish method) of the danish_groups, then rejection of what still fails.

        The statistic is w_D = v sqrt(p0) / sqrt(r0) with r0 the redundancy numbers of the full-weight adjustment
        before the reweighting (as in the classical method; with the current ones, two rays of a point that are
        both down-weighted would look consistent again and the weights would oscillate). Rays of control points
        are left to the snooping: their residuals carry errors of the control itself.
        """
        o = self.options
        groups = self._danish_groups()
        r0 = {g: self.stats[g].r.copy() for g in groups}

        def eligible(g):
            R, st = self.rows[g], self.stats[g]
            m = R.accepted & st.in_problem
            return m & ~self.control_ray if g == "image" else m

        def w_d(g):
            st = self.stats[g]
            with np.errstate(invalid="ignore", divide="ignore"):
                w = np.where(r0[g] > MIN_TESTABLE, np.abs(st.v) * np.sqrt(st.p0) / np.sqrt(r0[g]), np.nan)
            out = np.full(w.shape[0], np.nan)
            ok = np.any(np.isfinite(w), axis=1)
            out[ok] = np.nanmax(w[ok], axis=1)
            return out

        it, n_changed = 0, -1
        n_eligible = sum(int(eligible(g).sum()) for g in groups)
        for it in range(1, o.danish_max_iterations + 1):
            n_changed = 0
            for g in groups:
                R = self.rows[g]
                f = np.where(eligible(g), danish_weight(w_d(g), o.danish_c), 1.0)
                n_changed += int(np.sum(np.abs(f - R.danish) > DANISH_STABLE))
                R.danish = f
            if n_changed <= DANISH_SETTLED * n_eligible:
                break
            self.round += 1
            self.adjust(influence=False)  # w_D needs the residuals only
            self._log("danish", sum(int(np.sum(self.rows[g].danish < 1)) for g in groups), n_changed=n_changed)
        masks, ws = {}, {}
        for g in groups:
            ws[g] = w_d(g)
            # only the clear ones: the borderline are left to the snooping, which identifies them better
            masks[g] = eligible(g) & np.isfinite(ws[g]) & (ws[g] > self.k) & (self.rows[g].danish < DANISH_REJECT)
        picked = self._select(_Failing(masks, sum(int(m.sum()) for m in masks.values()), ws), local=True)
        self._reject(picked, "danish")
        for g in self.rows:
            self.rows[g].danish[:] = 1.0
        self.danish_info = {"ran": True, "groups": groups, "iterations": it,
                            "converged": n_changed <= DANISH_SETTLED * n_eligible,
                            "n_failing_first_test": n_fail, "n_tested": n_tested,
                            "n_rejected": int(sum(m.sum() for m in picked.values()))}
        self.round += 1
        self.adjust()
        self._log("danish rejections", self.danish_info["n_rejected"])

    def _danish_groups(self) -> list[str]:
        """The reweighted groups: danish_groups that are snooped, without the GNSS when no ground control holds
        the datum (a block held by its GNSS alone: the reweighting would free the datum with them, as their
        small redundancy numbers make every w_D large; the snooping still tests them one at a time)."""
        groups = [g for g in self.options.danish_groups if g in self.options.snooping_groups]
        if "gnss" in groups and not self.has_control:
            groups.remove("gnss")
        return groups

    def _select(self, fail: "_Failing", local: bool) -> dict:
        """The failing observations to reject now: the worst of the block, or the worst of every neighbourhood
        (no larger failing |w| among the observations sharing its image or its point)."""
        cand = []
        for g, mask in fail.masks.items():
            idx = np.flatnonzero(mask)
            if idx.size:
                R = self.rows[g]
                cand.append((g, idx, fail.w[g][idx], R.image[idx], R.point[idx]))
        picked = {g: np.zeros(self.rows[g].n, bool) for g in fail.masks}
        if not cand:
            return picked
        if not local:
            g, idx, w, _, _ = max(cand, key=lambda c: c[2].max())
            picked[g][idx[np.argmax(w)]] = True
            return picked
        n_img, n_pt = len(self.block.image_ids), len(self.block.point_ids)
        best_img, best_pt = np.zeros(n_img + 1), np.zeros(n_pt + 1)
        for _, _, w, im, pt in cand:
            np.maximum.at(best_img, np.where(im >= 0, im, n_img), w)
            np.maximum.at(best_pt, np.where(pt >= 0, pt, n_pt), w)
        # POS and control residuals spread through shifts, drifts and the datum: per round only the worst of
        # the GNSS, of the IMU, and of the control (GCP coordinates and the image rays of control points)
        best_key: dict[str, float] = {}
        keys = []
        for g, idx, w, im, pt in cand:
            key = np.full(idx.size, GLOBAL_KEY.get(g, ""), dtype=object)
            if g == "image":
                key[self.control_ray[idx]] = "control"
            keys.append(key)
            for kname in set(key) - {""}:
                best_key[kname] = max(best_key.get(kname, 0.0), float(w[key == kname].max()))
        for (g, idx, w, im, pt), key in zip(cand, keys):
            ok = ((im < 0) | (w >= best_img[np.maximum(im, 0)])) & ((pt < 0) | (w >= best_pt[np.maximum(pt, 0)]))
            glob = key != ""
            if glob.any():
                ok[glob] &= w[glob] >= np.array([best_key[kk] for kk in key[glob]])
            picked[g][idx[ok]] = True
        if "image" in picked:
            for i in np.flatnonzero(picked["image"]):
                for j, rho in self._inseparable(i):
                    if not picked["image"][j]:
                        picked["image"][j] = True
                        self._partner[("image", j)] = (self.rows["image"].labels[i], rho)
        return picked

    def _inseparable(self, i: int) -> list[tuple[int, float]]:
        """Rays of the same point whose w-test correlates with the failing coordinate(s) of image row i by more
        than snooping_max_correlation (Q_vv(i, j) = -a_i^T Q_xx a_j)."""
        infl, P, st = self.influence, self.internals.problem, self.stats["image"]
        ba = P.obs_rows[infl.pair_a]
        lo, hi = np.searchsorted(ba, [i, i + 1])
        if hi <= lo:
            return []
        with np.errstate(invalid="ignore", divide="ignore"):
            qi = 1.0 / st.p[i] - st.h[i]
            fail_c = np.flatnonzero(np.abs(st.w[i]) > self.k) if np.isfinite(st.w[i]).any() else []
        out = []
        for idx in range(lo, hi):
            j = int(P.obs_rows[infl.pair_b[idx]])
            if not (self.rows["image"].accepted[j] and st.in_problem[j]):
                continue
            with np.errstate(invalid="ignore", divide="ignore"):
                qj = 1.0 / st.p[j] - st.h[j]
                rho = -infl.pair_h[idx] / np.sqrt(np.outer(qi, qj))
            ok = (st.r[i] > MIN_TESTABLE)[:, None] & (st.r[j] > MIN_TESTABLE)[None, :]
            rho = np.where(ok, rho, 0.0)[list(fail_c)] if len(fail_c) else np.zeros((0, 2))
            if rho.size and np.nanmax(np.abs(rho)) >= self.options.snooping_max_correlation:
                out.append((j, float(rho.flat[np.nanargmax(np.abs(rho))])))
        return out

    def _reject(self, picked: dict, reason: str) -> int:
        n = 0
        for g, mask in picked.items():
            R, s = self.rows[g], self.stats[g]
            for i in np.flatnonzero(mask):
                w = s.w[i]
                c = int(np.nanargmax(np.abs(w)))
                self.rejected.append({"group": g, "row": int(i), "observation": R.labels[i],
                                      "point": self.block.point_ids[R.point[i]] if R.point[i] >= 0 else "",
                                      "image": self.block.image_ids[R.image[i]] if R.image[i] >= 0 else "",
                                      "component": R.comps[c], "round": self.round + 1,
                                      "reason": reason if (g, i) not in self._partner else
                                      f"{reason}: not separable from {self._partner[(g, i)][0]} (correlation of "
                                      f"the w-tests {self._partner[(g, i)][1]:+.3f})",
                                      "w_at_rejection": float(w[c]),
                                      "v_at_rejection": float(s.v[i, c] * R.scale), "unit": R.unit})
                R.accepted[i] = False
                n += 1
        return n

    def _readmit(self) -> bool:
        """Re-admit (once) the rejected observations whose standardised predicted residual now passes."""
        back = []
        for d in self.rejected:
            g, i = d["group"], d["row"]
            key = (g, i)
            if key in self.readmitted or key in self.never_readmit or self.rows[g].accepted[i]:
                continue
            st = self.stats[g]
            if not st.in_problem[i]:
                continue
            w = np.abs(st.w[i])
            if np.isfinite(w).any() and np.nanmax(w) <= self.k:
                back.append(d)
        if not back:
            return False
        for d in back:
            self.rows[d["group"]].accepted[d["row"]] = True
            self.readmitted[(d["group"], d["row"])] = dict(d, w_predicted=float(np.nanmax(np.abs(
                self.stats[d["group"]].w[d["row"]]))))
        ids = {id(d) for d in back}
        self.rejected = [d for d in self.rejected if id(d) not in ids]
        self.round += 1
        self.adjust()
        self._log("re-admitted", len(back))
        return True
