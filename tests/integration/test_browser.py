"""The live view in a browser: `errxfer demo --serve-web` on free 127.0.0.1 ports, its page loaded
in headless Chromium (Debian's, `make tools`) driven over the DevTools protocol, and the
screenshot checked by its pixels: past the loading screen, the map has drawn the targets' plots.

The screenshots are kept in `out/browser/` (git-ignored); the README's picture is one of them.
"""

from __future__ import annotations

import base64
import io
import itertools
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import websocket
from PIL import Image

from errxfer.services.demo import free_endpoint
from errxfer.services.viewer.service import COLOURS, port_free

ARTEFACTS = Path(__file__).resolve().parents[2] / "out" / "browser"
WIDTH, HEIGHT = 1400, 900
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def free_port() -> int:
    return int(free_endpoint().rsplit(":", 1)[1])


class DevTools:
    """A minimal client of the Chrome DevTools protocol over a page target's websocket."""

    def __init__(self, url: str) -> None:
        self.ws = websocket.create_connection(url, timeout=60)
        self.ids = itertools.count(1)

    def call(self, method: str, **params: object) -> dict:
        i = next(self.ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            reply = json.loads(self.ws.recv())
            if reply.get("id") == i:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def screenshot(self) -> Image.Image:
        data = self.call("Page.captureScreenshot", format="png")["data"]
        return Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")

    def close(self) -> None:
        self.ws.close()


def lines(stream, into: queue.Queue[str]) -> None:
    for line in stream:
        into.put(line)


def wait_for_line(out: queue.Queue[str], text: str, timeout_s: float, seen: list[str]) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            line = out.get(timeout=0.5)
        except queue.Empty:
            continue
        seen.append(line)
        if text in line:
            return line
    raise AssertionError(f"no line with {text!r} within {timeout_s} s: {''.join(seen)[-2000:]}")


def near(image: np.ndarray, colour: tuple[int, int, int], tolerance: int = 40) -> int:
    """Pixels within `tolerance` of a colour in every channel."""
    return int(np.all(np.abs(image.astype(int) - np.array(colour)) <= tolerance, axis=-1).sum())


@pytest.fixture
def demo_serving() -> Iterator[tuple[str, subprocess.Popen[str], list[str], tuple[int, int]]]:
    web, grpc = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ERRXFER_")}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "errxfer",
            "demo",
            "--serve-web",
            "--web-port",
            str(web),
            "--grpc-port",
            str(grpc),
            "--scans",
            "80",
            "--speed",
            "40",
            "--no-save",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    out: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lines, args=(proc.stdout, out), daemon=True).start()
    seen: list[str] = []
    try:
        line = wait_for_line(out, "until Ctrl-C", 180.0, seen)
        url = line.split("open ", 1)[1].split(" in a browser", 1)[0]
        assert url.startswith(f"http://127.0.0.1:{web}/?url=")
        yield url, proc, seen, (web, grpc)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[DevTools]:
    assert CHROMIUM is not None, "chromium is missing: `make tools` installs it (Debian: chromium)"
    port = free_port()
    proc = subprocess.Popen(
        [
            CHROMIUM,
            "--headless=new",
            "--no-sandbox",
            "--no-first-run",
            "--disable-extensions",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            f"--window-size={WIDTH},{HEIGHT}",
            "--remote-debugging-address=127.0.0.1",
            f"--remote-debugging-port={port}",
            f"--user-data-dir={tmp_path / 'profile'}",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60.0
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t["type"] == "page"]
                if pages:
                    break
            except OSError:
                pass
            assert time.monotonic() < deadline, "chromium's DevTools did not come up in 60 s"
            time.sleep(0.2)
        tools = DevTools(pages[0]["webSocketDebuggerUrl"])
        yield tools
        tools.close()
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


def test_the_web_viewer_draws_the_map_in_a_browser(demo_serving, browser):
    url, proc, seen, ports = demo_serving
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTEFACTS / "live-view.png"
    browser.call("Page.enable")
    browser.call(
        "Emulation.setDeviceMetricsOverride",
        width=WIDTH,
        height=HEIGHT,
        deviceScaleFactor=1,
        mobile=False,
    )
    browser.call("Page.navigate", url=url)
    # the map is the left three fifths: wait until the plots (raw red, corrected green, GPS
    # blue) are drawn there, the loading screen having none of them
    # there, and then until the drawing has settled (two screenshots alike)
    deadline = time.monotonic() + 120.0
    counts: dict[str, int] = {}
    drawn, before = False, None
    while time.monotonic() < deadline:
        time.sleep(1.0)
        image = browser.screenshot()
        pixels = np.asarray(image)
        if drawn and before is not None and np.array_equal(pixels, before):
            break
        before = pixels
        counts = {
            kind: near(pixels[:, : WIDTH * 3 // 5], COLOURS[kind])
            for kind in ("radar", "corrected", "gps")
        }
        drawn = all(n >= 30 for n in counts.values())
    image.save(shot)
    assert all(n >= 30 for n in counts.values()), (
        f"the map drew no plots ({counts} pixels of the plots' colours); screenshot: {shot}"
    )
    # the page is the viewer's, not its loading screen: it has drawn more than two colours
    colours = len(np.unique(np.asarray(image).reshape(-1, 3) // 32, axis=0))
    assert colours > 20, f"{colours} colours: the loading screen? screenshot: {shot}"
    # and Ctrl-C ends the demo, web viewer and all
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=20) == 0, "".join(seen)
    for port in ports:  # its rerun server gone with it (the browser's connections in TIME_WAIT)
        assert port_free("127.0.0.1", port), f"port {port} still taken after the demo ended"
