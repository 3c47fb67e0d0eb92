"""The HTML report in a real headless Chromium (Debian's `chromium`, driven over the DevTools
protocol) with the network off: every page loads without console errors and fetches nothing but
files inside the report folder, every image loads, the 3D view's WebGL canvas draws and a legend
click changes the picture, the lens timeline plots the EXR masks' coverage, thumbnails are
pictures of each sequence's mesh, and a cohort with a failed sequence still builds and shows
that sequence's error from the ledger.

One small cohort (two 10-frame synthetic sequences and a missing one) is processed with the real
`process` command and reported with the real `report` command, once for the module."""

import base64
import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import OpenEXR
import pytest
from cohortfactory import make_dataset, write_cohort

from endomd_batch.export.exr import read_exr_channels

pytestmark = pytest.mark.slow
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# WebGL: no GPU here, so ANGLE on SwiftShader (Chromium's CPU rasterizer); recent Chromium
# builds only fall back to it when --enable-unsafe-swiftshader is given.
FLAGS = ["--headless", "--no-sandbox", "--disable-quic", "--no-first-run",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--host-resolver-rules=MAP * ~NOTFOUND", "--remote-allow-origins=*",
         "--window-size=1200,900"]
ENV = dict(os.environ, OMP_NUM_THREADS="1")
PLANTED_FRAME = 4


class DevTools:
    """A minimal DevTools-protocol client over one page target."""

    def __init__(self, ws_url: str):
        import websocket

        self.ws = websocket.create_connection(ws_url, timeout=30, suppress_origin=True)
        self.next_id = 0
        self.events: list[dict] = []

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        my_id = self.next_id
        self.ws.send(json.dumps({"id": my_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == my_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def wait_event(self, method: str, timeout: float = 30.0) -> dict:
        deadline = time.monotonic() + timeout
        for i, ev in enumerate(self.events):
            if ev.get("method") == method:
                return self.events.pop(i)
        while time.monotonic() < deadline:
            msg = json.loads(self.ws.recv())
            if msg.get("method") == method:
                return msg
            self.events.append(msg)
        raise TimeoutError(method)

    def evaluate(self, expression: str):
        res = self.call("Runtime.evaluate", returnByValue=True, awaitPromise=True,
                        expression=expression)
        if "exceptionDetails" in res:
            raise RuntimeError(res["exceptionDetails"])
        return res["result"].get("value")

    def errors(self) -> list[str]:
        out = []
        for ev in self.events:
            m, p = ev.get("method"), ev.get("params", {})
            if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(f"console: {p.get('args')}")
            elif m == "Runtime.exceptionThrown":
                out.append(f"exception: {p.get('exceptionDetails')}")
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append(f"log: {p['entry'].get('text')} {p['entry'].get('url', '')}")
        return out

    def requests(self) -> list[str]:
        return [ev["params"]["request"]["url"] for ev in self.events
                if ev.get("method") == "Network.requestWillBeSent"]


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not shutil.which(CHROMIUM):
        pytest.fail("chromium is not installed: run scripts/setup.sh (it installs Debian's "
                    "chromium package for the tests)")
    profile = tmp_path_factory.mktemp("chromium-profile")
    proc = subprocess.Popen([CHROMIUM, *FLAGS, f"--user-data-dir={profile}",
                             "--remote-debugging-port=0", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.is_file() and port_file.read_text().strip()):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("chromium did not start its DevTools endpoint")
            time.sleep(0.2)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        dt = DevTools(page["webSocketDebuggerUrl"])
        for domain in ("Page", "Runtime", "Log", "Network"):
            dt.call(f"{domain}.enable")
        # the network is off for every page: only file:// loads
        dt.call("Network.emulateNetworkConditions", offline=True, latency=0,
                downloadThroughput=-1, uploadThroughput=-1)
        dt.call("Emulation.setDeviceMetricsOverride", width=1200, height=900,
                deviceScaleFactor=1, mobile=False)
        yield dt
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _plant_mask(exr: Path) -> tuple[float, float]:
    """Overwrite one frame's mask with a known pattern (and a lens channel); returns the
    coverages the timeline must show for it: mask ≥ 0.5 and lens ≥ 0.5."""
    with OpenEXR.File(str(exr)) as f:
        h, w = f.channels()["Y"].pixels.shape
    y = np.zeros((h, w), np.float32)
    y[5:25, 10:40] = 0.9  # 600 px in
    y[30:40, 10:40] = 0.49  # below the threshold: out
    y[45, :7] = 0.5  # at the threshold: in (as the evaluation counts)
    lens = np.zeros((h, w), np.float32)
    lens[:, : w // 4] = 0.8
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {"Y": y, "lens": lens}) as f:
        f.write(str(exr))
    return 607 / (h * w), (w // 4) / w


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    ids = make_dataset(tmp / "data", n=2, frames=10)
    manifest = write_cohort(tmp, tmp / "data", ids + ["missing"])
    res = subprocess.run([sys.executable, "-m", "endomd_batch", "process", str(manifest),
                          "--workers", "1", "--retries", "0"], capture_output=True, text=True,
                         env=ENV, timeout=300)
    assert res.returncode == 2, res.stderr  # the missing sequence fails, the others finish
    root = tmp / "out"
    planted = _plant_mask(root / ids[0] / "transient" / f"{PLANTED_FRAME:04d}.exr")
    rep = subprocess.run([sys.executable, "-m", "endomd_batch", "report", str(root)],
                         capture_output=True, text=True, env=ENV, timeout=300)
    assert rep.returncode == 0, rep.stderr
    return {"root": root, "ids": ids, "planted": planted, "stdout": rep.stdout,
            "stderr": rep.stderr, "index": root / "report" / "index.html"}


def _open(dt: DevTools, url: str) -> dict:
    dt.events.clear()
    dt.call("Page.navigate", url=url)
    dt.wait_event("Page.loadEventFired")
    return dt.evaluate("""(() => ({
        images: Array.from(document.images).map(i => [i.getAttribute('src'), i.complete,
                                                      i.naturalWidth]),
        links: Array.from(document.querySelectorAll('a')).map(a => a.href),
        scripts: Array.from(document.querySelectorAll('script[src]')).map(e => e.src),
        styles: Array.from(document.querySelectorAll('link[href]')).map(e => e.href),
        text: document.body.innerText}))()""")


def _screenshot(dt: DevTools, clip: dict | None = None) -> np.ndarray:
    kw = {"clip": dict(clip, scale=1)} if clip else {}
    shot = dt.call("Page.captureScreenshot", format="png", **kw)
    img = cv2.imdecode(np.frombuffer(base64.b64decode(shot["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > 50
    return img.astype(np.float64)


def _inside(url: str, folder: Path) -> bool:
    return url.startswith("file://") and Path(urllib.request.url2pathname(
        url[len("file://"):].split("#")[0])).resolve().is_relative_to(folder.resolve())


def test_report_command_prints_the_page_and_the_folder_size(cohort):
    index = cohort["index"]
    assert cohort["stdout"].strip() == index.resolve().as_uri()
    total = sum(p.stat().st_size for p in index.parent.rglob("*") if p.is_file())
    m = re.search(r"([\d.]+) (KB|MB) in (\d+) files", cohort["stderr"])
    assert m, cohort["stderr"]
    shown = float(m[1]) * {"KB": 1024, "MB": 1024**2}[m[2]]
    assert abs(shown - total) <= 0.05 * 1024**2
    assert int(m[3]) == sum(1 for p in index.parent.rglob("*") if p.is_file())
    # plotly's bundle once, at the top: no page carries its own copy
    assert [p.name for p in index.parent.rglob("plotly*.js")] == ["plotly.min.js"]
    assert all(p.stat().st_size < 3_000_000 for p in index.parent.rglob("*.html"))


def test_report_pages_load_cleanly_offline_with_every_image(browser, cohort):
    report = cohort["index"].parent
    page = _open(browser, cohort["index"].as_uri())
    assert browser.errors() == []
    assert "ATE (mm)" in page["text"] and cohort["ids"][0] in page["text"]
    assert page["scripts"] == [] and page["styles"] == []
    assert all(_inside(u, report) for u in page["links"]), page["links"]
    assert all(_inside(u, report) for u in browser.requests()), browser.requests()
    thumbs = [(src, w) for src, done, w in page["images"] if "thumb_" in src]
    assert len(thumbs) == 6 and all(w == 160 for _, w in thumbs), page["images"]
    seq_pages = sorted(u for u in page["links"] if u.endswith("/index.html")
                       and "/report/index.html" not in u)
    assert sorted({u.split("/")[-2] for u in seq_pages}) == cohort["ids"]
    for url in sorted(set(seq_pages)):
        sub = _open(browser, url)
        assert browser.errors() == [], url
        assert sub["scripts"] == [(report / "plotly.min.js").as_uri()]
        assert all(_inside(u, report) for u in sub["links"] + browser.requests()), url
        names = sorted(src for src, _, _ in sub["images"])
        # the lens strip shows the frames of most coverage: there is one exactly when some
        # frame's mask (EXR Y) reaches the threshold (with lens evidence on, as in cpu.yaml, a
        # tiny sequence may have none; the planted frame gives the first sequence one)
        seq = url.split("/")[-2]
        covered = any(float((read_exr_channels(p)["Y"] >= 0.5).mean()) > 0
                      for p in (cohort["root"] / seq / "transient").glob("*.exr"))
        if seq == cohort["ids"][0]:
            assert covered, url  # the planted mask
        want = ["coverage_map.png", "rho.png", "strip.png", "trajectory.png"]
        assert names == sorted(want + ["lens_strip.png"] * covered), url
        assert all(done and width > 0 for _, done, width in sub["images"]), sub["images"]
        assert "What the colours mean" in sub["text"] and "albedo" in sub["text"]


def test_thumbnails_are_each_sequences_mesh(cohort):
    report = cohort["index"].parent
    pics = {}
    for sid in cohort["ids"]:
        for view in ("side", "top", "end"):
            img = cv2.imread(str(report / sid / f"thumb_{view}.png"))
            fg = np.any(np.abs(img.astype(int) - img[0, 0].astype(int)) > 3, axis=-1)
            assert 0.05 < fg.mean() < 0.95, (sid, view)  # the mesh, not a blank frame
            # mucosa: red dominates where the mesh is
            assert img[fg][:, 2].mean() > img[fg][:, 1].mean(), (sid, view)
            pics[sid, view] = img
    a, b = cohort["ids"]
    for view in ("side", "top", "end"):
        assert np.abs(pics[a, view] - pics[b, view]).mean() > 2.0  # different meshes differ


def _scene_rect(dt: DevTools, scene: str) -> dict:
    return dt.evaluate(f"""(() => {{ const r = document.getElementById('{scene}')
        .getBoundingClientRect(); return {{x: r.x + window.scrollX, y: r.y + window.scrollY,
        width: r.width, height: r.height}}; }})()""")


def _wait_drawn(dt: DevTools, clip: dict, timeout: float = 20.0) -> np.ndarray:
    deadline = time.monotonic() + timeout
    while True:
        img = _screenshot(dt, clip)
        if img.std() > 10.0 or time.monotonic() > deadline:
            return img
        time.sleep(0.3)


def _click(dt: DevTools, x: float, y: float) -> None:
    for kind in ("mousePressed", "mouseReleased"):
        dt.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)


def test_3d_view_draws_and_a_legend_click_toggles_a_layer(browser, cohort):
    sid = cohort["ids"][0]
    _open(browser, (cohort["index"].parent / sid / "index.html").as_uri())
    assert browser.evaluate("document.querySelectorAll('#view3d canvas').length") >= 1
    browser.evaluate("window.scrollTo(0, 0)")
    left, right = _scene_rect(browser, "scene"), _scene_rect(browser, "scene2")
    assert left["width"] > 300 and left["height"] > 300
    before = _wait_drawn(browser, left)
    assert before.std() > 10.0  # the WebGL canvas drew something, not a uniform area
    assert _wait_drawn(browser, right).std() > 10.0
    item = browser.evaluate("""(() => { const it = Array.from(document.querySelectorAll(
        '#view3d .legend .traces')).find(e => e.textContent.startsWith('mesh ('));
        const r = it.querySelector('.legendtoggle').getBoundingClientRect();
        return {x: r.x + r.width / 2, y: r.y + r.height / 2}; })()""")
    _click(browser, item["x"], item["y"])
    time.sleep(1.0)
    assert browser.evaluate("document.getElementById('view3d').data[0].visible") == "legendonly"
    hidden = _screenshot(browser, left)
    assert np.abs(hidden - before).mean() > 3.0  # the mesh is gone from the picture
    _click(browser, item["x"], item["y"])
    time.sleep(1.0)
    shown = _screenshot(browser, left)
    assert np.abs(shown - before).mean() < np.abs(hidden - before).mean() / 3
    # turning the left scene turns the right one with it (the page's camera link)
    right_before = _screenshot(browser, right)
    eye = browser.evaluate("""(async () => { const gd = document.getElementById('view3d');
        await Plotly.relayout(gd, {'scene.camera': {eye: {x: 2.1, y: 0.2, z: 0.3},
                                                    up: {x: 0, y: 0, z: 1}}});
        await new Promise(r => setTimeout(r, 300));
        return gd.layout.scene2.camera.eye; })()""")
    assert eye == pytest.approx({"x": 2.1, "y": 0.2, "z": 0.3})
    time.sleep(0.5)
    assert np.abs(_screenshot(browser, right) - right_before).mean() > 3.0
    assert browser.errors() == []


def test_lens_timeline_shows_the_exr_masks_coverage(browser, cohort):
    sid = cohort["ids"][0]
    seq = cohort["root"] / sid
    _open(browser, (cohort["index"].parent / sid / "index.html").as_uri())
    traces = browser.evaluate("""Object.fromEntries(document.getElementById('lens-timeline')
        .data.map(t => [t.name, [Array.from(t.x), Array.from(t.y)]]))""")
    x, y = traces["transient mask coverage"]
    expect, expect_lens = {}, {}
    for exr in sorted((seq / "transient").glob("*.exr")):
        ch = read_exr_channels(exr)
        expect[int(exr.stem)] = float(np.mean(ch["Y"] >= 0.5))
        if "lens" in ch:  # every frame with lens evidence on (cpu.yaml), else the planted
            expect_lens[int(exr.stem)] = float(np.mean(ch["lens"] >= 0.5))
    assert x == sorted(expect) and len(x) == 10
    assert y == pytest.approx([expect[f] for f in x], abs=1e-12)
    mask_share, lens_share = cohort["planted"]
    assert y[x.index(PLANTED_FRAME)] == pytest.approx(mask_share, abs=1e-12)
    lx, ly = traces["lens evidence coverage"]
    assert ly[lx.index(PLANTED_FRAME)] == pytest.approx(lens_share, abs=1e-12)
    assert [v for f, v in zip(lx, ly) if f in expect_lens] == pytest.approx(
        [expect_lens[f] for f in lx if f in expect_lens], abs=1e-12)
    assert all(v is None for f, v in zip(lx, ly) if f not in expect_lens)  # no channel: a gap
    assert any(name.startswith("τ_ρ") for name in traces) and "ρ_t" in traces
    text = browser.evaluate("document.body.innerText")
    assert "flushes from the ground-truth labels" in text


def test_a_failed_sequence_shows_its_error(browser, cohort):
    page = _open(browser, cohort["index"].as_uri())
    assert browser.errors() == []
    row = next(line for line in page["text"].splitlines() if line.startswith("missing"))
    assert "FAILED" in row and "ingest" in row and "sequence folder not found" in row
    assert not any("/missing/" in u for u in page["links"])
    assert "2 sequences evaluated, 1 failed" in page["text"]


def test_a_missing_image_is_caught(browser, cohort):
    """The image check can fail: a page whose image is gone shows an error and naturalWidth 0."""
    page_dir = cohort["index"].parent / cohort["ids"][1]
    (page_dir / "rho.png").unlink()
    sub = _open(browser, (page_dir / "index.html").as_uri())
    assert any(w == 0 for src, _, w in sub["images"] if src == "rho.png")
    assert browser.errors() != []


def test_a_damaged_output_fails_its_own_page_not_the_report(cohort, tmp_path):
    """A truncated static_gaussians.ply (the 3D view reads it) must not stop the cohort's report:
    that sequence's row and page say what is wrong, the other sequence's page is built."""
    root = tmp_path / "out"
    shutil.copytree(cohort["root"], root, ignore=shutil.ignore_patterns("report"))
    bad, good = cohort["ids"][1], cohort["ids"][0]
    ply = root / bad / "static_gaussians.ply"
    ply.write_bytes(ply.read_bytes()[:200])
    rep = subprocess.run([sys.executable, "-m", "endomd_batch", "report", str(root)],
                         capture_output=True, text=True, env=ENV, timeout=300)
    assert rep.returncode == 0, rep.stderr
    index = (root / "report" / "index.html").read_text()
    assert "static_gaussians.ply" in index and "report:" in index
    page = (root / "report" / bad / "index.html").read_text()
    assert "could not be built" in page and "static_gaussians.ply" in page
    assert "What the colours mean" in (root / "report" / good / "index.html").read_text()
