"""Strip-wise adjustment: every flight strip adjusted on its own (WuCAPS function 3), the first quality step of a
block. Each strip keeps its images, the tie points seen in two or more of them, its POS rows and the surveyed
points it sees, and is adjusted with the block's options (data snooping and variance components included), so a
gross error shows in the strip that holds it, with the strip's own sigma0 and POS shift and drift.

A strip alone is a weak block: its GNSS shift is held only by the ground control it sees, its roll about the
flight line only by the IMU; the estimability analysis of each strip's adjustment says what it fixed (the
``parameters`` status). Pure maths; the caller maps the strips onto an executor (``map_fn``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .block import Block
from .errors import AdjustmentError
from .options import AdjustmentOptions
from .subset import subset_block

MIN_STRIP_IMAGES = 3  # a strip of fewer images is not adjusted alone (no redundancy in the image rays)


@dataclass
class StripResult:
    """One strip adjusted alone: figures, rejections (whole-block ids) and the POS parameters of the strip."""

    strip: int
    image_ids: list[str]
    n_points: int = 0
    n_observations: int = 0
    sigma0_um: float = float("nan")
    converged: bool = False
    iterations: int = 0
    rejected: list[dict] = field(default_factory=list)  # group, observation, component, w, v, unit
    parameters: dict = field(default_factory=dict)  # POS parameters of the strip: name -> value, sigma, status
    error: str = ""  # why the strip could not be adjusted ("" when it was)

    def summary(self) -> dict:
        """JSON-serialisable figures of the strip."""
        counts: dict[str, int] = {}
        for r in self.rejected:
            counts[r["group"]] = counts.get(r["group"], 0) + 1
        return {"strip": self.strip, "n_images": len(self.image_ids), "n_points": self.n_points,
                "n_observations": self.n_observations, "sigma0_um": self.sigma0_um, "converged": self.converged,
                "iterations": self.iterations, "n_rejected": counts, "rejected": self.rejected,
                "parameters": self.parameters, "error": self.error}


def _strip_options(options: AdjustmentOptions) -> AdjustmentOptions:
    """The block's options for one strip: no covariances beyond what the snooping needs."""
    return replace(options, covariance=False)


def _adjust_one(job: tuple[int, Block, AdjustmentOptions]) -> tuple[int, dict | str]:
    """Adjust one strip (picklable for an executor): its summary, or the error message."""
    from .quality import adjust_with_quality

    strip, part, options = job
    try:
        return strip, adjust_with_quality(part, options).summary()
    except AdjustmentError as e:
        return strip, " ".join(str(e).split())
    except (RuntimeError, ArithmeticError, np.linalg.LinAlgError) as e:
        # a strip alone is a weak block: what its quality control cannot handle (e.g. the Danish reweighting
        # leaving points with one weighted ray when two of six POS rows are swapped) is that strip's finding,
        # not the block's failure
        return strip, f"the strip's adjustment failed ({type(e).__name__}: {' '.join(str(e).split())})"


def adjust_strips(block: Block, options: AdjustmentOptions | None = None, map_fn=map) -> list[StripResult]:
    """Every strip of the block's POS (``pos.strip``) adjusted alone with ``options``; ``map_fn(fn, jobs)`` runs
    the strips (the builtin map, or an executor's map). Strips of fewer than MIN_STRIP_IMAGES images are
    reported, not adjusted. Raises AdjustmentError when the block has no POS strips."""
    options = options or AdjustmentOptions()
    if block.pos is None or len(block.pos.image_index) == 0:
        raise AdjustmentError("strip-wise adjustment needs the POS's strips (a block without POS has none)")
    pos_img = np.asarray(block.pos.image_index, int)
    strip_of = np.asarray(block.pos.strip)
    results: dict[int, StripResult] = {}
    jobs = []
    for s in sorted({int(v) for v in strip_of}):
        images = np.unique(pos_img[strip_of == s])
        res = StripResult(strip=s, image_ids=[block.image_ids[i] for i in images])
        results[s] = res
        if images.size < MIN_STRIP_IMAGES:
            res.error = f"{images.size} image(s): fewer than {MIN_STRIP_IMAGES}, not adjusted alone"
            continue
        part = subset_block(block, images)
        res.n_points, res.n_observations = len(part.block.point_ids), len(part.block.observations)
        jobs.append((s, part.block, _strip_options(options)))
    for s, out in map_fn(_adjust_one, jobs):
        res = results[s]
        if isinstance(out, str):
            res.error = out
            continue
        res.sigma0_um = float(out["sigma0_um"])
        res.converged = bool(out["converged"])
        res.iterations = int(out["iterations"])
        res.parameters = {k: v for k, v in out.get("parameters", {}).items()
                          if k.startswith(("gnss_", "imu_", "boresight", "lever_arm"))}
        q = out.get("quality") or {}
        res.rejected = [{"group": r["group"], "observation": r["observation"], "component": r.get("component", ""),
                         "w": r.get("w_at_rejection"), "v": r.get("v_at_rejection"), "unit": r.get("unit", "")}
                        for r in q.get("rejected", [])]
    return [results[s] for s in sorted(results)]
