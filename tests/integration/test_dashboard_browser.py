"""The dashboard in a real browser: a saved .rrd served by ``rerun --serve-web`` (127.0.0.1 only), opened in headless
Chromium, screenshot over the DevTools protocol, and the panels checked to have rendered with data.

Needs ``chromium`` (or ``chromium-browser``) on PATH, else skipped (``.ci/install-chromium`` installs it). Takes about
a minute on 2 cores: the viewer's 43 MB wasm is compiled in software. Set ``HYBRID_UAV_SCREENSHOT=/some/file.png`` to
keep the screenshot.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
import urllib.parse
import urllib.request

import numpy as np
import pytest

from infra.dashboard import _COLORS, _TRAJ_COLORS
from tests.logtools.test_dashboard import write_flight_rrd

pytestmark = pytest.mark.slow

APP_TIMEOUT_S = 120  # wasm download + compile + first frame
DATA_TIMEOUT_S = 60  # after the app started: the recording streamed and drawn
WIDTH, HEIGHT = 1400, 900
#: colours drawn only when the panels show data: generator power, SOC and both runs' trajectories
MARKS = {"gen_power_w": _COLORS["gen_power_w"], "soc": _COLORS["soc"],
         "trajectory policy": _TRAJ_COLORS["policy"], "trajectory baseline": _TRAJ_COLORS["baseline"]}
MIN_MARK_PX = 150  # pixels of each mark colour beyond what the bare viewer shows
RERUN = os.path.join(os.path.dirname(sys.executable), "rerun")


# -- a minimal WebSocket client (RFC 6455, text frames, client masking) and DevTools session --------------------------

class WebSocket:
    GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"

    def __init__(self, url: str, timeout: float = 30.0):
        u = urllib.parse.urlsplit(url)
        self.sock = socket.create_connection((u.hostname, u.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16))
        path = u.path + ("?" + u.query if u.query else "")
        self.sock.sendall((f"GET {path} HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key.decode()}\r\n"
                           "Sec-WebSocket-Version: 13\r\n\r\n").encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("websocket handshake: connection closed")
            self.buf += chunk
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        accept = base64.b64encode(hashlib.sha1(key + self.GUID).digest())
        if not head.startswith(b"HTTP/1.1 101") or accept not in head:
            raise ConnectionError(f"websocket handshake refused: {head[:200]!r}")

    def _exact(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(max(65536, n - len(self.buf)))
            if not chunk:
                raise ConnectionError("websocket closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def _send_frame(self, opcode: int, payload: bytes) -> None:
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        body = (np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), n)).tobytes()
        self.sock.sendall(head + mask + body)

    def send(self, text: str) -> None:
        self._send_frame(0x1, text.encode())

    def recv(self) -> str:
        parts = []
        while True:
            b0, b1 = self._exact(2)
            opcode, n = b0 & 0x0F, b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._exact(8))[0]
            mask = self._exact(4) if b1 & 0x80 else None
            payload = self._exact(n)
            if mask:
                payload = (np.frombuffer(payload, np.uint8) ^ np.resize(np.frombuffer(mask, np.uint8), n)).tobytes()
            if opcode == 0x9:  # ping
                self._send_frame(0xA, payload)
                continue
            if opcode == 0x8:
                raise ConnectionError("websocket closed by the browser")
            if opcode in (0x1, 0x2, 0x0):
                parts.append(payload)
                if b0 & 0x80:
                    return b"".join(parts).decode()

    def close(self) -> None:
        try:
            self._send_frame(0x8, b"")
        except OSError:
            pass
        self.sock.close()


class DevTools:
    def __init__(self, ws_url: str):
        self.ws = WebSocket(ws_url)
        self.next_id = 0

    def call(self, method: str, timeout: float = 30.0, **params):
        self.next_id += 1
        self.ws.sock.settimeout(timeout)
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:  # skip events until our answer
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.next_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def evaluate(self, js: str):
        r = self.call("Runtime.evaluate", expression=js, returnByValue=True)
        return r.get("result", {}).get("value")

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", timeout=60, format="png")["data"])


# -- helpers ---------------------------------------------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, timeout: float, what: str, interval: float = 0.5):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        try:
            last = pred()
            if last:
                return last
        except (OSError, ValueError, RuntimeError) as e:  # not up yet, page navigating
            last = e
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what} (last: {last!r})")


def _http_ok(url: str) -> bool:
    with urllib.request.urlopen(url, timeout=5) as r:
        return r.status == 200


def _json(url: str):
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def _stop(proc: subprocess.Popen | None) -> None:
    """Stop a process this test started and its own process group (it was started in a new session)."""
    if proc is None or proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


def _image(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)


def _near(img: np.ndarray, rgb, tol: int = 40) -> int:
    """Pixels within ``tol`` (max abs channel difference) of ``rgb``."""
    return int((np.abs(img - np.array(rgb, np.int16)).max(axis=2) <= tol).sum())


JS_STATE = """(() => {
  const c = document.getElementById('the_canvas_id');
  const t = document.getElementById('center_text');
  return JSON.stringify({
    canvas: !!c && c.classList.contains('visible') && c.width > 0,
    text: t && !t.classList.contains('hidden') ? t.innerText.trim().slice(0, 200) : ''});
})()"""


# -- the test --------------------------------------------------------------------------------------------------------

def test_dashboard_renders_in_headless_chromium(tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium not installed (apt-get install chromium; .ci/install-chromium does it in CI)")
    rrd = tmp_path / "flight.rrd"
    write_flight_rrd(rrd, compare=True)

    env = dict(os.environ)
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        env[var] = str(tmp_path / var.lower())
        os.makedirs(env[var], exist_ok=True)
    env["HOME"] = str(tmp_path / "home")  # chromium's profile bits stay in tmp too
    os.makedirs(env["HOME"], exist_ok=True)
    subprocess.run([RERUN, "analytics", "disable"], env=env, capture_output=True, timeout=60, check=True)

    grpc_port, web_port, cdp_port = _free_port(), _free_port(), _free_port()
    server = browser = cdp = None
    server_log = open(tmp_path / "rerun-serve.log", "wb")
    browser_log = open(tmp_path / "chromium.log", "wb")
    try:
        server = subprocess.Popen(
            [RERUN, "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
             "--web-viewer-port", str(web_port), str(rrd)],
            env=env, stdin=subprocess.DEVNULL, stdout=server_log, stderr=subprocess.STDOUT, start_new_session=True)
        _wait(lambda: _http_ok(f"http://127.0.0.1:{web_port}/"), 60, "the rerun web viewer server")

        browser = subprocess.Popen(
            [chromium, "--headless=new", "--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
             "--window-size=1400,900", f"--remote-debugging-port={cdp_port}", "--remote-debugging-address=127.0.0.1",
             f"--user-data-dir={tmp_path / 'chromium-profile'}", "--no-first-run", "--no-default-browser-check",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--metrics-recording-only", "--disable-features=Translate,OptimizationHints,MediaRouter",
             "about:blank"],
            env=env, stdin=subprocess.DEVNULL, stdout=browser_log, stderr=subprocess.STDOUT, start_new_session=True)

        def page_target():
            pages = [p for p in _json(f"http://127.0.0.1:{cdp_port}/json/list") if p.get("type") == "page"]
            return pages[0]["webSocketDebuggerUrl"] if pages else None

        cdp = DevTools(_wait(page_target, 60, "chromium's DevTools endpoint"))
        grpc_url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        page_url = f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"
        cdp.call("Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT, deviceScaleFactor=1, mobile=False)
        bare_url = f"http://127.0.0.1:{web_port}/"  # the viewer without a recording, for comparison

        def app_started():
            st = json.loads(cdp.evaluate(JS_STATE) or "{}")
            return st if st.get("canvas") and not st.get("text") else None

        t0 = time.monotonic()
        cdp.call("Page.navigate", url=bare_url)
        _wait(app_started, APP_TIMEOUT_S, "the bare viewer app to start", interval=1)
        time.sleep(5)
        bare = _image(cdp.screenshot())
        bare_counts = {k: _near(bare, rgb) for k, rgb in MARKS.items()}

        cdp.call("Page.navigate", url=page_url)
        time.sleep(1)
        state = _wait(app_started, APP_TIMEOUT_S, "the viewer app to start with the recording", interval=1)
        app_s = time.monotonic() - t0

        # Panels drawn with data: the series colours of the blueprint show up (generator power, SOC, the trajectory).
        # Then wait for the picture to settle (the plots re-fit their axes while the recording streams in).
        png = img = prev = None
        deadline = time.monotonic() + DATA_TIMEOUT_S
        counts: dict[str, int] = {}
        settled = False
        while time.monotonic() < deadline:
            time.sleep(2)
            png = cdp.screenshot()
            img = _image(png)
            counts = {k: _near(img, rgb) for k, rgb in MARKS.items()}
            if all(counts[k] >= bare_counts[k] + MIN_MARK_PX for k in MARKS):
                if prev is not None and np.abs(img - prev).max(axis=2).astype(bool).mean() < 0.002:
                    settled = True
                    break
                prev = img
            else:
                prev = None
        out = tmp_path / "dashboard.png"
        out.write_bytes(png)
        keep = os.environ.get("HYBRID_UAV_SCREENSHOT")
        if keep:
            shutil.copyfile(out, keep)

        assert state["canvas"]
        print(f"app started after {app_s:.0f} s; colour marks {counts} (bare viewer {bare_counts}); "
              f"settled {settled}; {out}")
        assert img.shape[:2] == (HEIGHT, WIDTH), img.shape
        flat = img.reshape(-1, 3).astype(np.int64)
        distinct = len(np.unique(flat[:, 0] * 65536 + flat[:, 1] * 256 + flat[:, 2]))
        assert flat.std(axis=0).max() > 10, "uniform screenshot"
        assert distinct > 500, f"only {distinct} colours: panels not drawn ({out})"
        assert np.abs(img - bare).max(axis=2).astype(bool).mean() > 0.05, "looks like the viewer without data"
        # (the bare viewer has some orange: its "Software rasterizer" badge)
        assert all(counts[k] >= bare_counts[k] + MIN_MARK_PX for k in MARKS), \
            f"series colours missing: {counts} vs the bare viewer's {bare_counts} ({out}; app {app_s:.0f} s)"
    finally:
        if cdp is not None:
            cdp.ws.close()
        _stop(browser)
        _stop(server)
        server_log.close()
        browser_log.close()
