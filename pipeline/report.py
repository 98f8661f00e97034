"""The report a photogrammetrist reads: one self-contained HTML file (plots embedded as PNG, no network) and
report/summary.json gathering every stage's figures. Plots are drawn with matplotlib (Agg)."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from adjustment.camera import ray_from_film
from adjustment.rotation import AngleConvention, rotation_from_angles

from .artifacts import adjusted, inner, read_summary
from .artifacts.imported import load_normalized

WEAK_SHOWN = 10  # weak combinations listed in the report (all are in summary.json)


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img(b64: str, alt: str) -> str:
    return f'<figure><img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}"><figcaption>' \
           f'{html.escape(alt)}</figcaption></figure>'


def _fmt(v, digits=3) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "&ndash;"
    if isinstance(v, float):
        return f"{v:.4g}" if v != 0 and abs(v) < 10 ** -digits * 10 else f"{v:.{digits}f}"
    return html.escape(str(v))


def _table(header: list[str], rows: list[list], cls: str = "") -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{c if isinstance(c, str) and c.startswith('&') else _fmt(c)}</td>"
                                    for c in r) + "</tr>" for r in rows)
    return f'<table class="{cls}"><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>'


# ------------------------------------------------------------------------------------------------ plots


def footprints(norm, centers_m: np.ndarray, angles_rad: np.ndarray, conv: str, height_m: float) -> np.ndarray:
    """Ground footprints (n_images, 4, 2) of the film format on a horizontal plane at height_m (local frame)."""
    cam = norm.camera
    hx, hy = 0.5 * cam.format_mm[0], 0.5 * cam.format_mm[1]
    corners = np.array([[-hx, hy], [hx, hy], [hx, -hy], [-hx, -hy]])
    R = rotation_from_angles(angles_rad[:, 0], angles_rad[:, 1], angles_rad[:, 2], AngleConvention(conv))
    out = np.zeros((len(centers_m), 4, 2))
    for k in range(4):
        d = ray_from_film(np.repeat(corners[k:k + 1], len(centers_m), 0), R, cam)
        t = (height_m - centers_m[:, 2]) / d[:, 2]
        out[:, k] = centers_m[:, :2] + t[:, None] * d[:, :2]
    return out


def plot_coverage(fp: np.ndarray, strips: list, gcp_xy: np.ndarray, chk_xy: np.ndarray, names: list[str]) -> str:
    """Image coverage chart: footprints by strip, GCPs and check points."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots(figsize=(8, 6))
    uniq = sorted(set(strips))
    colours = plt.cm.tab10(np.linspace(0, 1, max(len(uniq), 1)))
    for i, poly in enumerate(fp):
        c = colours[uniq.index(strips[i]) % len(colours)]
        ax.add_patch(Polygon(poly, closed=True, fill=False, edgecolor=c, lw=0.8))
        ax.text(*poly.mean(axis=0), names[i], fontsize=5, ha="center", va="center", color=c)
    if len(gcp_xy):
        ax.plot(gcp_xy[:, 0], gcp_xy[:, 1], "r^", ms=7, label="control")
    if len(chk_xy):
        ax.plot(chk_xy[:, 0], chk_xy[:, 1], "bo", ms=4, mfc="none", label="check")
    for s, c in zip(uniq, colours):
        ax.plot([], [], color=c, label=f"strip {s}")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("local X (m)")
    ax.set_ylabel("local Y (m)")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title("Image coverage")
    return _png(fig)


def _scale_bar(ax, length_plot: float, label: str) -> None:
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    x = x0 + 0.05 * (x1 - x0)
    y = y0 + 0.05 * (y1 - y0)
    ax.plot([x, x + length_plot], [y, y], "k-", lw=3)
    ax.text(x + 0.5 * length_plot, y + 0.02 * (y1 - y0), label, ha="center", fontsize=8)


def _nice(v: float) -> float:
    if not v > 0:
        return 1.0
    e = 10 ** np.floor(np.log10(v))
    return float(min((m * e for m in (1, 2, 5, 10) if m * e >= v), default=10 * e))


def plot_residual_sketch(xy: np.ndarray, d: np.ndarray, kind: list[str], title: str) -> tuple[str, str]:
    """The seed's Fig. 6: planimetric residual vectors and height residual bars with scale bars."""
    import matplotlib.pyplot as plt

    span = float(max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1]), 1.0))
    dmax = float(np.nanmax(np.abs(d))) if np.isfinite(d).any() else 1.0
    ref = _nice(dmax)
    k = 0.15 * span / ref  # plot units per metre of residual
    out = []
    for comp in ("xy", "z"):
        fig, ax = plt.subplots(figsize=(6.5, 5))
        for i in range(len(xy)):
            c = "r" if kind[i] == "control" else "b"
            if comp == "xy":
                ax.annotate("", xy=(xy[i, 0] + k * d[i, 0], xy[i, 1] + k * d[i, 1]), xytext=(xy[i, 0], xy[i, 1]),
                            arrowprops=dict(arrowstyle="->", color=c, lw=1))
            else:
                ax.plot([xy[i, 0], xy[i, 0]], [xy[i, 1], xy[i, 1] + k * d[i, 2]], color=c, lw=3)
            ax.plot(xy[i, 0], xy[i, 1], "^" if kind[i] == "control" else "o", color=c, ms=4)
        pad = 0.12 * span
        ax.set_xlim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
        ax.set_ylim(xy[:, 1].min() - pad, xy[:, 1].max() + pad)
        ax.set_aspect("equal")
        _scale_bar(ax, k * ref, f"{ref * 100:g} cm")
        ax.set_title(f"{title}: {'planimetric residual vectors' if comp == 'xy' else 'height residuals'}")
        ax.set_xlabel("local X (m)")
        ax.set_ylabel("local Y (m)")
        out.append(_png(fig))
    return out[0], out[1]


def plot_io(images: list[dict]) -> str:
    """Inner-orientation RMS residual per image."""
    import matplotlib.pyplot as plt

    ok = [r for r in images if r.get("rms_um") not in ("", None)]
    fig, ax = plt.subplots(figsize=(8, 3))
    names = [r["image"] for r in ok]
    ax.bar(range(len(ok)), [float(r["rms_um"]) for r in ok],
           color=["tab:green" if r["status"] == "ok" else "tab:red" for r in ok])
    ax.set_xticks(range(len(ok)), names, rotation=90, fontsize=6)
    ax.set_ylabel("fiducial RMS (um)")
    ax.set_title("Inner orientation residuals")
    return _png(fig)


# ------------------------------------------------------------------------------------------------ report


CSS = """body{font-family:sans-serif;margin:2em;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:0.85em}
td,th{border:1px solid #bbb;padding:2px 6px;text-align:right}th{background:#eee}
td:first-child{text-align:left}figure{display:inline-block;margin:0.5em}img{max-width:100%}
h2{border-bottom:2px solid #468;padding-bottom:2px}.warn{color:#a40}"""


def build_report(project, stage_dirs: dict[str, Path], manifests: dict[str, dict],
                 experiment: dict | None = None) -> tuple[str, dict]:
    """HTML text and the gathered summary of every stage present."""
    summaries = {s: read_summary(d) or None for s, d in stage_dirs.items()}
    parts = [f"<h1>Aerial triangulation report: {html.escape(project.name)}</h1>",
             f"<p>Project file {html.escape(str(project.path))}; CRS {html.escape(project.crs)}.</p>"]
    norm = load_normalized(stage_dirs["import"], project.path.parent) if "import" in stage_dirs else None
    adj = summaries.get("adjustment")

    # block overview
    eo = None
    if norm is not None:
        parts.append("<h2>Block overview</h2>")
        imp = summaries["import"]
        parts.append(_table(["images", "scans", "POS", "strips", "control", "check", "frame", "geoid"],
                            [[imp["n_images"], imp["n_scans"], imp["n_pos"], imp["n_strips"], imp["n_control"],
                              imp["n_check"], imp["frame"]["kind"], imp.get("geoid", "")]]))
        eo = adjusted.read_orientations(stage_dirs["adjustment"]) if "adjustment" in stage_dirs else None
        strips = {r["image"]: r["strip"] for r in norm.images}
        if eo is not None and eo.image_ids:
            centers, angles, names, conv = eo.centers_m, eo.angles_rad, eo.image_ids, eo.convention.value
        elif norm.pos:
            centers = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in norm.pos])
            angles = np.array([[float(r[k]) for k in ("phi_rad", "omega_rad", "kappa_rad")] for r in norm.pos])
            names = [r["image"] for r in norm.pos]
            conv = norm.frame.get("angles", "phi_omega_kappa")
        else:
            centers = None
        g = norm.gcps or []
        gxyz = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in g]).reshape(-1, 3)
        is_chk = np.array([r["role"] == "check" for r in g], bool)
        if centers is not None:
            zs = gxyz[np.isfinite(gxyz[:, 2]), 2]  # planimetric points have no height
            h = float(np.mean(zs)) if len(zs) else float(np.mean(centers[:, 2]) - 1000.0)
            fp = footprints(norm, centers, angles, conv, h)
            parts.append(_img(plot_coverage(fp, [strips.get(n, "") for n in names], gxyz[~is_chk, :2],
                                            gxyz[is_chk, :2], names), "Image coverage by strip; control "
                                                                       "(triangles) and check points (circles)"))

    # inner orientation
    if "inner_orientation" in stage_dirs and summaries.get("inner_orientation"):
        s = summaries["inner_orientation"]
        parts.append("<h2>Inner orientation</h2>")
        parts.append(f"<p>{s['n_ok']} of {s['n_images']} scans oriented; block RMS {_fmt(s.get('rms_um'), 2)} um "
                     f"({html.escape(str(s.get('model', '')))} model).</p>")
        if s.get("failed"):
            parts.append('<p class="warn">Excluded scans:</p>' + _table(
                ["image", "reason"], [[k, v] for k, v in s["failed"].items()]))
        rows = inner.read_images(stage_dirs["inner_orientation"])
        if rows:
            parts.append(_img(plot_io(rows), "Fiducial RMS residual per scan (green ok, red rejected)"))
            parts.append(_table(["image", "status", "orientation", "RMS um", "scale x um/px", "scale y um/px",
                                 "shear deg", "rejected"],
                                [[r["image"], r["status"], r["orientation"], _f(r["rms_um"]),
                                  _f(r["scale_x_um_per_px"]), _f(r["scale_y_um_per_px"]), _f(r["shear_deg"], 5),
                                  r["rejected"]] for r in rows]))

    # tie points
    mt = summaries.get("matching")
    if mt and mt.get("images"):
        st = mt["images"]
        parts.append("<h2>Tie points</h2>")
        parts.append(f"<p>{mt['n_tie_points']} tie points, {mt['n_observations']} observations from "
                     f"{mt['n_pairs']} image pairs ({html.escape(str(mt.get('pair_method')))}); "
                     f"{100 * mt['share_3_or_more_rays']:.0f}% seen in 3 or more images; median LSM sigma "
                     f"{_fmt(mt.get('median_sigma_px'), 3)} px.</p>")
        names = [r["image"] for r in norm.images if r["scan"]] if norm is not None else []
        rows = []
        for k, n in enumerate(st.get("points", [])):
            reg = st["points_per_region"][k]
            grid = " / ".join(" ".join(f"{v:3d}" for v in reg[r * 3:(r + 1) * 3]) for r in range(3))
            rows.append([names[k] if k < len(names) else str(k), n, st["mean_rays_per_point"][k],
                         f"&#8203;{html.escape(grid)}"])
        parts.append(_table(["image", "points", "rays per point", "points per Gruber region (rows top to bottom)"],
                            rows))

    # adjustment
    if adj:
        parts.append("<h2>Bundle block adjustment</h2>")
        parts.append("<p>The seed's Table 2 for this run (sigma0 in um; residuals and precisions in m).</p>")
        parts.append(_table(
            ["GCPs", "sigma0 um", "check points", "max X", "max Y", "max XY", "max height", "RMSE X", "RMSE Y",
             "RMSE XY", "RMSE height", "theor. X", "theor. Y", "theor. XY", "theor. height"],
            [[adj["n_control"], adj["sigma0_um"], adj["n_check"], adj["check_max_x_m"], adj["check_max_y_m"],
              adj["check_max_xy_m"], adj["check_max_z_m"], adj["check_rmse_x_m"], adj["check_rmse_y_m"],
              adj["check_rmse_xy_m"], adj["check_rmse_z_m"], adj["theoretical_x_m"], adj["theoretical_y_m"],
              adj["theoretical_xy_m"], adj["theoretical_z_m"]]]))
        parts.append(f"<p>{adj['iterations']} iterations, converged: {adj['converged']}; "
                     f"{adj['n_observations']} observations, {adj['n_unknowns']} unknowns, redundancy "
                     f"{adj['redundancy']}.</p>")
        prm = adj.get("parameters", {})
        if prm:
            parts.append("<h3>Systematic parameters (POS and additional parameters)</h3>")
            rows = []
            for n, p in prm.items():
                shown, scale, unit, s_scale, s_unit = _photogrammetric_units(n)
                rows.append([shown, p["value"] * scale, unit, p["sigma"] * s_scale, s_unit,
                             abs(p["value"]) / p["sigma"] if p["sigma"] > 0 else None, p["status"]])
            parts.append("<p>Angles in degrees with their sigmas in arc seconds, angle drifts in degrees per minute "
                         "with sigmas in arc seconds per minute (summary.json and parameters.csv keep radians and "
                         "radians per second).</p>")
            parts.append(_table(["parameter", "value", "unit", "sigma", "unit", "|value| / sigma", "status"], rows))
        if eo is not None and eo.image_ids:
            parts.append("<h3>Exterior orientations</h3>")
            parts.append(f"<p>Projection centres in the project CRS (m) with their sigmas (m); angles "
                         f"{html.escape(eo.convention.value)} (docs/frames.md) in degrees with their sigmas in arc "
                         f"seconds (orientations.csv: the same in degrees).</p>")
            sa = np.degrees(eo.sigma_angles_rad) * 3600.0
            ang = np.degrees(eo.angles_rad)
            parts.append(_table(
                ["image", "X m", "Y m", "Z m", "sX m", "sY m", "sZ m", "phi deg", "omega deg", "kappa deg",
                 "s phi \u2033", "s omega \u2033", "s kappa \u2033"],
                [[im, f"{eo.crs_xyz[i, 0]:.3f}", f"{eo.crs_xyz[i, 1]:.3f}", f"{eo.crs_xyz[i, 2]:.3f}",
                  f"{eo.sigma_centers_m[i, 0]:.3f}", f"{eo.sigma_centers_m[i, 1]:.3f}",
                  f"{eo.sigma_centers_m[i, 2]:.3f}", f"{ang[i, 0]:.5f}", f"{ang[i, 1]:.5f}", f"{ang[i, 2]:.5f}",
                  f"{sa[i, 0]:.1f}", f"{sa[i, 1]:.1f}", f"{sa[i, 2]:.1f}"] for i, im in enumerate(eo.image_ids)]))
        if adj.get("strips"):
            parts.append("<h3>Strip-wise adjustment</h3>")
            parts.append("<p>Every strip adjusted alone before the block, with the block's options: a gross error "
                         "shows in the strip that holds it (strips.csv, strip_rejections.csv). GNSS shifts in m, "
                         "drifts in m per minute; an entry is empty where the strip alone could not estimate it.</p>")
            srows = []
            for st in adj["strips"]:
                prm_s = st.get("parameters", {})

                def pv(kind, comp, strip=st["strip"], scale=1.0):
                    p = prm_s.get(f"{kind}_{comp}[strip {strip}]")
                    return p["value"] * scale if p and p.get("status") == "estimated" else None

                n_rej = st.get("n_rejected", {})
                srows.append([st["strip"], st["n_images"], st["sigma0_um"], str(st["converged"]),
                              n_rej.get("image", 0), n_rej.get("gnss", 0), n_rej.get("imu", 0),
                              *(pv("gnss_shift", f"{c}_m") for c in "xyz"),
                              *(pv("gnss_drift", f"{c}_m_s", scale=60.0) for c in "xyz"), st.get("error", "")])
            parts.append(_table(["strip", "images", "sigma0 um", "converged", "rejected image", "rejected GNSS",
                                 "rejected IMU", "GNSS shift X m", "Y m", "Z m", "GNSS drift X m/min", "Y m/min",
                                 "Z m/min", "note"], srows))
        diag = adj.get("diagnosis", [])
        modes = [d for d in diag if d.get("kind") in ("not estimable", "weak")]
        for d in diag:
            if d in modes:
                continue
            parts.append(f'<p class="warn">{html.escape(", ".join(d.get("parameters", [])))}: '
                         f'{html.escape(d.get("reason", d.get("message", "")))} &rarr; '
                         f'{html.escape(d.get("action", ""))}</p>')
        if modes:
            # every not-estimable combination, and the weakest weak ones (many are routine per-strip remainders)
            null = [d for d in modes if d["kind"] == "not estimable"]
            weak = sorted((d for d in modes if d["kind"] == "weak"), key=lambda d: -(d.get("sigma_ratio") or 0))
            shown = null + weak[:WEAK_SHOWN]
            parts.append("<h3>Constrained combinations (estimability, docs/adjustment.md)</h3>")
            parts.append(_table(["kind", "combination", "sigma / nominal", "effect on the block", "reason",
                                 "action", "remedy"],
                                [[d["kind"], d.get("combination", ""), d.get("sigma_ratio"), d.get("effect", ""),
                                  d.get("reason", ""), d.get("action", ""), d.get("remedy", "")] for d in shown]))
            if len(weak) > WEAK_SHOWN:
                parts.append(f"<p>and {len(weak) - WEAK_SHOWN} more weak combinations with smaller sigma ratios "
                             f"(all in summary.json, \"diagnosis\").</p>")
        q = adj.get("quality") or {}
        if q.get("variance_components"):
            parts.append("<h3>Variance components</h3>")
            parts.append(_table(["group", "observations", "redundancy", "a-priori sigma", "estimated sigma", "unit",
                                 "estimated", "note"],
                                [[v["group"], v["n"], v["redundancy"], v["sigma_apriori"], v["sigma_estimated"],
                                  v["unit"], str(v["estimated"]), v.get("note", "")] for v in q["variance_components"]]))
        if q.get("groups"):
            parts.append("<h3>Blunder detection and reliability</h3>")
            parts.append(f"<p>Data snooping at alpha {q.get('settings', {}).get('alpha')} (critical |w| "
                         f"{_fmt(q.get('critical_w'), 2)}); {q.get('n_rejected', 0)} observations rejected, every one "
                         f"kept in rejected.csv with its residual, w-value and reason.</p>")
            parts.append(_table(["group", "used", "rejected", "max |w|", "mean redundancy", "mean MDB",
                                 "max MDB", "max effect on points (m)", "unit"],
                                [[g, v["n_used"], v["n_rejected"], v["max_abs_w"], v["mean_redundancy"],
                                  v["mean_mdb"], v["max_mdb"], v["max_ext_point_m"], v["unit"]]
                                 for g, v in q["groups"].items() if v["n"]]))
            rej = q.get("rejected", [])[:20]
            if rej:
                parts.append(_table(["observation", "group", "component", "w", "residual", "unit", "reason"],
                                    [[r["observation"], r["group"], r["component"], r.get("w_at_rejection"),
                                      r.get("v_at_rejection"), r["unit"], r["reason"]] for r in rej]))
        # residual sketches of the control and check points (the seed's Fig. 6)
        points = adjusted.read_points(stage_dirs["adjustment"])
        at = {pid: k for k, pid in enumerate(points.ids)}
        chk = adjusted.read_check_points(stage_dirs["adjustment"])
        xy, dd, kind = [], [], []
        for r in chk:
            if r["point"] in at and r["dx_m"] not in ("nan", ""):
                xy.append(points.xyz_m[at[r["point"]], :2].tolist())
                dd.append([float(r["dx_m"]), float(r["dy_m"]), float(r["dz_m"])])
                kind.append("check")
        if norm is not None:
            for gr in norm.gcps or []:
                k = at.get(gr["id"])
                if gr["role"] == "control" and k is not None and points.status[k] in ("control", "fixed"):
                    xy.append([float(gr["x_m"]), float(gr["y_m"])])
                    dd.append([float(points.xyz_m[k, j]) - float(gr[c]) for j, c in enumerate(("x_m", "y_m", "z_m"))])
                    kind.append("control")
        if xy:
            a, b = plot_residual_sketch(np.array(xy), np.array(dd), kind, "Check (blue) and control (red) points")
            parts.append(_img(a, "Planimetric residual vectors (adjusted minus surveyed)"))
            parts.append(_img(b, "Height residuals (bars up: adjusted above surveyed)"))

    dg = (summaries.get("dg") or {}).get("comparison", {}).get("orientations")
    if dg:
        parts.append("<h2>Direct georeferencing versus adjustment</h2>")
        parts.append("<p>Stereo models of consecutive images of each strip, built from the POS alone (with and "
                     "without the known calibration) and from the adjusted orientations: y-parallax at the tie "
                     "points and the space intersection of the check points in every model that sees them (a "
                     "check point in three models counts three times).</p>")
        rows = []
        for name, r in dg.items():
            c = r.get("check_points", {})
            rmse = c.get("rmse_m") or [None] * 3
            mx = c.get("max_abs_m") or [None] * 3
            rows.append([name, r.get("n_models"), r.get("n_y_parallax"), r.get("y_parallax_rms_um"),
                         r.get("y_parallax_max_abs_um"), c.get("n"), *rmse, c.get("rmse_xy_m"), *mx])
        parts.append(_table(["orientations", "models", "y-parallax points", "y-parallax RMS um", "y-parallax max um",
                             "check-point intersections",
                             "RMSE X", "RMSE Y", "RMSE Z", "RMSE XY", "max X", "max Y", "max Z"], rows))
    ortho = summaries.get("orthophoto")
    if ortho and ortho.get("grid"):
        g = ortho["grid"]
        parts.append("<h2>Orthophotos</h2>")
        files = [f"{v} per-image orthophotos (images/)" if k == "per_image" else str(v)
                 for k, v in ortho["files"].items()]
        parts.append(f"<p>Mosaic of {ortho['n_images']} images on the {html.escape(ortho['surface'])} surface: "
                     f"{g['width']} x {g['height']} cells of {g['cell_m']:g} m "
                     f"({html.escape(', '.join(files))}).</p>")
        if "orthophoto" in stage_dirs:
            parts.extend(_previews(stage_dirs["orthophoto"], g["cell_m"]))
        d = ortho.get("dsm")
        if d:
            have = 100 * (1 - d["filled_share"])
            how = {"dense": f"{have:.1f} % of the cells matched, the other {100 - have:.1f} % filled",
                   "tie_points": f"{d.get('cells_measured', 0)} cells ({have:.2f} %) hold a tie point, the others "
                                 f"are interpolated between them",
                   "dem": f"the DEM gives {have:.1f} % of the cells, its holes ({100 - have:.1f} %) are filled"
                   }.get(ortho.get("surface"), f"{have:.1f} % of the cells measured, {100 - have:.1f} % filled")
            parts.append(f"<p>Surface (dsm.tif): {d['width']} x {d['height']} cells of {d['cell_m']:g} m, heights "
                         f"{_fmt(d['height_range_m'][0], 2)} to {_fmt(d['height_range_m'][1], 2)} m; {how}; "
                         f"{html.escape(d['count_meaning'])} (dsm_count.tif): mean {_fmt(d['count_mean'], 2)}, "
                         f"max {d['count_max']}.</p>")

    if experiment and experiment.get("table"):
        parts.append(_control_plans(experiment))

    # timings
    parts.append("<h2>Stages</h2>")
    parts.append(_table(["stage", "seconds", "key"],
                        [[s, m.get("seconds"), m.get("key", "")[:12]] for s, m in manifests.items()]))
    body = "\n".join(parts)
    # an inline check a browser runs on load: how many of the embedded plots decoded (the report test reads it)
    check = ("<script>window.addEventListener('load',function(){var im=Array.prototype.slice.call("
             "document.images);var ok=im.filter(function(i){return i.complete&&i.naturalWidth>0;}).length;"
             "document.body.setAttribute('data-images-loaded',ok+'/'+im.length);});</script>")
    doc = f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{html.escape(project.name)} report</title>" \
          f"<style>{CSS}</style></head><body>{body}{check}</body></html>"
    return doc, {"stages": summaries, "timings_s": {s: m.get("seconds") for s, m in manifests.items()}}


def _previews(folder: Path, cell_m: float) -> list[str]:
    """The mosaic and the DSM, decimated, as figures."""
    import matplotlib.pyplot as plt

    from .artifacts.products import read_previews

    out = []
    prev = read_previews(folder)
    m = prev.get("mosaic")
    if m is not None:
        rgb = m[:3] if m.shape[0] >= 3 else np.repeat(m[:1], 3, axis=0)
        alpha = m[-1] if m.shape[0] in (2, 4) else np.full(m.shape[1:], 255, m.dtype)
        img = np.dstack([*rgb, alpha]).astype(np.uint8)
        fig, ax = plt.subplots(figsize=(7, 7 * img.shape[0] / max(img.shape[1], 1)))
        ax.imshow(img)
        ax.set_axis_off()
        out.append(_img(_png(fig), f"Mosaic (mosaic.tif), decimated; cell {cell_m:g} m"))
    d = prev.get("dsm")
    if d is not None and np.isfinite(d).any():
        fig, ax = plt.subplots(figsize=(7, 7 * d.shape[1] / max(d.shape[2], 1)))
        im = ax.imshow(d[0], cmap="terrain")
        ax.set_axis_off()
        fig.colorbar(im, ax=ax, shrink=0.7, label="height (m)")
        out.append(_img(_png(fig), "Surface (dsm.tif), decimated; heights in m"))
    return out


UNIT_SUFFIXES = (("_m_s", "m/s"), ("_um", "um"), ("_m", "m"))


def _photogrammetric_units(name: str) -> tuple[str, float, str, float, str]:
    """A parameter's report name, value factor and unit, sigma factor and unit: angles (rad) in deg with sigmas
    in arc seconds, angle drifts (rad/s) in deg/min with sigmas in arc seconds per minute."""
    base, bracket, rest = name.partition("[")
    deg = float(np.degrees(1.0))
    if base.endswith("_rad_s"):
        return (base.removesuffix("_rad_s") + "_deg_min" + bracket + rest, deg * 60.0, "deg/min",
                deg * 3600.0 * 60.0, "\u2033/min")
    if base.endswith("_rad"):
        return base.removesuffix("_rad") + "_deg" + bracket + rest, deg, "deg", deg * 3600.0, "\u2033"
    unit = next((u for suffix, u in UNIT_SUFFIXES if base.endswith(suffix)), "")
    return name, 1.0, unit, 1.0, unit


def _control_plans(experiment: dict) -> str:
    """The control-plan experiment (seed Table 2 on this block): one row per control plan and POS variant."""
    rows = []
    for r in experiment["table"]:
        if r.get("error"):
            rows.append([r["gcps"], r["pos"], r["plan"], "failed: " + html.escape(str(r["error"])[:120])] + [""] * 8)
            continue
        rows.append([r["gcps"], r["pos"], r["plan"], _fmt(r.get("sigma0_um"), 2), r.get("n_check"),
                     *(_fmt(r.get(k), 3) for k in ("check_rmse_x_m", "check_rmse_y_m", "check_rmse_z_m",
                                                  "check_max_xy_m", "check_max_z_m", "theoretical_xy_m",
                                                  "theoretical_z_m"))])
    rec = "".join(f"<p>{html.escape(r['text'])}</p>" for r in experiment.get("recommendation", []))
    return ("<h2>Control-plan experiment</h2><p>The adjustment stage's options (data snooping and variance "
            "components included) with 4, 2, 1 and 0 GCPs, the other surveyed points as check points "
            "(<code>experiment control-plans</code>; metres, sigma0 in film um).</p>"
            + _table(["GCPs", "POS", "plan", "sigma0 um", "check points", "RMSE X", "RMSE Y", "RMSE Z", "max XY",
                      "max Z", "theoretical XY", "theoretical Z"], rows) + rec)


def _f(v: str, d: int = 3):
    try:
        return float(v)
    except (TypeError, ValueError):
        return v
