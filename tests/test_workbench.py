"""The measuring workbench (pipeline/workbench.py): its HTTP endpoints on a copy of the sample project, the tiles of
a big synthetic scan, and a real browser (headless Chromium through Selenium and Debian's chromedriver) measuring a
ground point that the adjustment then uses."""

from __future__ import annotations

import csv
import json
import re
import shutil
import subprocess
import sys
import threading
import time
import tracemalloc
import urllib.error
import urllib.request
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from conftest import pipeline_cli

pytestmark = pytest.mark.filterwarnings("ignore::rasterio.errors.NotGeoreferencedWarning")  # scans: no georeference
ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")


# --------------------------------------------------------------------------------------------- helpers


def _clone(src_project: Path, dest: Path, work_from: Path | None = None, image_points: bool = True) -> Path:
    """A copy of a project folder (its scans linked, not copied) with its own work folder (copied from
    `work_from`); returns the new project file."""
    dest.mkdir(parents=True)
    for p in src_project.parent.iterdir():
        if p.name == "scans":
            (dest / "scans").symlink_to(p.resolve(), target_is_directory=True)
        elif p.is_dir():
            shutil.copytree(p, dest / p.name)
        else:
            shutil.copy2(p, dest / p.name)
    work = dest.parent / f"{dest.name}_work"
    if work_from is not None:
        shutil.copytree(work_from, work)
    text = (dest / "project.toml").read_text()
    text = re.sub(r"(?m)^work_dir = .*$", f'work_dir = "{work.as_posix()}"', text)
    if not image_points:
        text = re.sub(r"(?m)^image_points = .*\n", "", text)
        (dest / "gcp_image_px.csv").unlink()
    (dest / "project.toml").write_text(text)
    return dest / "project.toml"


@contextmanager
def serving(wb):
    """The workbench's server on a free port of 127.0.0.1 in a thread; yields its base URL."""
    from pipeline.workbench import make_server

    srv = make_server(wb, 0)
    th = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}"
    finally:
        srv.shutdown()
        srv.server_close()
        th.join(5)


def _request(url: str, body: dict | None = None, headers: dict | None = None, raw: bytes | None = None):
    """(status, parsed JSON or bytes) of a GET, or of a POST of `body` as JSON."""
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    h = {"Content-Type": "application/json"} if data is not None else {}
    h.update(headers or {})
    req = urllib.request.Request(url, data=data, headers=h, method="POST" if data is not None else "GET")
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            status, ctype, payload = r.status, r.headers.get("Content-Type", ""), r.read()
    except urllib.error.HTTPError as e:
        status, ctype, payload = e.code, e.headers.get("Content-Type", ""), e.read()
    return status, (json.loads(payload) if ctype.startswith("application/json") else payload)


def _rows(path: Path) -> list[dict]:
    return list(csv.DictReader(line for line in path.read_text().splitlines() if not line.startswith("#")))


def _truth_px(project: Path, point: str, image: str) -> np.ndarray:
    """The true scan pixel of a point in an image: its noise-free film position through the scan's true
    pixel -> film affine (the generator's truth/ files)."""
    t = project.parent / "truth"
    s = next(r for r in _rows(t / "truth_scans.csv") if r["image"] == image)
    f = next(r for r in _rows(t / "truth_observations_film.csv") if r["point"] == point and r["image"] == image)
    A = np.array([[float(s["x_col_mm"]), float(s["x_row_mm"])], [float(s["y_col_mm"]), float(s["y_row_mm"])]])
    return np.linalg.solve(A, np.array([float(f["x_mm"]), float(f["y_mm"])]) - [float(s["x0_mm"]), float(s["y0_mm"])])


@pytest.fixture(scope="module")
def base(sample_project, tmp_path_factory):
    """A copy of the sample project with its import and inner orientation run (by the workbench itself, as
    `pipeline measure` does when their outputs are missing); its clones are siblings, so the scans' paths
    relative to the project file (import/images.csv) hold for each."""
    from pipeline.workbench import Workbench

    root = tmp_path_factory.mktemp("workbench")
    project = _clone(sample_project, root / "base")
    t0 = time.perf_counter()
    Workbench(project, quiet=True)
    print(f"import + inner orientation of the sample: {time.perf_counter() - t0:.1f} s")
    return project


def clone(base: Path, name: str, **kw) -> Path:
    """A sibling copy of the prepared base project, with a copy of its work folder."""
    return _clone(base, base.parent.parent / name, work_from=base.parent.parent / "base_work", **kw)


@pytest.fixture(scope="module")
def served(base):
    """(workbench, URL, project file) of a clone of the sample project; each test leaves its file as it was."""
    from pipeline.workbench import Workbench

    project = clone(base, "served")
    wb = Workbench(project, prepare=False, quiet=True)
    with serving(wb) as url:
        yield wb, url, project


# ------------------------------------------------------------------------------------------- endpoints


def test_project_and_image_endpoints(served):
    wb, url, project = served
    status, d = _request(f"{url}/api/project")
    assert status == 200
    assert len(d["images"]) == 21 and all(i["scan"] and i["inner_orientation"] for i in d["images"])
    ids = {p["id"]: p for p in d["points"]}
    assert {"GCP_NW", "GCP_C", "CHK000"} <= set(ids) and ids["GCP_C"]["role"] == "control"
    assert ids["GCP_C"]["n_measured"] == 3 and "s02_0011" in d["sees"]["GCP_C"]
    assert d["note"] is None and d["measurements_file"] == str(project.parent / "gcp_image_px.csv")
    assert any(k["key"].startswith("n") for k in d["keys"]) and not d["adjusted"]
    # the POS prediction of every measured ground point lies near the measurement (within the POS's errors)
    worst = 0.0
    for im in ("s01_0000", "s02_0011", "s02_0012", "s01_0003"):  # plain, mirrored (12) and turned (3) scans
        status, info = _request(f"{url}/api/images/{im}")
        assert status == 200 and info["levels"] == 5 and info["tile_px"] == 256 and info["film_affine_exact"]
        assert info["residuals"] == [] and info["measurements"]
        for m in info["measurements"]:
            pr = info["predictions"][m["point"]]
            assert pr["adjusted"] is None
            worst = max(worst, float(np.hypot(pr["pos"][0] - m["col_px"], pr["pos"][1] - m["row_px"])))
        m = info["measurements"][0]
        status, f = _request(f"{url}/api/film/{im}?col_px={m['col_px']}&row_px={m['row_px']}")
        a = np.array(info["film_affine"])
        assert np.allclose(f["film_mm"], a[:, :2] @ [m["col_px"], m["row_px"]] + a[:, 2], atol=1e-4)
    assert worst < 15.0, worst


def test_ground_points_in_the_import_frame(served, sim_project):
    """The workbench converts gcps.csv as the import stage does: the sample's projected frame, and a topocentric
    frame with orthometric heights through a constant geoid."""
    from adjustment.frames import Geoid
    from pipeline.artifacts.imported import load_geoid, load_normalized
    from pipeline.cli import main
    from pipeline.readers import read_gcps
    from pipeline.workbench import local_from_project_crs

    wb, _, project = served
    gi = {r["id"]: r for r in _rows(wb.project.stage_dir("import") / "gcps.csv")}
    for pid, gp in wb.points.items():
        assert np.allclose(gp.xyz_local_m, [float(gi[pid][k]) for k in ("x_m", "y_m", "z_m")], atol=1e-6)
    text = sim_project.read_text().replace('local_frame = "projected"', 'local_frame = "topocentric"')
    sim_project.write_text(text.replace('gcp_heights = "ellipsoidal"', "geoid_undulation_m = 47.5"))
    assert main(["-q", "run", str(sim_project), "--only", "import"]) == 0
    norm = load_normalized(sim_project.parent / "work" / "import")
    assert norm.frame["kind"] == "topocentric" and load_geoid(norm).kind == "constant"
    g = read_gcps(sim_project.parent / "gcps.csv")
    local = local_from_project_crs(norm.frame, "EPSG:32632", g.xyz, Geoid.constant(47.5), "orthometric")
    want = np.array([[float(r[k]) for k in ("x_m", "y_m", "z_m")] for r in norm.gcps])
    assert np.abs(local - want).max() < 1e-6


def test_measure_move_delete_undo_keep_the_other_rows(served):
    wb, url, project = served
    path = project.parent / "gcp_image_px.csv"
    before = path.read_bytes()
    lines = before.decode().splitlines(keepends=True)
    assert lines[0].startswith("#")  # the generator's comment line
    inode = path.stat().st_ino
    try:
        status, d = _request(f"{url}/api/measurements", {"point": "GCP_NW", "image": "s01_0003", "col_px": 1500.25,
                                                         "row_px": 1600.5})
        assert status == 200 and d["sigma_px"] == 0.5 and d["film_mm"] is not None
        after = path.read_text().splitlines(keepends=True)
        assert after[:-1] == lines and after[-1] == "GCP_NW,s01_0003,1500.25,1600.5,0.5\n"
        assert path.stat().st_ino != inode  # replaced by a renamed temporary file (pipeline.atomic)
        # move an existing row: it is rewritten in its place, every other line stays as it was
        k = next(i for i, ln in enumerate(lines) if ln.startswith("CHK001,s01_0002,"))
        status, d = _request(f"{url}/api/measurements", {"point": "CHK001", "image": "s01_0002", "col_px": 10,
                                                         "row_px": 20, "sigma_px": 0.25})
        after = path.read_text().splitlines(keepends=True)
        assert after[k] == "CHK001,s01_0002,10,20,0.25\n"
        assert [ln for i, ln in enumerate(after[:-1]) if i != k] == [ln for i, ln in enumerate(lines) if i != k]
        status, d = _request(f"{url}/api/delete", {"point": "CHK001", "image": "s01_0002"})
        assert status == 200 and not any(ln.startswith("CHK001,s01_0002,") for ln in path.read_text().splitlines())
        for undone in ("deleted", "measured", "measured"):
            status, d = _request(f"{url}/api/undo", {})
            assert status == 200 and d["undone"] == undone
        assert path.read_bytes() == before
        status, d = _request(f"{url}/api/undo", {})
        assert status == 409 and "nothing to undo" in d["error"]
    finally:
        path.write_bytes(before)


def test_refine_reports_shift_and_sigma(served):
    """Least-squares matching against the images where the point is measured brings a point placed 2 px off back
    to the true position within the references' own measurement noise (0.3 px in the generated file)."""
    wb, url, project = served
    path = project.parent / "gcp_image_px.csv"
    before = path.read_bytes()
    truth = _truth_px(project, "CHK000", "s02_0012")  # a mirrored scan; 4 references
    try:
        _request(f"{url}/api/measurements", {"point": "CHK000", "image": "s02_0012", "col_px": truth[0] + 1.6,
                                             "row_px": truth[1] - 1.2})
        status, d = _request(f"{url}/api/refine", {"point": "CHK000", "image": "s02_0012"})
        assert status == 200 and d["ok"] and d["n_references"] == 4, d
        assert all(m["status"] == "ok" and m["sigma_px"] > 0 for m in d["matches"])
        assert np.hypot(d["shift_px"][0] + 1.6, d["shift_px"][1] - 1.2) < 0.5
        assert np.hypot(d["col_px"] - truth[0], d["row_px"] - truth[1]) < 0.5 and 0.05 <= d["sigma_px"] < 0.5
        row = next(r for r in _rows(path) if r["point"] == "CHK000" and r["image"] == "s02_0012")
        assert float(row["col_px"]) == pytest.approx(d["col_px"], abs=1e-3)
        assert float(row["sigma_px"]) == pytest.approx(d["sigma_px"], abs=1e-3)
    finally:
        path.write_bytes(before)


def test_errors_are_4xx_json_naming_the_id_or_file(served):
    wb, url, project = served
    status, d = _request(f"{url}/api/images/nope")
    assert status == 404 and "unknown image 'nope'" in d["error"] and d["file"].endswith("import/images.csv")
    status, d = _request(f"{url}/api/measurements", {"point": "NOPE", "image": "s01_0000", "col_px": 5, "row_px": 5})
    assert status == 404 and "unknown point 'NOPE'" in d["error"] and d["file"].endswith("gcps.csv")
    status, d = _request(f"{url}/api/measurements", {"point": "GCP_C", "image": "s01_0000", "col_px": -9,
                                                     "row_px": 5})
    assert status == 400 and "outside scan 's01_0000'" in d["error"]
    status, d = _request(f"{url}/api/measurements", {"point": "GCP_C", "image": "s01_0000"})
    assert status == 400 and "col_px" in d["error"]
    status, d = _request(f"{url}/api/measurements", raw=b"{not json")
    assert status == 400 and "not JSON" in d["error"]
    status, d = _request(f"{url}/api/tiles/s01_0000/7/0/0.png")
    assert status == 404 and "levels 0..4" in d["error"]
    status, d = _request(f"{url}/api/tiles/s01_0000/0/99/0.png")
    assert status == 404 and "tiles 0..12" in d["error"]
    status, d = _request(f"{url}/api/refine", {"point": "GCP_NW", "image": "s01_0000"})
    assert status == 409 and "not measured in image 's01_0000'" in d["error"]
    status, d = _request(f"{url}/api/nothing")
    assert status == 404 and "no page" in d["error"]
    status, d = _request(f"{url}/api/project", headers={"Host": "example.com"})
    assert status == 403 and "refused" in d["error"]
    assert all(r["client"] == "127.0.0.1" for r in wb.requests)


def test_cli_prints_the_url_and_the_line_to_add(base, capsys):
    """`pipeline measure` on a project without [inputs] image_points: the URL and the line to add on the terminal
    and in the page; the measurements go to gcp_image_px.csv beside the project file. A bad project path is
    one line naming the file (exit code 2)."""
    from pipeline.cli import main

    project = clone(base, "no_image_points", image_points=False)
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "measure", str(project), "--port", "0"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            out.append(line)
            if "Ctrl+C" in line:
                break
        text = "".join(out)
        m = re.search(r"http://127\.0\.0\.1:(\d+)/", text)
        assert m, text + proc.stderr.read() if proc.poll() is not None else text
        assert 'image_points = "gcp_image_px.csv"' in text
        url = m.group(0).rstrip("/")
        status, d = _request(f"{url}/api/project")
        assert status == 200 and not d["file_named"] and 'image_points = "gcp_image_px.csv"' in d["note"]
        status, d = _request(f"{url}/api/measurements", {"point": "GCP_C", "image": "s02_0010", "col_px": 100.5,
                                                         "row_px": 200})
        assert status == 200 and "image_points" in d["note"]
        assert (project.parent / "gcp_image_px.csv").read_text() == \
            "point,image,col_px,row_px,sigma_px\nGCP_C,s02_0010,100.5,200,0.5\n"
        status, page = _request(f"{url}/")
        assert status == 200 and b"workbench.js" in page
    finally:
        proc.terminate()
        proc.wait(10)
    assert main(["measure", str(project.parent / "missing.toml"), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "missing.toml" in err and "project file not found" in err


def test_tiles_of_a_big_scan_are_read_window_by_window(sample_project, tmp_path):
    """An 11500 x 12000 px 16-bit tiled scan (276 MB of pixels): every zoom level's tiles come through the tile
    endpoint, with the pixels of the scan, and serving them allocates a few MB (tracemalloc) while the process
    grows by far less than the scan."""
    import cv2
    import rasterio
    from rasterio.windows import Window

    from pipeline.cli import main
    from pipeline.workbench import Workbench, tile_extent

    width, height = 11500, 12000
    scan = tmp_path / "scans" / "big.tif"
    scan.parent.mkdir()

    def pattern(r0, r1, c0, c1):
        rr, cc = np.arange(r0, r1)[:, None], np.arange(c0, c1)[None, :]
        return (((rr // 512 + cc // 512) % 2) * 20000 + rr % 1000 + cc % 7).astype(np.uint16)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with rasterio.open(scan, "w", driver="GTiff", width=width, height=height, count=1, dtype="uint16",
                           tiled=True, blockxsize=256, blockysize=256, compress="deflate") as ds:
            for r0 in range(0, height, 1024):
                ds.write(pattern(r0, min(r0 + 1024, height), 0, width), 1,
                         window=Window(0, r0, width, min(1024, height - r0)))
    shutil.copy(sample_project.parent / "camera.toml", tmp_path / "camera.toml")
    (tmp_path / "project.toml").write_text('[project]\nname = "big"\ncrs = "EPSG:32632"\n\n[inputs]\n'
                                           'camera = "camera.toml"\nscans = "scans"\n\n[inner_orientation]\n'
                                           'scan_pixel_um = 20.0\n')
    assert main(["-q", "run", str(tmp_path / "project.toml"), "--only", "import"]) == 0
    wb = Workbench(tmp_path / "project.toml", prepare=False, quiet=True)
    sc = wb.scan("big")
    assert (sc.width_px, sc.height_px, sc.levels) == (width, height, 7)
    with serving(wb) as url:
        status, info = _request(f"{url}/api/images/big")
        assert status == 200 and info["levels"] == 7 and info["film_affine"] is None and info["predictions"] == {}

        def rss_mb() -> float:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
            return 0.0

        _request(f"{url}/api/tiles/big/0/0/0.png")  # the first read sets the grey stretch (from the top level)
        rss0 = rss_mb()
        tracemalloc.start()
        got = {}
        try:
            for z in range(7):
                n = -(-max(width, height) // (256 << z))
                for tx, ty in {(0, 0), (n // 2, n // 2), (-(-width // (256 << z)) - 1, -(-height // (256 << z)) - 1)}:
                    status, png = _request(f"{url}/api/tiles/big/{z}/{tx}/{ty}.png")
                    assert status == 200, png
                    got[z, tx, ty] = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
            peak_mb = tracemalloc.get_traced_memory()[1] / 2**20
        finally:
            tracemalloc.stop()
        grown_mb = rss_mb() - rss0
    assert peak_mb < 8.0, peak_mb
    assert grown_mb < 64.0, grown_mb  # the scan's pixels are 263 MiB
    lo, hi = sc.stretch
    for (z, tx, ty), a in got.items():
        c0, r0, ww, wh, ow, oh = tile_extent(width, height, z, tx, ty)
        assert a.shape == (oh, ow) and a.dtype == np.uint8
        if z == 0:
            want = np.clip((pattern(r0, r0 + wh, c0, c0 + ww) - lo) * (255.0 / (hi - lo)), 0, 255)
            assert np.abs(a.astype(float) - want).max() <= 1.0
    top = got[6, 0, 0]
    assert top.shape == (187, 179)  # the whole scan in one tile: 11500 / 64, 12000 / 64
    # the checkerboard of 512 px squares shows at the top level (8 x 8 tile pixels each)
    assert top[4, 4] < 80 and top[4, 12] > 170


# ------------------------------------------------------------------------------------------ the browser


def _chrome():
    """Headless Chromium through Debian's chromedriver (Selenium Manager never runs: the driver's path is given)."""
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        pytest.skip("chromium and chromium-driver are not installed (make browser)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,900",
              "--no-first-run", "--no-default-browser-check", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", "--disable-extensions"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
    return webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=opts)


def _wait(driver, script: str, timeout: float = 20.0):
    """Poll a JS expression until it is truthy; returns its value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = driver.execute_script(f"return {script};")
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {script}")


def browser_measurement(project: Path, match_meanwhile: bool = True) -> None:
    """Remove one control point's measurement, measure it again in headless Chromium with a click at its true
    position (and refine it), then adjust: the new measurement is among the adjustment's observations. The
    project's import and inner orientation have run; its matching too unless ``match_meanwhile`` (then it runs
    while the browser works). Called by test_sample_end_to_end.py on a clone of its sample run (the matching
    reused: one run of the sample for both)."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.actions.action_builder import ActionBuilder
    from selenium.webdriver.common.by import By

    from pipeline.workbench import Workbench

    point, image = "GCP_C", "s02_0011"  # a control point; measured in two other images (the references)
    path = project.parent / "gcp_image_px.csv"
    lines = path.read_text().splitlines(keepends=True)
    removed = [ln for ln in lines if ln.startswith(f"{point},{image},")]
    assert len(removed) == 1
    path.write_text("".join(ln for ln in lines if ln not in removed))
    truth = _truth_px(project, point, image)
    # the matching does not read the measurements (docs/outputs.md): it may run meanwhile, the adjustment after
    log = (project.parent / "matching.log").open("w")
    t_match = time.perf_counter()
    matching = subprocess.Popen([sys.executable, "-m", "pipeline", "-q", "run", str(project), "--until", "matching"],
                                cwd=ROOT, stdout=log, stderr=subprocess.STDOUT) if match_meanwhile else None
    wb = Workbench(project, prepare=False, quiet=True)
    driver = _chrome()
    t0 = time.perf_counter()
    try:
        with serving(wb) as url:
            driver.get(f"{url}/")
            _wait(driver, "document.getElementById('viewport').dataset.ready === '1'")
            driver.find_element(By.CSS_SELECTOR, f"#points li[data-point='{point}']").click()
            _wait(driver, f"document.getElementById('viewport').dataset.point === '{point}'")
            driver.find_element(By.CSS_SELECTOR, f"#images li[data-image='{image}']").click()
            _wait(driver, f"document.getElementById('viewport').dataset.image === '{image}' && "
                          f"document.getElementById('viewport').dataset.ready === '1'")
            view = driver.execute_script("return filmtri.view();")
            pos = wb.predict(image)[point]["pos"]
            assert view["point"] == point and (view["cx"], view["cy"]) == pytest.approx(pos, abs=1e-6)  # centred
            assert np.hypot(*(np.array(pos) - truth)) < 15.0
            assert driver.find_elements(By.ID, "mark-pos") and not driver.find_elements(By.ID, "mark-meas")
            body = driver.find_element(By.TAG_NAME, "body")
            body.send_keys("++")  # 4 screen px per scan px: a click lands within 1/8 px
            _wait(driver, "filmtri.view().scale === 4")
            x, y = driver.execute_script("return filmtri.screenFromScan(arguments[0], arguments[1]);",
                                         float(truth[0]), float(truth[1]))
            actions = ActionBuilder(driver)
            actions.pointer_action.move_to_location(int(round(x)), int(round(y))).click()
            actions.perform()
            row = None
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and row is None:
                row = next((r for r in _rows(path) if r["point"] == point and r["image"] == image), None)
                time.sleep(0.05)
            assert row is not None, "the click wrote no row"
            clicked = np.array([float(row["col_px"]), float(row["row_px"])])
            assert np.hypot(*(clicked - truth)) < 1.0, (clicked, truth)
            _wait(driver, "document.getElementById('mark-meas') !== null")
            assert "not measured" not in driver.find_element(By.ID, "m-px").text
            film = driver.find_element(By.ID, "m-film").text
            assert re.fullmatch(r"-?\d+\.\d{4}, -?\d+\.\d{4}", film), film
            ActionChains(driver).send_keys("r").perform()  # refine against the two other images
            _wait(driver, "document.getElementById('viewport').dataset.refined === '1'")
            assert "refined by" in driver.find_element(By.ID, "refinement").text
            row = next(r for r in _rows(path) if r["point"] == point and r["image"] == image)
            refined = np.array([float(row["col_px"]), float(row["row_px"])])
            assert np.hypot(*(refined - truth)) < 0.5, (refined, truth)
            # every other row as it was
            others = [ln for ln in path.read_text().splitlines(keepends=True) if not ln.startswith(f"{point},{image},")]
            assert others == [ln for ln in lines if ln not in removed]
            # the tiles were asked for and served, all by this machine
            tiles = [r for r in wb.requests if "tile" in r]
            assert any(r["tile"][0] == image and r["status"] == 200 for r in tiles), list(wb.requests)[-5:]
            assert all(r["client"] == "127.0.0.1" for r in wb.requests)
            requested = [json.loads(e["message"])["message"] for e in driver.get_log("performance")]
            urls = {m["params"]["request"]["url"] for m in requested if m.get("method") == "Network.requestWillBeSent"}
            assert any("/api/tiles/" in u for u in urls)
            outside = [u for u in urls if not (u.startswith(url + "/") or u.startswith("data:"))]
            assert not outside, outside
            # keys: next point and back, undo (back to the click) and refine again
            ActionChains(driver).send_keys("p").perform()
            _wait(driver, f"filmtri.view().point !== '{point}' && "
                          f"document.getElementById('viewport').dataset.ready === '1'")
            ActionChains(driver).send_keys("P").perform()
            _wait(driver, f"filmtri.view().point === '{point}' && filmtri.view().image === '{image}' && "
                          f"document.getElementById('viewport').dataset.ready === '1'")
            ActionChains(driver).send_keys("u").perform()
            _wait(driver, "document.getElementById('message').textContent.startsWith('undone')")
            row = next(r for r in _rows(path) if r["point"] == point and r["image"] == image)
            assert [float(row["col_px"]), float(row["row_px"])] == pytest.approx(clicked, abs=1e-3)
            driver.execute_script("document.getElementById('viewport').dataset.refined = '';")
            ActionChains(driver).send_keys("r").perform()
            _wait(driver, "document.getElementById('viewport').dataset.refined === '1'")
            row = next(r for r in _rows(path) if r["point"] == point and r["image"] == image)
            assert [float(row["col_px"]), float(row["row_px"])] == pytest.approx(refined, abs=1e-3)
            browser_s = time.perf_counter() - t0
            # the adjustment uses the new measurement (the matching, run meanwhile, is reused)
            if matching is not None:
                assert matching.wait(600) == 0, (project.parent / "matching.log").read_text()[-3000:]
            match_s = time.perf_counter() - t_match
            t1 = time.perf_counter()
            out = pipeline_cli("run", str(project), "--until", "adjustment").stdout
            adjust_s = time.perf_counter() - t1
            assert re.search(r"(?m)^\s+matching\s+reused", out), out
            res = _rows(wb.project.stage_dir("adjustment") / "residuals.csv")
            mine = [r for r in res if r["point"] == point and r["image"] == image]
            assert len(mine) == 1 and np.isfinite(float(mine[0]["vx_um"])), mine
            summary = json.loads((wb.project.stage_dir("adjustment") / "summary.json").read_text())
            assert summary["observations"]["scan_pixel_measurements"] == len(_rows(path))
            # after the adjustment the page shows the adjusted prediction, close to the truth
            driver.refresh()
            _wait(driver, f"document.getElementById('viewport').dataset.image === '{image}' && "
                          f"document.getElementById('viewport').dataset.ready === '1'")
            _wait(driver, "document.getElementById('mark-adj') !== null")
            adj = wb.predict(image)[point]["adjusted"]
            assert np.hypot(*(np.array(adj) - truth)) < 2.0
            # the review page: the coverage map and the tables; a row opens the measuring page at its image
            driver.get(f"{url}/review")
            _wait(driver, "document.getElementById('content').dataset.ready === '1'")
            assert len(driver.find_elements(By.CSS_SELECTOR, "#coverage polygon.fp")) == 21
            assert driver.find_elements(By.CSS_SELECTOR, "#largest tr.link")
            assert driver.find_elements(By.CSS_SELECTOR, "#diagnosis tbody tr")
            first = driver.find_element(By.CSS_SELECTOR, "#largest tr.link")
            href = first.get_attribute("data-href")
            first.click()  # (a tie point: its residual is shown, centred and ringed)
            _wait(driver, "window.filmtri && document.getElementById('viewport').dataset.ready === '1'")
            assert "residuals=1" in driver.current_url and driver.current_url.endswith(href)
            _wait(driver, "document.getElementById('mark-focus') !== null")
            severe = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
            assert not severe, severe
    finally:
        driver.quit()
        if matching is not None and matching.poll() is None:
            matching.terminate()
            matching.wait(30)
        log.close()
    print(f"browser measuring {browser_s:.1f} s (with the matching running), matching until done "
          f"{match_s:.1f} s, then pipeline --until adjustment {adjust_s:.1f} s")
