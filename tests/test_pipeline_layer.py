"""The pipeline layer (issue 16): the code in the cache key, one owner per stage output, one error tree, every
option documented, messages that name only options that exist."""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.artifacts import MANIFEST, OUTPUTS, SUMMARY
from pipeline.cli import HIDDEN_OPTIONS, main, option_tables
from pipeline.config import describe_config, options_reference
from pipeline.project import load_project
from pipeline.runner import Runner
from pipeline.stages import registered, stage_configs

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("adjustment", "matching", "orthophoto", "pipeline")


def _sources():
    """Every first-party module outside the tests (path, text)."""
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            yield p, p.read_text()


def _strings(tree: ast.AST):
    """The string constants of a module (docstrings excluded) and the literal text of its f-strings."""
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docstrings.add(id(first.value))
    in_fstring = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.JoinedStr):
            in_fstring.update(id(v) for v in node.values)
            yield node.lineno, "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings \
                and id(node) not in in_fstring:
            yield node.lineno, node.value


def _runner(project: Path, code_root: Path | None = None) -> Runner:
    return Runner(load_project(project, stage_configs()), registered(), quiet=True, code_root=code_root)


# ------------------------------------------------------------------------------------------ code in the key


@pytest.mark.slow
def test_a_code_change_makes_the_stage_and_its_downstream_stale(sim_project, tmp_path):
    assert main(["-q", "run", str(sim_project)]) == 0
    code = tmp_path / "code"
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, code / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    assert all(s.state == "fresh" for s in _runner(sim_project, code).status())
    quality = code / "adjustment" / "quality.py"
    text = quality.read_text()
    # a comment and a docstring reworded: nothing changes
    edited = text.replace('"""Quality control of', '"""Reworded: quality control of', 1) + "\n# a new comment\n"
    assert edited != text
    quality.write_text(edited)
    assert all(s.state == "fresh" for s in _runner(sim_project, code).status())
    # a line of code: the adjustment and every stage downstream of it are stale, and say why
    quality.write_text(text + "\n_CHANGED = 1\n")
    states = {s.name: s for s in _runner(sim_project, code).status()}
    for name in ("import", "inner_orientation", "matching"):
        assert states[name].state == "fresh", (name, states[name].reasons)
    for name in ("adjustment", "dg", "orthophoto", "report"):
        assert states[name].state == "stale", name
        assert any("code of adjustment/quality.py changed" in r for r in states[name].reasons), \
            (name, states[name].reasons)
    # ... and `status` prints it
    out = subprocess.run([sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())",
                          "status", str(sim_project)], cwd=ROOT, capture_output=True, text=True).stdout
    assert "fresh" in out  # the real code is unchanged


@pytest.mark.slow
def test_a_code_change_in_the_matching_leaves_the_import_fresh(sim_project, tmp_path):
    assert main(["-q", "run", str(sim_project)]) == 0
    code = tmp_path / "code"
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, code / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    lsm = code / "matching" / "lsm.py"
    lsm.write_text(lsm.read_text() + "\n_CHANGED = 2\n")
    states = {s.name: s for s in _runner(sim_project, code).status()}
    assert states["import"].state == "fresh" and states["inner_orientation"].state == "fresh"
    assert states["matching"].state == "stale"
    assert "code of matching/lsm.py changed" in states["matching"].reasons


@pytest.mark.slow
def test_options_that_do_not_change_results_leave_the_key(sim_project):
    assert main(["-q", "run", str(sim_project)]) == 0
    sim_project.write_text(sim_project.read_text() + "\n[orthophoto]\nworkers = 1\n\n[adjustment]\nblas_threads = 2\n")
    assert all(s.state == "fresh" for s in _runner(sim_project).status())
    sim_project.write_text(sim_project.read_text().replace("blas_threads = 2", "snooping_alpha = 0.01"))
    states = {s.name: s for s in _runner(sim_project).status()}
    assert states["adjustment"].state == "stale"
    assert "option snooping_alpha: 0.001 -> 0.01" in states["adjustment"].reasons


# ------------------------------------------------------------------------------------------ artifacts


def _output_names() -> set[str]:
    names = {SUMMARY, MANIFEST}
    for files in OUTPUTS.values():
        names.update(f for f in files if not f.endswith("/"))
    return names


def test_no_module_outside_the_artifacts_package_opens_a_stage_output_by_name():
    names = _output_names()
    found = []
    for path, text in _sources():
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("pipeline/artifacts/"):
            continue
        for line, s in _strings(ast.parse(text)):
            if s in names or any(s.endswith("/" + n) for n in names):
                found.append(f"{rel}:{line}: {s!r}")
    assert not found, "stage outputs named outside pipeline/artifacts:\n" + "\n".join(found)


def test_every_stage_output_is_documented():
    doc = (ROOT / "docs" / "outputs.md").read_text()
    missing = [f"{stage}/{name}" for stage, files in OUTPUTS.items() for name in files if f"`{name}`" not in doc]
    assert not missing, missing
    assert f"`{SUMMARY}`" in doc and f"`{MANIFEST}`" in doc


def test_the_adjusted_block_round_trips(sim_project):
    """block.npz holds the block the adjustment adjusted: the same observations as the normalised inputs."""
    from pipeline.artifacts.adjusted import read_block, read_orientations
    from pipeline.artifacts.imported import block_from_film_points, load_normalized

    assert main(["-q", "run", str(sim_project)]) == 0
    wd = load_project(sim_project, stage_configs()).work_dir
    ab = read_block(wd / "adjustment")
    ref = block_from_film_points(load_normalized(wd / "import"))
    assert ab.block.image_ids == ref.image_ids and ab.block.point_ids == ref.point_ids
    import numpy as np

    np.testing.assert_array_equal(ab.block.observations.xy_film_mm, ref.observations.xy_film_mm)
    np.testing.assert_array_equal(ab.block.pos.antenna_xyz_m, ref.pos.antenna_xyz_m)
    np.testing.assert_array_equal(ab.block.ground.sigma_xyz_m, ref.ground.sigma_xyz_m)
    import csv

    with open(wd / "adjustment" / "rejected.csv", newline="") as f:
        rejected = {(r["point"], r["image"]) for r in csv.DictReader(f) if r["group"] == "image"}
    o = ab.block.observations
    flagged = {(ab.block.point_ids[p], ab.block.image_ids[i])
               for p, i, u in zip(o.point_index, o.image_index, ab.used) if not u}
    assert flagged == rejected
    assert len(ab.kept().observations) == len(ref.observations) - len(rejected)
    eo = read_orientations(wd / "adjustment")
    assert eo.image_ids == ref.image_ids and eo.convention.value == "phi_omega_kappa"


# ------------------------------------------------------------------------------------------ options


def test_every_option_has_a_help_text_and_docs_options_is_current():
    for table, cls in option_tables().items():
        rows = describe_config(cls) if isinstance(cls, type) else list(cls.items())
        for row in rows:
            key, text = row[0], row[-1]
            assert key in HIDDEN_OPTIONS or text.strip(), f"[{table}] {key} has no help text"
    assert (ROOT / "docs" / "options.md").read_text() == options_reference(option_tables(), HIDDEN_OPTIONS), \
        "docs/options.md is out of date: run `python -m pipeline options --markdown > docs/options.md`"


def _known_options() -> dict[str, set[str]]:
    out = {}
    for table, cls in option_tables().items():
        out[table] = {r[0] for r in describe_config(cls)} if isinstance(cls, type) else set(cls)
    return out


# words that follow a table name in prose ("[inputs] unknown key", "the [orthophoto] table")
PROSE = {"unknown", "give", "table", "dense"}


def test_messages_name_only_options_that_exist():
    """Every '[table] key' in a message and every 'set/raise/lower key' names an option of the project file."""
    known = _known_options()
    every = set().union(*known.values())
    sectioned = re.compile(r"\[(\w+)\]\s+(\w+)(\s*=)?")
    verb = re.compile(r"\b(?:set|raise|lower|increase|reduce)\s+(?:\[\w+\]\s+)?([a-z]+_[a-z0-9_]+)\b")
    bad = []
    for path, text in _sources():
        rel = path.relative_to(ROOT).as_posix()
        for line, s in _strings(ast.parse(text)):
            for m in sectioned.finditer(s):
                table, key, assign = m.group(1), m.group(2), m.group(3)
                if table not in known:
                    continue  # camera.toml tables ([camera], [fiducials], ...) are not project options
                if key in known[table] or (key in PROSE and not assign):
                    continue
                bad.append(f"{rel}:{line}: [{table}] {key}")
            for m in verb.finditer(s):
                if m.group(1) not in every:
                    bad.append(f"{rel}:{line}: {m.group(0)}")
    assert not bad, "messages name options that do not exist:\n" + "\n".join(bad)


# ------------------------------------------------------------------------------------------ errors


def _error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.strip().splitlines() if ln.startswith("error:")]


def test_a_maths_failure_in_a_stage_is_one_line_with_exit_1(sim_project):
    sim_project.write_text(sim_project.read_text() + "\n[adjustment]\npos_mode = \"none\"\ncontrol_plan = \"none\"\n"
                                                     "on_rank_defect = \"raise\"\n")
    p = subprocess.run([sys.executable, "-m", "pipeline", "-q", "run", str(sim_project)], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 1, p.stderr
    lines = _error_lines(p.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: stage adjustment: "), p.stderr
    assert "Traceback" not in p.stderr


def test_an_unexpected_exception_is_one_line_and_a_traceback_only_with_debug(sim_project, monkeypatch, capsys):
    import pipeline.stages.products as products

    def broken(*a, **k):
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(products, "dg_comparison", broken)
    assert main(["-q", "run", str(sim_project)]) == 1
    err = capsys.readouterr().err
    lines = _error_lines(err)
    assert len(lines) == 1, err
    assert lines[0].startswith("error: stage dg: internal error (ZeroDivisionError: division by zero)")
    assert "--debug" in lines[0] and "Traceback" not in err
    assert main(["-q", "--debug", "run", str(sim_project)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "ZeroDivisionError" in err and len(_error_lines(err)) == 1


def test_a_bad_input_found_by_a_stage_is_one_line_with_exit_2(sim_project, capsys):
    sim_project.write_text(sim_project.read_text() + "\n[adjustment]\npos_mode = \"calibrated\"\n"
                                                     "calibration = \"missing.toml\"\n")
    assert main(["-q", "run", str(sim_project)]) == 2
    lines = _error_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "missing.toml" in lines[0] and "[adjustment] calibration" in lines[0]


def test_a_failing_job_names_its_image_and_the_stage(monkeypatch):
    from dataclasses import dataclass

    from matching import MatchingError
    from pipeline.errors import StageError, stage_failure
    from pipeline.executor import SerialExecutor, map_with_progress

    @dataclass
    class Job:
        image: str

    def work(job):
        if job.image == "b":
            raise MatchingError("no features in the film area")
        return job.image

    with pytest.raises(MatchingError) as e:
        map_with_progress(SerialExecutor(), work, [Job("a"), Job("b"), Job("c")], "features", quiet=True)
    failure = stage_failure("matching", e.value)
    assert isinstance(failure, StageError)
    assert f"{failure.where()}{failure}" == "stage matching: image b: no features in the film area"


def test_pair_jobs_are_named_by_their_images():
    from pipeline.executor import describe_item

    class Feat:  # as matching.features.ImageFeatures
        def __init__(self, image_id):
            self.image_id = image_id

    assert describe_item((Feat("x1"), Feat("x2"), None, 0, 1)) == "pair x1-x2"
    assert describe_item("/data/scans/s01.tif") == "scan s01.tif"


# ------------------------------------------------------------------------------------------ shared types


def test_one_pixel_film_mapping_and_one_read_window_type():
    """matching and orthophoto share adjustment.imaging's PixelFilm and ReadWindow; the affine fast path is
    found for an affine inner orientation and survives pickling (process executors)."""
    import pickle

    import numpy as np

    import matching.features as mf
    import matching.lsm as ml
    import orthophoto.rectify as orr
    from adjustment.imaging import PixelFilm, ReadWindow
    from adjustment.interior import TransformModel, fit_interior

    assert mf.PixelFilm is PixelFilm and orr.PixelFilm is PixelFilm
    assert mf.ReadWindow is ReadWindow and ml.ReadWindow is ReadWindow and orr.ReadWindow is ReadWindow
    A = np.array([[0.0201, 0.0003, -114.0], [0.0002, -0.0199, 116.0]])
    cr = np.array([[0.0, 0.0], [11000.0, 0.0], [0.0, 11500.0], [11000.0, 11500.0], [5000.0, 6000.0]])
    xy = cr @ A[:, :2].T + A[:, 2]
    io = fit_interior(cr, xy, model=TransformModel.AFFINE, fiducial_ids=[f"F{i}" for i in range(5)], snooping=False)
    for pf in (PixelFilm(A), orr.as_pixel_film(io, (11000, 11500)), PixelFilm((io.film_from_pixel,
                                                                                io.pixel_from_film))):
        back = pickle.loads(pickle.dumps(pf))
        assert back.affine is not None
        np.testing.assert_allclose(back.affine, A, atol=1e-9)
        np.testing.assert_allclose(back.pixel_from_film(back.film_from_pixel(cr)), cr, atol=1e-6)


def test_the_readme_figures_are_the_benchmarks_json():
    """The README's benchmark table is the rendering of benchmarks/figures.json (make bench writes both)."""
    from benchmarks.figures import FIGURES_JSON, load
    from benchmarks.readme import current_block, render

    block = current_block((ROOT / "README.md").read_text())
    assert block is not None, "README.md lost its benchmark-figure markers"
    assert FIGURES_JSON.is_file(), "benchmarks/figures.json is missing: run make bench"
    assert block == render(load(FIGURES_JSON)), "README.md is out of date: run python -m benchmarks.readme"
    assert load(FIGURES_JSON), "benchmarks/figures.json holds no figures"


def test_every_table_of_the_adjustment_reads_back(sim_project):
    """The artifact readers give back what the tables hold: one row per observation, the parameters with
    their status, a square correlation matrix, the orientations in their frame."""
    import csv

    import numpy as np

    from pipeline.artifacts import adjusted
    from pipeline.artifacts.products import read_comparison, read_models

    assert main(["-q", "run", str(sim_project)]) == 0
    wd = load_project(sim_project, stage_configs()).work_dir
    a = wd / "adjustment"

    def rows(name):
        with open(a / name, newline="") as f:
            return list(csv.DictReader(ln for ln in f if not ln.startswith("#")))

    res = adjusted.read_residuals(a)
    assert len(res) == len(rows("residuals.csv")) == len(adjusted.read_block(a).block.observations)
    assert np.isfinite(res["sigma_um"]).all()
    par = adjusted.read_parameters(a)
    assert len(par) == len(rows("parameters.csv")) and all(isinstance(s, str) for s in par["status"])
    names, corr = adjusted.read_correlation(a)
    assert corr.shape == (len(names), len(names))
    assert len(adjusted.read_pos_residuals(a)) == len(rows("pos_residuals.csv"))
    rel = adjusted.read_reliability(a)
    assert len(rel) == len(rows("reliability.csv")) and np.nanmax(rel["redundancy"]) <= 1.0 + 1e-9
    assert adjusted.read_geodetic_residuals(a) is None  # no geodetic.csv in this project
    eo = adjusted.read_orientations(a)
    assert eo.frame["kind"] == "projected" and len(eo.image_ids) == len(rows("orientations.csv"))
    models = read_models(wd / "dg")
    assert len(models) == sum(len(v.get("y_parallax_rms_um_per_model", {}))
                              for v in read_comparison(wd / "dg")["orientations"].values())
