"""Command line: `python -m pipeline run|status|clean PROJECT` (also installed as `filmtri`)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import traceback
from pathlib import Path

from .atomic import write_json_atomic
from .artifacts import read_summary
from .artifacts.products import report_path
from .errors import InputError, PipelineError, os_failure
from .project import load_project
from .runner import Runner
from .stages import registered, stage_configs


def _runner(path: str, quiet: bool) -> Runner:
    project = load_project(path, stage_configs())
    return Runner(project, registered(), quiet=quiet)


def _headline(stage: str, summary: dict) -> str:
    keys = [k for k in ("n_images", "n_scans", "n_pos", "n_control", "n_check", "n_film_observations",
                        "sigma0_um", "check_rmse_xy_m", "check_rmse_z_m", "n_ok", "n_failed", "rms_um", "n_pairs",
                        "n_tie_points", "n_models", "epipolar_pairs", "megapixels")
            if k in summary and not isinstance(summary[k], (dict, list))]
    return ", ".join(f"{k}={summary[k]:.4g}" if isinstance(summary[k], float) else f"{k}={summary[k]}"
                     for k in keys)


def cmd_run(args) -> int:
    runner = _runner(args.project, args.quiet)
    records = runner.run(from_stage=args.from_stage, only=args.only, force=args.force, until=args.until)
    p = runner.project
    if args.json:
        out = []
        for r in records:
            out.append({**r, "summary": read_summary(p.stage_dir(r["stage"])) or None})
        print(json.dumps({"work_dir": str(p.work_dir), "stages": out}, indent=2))
        return 0
    if not args.quiet:
        print(f"\nproject {p.name}: results in {p.work_dir}")
        for r in records:
            summary = read_summary(p.stage_dir(r["stage"]))
            what = f"ran in {r['seconds']:.1f} s" if r["ran"] else "reused"
            print(f"  {r['stage']:<18} {what:<16} {_headline(r['stage'], summary)}")
            print(f"  {'':<18} {p.stage_dir(r['stage'])}")
        report = report_path(p.stage_dir("report"))
        if report.is_file():
            print(f"\nopen the report: {report}")
    return 0


def cmd_status(args) -> int:
    runner = _runner(args.project, True)
    states = runner.status(verify=args.verify)
    if args.json:
        print(json.dumps([{"stage": s.name, "state": s.state, "reasons": s.reasons, "key": s.key}
                          for s in states], indent=2))
        return 0
    for s in states:
        why = "" if s.state == "fresh" else "  (" + "; ".join(s.reasons) + ")"
        print(f"{s.name:<18} {s.state}{why}")
    return 0


def cmd_clean(args) -> int:
    runner = _runner(args.project, True)
    removed = runner.clean(args.stage)
    if not args.quiet:
        for p in removed:
            print(f"removed {p}")
        if not removed:
            print("nothing to remove")
    return 0


def cmd_report(args) -> int:
    runner = _runner(args.project, args.quiet)
    runner.run(until="report")
    runner.run(only="report", force=True)
    path = report_path(runner.project.stage_dir("report"))
    print(json.dumps({"report": str(path)}) if args.json else f"report: {path}")
    return 0


def cmd_experiment(args) -> int:
    from .experiment import control_plans

    runner = _runner(args.project, True)
    summary = control_plans(runner, Path(args.tolerances) if args.tolerances else None)
    if args.json:
        print(json.dumps({k: v for k, v in summary.items() if k != "text"}, indent=2))
    elif not args.quiet:
        print(summary["text"])
        print(f"written to {summary['folder']}")
    return 0


def cmd_orthorectify(args) -> int:
    from .orthorectify import orthorectify

    summary = orthorectify(Path(args.project), Path(args.orientations), quiet=args.quiet)
    if args.json:
        print(json.dumps(summary, indent=2))
    elif not args.quiet:
        g = summary["grid"]
        print(f"orthophotos of {summary['n_images']} images and their mosaic ({g['width']} x {g['height']} cells of "
              f"{g['cell_m']:.3g} m) in {summary['folder']}")
    return 0


def _scan_grids(project, block) -> dict:
    """{image: (pixel -> film affine (2, 3), width, height)} of the scans whose inner orientation is affine."""
    import numpy as np

    from adjustment.imaging import PixelFilm

    from .artifacts import inner
    from .artifacts.imported import load_normalized

    io_dir = project.stage_dir("inner_orientation")
    if not io_dir.is_dir():
        return {}
    transforms = inner.read_transforms(io_dir)
    sizes = {r["image"]: (int(r["width_px"]), int(r["height_px"])) for r in
             load_normalized(project.stage_dir("import"), project.path.parent).images if r["scan"]}
    out = {}
    for im in block.image_ids:
        if im in transforms and im in sizes:
            pf = PixelFilm(transforms[im], sizes[im])
            if pf.affine is not None:
                out[im] = (np.asarray(pf.affine, float), *sizes[im])
    return out


def cmd_export(args) -> int:
    import numpy as np

    from . import exchange
    from .artifacts import adjusted

    runner = _runner(args.project, True)
    runner.run(until="adjustment")
    runner.verify("adjustment")  # an output edited since it was written is not exported
    p = runner.project
    folder = p.stage_dir("adjustment")
    block = adjusted.read_block(folder).block
    eo = adjusted.read_orientations(folder)
    at = {im: k for k, im in enumerate(eo.image_ids)}
    idx = np.array([at[i] for i in block.image_ids], int)
    centers, angles, conv = eo.centers_m[idx], eo.angles_rad[idx], eo.convention
    pts = adjusted.read_points(folder)
    pat = {q: k for k, q in enumerate(pts.ids)}
    points = np.array([pts.xyz_m[pat[q]] if q in pat else np.full(3, np.nan) for q in block.point_ids]).reshape(-1, 3)
    frame = eo.frame
    where = args.frame or ("crs" if frame.get("kind") == "projected" else "local")
    if where == "crs":
        if frame.get("kind") != "projected":
            raise InputError(f"the block was adjusted in a {frame.get('kind')} frame (import/frame.json): in the "
                             f"CRS its rotations and the earth curvature would need a rigorous transformation; "
                             f"export with --frame local (export_frame.json, written beside, defines the frame)")
        from dataclasses import replace

        shift = np.asarray(frame["origin_m"], float)  # the naive frame: the CRS shifted to its origin
        centers, points = centers + shift, points + shift
        block = replace(block, ground=replace(block.ground, xyz_m=np.asarray(block.ground.xyz_m, float) + shift))
    out = Path(args.out) if args.out else p.work_dir / "exports" / args.format
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "export_frame.json", {**frame, "export_frame": where,
                                           "note": "coordinates of this export: the project CRS" if where == "crs"
                                           else "coordinates of this export: the local frame described here"})
    if args.format == "patb":
        written = exchange.export_patb(out, block, centers, angles, conv)
    elif args.format == "bingo":
        written = exchange.export_bingo(out, block)
    else:
        grids, used = _scan_grids(p, block), adjusted.read_block(folder).used
        written = {"model": exchange.export_colmap(out, block, centers, angles, points, convention=conv,
                                                   scan_grids=grids, used=used)}
    if args.json:
        print(json.dumps({k: str(v) for k, v in written.items()}))
    elif not args.quiet:
        print(f"{args.format} export of the adjusted block "
              f"({'project CRS ' + str(frame.get('crs')) if where == 'crs' else 'local frame, see export_frame.json'}; "
              f"image coordinates in film mm) in {out}")
    return 0


def cmd_import_block(args) -> int:
    from .foreign import ImportSettings, import_into_project, write_project

    src, out = Path(args.source), Path(args.out)
    if (out / "project.toml").exists() and not args.force:
        raise InputError("the folder already holds a project.toml: choose another --out, or --force to overwrite "
                         "the imported files", out / "project.toml")
    if args.tool == "colmap":
        from .foreign_colmap import read_colmap

        fb = read_colmap(src, crs=args.crs)
    elif args.tool == "opensfm":
        from .foreign_opensfm import read_opensfm_block

        fb = read_opensfm_block(src, crs=args.crs)
    else:
        from .foreign_micmac import read_micmac

        fb = read_micmac(src, ori=args.ori, homol=args.homol)
    settings = ImportSettings(pixel_um=args.pixel_um, sigma_px=args.sigma_px, crs=args.crs,
                              position_sigma_m=args.position_sigma_m, attitude_sigma_deg=args.attitude_sigma_deg,
                              additional_parameters=tuple(args.self_calibration), name=args.name,
                              min_rays=args.min_rays)
    log = (lambda m: None) if args.quiet or args.json else (lambda m: print(f"note: {m}", file=sys.stderr))
    if args.project:
        summary = import_into_project(fb, Path(args.project), out, settings, log=log)
    else:
        summary = write_project(fb, out, settings)
    if args.json:
        print(json.dumps(summary, indent=2))
    elif not args.quiet:
        for n in fb.notes:
            print(f"note: {n}")
        print(f"{summary['n_images']} images, {summary['n_points']} tie points, {summary['n_observations']} image "
              f"observations from {args.tool} ({src})\nthe project: {summary['project']}\n"
              f"adjust it: filmtri run {summary['project']}")
    return 0


def option_tables() -> dict:
    """Every table of the project file with its config class (or key help)."""
    from .project import INPUT_HELP, PROJECT_HELP, ExecutorConf

    return {"project": PROJECT_HELP, "inputs": INPUT_HELP, "executor": ExecutorConf, **stage_configs()}


HIDDEN_OPTIONS = frozenset({"pos_calibration"})  # set from [adjustment] calibration, not a key of the table


def cmd_options(args) -> int:
    from .config import options_reference

    print(options_reference(option_tables(), HIDDEN_OPTIONS, markdown=args.markdown), end="")
    return 0


def cmd_camera(args) -> int:
    from .atomic import write_text_atomic
    from .calibration_report import camera_toml_text, intrinsics_csv_to_toml, read_usgs_report_text

    src = Path(args.report)
    fmt = tuple(args.format_mm) if args.format_mm else None
    if src.suffix.lower() == ".csv":
        text = intrinsics_csv_to_toml(src, format_mm=fmt)
    else:
        text = camera_toml_text(read_usgs_report_text(src, format_mm=fmt),
                                [f"from the calibration report {src.name}"])
    if args.out:
        write_text_atomic(Path(args.out), text)
        if not args.quiet:
            print(f"wrote {args.out}; add the fiducial mark description ([fiducials] mark) before use")
    else:
        print(text, end="")
    return 0


def cmd_measure(args) -> int:
    from .workbench import serve

    return serve(args.project, port=args.port, open_browser=args.open, quiet=args.quiet)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the CLI."""
    names = [s.name for s in registered()]
    ap = argparse.ArgumentParser(prog="filmtri", description="Aerial triangulation of scanned film photographs")
    ap.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    ap.add_argument("--json", action="store_true", help="machine-readable output")
    ap.add_argument("--debug", action="store_true", help="print the traceback of an error (and debug logging)")
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the stages whose inputs or options changed")
    r.add_argument("project", help="path of the project.toml")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--from", dest="from_stage", choices=names, help="rerun this stage and every later one")
    g.add_argument("--only", choices=names, help="run only this stage (its upstream must be fresh)")
    r.add_argument("--until", choices=names, help="stop after this stage (with --from: that range)")
    r.add_argument("--force", action="store_true", help="rerun the selected stages even when fresh")
    r.set_defaults(func=cmd_run)
    s = sub.add_parser("status", help="each stage: fresh / stale / missing, and why")
    s.add_argument("project")
    s.add_argument("--verify", action="store_true", help="compare every output with its recorded sha256 (reads "
                                                         "every output file)")
    s.set_defaults(func=cmd_status)
    rp = sub.add_parser("report", help="bring every stage up to date and rewrite the HTML report")
    rp.add_argument("project")
    rp.set_defaults(func=cmd_report)
    ex = sub.add_parser("experiment", help="experiments on the block")
    exs = ex.add_subparsers(dest="experiment", required=True)
    cp = exs.add_parser("control-plans", help="the seed's Table 2: GCPs at 4 corners / 2 diagonal / 1 centre / "
                                              "none, calibrated and uncalibrated POS")
    cp.add_argument("project")
    cp.add_argument("--tolerances", help="TOML table of specification tolerances (default: the seed's two)")
    cp.set_defaults(func=cmd_experiment)
    xp = sub.add_parser("export", help="export the adjusted block to PAT-B, BINGO or a COLMAP text model")
    xp.add_argument("project")
    xp.add_argument("--format", choices=("patb", "bingo", "colmap"), required=True)
    xp.add_argument("--out", help="folder to write (default work/<project>/exports/<format>)")
    xp.add_argument("--frame", choices=("crs", "local"),
                    help="object coordinates in the project CRS (default for a projected computation frame) or in "
                         "the local computation frame (default for a topocentric one); export_frame.json says which")
    xp.set_defaults(func=cmd_export)
    orp = sub.add_parser("orthorectify", help="orthophotos and a mosaic from given orientations and the [orthophoto] "
                                              "dem, without matching or adjustment")
    orp.add_argument("project")
    orp.add_argument("--orientations", required=True,
                     help="filename,x,y,z,omega,phi,kappa CSV (project CRS, degrees, R = Rx Ry Rz), a filmtri "
                          "orientations.csv, a PAT-B .ori file or an OpenSfM reconstruction.json (docs/outputs.md)")
    orp.set_defaults(func=cmd_orthorectify)
    cm = sub.add_parser("camera", help="a camera.toml from a calibration report (USGS report text, or a "
                                       "camera_model_intrinsics.csv)")
    cm.add_argument("report")
    cm.add_argument("--out", help="camera.toml to write (default: print)")
    cm.add_argument("--format-mm", type=float, nargs=2, help="film format, e.g. 230 230")
    cm.set_defaults(func=cmd_camera)
    ib = sub.add_parser("import-block", help="a block of COLMAP, OpenSfM / ODM or MicMac (tie points, cameras, "
                                             "orientations) as a film-mm project to adjust (docs/import.md)")
    ib.add_argument("tool", choices=("colmap", "opensfm", "micmac"))
    ib.add_argument("source", help="colmap: the model folder (sparse/0); opensfm: reconstruction.json (tracks.csv "
                                   "beside it for tie points); micmac: the folder holding Ori-* and Homol*")
    ib.add_argument("--out", required=True, help="folder of the project to write")
    ib.add_argument("--project", help="the model is of this project's scans: tie points through its inner "
                                      "orientation, with its camera, POS, control and image measurements")
    ib.add_argument("--crs", help="CRS of the model's object frame (a georeferenced model), e.g. EPSG:2154")
    ib.add_argument("--pixel-um", type=float, default=10.0, help="film um per image pixel of the generated "
                                                                 "digital camera (default 10)")
    ib.add_argument("--sigma-px", type=float, default=0.5, help="sigma of an imported image coordinate, the "
                                                                "model's pixels (default 0.5)")
    ib.add_argument("--position-sigma-m", type=float, default=1.0,
                    help="sigma of the imported projection centres as weighted positions, m (default 1)")
    ib.add_argument("--attitude-sigma-deg", type=float,
                    help="the imported attitudes as weighted observations with this sigma, deg (default: "
                         "approximations only)")
    ib.add_argument("--self-calibration", nargs="*", default=["interior", "brown"],
                    help="[adjustment] additional_parameters of the project (default: interior brown)")
    ib.add_argument("--min-rays", type=int, default=2, help="leave out tie points seen in fewer images (default 2; "
                                                            "3 drops a raw matcher database's two-image tracks)")
    ib.add_argument("--name", help="[project] name (default: the --out folder's name)")
    ib.add_argument("--ori", help="micmac: the Ori-* folder (default: the only one)")
    ib.add_argument("--homol", help="micmac: the Homol* folder (default: the only one)")
    ib.add_argument("--force", action="store_true", help="overwrite the files of an earlier import in --out")
    ib.set_defaults(func=cmd_import_block)
    ms = sub.add_parser("measure", help="a local web page (127.0.0.1) to measure the ground points in the scans "
                                        "and review the adjustment (docs/workbench.md)")
    ms.add_argument("project")
    ms.add_argument("--port", type=int, default=8765, help="port on 127.0.0.1 (default 8765; 0: any free port)")
    ms.add_argument("--open", action="store_true", help="open the page in the default web browser")
    ms.set_defaults(func=cmd_measure)
    op = sub.add_parser("options", help="every table and option of the project file, with default and unit")
    op.add_argument("--markdown", action="store_true", help="as the Markdown of docs/options.md")
    op.set_defaults(func=cmd_options)
    c = sub.add_parser("clean", help="delete a stage's outputs, or the whole work folder")
    c.add_argument("project")
    c.add_argument("stage", nargs="?", choices=names)
    c.set_defaults(func=cmd_clean)
    return ap


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def main(argv: list[str] | None = None) -> int:
    """Entry point; exit code 2 for bad input (one-line message naming file and line), 1 for other failures."""
    args = build_parser().parse_args(argv)
    import warnings

    from rasterio.errors import NotGeoreferencedWarning

    warnings.filterwarnings("ignore", category=NotGeoreferencedWarning)  # scans carry no georeference
    level = logging.DEBUG if args.debug else logging.WARNING if args.quiet or args.json else logging.INFO
    logging.basicConfig(level=level,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%Y-%m-%d %H:%M:%S",
                        stream=sys.stderr)
    try:
        return args.func(args)
    except PipelineError as e:
        if args.debug:
            traceback.print_exception(e, file=sys.stderr)
        print(f"error: {e.where()}{_one_line(e)}", file=sys.stderr)
        return 2 if isinstance(e, InputError) else 1
    except OSError as e:
        if args.debug:
            traceback.print_exception(e, file=sys.stderr)
        known = os_failure(e)
        if known is not None:  # permissions, a read-only or full disk: the user's to fix
            print(f"error: {_one_line(known)}", file=sys.stderr)
            return 2
        print(f"error: internal error ({type(e).__name__}: {_one_line(e)}); rerun with --debug for the traceback "
              f"and report it", file=sys.stderr)
        return 1
    except Exception as e:  # a bug outside the stages: still one line, the traceback with --debug
        if args.debug:
            traceback.print_exception(e, file=sys.stderr)
        print(f"error: internal error ({type(e).__name__}: {_one_line(e)}); rerun with --debug for the traceback "
              f"and report it", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted; completed stages are kept, the running one left nothing behind", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
