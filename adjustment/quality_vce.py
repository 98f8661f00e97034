"""Variance component estimation of the quality control (Foerstner, iterated; robust start)."""

from __future__ import annotations

import numpy as np


class _Vce:
    """The variance component steps of adjust_with_quality (mixed into quality._QC)."""

    def _vce_estimates(self) -> np.ndarray:
        """Foerstner's estimate per component (1 where not estimated) with the current weights."""
        num = np.zeros(len(self.vce_labels))
        den = np.zeros(len(self.vce_labels))
        for name, R in self.rows.items():
            s = self.stats[name]
            ok = (R.vce >= 0) & s.in_problem & R.accepted
            if not ok.any():
                continue
            pv2 = np.nansum(s.p[ok] * s.v[ok] ** 2, axis=1)
            rr = np.nansum(s.r[ok], axis=1)
            np.add.at(num, R.vce[ok], pv2)
            np.add.at(den, R.vce[ok], rr)
        self.vce_redundancy = den
        est = np.ones(len(self.vce_labels))
        self.vce_estimated = den >= max(self.options.vce_min_redundancy, 1e-9)
        est[self.vce_estimated] = num[self.vce_estimated] / den[self.vce_estimated]
        return est

    def _robust_estimates(self) -> np.ndarray:
        """Variance factors from 1.4826 x the median |w| of each component (insensitive to blunders)."""
        est = self._vce_estimates()  # also sets vce_estimated / vce_redundancy
        for name, R in self.rows.items():
            s = self.stats[name]
            ok = (R.vce >= 0) & s.in_problem & R.accepted
            for g in np.unique(R.vce[ok]):
                if not self.vce_estimated[g]:
                    continue
                sel = ok & (R.vce == g)
                wv = np.abs(s.w[sel])[np.nan_to_num(s.r[sel], nan=0.0) > 0.05]
                if wv.size >= 10:
                    est[g] = (1.4826 * np.median(wv)) ** 2
        return est

    def _apply_vce(self, est: np.ndarray) -> None:
        self.vce_var = self.vce_var * est
        self.vce_iterations += 1

    def _vce_factors(self) -> dict:
        return {lb: float(np.sqrt(v)) for lb, v in zip(self.vce_labels, self.vce_var)}

    def _vce_tolerance(self) -> np.ndarray:
        """Convergence band of every component: vce_tolerance, or a tenth of the estimate's own standard
        deviation sqrt(2 / r_g) where that is wider (a group of little redundancy need not converge further)."""
        r = np.maximum(self.vce_redundancy, 1e-9)
        return np.maximum(self.options.vce_tolerance, 0.1 * np.sqrt(2.0 / r))

    def _grossly_off(self, est: np.ndarray) -> np.ndarray:
        """Components whose robust estimate is more than 10 % and more than two of its standard deviations
        (2.33 / sqrt(n) for a median-based variance, n observations) away from 1."""
        n = np.maximum(self.vce_count, 1)
        return self.vce_estimated & (np.abs(est - 1.0) > np.maximum(0.1, 2.0 * 2.33 / np.sqrt(n)))
