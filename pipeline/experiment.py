"""`filmtri experiment control-plans PROJECT`: the seed's section 4 on the user's own block.

The adjustment (the stage's options, data snooping and variance components included) is run for GCPs at the
4 corners / 2 diagonal corners / 1 centre / none, each with the calibrated POS (when the project gives a
calibration) and the uncalibrated POS with self-calibration, and the seed's Table 2 is written for this
block, with the combinations each run constrained (not estimable: fixed; weak: weak_parameters), with the recommendation the seed draws: how many GCPs the block
needs to meet a map-scale tolerance from an editable table of specifications."""

from __future__ import annotations

import tomllib
from pathlib import Path

from adjustment.errors import AdjustmentError as MathAdjustmentError
from adjustment.quality import adjust_with_quality

from .artifacts import SUMMARY
from .atomic import staged_folder, write_json_atomic, write_text_atomic
from .errors import InputError
from .runner import Runner
from .stages.adjustment_stage import AdjustmentConf, load_block, load_calibration, options_from_conf

PLANS = (("corners4", 4), ("diagonal2", 2), ("centre1", 1), ("none", 0))

# The specifications the seed quotes (its refs. 20 and 21): largest check-point residual allowed, in metres.
DEFAULT_TOLERANCES = """\
# Largest check-point residuals allowed by a mapping specification (m). Edit or extend, then pass the file
# with --tolerances. The first two rows are the ones the seed paper quotes (section 4.3).
[[tolerance]]
name = "1:500 flat (GB 7930-87)"
map_scale = 500
terrain = "flat"
max_xy_m = 0.25
max_z_m = 0.30

[[tolerance]]
name = "1:10,000 high mountains (GB/T 13990-92)"
map_scale = 10000
terrain = "mountainous"
max_xy_m = 4.0
max_z_m = 2.2
"""

COLUMNS = ("gcps", "pos", "sigma0_um", "n_check", "check_max_x_m", "check_max_y_m", "check_max_xy_m",
           "check_max_z_m", "check_rmse_x_m", "check_rmse_y_m", "check_rmse_xy_m", "check_rmse_z_m",
           "theoretical_x_m", "theoretical_y_m", "theoretical_xy_m", "theoretical_z_m")


def read_tolerances(path: Path | None) -> list[dict]:
    """The tolerance table (TOML [[tolerance]] rows) from a file, or the default one."""
    text = DEFAULT_TOLERANCES if path is None else Path(path).read_text()
    try:
        rows = tomllib.loads(text).get("tolerance", [])
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"not valid TOML: {e}", path) from None
    for i, r in enumerate(rows):
        missing = [k for k in ("name", "max_xy_m", "max_z_m") if k not in r]
        if missing:
            raise InputError(f"[[tolerance]] row {i + 1} lacks {', '.join(missing)}", path)
    return rows


def recommend(table: list[dict], tolerances: list[dict]) -> list[dict]:
    """For each specification, the fewest GCPs whose uncalibrated self-calibrating run meets it."""
    out = []
    for tol in tolerances:
        ok = [r for r in table if r["pos"] == "uncalibrated" and r["n_check"] > 0
              and r["check_max_xy_m"] is not None and r["check_max_xy_m"] <= tol["max_xy_m"]
              and r["check_max_z_m"] <= tol["max_z_m"]]
        best = min(ok, key=lambda r: r["gcps"]) if ok else None
        out.append({"specification": tol["name"], "max_xy_m": tol["max_xy_m"], "max_z_m": tol["max_z_m"],
                    "gcps_needed": None if best is None else best["gcps"],
                    "text": (f"{tol['name']}: {best['gcps']} full GCP(s) "
                             f"({dict((n, p) for p, n in PLANS)[best['gcps']]}) meet it with the uncalibrated POS "
                             f"and self-calibration (max check residual {best['check_max_xy_m']:.3f} m XY, "
                             f"{best['check_max_z_m']:.3f} m height)") if best else
                            f"{tol['name']}: no control plan tried meets it; add GCPs or improve the image "
                            f"measurements"})
    return out


def constrained(diagnosis: list[dict]) -> list[dict]:
    """The combinations a run constrained (not estimable: fixed; weak: per weak_parameters), from its diagnosis."""
    return [{"kind": d["kind"], "combination": d.get("combination") or ", ".join(d.get("parameters", [])),
             "action": d.get("action", ""), "reason": d.get("reason", ""), "sigma_ratio": d.get("sigma_ratio")}
            for d in diagnosis if d.get("kind") in ("not estimable", "weak")]


def _constraint_words(rows: list[dict], k: int = 4) -> str:
    null = [r["combination"] for r in rows if r["kind"] == "not estimable"]
    weak = [r for r in rows if r["kind"] == "weak"]
    parts = [f"fixed (not estimable): {', '.join(null)}"] if null else []
    if weak:
        acts = sorted({r["action"].split(" along")[0].split(" of one")[0] for r in weak})
        names = ", ".join(r["combination"].split(" with ")[0] for r in weak[:k])
        parts.append(f"{len(weak)} weak ({'; '.join(acts)}): {names}" + (", ..." if len(weak) > k else ""))
    return "; ".join(parts) or "nothing constrained"


def format_table(table: list[dict]) -> str:
    """The seed's Table 2 layout as plain text, each run followed by what it constrained."""
    head = ("GCPs", "POS", "s0 um", "chk", "max X", "max Y", "max XY", "max H", "RMS X", "RMS Y", "RMS XY",
            "RMS H", "th X", "th Y", "th XY", "th H")
    lines = [" ".join(f"{h:>8}" for h in head)]
    for r in table:
        vals = [str(r["gcps"]), r["pos"][:8]] + [
            "-" if r[c] is None else (f"{r[c]:.1f}" if c == "sigma0_um" else str(r[c]) if c == "n_check"
                                      else f"{r[c]:.3f}") for c in COLUMNS[2:]]
        lines.append(" ".join(f"{v:>8}" for v in vals))
        if r.get("error"):
            lines.append(f"{'':>17} failed: {r['error']}")
            continue
        lines.append(f"{'':>17} {_constraint_words(r.get('constrained', []))}")
        dr = r.get("check_datum_removed")
        if dr:
            lines.append(f"{'':>17} with the undetermined datum removed: RMS X {dr['check_rmse_x_m']:.3f}, "
                         f"Y {dr['check_rmse_y_m']:.3f}, H {dr['check_rmse_z_m']:.3f} m")
    return "\n".join(lines)


def control_plans(runner: Runner, tolerances_path: Path | None = None) -> dict:
    """Run the experiment; write work/<project>/experiments/control-plans/ and return its summary."""
    project = runner.project
    tolerances = read_tolerances(tolerances_path)
    runner.run(until="adjustment", include_last=False)  # the adjustment's inputs, fresh
    conf: AdjustmentConf = project.stage_conf("adjustment", AdjustmentConf)
    adj_stage = runner.by_name["adjustment"]
    upstream = {u: project.stage_dir(u) for u in adj_stage.upstream}
    norm, block, _ = load_block(project, upstream, conf)
    if block.pos is None:
        raise InputError("the control-plan experiment compares POS variants: the project has no POS file",
                         project.path)
    cal = load_calibration(project, conf, block, required=False)
    modes = (["calibrated"] if cal is not None else []) + ["uncalibrated"]
    table = []
    for plan, n in PLANS:
        for mode in modes:
            try:  # the stage's options, data snooping and variance components included
                opts = options_from_conf(conf, cal, control_plan=plan, pos_mode=mode)
                s = adjust_with_quality(block, opts).summary()
            except MathAdjustmentError as e:
                table.append({"gcps": n, "pos": mode, "plan": plan, "error": str(e),
                              **{k: None for k in COLUMNS[2:]}})
                continue
            table.append({"gcps": n, "pos": mode, "plan": plan, **{k: s.get(k) for k in COLUMNS[2:]},
                          "constrained": constrained(s.get("diagnosis", [])),
                          "check_datum_removed": s.get("check_datum_removed")})
    rec = recommend(table, tolerances)
    summary = {"table": table, "recommendation": rec, "tolerances": tolerances,
               "calibration": conf.calibration or None}
    text = format_table(table) + "\n\n" + "\n".join(r["text"] for r in rec) + "\n"
    out = project.work_dir / "experiments" / "control-plans"
    with staged_folder(out) as tmp:
        write_json_atomic(tmp / SUMMARY, summary)
        write_text_atomic(tmp / "table.txt", text)
        write_text_atomic(tmp / "tolerances.toml", DEFAULT_TOLERANCES if tolerances_path is None
                          else Path(tolerances_path).read_text())
    summary["folder"] = str(out)
    summary["text"] = text
    return summary
