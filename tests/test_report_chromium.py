"""The HTML report in a real headless Chromium (Debian's `chromium`, driven over the DevTools
protocol): every page loads without console errors, every image loads, nothing is blank."""

import base64
import json
import shutil
import subprocess
import time
import urllib.request

import cv2
import numpy as np
import pytest
from evaluate_helpers import make_run

from endomd_batch.evaluate.sequence import evaluate_sequence
from endomd_batch.report.html import write_report

pytestmark = pytest.mark.slow
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--remote-allow-origins=*", "--window-size=1200,900"]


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
        for domain in ("Page", "Runtime", "Log"):
            dt.call(f"{domain}.enable")
        yield dt
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="module")
def report_index(tmp_path_factory):
    root = make_run(tmp_path_factory.mktemp("report"), names=("s0", "s1"), frames=12)
    for d in sorted(root.iterdir()):
        evaluate_sequence(d)
    return write_report(root)


def _open(dt: DevTools, url: str) -> dict:
    dt.events.clear()
    dt.call("Page.navigate", url=url)
    dt.wait_event("Page.loadEventFired")
    res = dt.call("Runtime.evaluate", returnByValue=True, expression="""(() => ({
        images: Array.from(document.images).map(i => [i.getAttribute('src'), i.complete,
                                                      i.naturalWidth]),
        links: Array.from(document.querySelectorAll('a')).map(a => a.href),
        external: Array.from(document.querySelectorAll('script[src],link[href]'))
                       .map(e => e.src || e.href),
        text: document.body.innerText}))()""")
    return res["result"]["value"]


def _screenshot_variance(dt: DevTools) -> float:
    shot = dt.call("Page.captureScreenshot", format="png")
    img = cv2.imdecode(np.frombuffer(base64.b64decode(shot["data"]), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape[0] > 100
    return float(img.astype(np.float64).var())


def test_report_pages_load_cleanly_with_every_image(browser, report_index):
    page = _open(browser, report_index.as_uri())
    assert browser.errors() == []
    assert "ATE (mm)" in page["text"] and "s0" in page["text"] and "mean" in page["text"]
    assert page["external"] == []  # no scripts or stylesheets fetched from anywhere
    assert _screenshot_variance(browser) > 50.0
    seq_pages = sorted(u for u in page["links"] if u.endswith("/index.html"))
    assert [u.split("/")[-2] for u in seq_pages] == ["s0", "s1"]
    for url in seq_pages:
        sub = _open(browser, url)
        assert browser.errors() == [], url
        names = sorted(src for src, _, _ in sub["images"])
        assert names == ["rho.png", "strip.png", "trajectory.png"], url
        assert all(done and width > 0 for _, done, width in sub["images"]), sub["images"]
        assert _screenshot_variance(browser) > 50.0


def test_a_missing_image_is_caught(browser, report_index):
    """The check above can fail: a page whose image is gone shows an error and naturalWidth 0."""
    page_dir = report_index.parent / "s1"
    (page_dir / "rho.png").unlink()
    sub = _open(browser, (page_dir / "index.html").as_uri())
    assert any(w == 0 for src, _, w in sub["images"] if src == "rho.png")
    assert browser.errors() != []
