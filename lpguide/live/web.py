"""The browser view of a live session: the overlay as it is drawn, the state and its reason, the
predicted error, the latency, the registration's quality, and the controls.

A small HTTP server (Python's own ``http.server``, one thread per request), bound to
``127.0.0.1`` unless told otherwise:

``GET /``              the page (no external files: it works on a machine with no network);
``GET /stream.mjpg``   the overlay as an MJPEG stream (``multipart/x-mixed-replace``, which
                       browsers show in an ``<img>``), each frame JPEG-encoded once, in the
                       server's thread, not the pipeline's;
``GET /frame.jpg``     the newest overlay as one JPEG;
``GET /status.json``   the state, status, reason, predicted error, latency, frame, registration;
``POST /control``      ``{"action": "start_sweep" | "end_sweep" | "accept" | "reset" |
                       "landmark", "level": "L3"}``: the user's controls
                       (:class:`~lpguide.live.session.LiveSession`); 400 with a one-line reason
                       for anything else.

The page shows "withheld" in red whenever the status is not valid, and the image it shows is
the one the pipeline drew (withheld frames carry the reason across the image).
"""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import cv2

from lpguide.errors import LpguideError

__all__ = ["PAGE", "WebView"]

ACTIONS = ("start_sweep", "end_sweep", "accept", "reset", "landmark")

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>lpguide live</title>
<style>
 body { font-family: sans-serif; background: #111; color: #eee; margin: 0; display: flex; }
 #view { padding: 12px; } #side { padding: 12px; width: 380px; }
 img { max-height: 92vh; border: 1px solid #444; }
 .state { font-size: 22px; font-weight: bold; margin-bottom: 6px; }
 .valid { color: #4c4; } .withheld { color: #e44; }
 table { border-collapse: collapse; margin: 8px 0; } td { padding: 2px 8px 2px 0; vertical-align: top; }
 td:first-child { color: #999; }
 button { margin: 3px 3px 3px 0; padding: 6px 10px; font-size: 14px; }
 #reason { min-height: 3em; }
</style></head>
<body>
<div id="view"><img id="overlay" src="/stream.mjpg" alt="live overlay"></div>
<div id="side">
 <div class="state" id="state">connecting</div>
 <div id="status" class="withheld">withheld</div>
 <div id="reason"></div>
 <table>
  <tr><td>predicted error</td><td id="bound">-</td></tr>
  <tr><td>latency</td><td id="latency">-</td></tr>
  <tr><td>frame</td><td id="frame">-</td></tr>
  <tr><td>frames/s</td><td id="fps">-</td></tr>
  <tr><td>registration</td><td id="registration">-</td></tr>
 </table>
 <div>
  <button id="start_sweep" onclick="act('start_sweep')">start sweep</button>
  <button id="end_sweep" onclick="act('end_sweep')">end sweep</button>
  <button id="accept" onclick="act('accept')">accept registration</button>
  <button id="reset" onclick="act('reset')">reset</button>
 </div>
 <div>landmark:
  <button onclick="mark('L1')">L1</button><button onclick="mark('L2')">L2</button>
  <button onclick="mark('L3')">L3</button><button onclick="mark('L4')">L4</button>
  <button onclick="mark('L5')">L5</button>
 </div>
 <div id="message"></div>
</div>
<script>
function act(action, extra) {
  fetch('/control', {method: 'POST', headers: {'Content-Type': 'application/json'},
                     body: JSON.stringify(Object.assign({action: action}, extra || {}))})
    .then(r => r.json()).then(j => { document.getElementById('message').textContent = j.message || j.error || ''; });
}
function mark(level) { act('landmark', {level: level}); }
function show(s) {
  document.getElementById('state').textContent = s.state;
  const st = document.getElementById('status');
  st.textContent = s.shown; st.className = s.shown === 'valid' ? 'valid' : 'withheld';
  document.getElementById('reason').textContent = s.reason || '';
  document.getElementById('bound').textContent = s.predicted_error_mm == null ? '-' : s.predicted_error_mm.toFixed(1) + ' mm (95 %)';
  document.getElementById('latency').textContent = s.latency_ms == null ? '-' : s.latency_ms.toFixed(1) + ' ms';
  document.getElementById('frame').textContent = s.frame == null ? '-' : s.frame;
  document.getElementById('fps').textContent = s.fps == null ? '-' : s.fps.toFixed(1);
  const r = s.registration;
  document.getElementById('registration').textContent = r ? ('fitness ' + r.fitness.toFixed(2) + ', RMSE ' +
      r.inlier_rmse_mm.toFixed(2) + ' mm' + (r.problem ? '; not trusted: ' + r.problem : '')) : '-';
}
function poll() {
  fetch('/status.json').then(r => r.json()).then(show).catch(() => {
    document.getElementById('state').textContent = 'no connection';
    const st = document.getElementById('status'); st.textContent = 'withheld'; st.className = 'withheld';
  }).finally(() => setTimeout(poll, 200));
}
poll();
</script>
</body></html>
"""


class _Handler(BaseHTTPRequestHandler):
    server_version = "lpguide-live"
    view: WebView  # set on the class made per server

    def log_message(self, *args) -> None:  # no request log on stderr
        pass

    def _send(self, code: int, body: bytes, ctype: str) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        path = self.path.split("?")[0]
        if path == "/":
            self._send(200, PAGE.encode(), "text/html; charset=utf-8")
        elif path == "/status.json":
            self._send(200, json.dumps(self.view.status()).encode(), "application/json")
        elif path == "/frame.jpg":
            jpg = self.view.jpeg()[1]
            if jpg is None:
                self._send(404, b"no frame yet", "text/plain")
            else:
                self._send(200, jpg, "image/jpeg")
        elif path == "/stream.mjpg":
            self._stream()
        else:
            self._send(404, b"not found", "text/plain")

    def _stream(self) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        seq = -1
        try:
            while not self.view.closed:
                seq, jpg = self.view.wait_jpeg(seq, timeout=1.0)
                if jpg is None:
                    continue
                self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                 + str(len(jpg)).encode() + b"\r\n\r\n" + jpg + b"\r\n")
                self.wfile.flush()
        except OSError:  # the browser went away
            pass

    def do_POST(self) -> None:  # noqa: N802
        if self.path.split("?")[0] != "/control":
            self._send(404, b"not found", "text/plain")
            return
        try:
            n = int(self.headers.get("Content-Length") or 0)
            body = json.loads(self.rfile.read(n) or b"{}")
            msg = self.view.control(body)
        except (ValueError, LpguideError) as err:
            self._send(400, json.dumps({"error": " ".join(str(err).split())}).encode(), "application/json")
            return
        self._send(200, json.dumps({"message": msg}).encode(), "application/json")


class WebView:
    """The browser view of a :class:`~lpguide.live.session.LiveSession` (module docstring); a
    publisher of :func:`lpguide.live.run.run_live` (:meth:`publish`, :meth:`models`)."""

    def __init__(self, session, port: int = 8080, host: str = "127.0.0.1", stop: threading.Event | None = None):
        self.session = session
        handler = type("Handler", (_Handler,), {"view": self})
        try:
            self._httpd = ThreadingHTTPServer((host, int(port)), handler)
        except OSError as err:
            raise LpguideError(f"--http-port {port}: cannot listen on {host}:{port} ({err.strerror})") from None
        self._httpd.daemon_threads = True
        self.host, self.port = host, self._httpd.server_address[1]
        self.url = f"http://{host}:{self.port}/"
        self._cv = threading.Condition()
        self._out = None
        self._latency = None
        self._seq = 0
        self._jpeg: tuple[int, bytes | None] = (-1, None)
        self._times: list[float] = []
        self.closed = False
        threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2},
                         name="lpguide-web", daemon=True).start()

    # -- publisher ----------------------------------------------------------------------------

    def publish(self, out, latency_ms) -> None:
        now = time.monotonic()
        with self._cv:
            self._out, self._latency = out, latency_ms
            self._seq += 1
            self._times = [t for t in self._times if now - t < 2.0] + [now]
            self._cv.notify_all()

    def models(self, registration) -> None:
        pass

    # -- what the handlers read ---------------------------------------------------------------

    def jpeg(self) -> tuple[int, bytes | None]:
        """The newest overlay as JPEG (encoded once per frame, by whichever handler asks first)."""
        with self._cv:
            out, seq = self._out, self._seq
            if out is None:
                return -1, None
            if self._jpeg[0] == seq:
                return self._jpeg
        ok, buf = cv2.imencode(".jpg", out.overlay, [cv2.IMWRITE_JPEG_QUALITY, 85])
        jpg = buf.tobytes() if ok else None
        with self._cv:
            if self._jpeg[0] < seq:
                self._jpeg = (seq, jpg)
        return seq, jpg

    def wait_jpeg(self, after: int, timeout: float) -> tuple[int, bytes | None]:
        with self._cv:
            if self._seq <= after:
                self._cv.wait(timeout)
            if self._seq <= after:
                return after, None
        return self.jpeg()

    def status(self) -> dict:
        s = self.session
        with self._cv:
            out, latency, times = self._out, self._latency, list(self._times)
        reg = s.registration_summary
        fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] else None
        d = {"state": s.state, "reason": s.reason, "shown": "withheld", "status": "withheld",
             "predicted_error_mm": None, "latency_ms": latency, "frame": None, "fps": fps,
             "registration": None if reg is None else {
                 "fitness": reg.get("fitness"), "inlier_rmse_mm": reg.get("inlier_rmse_mm"),
                 "problem": (reg.get("integrity") or {}).get("problem") or "",
                 "accepted": s.registration is not None}}
        if out is not None:
            d.update(status=out.status, shown=out.shown, frame=out.index, predicted_error_mm=out.predicted_error_mm,
                     reason=out.source_problem or out.reason, state=out.state)
        return d

    def control(self, body) -> str:
        """Apply a control from the page; returns what happened (raises on a bad request)."""
        if not isinstance(body, dict) or body.get("action") not in ACTIONS:
            raise LpguideError(f"control: expected an action among {', '.join(ACTIONS)}, got "
                               f"{body.get('action') if isinstance(body, dict) else body!r}")
        a, s = body["action"], self.session
        before = s.state
        if a == "landmark":
            level = body.get("level")
            if not isinstance(level, str) or not level:
                raise LpguideError("control landmark: give the level, e.g. {\"level\": \"L3\"}")
            s.mark_landmark(level)
            return f"the next sweep frame captures {level}" if s.state == "acquiring" else "not sweeping"
        {"start_sweep": s.start_sweep, "end_sweep": s.end_sweep, "accept": s.accept, "reset": s.reset}[a]()
        return f"{a}: {before} -> {s.state}"

    def close(self) -> None:
        self.closed = True
        with self._cv:
            self._cv.notify_all()
        self._httpd.shutdown()
        self._httpd.server_close()
