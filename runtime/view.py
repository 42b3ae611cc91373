"""`tileloc view`: a live web view of one robot, served on 127.0.0.1, with no internet resources.

The page (one HTML document, inline CSS and JS, a canvas) polls `/state` (JSON) and
`/image.png` and draws: the floor's tile grid, the true pose (sim/truth, in sim only), the
estimate's boxes and hull and point estimate, the setpoint with the controller's Lissajous path
and the trails of truth and estimate, the camera image with the tile grid the vision detected
(state/observation's y) drawn over it, and every node's health.

Sources: a live Zenoh session (a client of the router, like every tool), or a recording
(`--file FILE.mcap`, played at its recorded timing or `--speed`, looping with `--loop`).
Zenoh callbacks (or the replay thread) only store bytes under a lock; decoding happens there too
but is cheap JSON, and images are PNG-encoded at most once per new frame, when the page asks.

For tests and scripts the page exposes what it drew: `<body data-frames=N data-layers="...">`
and `#status` (Chromium's `--dump-dom` shows them after the page's script ran).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import msgspec

from tileloc.runtime.cli import Command
from tileloc.runtime.config import Config, config_from_args
from tileloc.runtime.keys import PREFIX, key, message_type
from tileloc.runtime.messages import DecodeError, Image, decode

log = logging.getLogger("tileloc.view")
TRAIL = 3000


class ViewState:
    """The newest message of each key, trails of poses, and health per node; thread-safe."""

    def __init__(self, config: Config, source: str) -> None:
        self.config = config
        self.source = source
        self._lock = threading.Lock()
        self.latest: dict[str, dict[str, Any]] = {}
        self.health: dict[str, dict[str, Any]] = {}
        self.trails: dict[str, deque[tuple[float, float]]] = {
            p: deque(maxlen=TRAIL) for p in ("sim/truth", "state/estimate", "state/setpoint")
        }
        self.counts: dict[str, int] = {}
        self.rejected = 0
        self._image: bytes | None = None
        self._image_seq = 0
        self._png: tuple[int, bytes] | None = None
        self._image_stamp_ns = 0
        # Observations by the stamp of the frame they came from, so the overlay drawn on the image
        # is that image's grid, not a later frame's (the robot moves between frames).
        self._observations: dict[int, dict[str, Any]] = {}
        self.received_at: float | None = None

    def ingest(self, path: str, payload: bytes) -> None:
        """One wire message (any thread)."""
        try:
            msg_type = message_type(path)
        except KeyError:
            return
        with self._lock:
            self.counts[path] = self.counts.get(path, 0) + 1
            self.received_at = time.monotonic()
            if msg_type is Image:
                self._image = payload
                self._image_seq += 1
                self._image_stamp_ns = _image_stamp(payload)
                return
        try:
            msg = decode(payload, msg_type)
        except DecodeError:
            with self._lock:
                self.rejected += 1
            return
        data = msgspec.to_builtins(msg)
        with self._lock:
            if path.startswith("health/"):
                self.health[path.removeprefix("health/")] = data
                return
            self.latest[path] = data
            if path == "state/observation":
                self._observations[data["image_stamp_ns"]] = data
                while len(self._observations) > 64:
                    del self._observations[next(iter(self._observations))]
            trail = self.trails.get(path)
            if trail is not None:
                trail.append((round(data["x_m"], 4), round(data["y_m"], 4)))

    def snapshot(self) -> dict[str, Any]:
        c = self.config
        with self._lock:
            age = None if self.received_at is None else time.monotonic() - self.received_at
            return {
                "robot": c.robot.id,
                "source": self.source,
                "age_s": age,
                "counts": dict(self.counts),
                "rejected": self.rejected,
                "latest": dict(self.latest),
                "health": dict(self.health),
                "trails": {k: list(v) for k, v in self.trails.items()},
                "image_seq": self._image_seq,
                "image_stamp_ns": self._image_stamp_ns,
                # The observation of the frame on show, if it has arrived (else the newest).
                "image_observation": self._observations.get(self._image_stamp_ns),
                "setup": _setup(c),
            }

    def png(self) -> bytes | None:
        """The newest camera image as PNG, encoded once per frame."""
        import cv2

        with self._lock:
            payload, seq, cached = self._image, self._image_seq, self._png
        if payload is None:
            return None
        if cached is not None and cached[0] == seq:
            return cached[1]
        try:
            img = decode(payload, Image)
        except DecodeError:
            return None
        ok, buf = cv2.imencode(".png", img.pixels)
        if not ok:
            return None
        data = buf.tobytes()
        with self._lock:
            self._png = (seq, data)
        return data


def _image_stamp(payload: bytes) -> int:
    """The stamp of an image payload from its JSON header alone (no pixel decoding)."""
    try:
        n = int.from_bytes(payload[:4], "little")
        return int(json.loads(payload[4 : 4 + n]).get("stamp_ns", 0))
    except (ValueError, TypeError, AttributeError):
        return 0


def _setup(c: Config) -> dict[str, Any]:
    """What the page needs to draw the floor, the path and the camera overlay."""
    tile = c.tiles.size_m
    cam = c.camera
    ctl = c.controller
    w, h = cam.width, cam.height
    # The overlay is the ideal (undistorted) camera: good to a few pixels, which is what a person sees.
    cx, cy = (
        (cam.intrinsics[2], cam.intrinsics[3]) if len(cam.intrinsics) == 4 else ((w - 1) / 2, (h - 1) / 2)
    )
    ppt = cam.px_per_tile
    return {
        "tile_m": tile,
        "camera": {
            "width": w,
            "height": h,
            "cx": cx,
            "cy": cy,
            "px_per_tile": ppt,
            "mount_offset_tiles": [v / tile for v in cam.mount_offset_m],
            "mount_yaw_rad": cam.mount_yaw_rad,
        },
        "path": {
            "centre_m": list(ctl.centre_m),
            "amplitude_m": list(ctl.amplitude_m),
            "phase_rad": ctl.phase_rad,
        },
        "initial_pose": list(c.robot.initial_pose),
    }


def _handler(state: ViewState) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "tileloc-view"

        def log_message(self, fmt: str, *args: Any) -> None:  # requests go to debug, not stderr
            log.debug(fmt, *args)

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            # Nothing on the page may come from elsewhere.
            self.send_header(
                "Content-Security-Policy",
                "default-src 'self'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; img-src 'self'",
            )
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            route = self.path.split("?", 1)[0]
            if route in ("/", "/index.html"):
                self._send(200, PAGE.encode(), "text/html; charset=utf-8")
            elif route == "/state":
                self._send(200, json.dumps(state.snapshot(), allow_nan=False).encode(), "application/json")
            elif route == "/image.png":
                png = state.png()
                if png is None:
                    self._send(404, b"no image yet", "text/plain")
                else:
                    self._send(200, png, "image/png")
            else:
                self._send(404, b"not found", "text/plain")

    return Handler


def serve(state: ViewState, host: str, port: int) -> ThreadingHTTPServer:
    """Bind the page's server (loopback by default); the caller runs `serve_forever`."""
    server = ThreadingHTTPServer((host, port), _handler(state))
    server.daemon_threads = True
    return server


def _play(state: ViewState, path: str, speed: float, loop: bool, stop: threading.Event) -> None:
    from tileloc.runtime.recording import key_path, read_mcap
    from tileloc.runtime.tools import replay

    while not stop.is_set():
        replay(
            read_mcap(path),
            lambda k, payload, _enc: state.ingest(key_path(k), payload),
            speed=speed,
            sleep=lambda s: stop.wait(s),
            stopped=stop.is_set,
        )
        if not loop:
            return


def _view(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if args.host not in ("127.0.0.1", "localhost", "::1") and not args.allow_remote:
        print("tileloc view: serving beyond loopback needs --allow-remote", file=sys.stderr)
        return 2
    stop = threading.Event()
    bus = None
    if args.file:
        state = ViewState(config, f"recording {args.file}")
        threading.Thread(
            target=_play, args=(state, args.file, args.speed, args.loop, stop), daemon=True
        ).start()
    else:
        from tileloc.runtime.zenoh_session import ZenohBus, open_session

        state = ViewState(config, "live")
        try:
            bus = ZenohBus(open_session(config.zenoh, wait_s=args.wait))
        except ConnectionError as exc:
            print(f"tileloc view: {exc}", file=sys.stderr)
            return 1
        head = f"{PREFIX}/{config.robot.id}/"
        bus.subscribe(key(config.robot.id, "**"), lambda k, p: state.ingest(k.removeprefix(head), p))
    try:
        server = serve(state, args.host, args.port)
    except OSError as exc:
        print(f"tileloc view: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        if bus is not None:
            bus.close()
        return 1
    host, port = server.server_address[:2]
    print(f"tileloc view: http://{host}:{port}/ ({state.source}, robot {config.robot.id})", flush=True)
    import signal

    def on_signal(*_: object) -> None:
        stop.set()
        threading.Thread(target=server.shutdown, daemon=True).start()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        server.serve_forever(poll_interval=0.2)
    finally:
        stop.set()
        server.server_close()
        if bus is not None:
            bus.close()
    return 0


def _view_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, default=8470, help="HTTP port on --host (default 8470; 0: any free)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument("--allow-remote", action="store_true", help="allow a --host beyond loopback")
    p.add_argument("--file", metavar="FILE.mcap", help="show a recording instead of the live session")
    p.add_argument("--speed", type=float, default=1.0, help="recording playback speed (0: flat out)")
    p.add_argument("--loop", action="store_true", help="play the recording again and again")
    p.add_argument("--wait", type=float, default=5.0, help="seconds to wait for the router (default 5)")


VIEW = Command(
    help="live web view (floor, truth, estimate, setpoint, camera + grid, health) on 127.0.0.1",
    run=_view,
    add_arguments=_view_args,
)

PAGE = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>tileloc view</title>
<style>
  body { margin: 0; font: 13px/1.35 system-ui, sans-serif; background: #15181c; color: #dde3ea; }
  header { padding: 6px 12px; background: #1f242b; display: flex; gap: 18px; align-items: baseline; }
  header b { font-size: 15px; }
  main { display: grid; grid-template-columns: minmax(420px, 3fr) minmax(320px, 2fr); gap: 10px; padding: 10px; }
  .panel { background: #1c2026; border-radius: 6px; padding: 8px; }
  .panel h2 { margin: 0 0 6px; font-size: 12px; text-transform: uppercase; letter-spacing: .06em; color: #8ea0b3; }
  canvas { width: 100%; display: block; background: #0f1114; border-radius: 4px; }
  table { width: 100%; border-collapse: collapse; font-variant-numeric: tabular-nums; }
  td, th { padding: 2px 4px; text-align: left; border-bottom: 1px solid #2a3038; white-space: nowrap; }
  td:nth-child(4) { white-space: normal; }
  .ok { color: #7bd88f; } .bad { color: #ff7272; } .warn { color: #f2c14e; }
  .legend span { margin-right: 12px; white-space: nowrap; }
  .sw { display: inline-block; width: 10px; height: 10px; border-radius: 2px; margin-right: 4px; vertical-align: -1px; }
  #status { color: #8ea0b3; }
</style></head>
<body data-frames="0" data-layers="">
<header><b>tileloc view</b><span id="robot"></span><span id="source"></span><span id="status">waiting…</span></header>
<main>
  <div class="panel"><h2>Floor</h2><canvas id="floor" width="900" height="640"></canvas>
    <div class="legend">
      <span><i class="sw" style="background:#4cd964"></i>truth</span>
      <span><i class="sw" style="background:#4aa3ff"></i>estimate (boxes, hull, point)</span>
      <span><i class="sw" style="background:#ff6b6b"></i>setpoint + path</span>
    </div></div>
  <div>
    <div class="panel"><h2>Camera + detected grid</h2><canvas id="camera" width="640" height="480"></canvas>
      <div id="obs"></div></div>
    <div class="panel" style="margin-top:10px"><h2>Estimate</h2><div id="est"></div></div>
    <div class="panel" style="margin-top:10px"><h2>Health</h2><table id="health"></table></div>
  </div>
</main>
<script>
"use strict";
let frames = 0, imageSeq = -1, lastState = null;
const img = new Image();
let imgReady = false;
img.onload = () => { imgReady = true; };
const $ = (id) => document.getElementById(id);
const fmt = (v, d = 3) => (v === undefined || v === null || !isFinite(v)) ? "–" : Number(v).toFixed(d);

function bounds(s) {
  const xs = [], ys = [];
  const add = (x, y) => { if (isFinite(x) && isFinite(y)) { xs.push(x); ys.push(y); } };
  const p = s.setup.path;
  add(p.centre_m[0] - p.amplitude_m[0], p.centre_m[1] - p.amplitude_m[1]);
  add(p.centre_m[0] + p.amplitude_m[0], p.centre_m[1] + p.amplitude_m[1]);
  add(s.setup.initial_pose[0], s.setup.initial_pose[1]);
  for (const k in s.trails) for (const q of s.trails[k]) add(q[0], q[1]);
  const e = s.latest["state/estimate"];
  if (e) { add(e.hull[0][0], e.hull[1][0]); add(e.hull[0][1], e.hull[1][1]); }
  const pad = 0.3;
  return [Math.min(...xs) - pad, Math.max(...xs) + pad, Math.min(...ys) - pad, Math.max(...ys) + pad];
}

function drawFloor(s, layers) {
  const cv = $("floor"), g = cv.getContext("2d");
  const [x0, x1, y0, y1] = bounds(s);
  const sc = Math.min(cv.width / (x1 - x0), cv.height / (y1 - y0));
  const ox = (cv.width - sc * (x1 - x0)) / 2, oy = (cv.height - sc * (y1 - y0)) / 2;
  const X = (x) => ox + (x - x0) * sc, Y = (y) => cv.height - oy - (y - y0) * sc;
  g.fillStyle = "#d9d4c7"; g.fillRect(0, 0, cv.width, cv.height);
  const t = s.setup.tile_m;
  g.strokeStyle = "#6f675a"; g.lineWidth = Math.max(1, 0.004 * sc);
  g.beginPath();
  for (let k = Math.floor(x0 / t); k * t <= x1; k++) { g.moveTo(X(k * t), 0); g.lineTo(X(k * t), cv.height); }
  for (let k = Math.floor(y0 / t); k * t <= y1; k++) { g.moveTo(0, Y(k * t)); g.lineTo(cv.width, Y(k * t)); }
  g.stroke(); layers.add("grid");
  // The controller's Lissajous path and the setpoint.
  const p = s.setup.path;
  g.strokeStyle = "rgba(255,107,107,0.55)"; g.lineWidth = 1.5; g.setLineDash([6, 4]); g.beginPath();
  for (let i = 0; i <= 400; i++) {
    const a = (2 * Math.PI * i) / 400 + p.phase_rad;
    const x = p.centre_m[0] + p.amplitude_m[0] * Math.cos(a), y = p.centre_m[1] + p.amplitude_m[1] * Math.sin(2 * a);
    i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y));
  }
  g.stroke(); g.setLineDash([]); layers.add("path");
  const trail = (name, color) => {
    const tr = s.trails[name]; if (!tr || tr.length < 2) return;
    g.strokeStyle = color; g.lineWidth = 2; g.beginPath();
    tr.forEach((q, i) => i ? g.lineTo(X(q[0]), Y(q[1])) : g.moveTo(X(q[0]), Y(q[1])));
    g.stroke();
  };
  trail("sim/truth", "rgba(47,191,79,0.85)");
  // The point estimate as dots: when it is ambiguous it jumps between boxes, and lines would draw spokes.
  g.fillStyle = "rgba(74,163,255,0.6)";
  for (const q of s.trails["state/estimate"] || []) g.fillRect(X(q[0]) - 1, Y(q[1]) - 1, 2, 2);
  const e = s.latest["state/estimate"];
  if (e) {
    g.lineWidth = 1.5;
    for (const h of e.hypotheses) {
      const b = h.box;
      g.fillStyle = "rgba(74,163,255,0.25)"; g.strokeStyle = "#4aa3ff";
      const w = Math.max(2, (b[0][1] - b[0][0]) * sc), hh = Math.max(2, (b[1][1] - b[1][0]) * sc);
      g.fillRect(X(b[0][0]), Y(b[1][1]), w, hh); g.strokeRect(X(b[0][0]), Y(b[1][1]), w, hh);
    }
    const hu = e.hull;
    g.setLineDash([4, 3]); g.strokeStyle = "#1f6fd1"; g.lineWidth = 2;
    g.strokeRect(X(hu[0][0]) - 2, Y(hu[1][1]) - 2, (hu[0][1] - hu[0][0]) * sc + 4, (hu[1][1] - hu[1][0]) * sc + 4);
    g.setLineDash([]);
    pose(g, X(e.x_m), Y(e.y_m), e.heading_rad, "#4aa3ff", 12);
    layers.add("estimate");
  }
  const tr = s.latest["sim/truth"];
  if (tr) { pose(g, X(tr.x_m), Y(tr.y_m), tr.heading_rad, "#2fbf4f", 14); layers.add("truth"); }
  const sp = s.latest["state/setpoint"];
  if (sp) {
    g.fillStyle = "#ff6b6b"; g.beginPath(); g.arc(X(sp.x_m), Y(sp.y_m), 6, 0, 2 * Math.PI); g.fill();
    layers.add("setpoint");
  }
  // Scale bar: 1 m.
  g.fillStyle = "#333"; g.fillRect(12, cv.height - 18, sc, 4);
  g.font = "12px system-ui"; g.fillText("1 m", 14 + sc, cv.height - 12);
}

function pose(g, x, y, th, color, r) {
  g.save(); g.translate(x, y); g.rotate(-th);
  g.fillStyle = color; g.strokeStyle = "#111"; g.lineWidth = 1.5;
  g.beginPath(); g.moveTo(r, 0); g.lineTo(-r * 0.7, r * 0.6); g.lineTo(-r * 0.4, 0); g.lineTo(-r * 0.7, -r * 0.6);
  g.closePath(); g.fill(); g.stroke(); g.restore();
}

function drawCamera(s, layers) {
  const cv = $("camera"), g = cv.getContext("2d"), cam = s.setup.camera;
  if (cv.width !== cam.width || cv.height !== cam.height) { cv.width = cam.width; cv.height = cam.height; }
  g.fillStyle = "#222"; g.fillRect(0, 0, cv.width, cv.height);
  if (imgReady) { g.drawImage(img, 0, 0, cv.width, cv.height); layers.add("image"); }
  const o = s.image_observation || s.latest["state/observation"];
  if (!o) { $("obs").textContent = "no observation"; return; }
  // y = robot pose in tile units modulo the grid's symmetries. A floor point w seen at robot-frame
  // point a = Rot(-y3)(w - y12); camera frame c = Rot(-psi)(a - offset); pixel u = cx - c2 s,
  // v = cy - c1 s (c1 forward = image up, c2 left), as tileloc.vision.CameraModel says.
  const [y1, y2, y3] = o.y, s_ = cam.px_per_tile, psi = cam.mount_yaw_rad, off = cam.mount_offset_tiles;
  const px = (w1, w2) => {
    const d1 = w1 - y1, d2 = w2 - y2;
    const a1 = Math.cos(y3) * d1 + Math.sin(y3) * d2, a2 = -Math.sin(y3) * d1 + Math.cos(y3) * d2;
    const b1 = a1 - off[0], b2 = a2 - off[1];
    const c1 = Math.cos(psi) * b1 + Math.sin(psi) * b2, c2 = -Math.sin(psi) * b1 + Math.cos(psi) * b2;
    return [cam.cx - c2 * s_, cam.cy - c1 * s_];
  };
  const R = Math.ceil(Math.hypot(cam.width, cam.height) / s_) + 2;
  g.strokeStyle = "rgba(255,80,200,0.9)"; g.lineWidth = 2; g.beginPath();
  for (let k = -R; k <= R; k++) {
    let p = px(k, y2 - R), q = px(k, y2 + R); g.moveTo(...p); g.lineTo(...q);
    p = px(y1 - R, k); q = px(y1 + R, k); g.moveTo(...p); g.lineTo(...q);
  }
  g.stroke(); layers.add("grid-overlay");
  $("obs").textContent = `y = (${fmt(y1)}, ${fmt(y2)}) tiles, ${fmt(y3 * 180 / Math.PI, 2)}°  ± (${o.bound.map((b) => fmt(b)).join(", ")})`;
}

function drawText(s) {
  const e = s.latest["state/estimate"], tr = s.latest["sim/truth"];
  if (e) {
    const cls = e.status === "tracking" ? "ok" : e.status === "lost" ? "bad" : "warn";
    let txt = `<span class="${cls}">${e.status}</span> · ${e.hypotheses.length} box(es) · x ${fmt(e.x_m)} y ${fmt(e.y_m)} m · θ ${fmt(e.heading_rad * 180 / Math.PI, 1)}°`;
    if (tr) txt += ` · error ${fmt(Math.hypot(e.x_m - tr.x_m, e.y_m - tr.y_m) * 1000, 1)} mm`;
    $("est").innerHTML = txt;
  } else $("est").textContent = "no estimate yet";
  const rows = Object.keys(s.health).sort().map((n) => {
    const h = s.health[n];
    const st = !h.alive ? '<span class="bad">stopped</span>' : h.status === "ok" ? '<span class="ok">ok</span>' : `<span class="warn">${h.status}</span>`;
    const rates = Object.entries(h.rates_hz || {}).map(([k, v]) => `${k} ${fmt(v, 1)}`).join(", ");
    const rej = Object.values(h.rejected || {}).reduce((a, b) => a + b, 0);
    return `<tr><td>${n}</td><td>${st}</td><td>${fmt(h.uptime_s, 0)} s</td><td>${rates || "–"}</td><td>${rej ? rej + " rejected" : ""}</td></tr>`;
  });
  $("health").innerHTML = "<tr><th>node</th><th>status</th><th>up</th><th>input rates (Hz)</th><th></th></tr>" + rows.join("");
}

async function poll() {
  try {
    const r = await fetch("/state", { cache: "no-store" });
    const s = await r.json();
    lastState = s;
    if (s.image_seq !== imageSeq && s.image_seq > 0) {
      imageSeq = s.image_seq;
      // Draw the new frame once it has loaded; until then the previous one stays on show.
      await new Promise((done) => { img.onload = () => { imgReady = true; done(); }; img.onerror = done; img.src = "/image.png?" + imageSeq; });
    }
    const layers = new Set();
    drawFloor(s, layers); drawCamera(s, layers); drawText(s);
    frames++;
    document.body.dataset.frames = String(frames);
    document.body.dataset.layers = [...layers].sort().join(",");
    $("robot").textContent = "robot " + s.robot;
    $("source").textContent = s.source;
    const n = Object.values(s.counts).reduce((a, b) => a + b, 0);
    $("status").textContent = `frames=${frames} messages=${n} layers=${document.body.dataset.layers}` + (s.age_s !== null && s.age_s > 2 ? ` (stale ${fmt(s.age_s, 0)} s)` : "");
  } catch (err) {
    $("status").textContent = "no connection to tileloc view: " + err;
  }
  setTimeout(poll, 100);
}
poll();
</script>
</body></html>
"""
