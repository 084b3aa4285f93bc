"""The labelling web page of `lmls label`: one frame at a time, buttons and their keyboard shortcuts, playback
at the dataset's frame rate, a label timeline.

Served by the standard library's http.server on 127.0.0.1; saving goes through
`lmls.data.labels.write_labels`, the same path as the non-interactive form.
Endpoints: GET /, /api/episodes, /api/labels/<ep>, /api/frame/<ep>/<frame>.png|jpg;
POST /api/labels/<ep> with {"labels": [...]}.

Other web pages open in the same browser must not be able to change a dataset, so every
request is checked before anything is read or written, and a refused one gets 403:
- its `Host` must be this server's own address (127.0.0.1, localhost or [::1] at its port),
  which stops a name rebound by DNS to 127.0.0.1;
- it must carry the session's token, a random string made when the server starts and
  printed in the URL the command shows: the page reads it from its own URL and sends it as
  the X-Lmls-Token header (images, which cannot send headers, as ?token=); a write takes it
  from the header only, which no cross-origin "simple" request can set;
- a write whose `Origin` is another site's is refused even with the token;
- a body over MAX_BODY bytes is refused (413) before it is read.
"""

from __future__ import annotations

import hmac
import json
import logging
import re
import secrets
import threading
from collections import OrderedDict
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from lmls.data.labels import episode_length, read_labels, summarize_labels, write_labels
from lmls.errors import ConfigError, DatasetError, LmlsError

__all__ = ["MAX_BODY", "TOKEN_HEADER", "make_labeller_server"]

log = logging.getLogger(__name__)

MAX_BODY = 8 * 2**20
"""Largest request body, bytes: the labels of an episode of a million frames fit."""
TOKEN_HEADER = "X-Lmls-Token"
"""The header that carries the session's token."""
_LOCAL_NAMES = ("127.0.0.1", "localhost", "[::1]")
"""How a browser on this machine (or at the end of an ssh tunnel to the same port) names the server."""


class _Labeller:
    """What the web page's requests read and change: frames, the labels held in memory, saving."""

    def __init__(self, root: Path, display_px: int, start_episode: int, user: str | None) -> None:
        from lmls.data.dataset import EpisodeDataset

        self.ds = EpisodeDataset(root, progress=False)
        self.root = self.ds.root
        self.labels = read_labels(self.root)
        episode_length(self.root, self.labels, start_episode, "--episode")
        self.display_px = display_px
        self.start = start_episode
        self.user = user
        self.lock = threading.Lock()
        self._images: OrderedDict[tuple[int, int, str], bytes] = OrderedDict()

    def episodes(self) -> dict[str, object]:
        with self.lock:
            summaries = summarize_labels(self.labels)
            tasks = [self.ds.task(e) for e in range(self.ds.num_episodes)]
        rows = [{**s.as_dict(), "task": t} for s, t in zip(summaries, tasks, strict=True)]
        return {"dataset": self.root.name, "start": self.start, "fps": self.ds.fps, "episodes": rows}

    def episode_labels(self, episode: int) -> dict[str, object]:
        episode_length(self.root, self.labels, episode, "/api/labels")
        return {"episode": episode, "labels": self.labels[episode].tolist()}

    def save(self, episode: int, values: object) -> dict[str, object]:
        if not isinstance(values, list) or not all(isinstance(v, int) for v in values):
            raise DatasetError('POST /api/labels/<episode> takes {"labels": [one -1, 0 or 1 per frame]}')
        labels = np.asarray(values, dtype=np.int64)
        with self.lock:
            write_labels(self.root, {episode: labels}, "web", self.user)
            self.labels[episode] = labels
        return {"saved": True, **summarize_labels([labels], [episode])[0].as_dict()}

    def image(self, episode: int, frame: int, kind: str) -> bytes:
        """The frame as PNG or JPEG bytes, scaled to display_px (the last 256 are kept)."""
        import cv2

        key = (episode, frame, kind)
        with self.lock:
            if key not in self._images:
                episode_length(self.root, self.labels, episode, "/api/frame")
                rgb = self.ds.reader.frame(episode, frame, self.ds.camera_key)
                scale = self.display_px / max(rgb.shape[:2])
                size = (round(rgb.shape[1] * scale), round(rgb.shape[0] * scale))
                resized = cv2.resize(rgb, size, interpolation=cv2.INTER_NEAREST if scale > 1 else cv2.INTER_AREA)
                self._images[key] = cv2.imencode(f".{kind}", np.ascontiguousarray(resized[..., ::-1]))[1].tobytes()
                while len(self._images) > 256:
                    self._images.popitem(last=False)
            self._images.move_to_end(key)
            return self._images[key]


class _Handler(BaseHTTPRequestHandler):
    """GET /, /api/episodes, /api/labels/<ep>, /api/frame/<ep>/<frame>.png|jpg; POST /api/labels/<ep>."""

    labeller: _Labeller
    token: str
    """The session's token (the URL the command prints carries it)."""
    hosts: frozenset[str]
    """The Host values this server answers to."""

    def _route(self, method: str, path: str, body: dict) -> object:
        """The answer: a JSON-ready object or (content type, bytes); None when nothing is there."""
        lab = self.labeller
        if method == "GET" and path == "/":
            return "text/html; charset=utf-8", _PAGE.encode()
        if method == "GET" and path == "/api/episodes":
            return lab.episodes()
        if match := re.fullmatch(r"/api/labels/(\d+)", path):
            return (
                lab.save(int(match[1]), body.get("labels")) if method == "POST" else lab.episode_labels(int(match[1]))
            )
        if method == "GET" and (match := re.fullmatch(r"/api/frame/(\d+)/(\d+)\.(png|jpg)", path)):
            return f"image/{'png' if match[3] == 'png' else 'jpeg'}", lab.image(int(match[1]), int(match[2]), match[3])
        return None

    def do_GET(self) -> None:
        self._answer("GET")

    def do_POST(self) -> None:
        self._answer("POST")

    def _refusal(self, method: str, query: dict[str, list[str]]) -> str | None:
        """Why this request may not be answered (see the module's docstring), or None."""
        host = self.headers.get("Host", "")
        if host not in self.hosts:
            return f"Host {host!r} is not this server's address"
        origin = self.headers.get("Origin")
        if method == "POST" and origin is not None and urlsplit(origin).netloc not in self.hosts:
            return f"a page from {origin} may not write here"
        given = self.headers.get(TOKEN_HEADER)
        if given is None and method == "GET":
            given = (query.get("token") or [None])[0]
        if given is None or not hmac.compare_digest(given.encode(), self.token.encode()):
            return "missing or wrong session token: open the URL `lmls label` printed"
        return None

    def _answer(self, method: str) -> None:
        path, _, raw_query = self.path.partition("?")
        refusal = self._refusal(method, parse_qs(raw_query))
        if refusal is not None:
            return self._send(403, {"error": refusal})
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            return self._send(400, {"error": "Content-Length is not a number"})
        if not 0 <= length <= MAX_BODY:
            return self._send(413, {"error": f"the request body must be at most {MAX_BODY} bytes, got {length}"})
        try:
            body = json.loads(self.rfile.read(length) or b"{}")
            if not isinstance(body, dict):
                raise DatasetError("the request body must be a JSON object")
            answer = self._route(method, path, body)
        except json.JSONDecodeError as err:
            return self._send(400, {"error": f"the request body is not JSON ({err})"})
        except LmlsError as err:
            return self._send(400, {"error": str(err)})
        self._send(404, {"error": f"no {method} {path}"}) if answer is None else self._send(200, answer)

    def _send(self, status: int, payload: object) -> None:
        kind, data = payload if isinstance(payload, tuple) else ("application/json", json.dumps(payload).encode())
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")  # the page's URL carries the token
        self.send_header(
            "Content-Security-Policy",
            "default-src 'self'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; frame-ancestors 'none'",
        )
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, format: str, *args: object) -> None:
        log.debug("%s " + format, self.address_string(), *args)


def make_labeller_server(
    root: Path, port: int = 0, display_px: int = 512, start_episode: int = 0, user: str | None = None
) -> ThreadingHTTPServer:
    """The labelling web page's server on 127.0.0.1:`port` (0: a free port), not yet serving; its
    `server_address` gives the port and its `url` the address to open, with the session's token.
    Saving goes through `write_labels`."""
    labeller = _Labeller(Path(root), display_px, start_episode, user)
    handler = type("LabelHandler", (_Handler,), {"labeller": labeller, "token": secrets.token_urlsafe(24)})
    try:
        server = ThreadingHTTPServer(("127.0.0.1", port), handler)
    except OSError as err:
        raise ConfigError(f"port {port}: cannot listen on 127.0.0.1 ({err}); choose another with --port") from None
    bound = server.server_address[1]
    handler.hosts = frozenset(f"{name}:{bound}" for name in _LOCAL_NAMES)
    server.daemon_threads = True
    server.url = f"http://127.0.0.1:{bound}/?token={handler.token}"  # type: ignore[attr-defined]
    return server


_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>lmls label</title><style>
body { font: 14px sans-serif; background: #1e1e1e; color: #ddd; margin: 16px; }
#frame { image-rendering: pixelated; display: block; }
#strip { width: 100%; height: 28px; cursor: pointer; display: block; margin: 8px 0; }
.bar { margin: 6px 0; display: flex; flex-wrap: wrap; gap: 6px; align-items: center; }
button { font: inherit; background: #333; color: #ddd; border: 1px solid #555; border-radius: 4px;
         padding: 4px 10px; cursor: pointer; }
button:hover { background: #444; }  kbd { color: #9cf; font-size: 12px; }
#closed { border-color: #e0573f; }  #open { border-color: #4caf50; }  #save { border-color: #9cf; }
.dirty { color: #fb4; }
</style></head><body>
<div id="head">loading</div>
<img id="frame" alt="frame">
<canvas id="strip" height="28"></canvas>
<div class="bar">
  <button id="prev-episode">&laquo; episode <kbd>p</kbd></button>
  <button id="back-10">-10 <kbd>shift &larr;</kbd></button>
  <button id="back">&lsaquo; frame <kbd>&larr;</kbd></button>
  <button id="play">play <kbd>space</kbd></button>
  <button id="forward">frame &rsaquo; <kbd>&rarr;</kbd></button>
  <button id="forward-10">+10 <kbd>shift &rarr;</kbd></button>
  <button id="next-episode">episode &raquo; <kbd>n</kbd></button>
</div>
<div class="bar">
  <button id="closed">closed <kbd>c</kbd></button>
  <button id="open">open <kbd>o</kbd></button>
  <button id="unlabel">unlabel <kbd>u</kbd></button>
  <label><input type="checkbox" id="only"> this frame only (or hold <kbd>shift</kbd>),
    else from here to the end</label>
  <button id="save">save <kbd>s</kbd></button>
</div>
<div id="status"></div>
<p>Click the strip to jump. Strip: <span style="color:#e0573f">closed</span>,
<span style="color:#4caf50">open</span>, grey unlabelled; white, the frame shown.</p>
<script>
const COLOUR = {"1": "#e0573f", "0": "#4caf50", "-1": "#555"};
const NAME = {"1": "closed", "0": "open", "-1": "unlabelled"};
const edits = {}, saved = {}, $ = (id) => document.getElementById(id);
let episodes = [], ep = 0, i = 0, labels = [], fps = 10, timer = null;

const TOKEN = new URLSearchParams(location.search).get("token") || "";
async function api(url, options = {}) {
  options.headers = {...(options.headers || {}), "X-Lmls-Token": TOKEN};
  const response = await fetch(url, options), body = await response.json();
  if (!response.ok) throw new Error(body.error);
  return body;
}
const dirty = (e) => edits[e].some((v, k) => v !== saved[e][k]);

async function load(e) {
  stop();
  if (!(e in edits)) {
    const body = await api(`/api/labels/${e}`);
    edits[e] = body.labels;
    saved[e] = body.labels.slice();
  }
  ep = e; labels = edits[e]; i = Math.min(i, labels.length - 1);
  show();
}
function show() {
  const frame = (k) => `/api/frame/${ep}/${k}.png?token=${encodeURIComponent(TOKEN)}`;
  $("frame").src = frame(i);
  for (let k = i + 1; k < Math.min(i + 4, labels.length); k++) new Image().src = frame(k);
  draw();
}
function draw() {
  const strip = $("strip"), g = strip.getContext("2d"), n = labels.length;
  strip.width = strip.clientWidth;
  const w = strip.width / n;
  labels.forEach((v, k) => { g.fillStyle = COLOUR[v]; g.fillRect(k * w, 0, Math.ceil(w), strip.height); });
  g.fillStyle = "#fff"; g.fillRect(i * w, 0, Math.max(2, w), strip.height);
  const unsaved = Object.keys(edits).filter(dirty);
  $("head").textContent = `episode ${ep} (${ep + 1} of ${episodes.length}, ${episodes[ep].task}): ` +
    `frame ${i} of 0..${n - 1}, ${NAME[labels[i]]}`;
  $("status").textContent = unsaved.length ? `unsaved: episode ${unsaved.join(", ")} (press s)` : "all saved";
  $("status").className = unsaved.length ? "dirty" : "";
}
function go(frames) { i = Math.max(0, Math.min(i + frames, labels.length - 1)); show(); }
function mark(value, thisFrameOnly) {
  for (let k = i; k < (thisFrameOnly ? i + 1 : labels.length); k++) labels[k] = value;
  draw();
}
function stop() {
  if (timer !== null) clearInterval(timer);
  timer = null;
  $("play").firstChild.textContent = "play ";
}
function play() {  // plays the episode at the dataset's frame rate, from the start once at its end
  if (timer !== null) return stop();
  if (i >= labels.length - 1) i = 0;
  timer = setInterval(() => (i >= labels.length - 1 ? stop() : go(1)), 1000 / fps);
  $("play").firstChild.textContent = "pause ";
}
async function save() {
  for (const e of Object.keys(edits).filter(dirty)) {
    const request = {method: "POST", headers: {"Content-Type": "application/json"},
                     body: JSON.stringify({labels: edits[e]})};
    try { await api(`/api/labels/${e}`, request); saved[e] = edits[e].slice(); }
    catch (err) { alert(`episode ${e} not saved: ${err.message}`); }
  }
  draw();
}
const one = (ev) => ev.shiftKey || $("only").checked;  // mark the frame shown only, else to the episode's end
const episode = (step) => { const e = ep + step; if (e >= 0 && e < episodes.length) { i = 0; load(e); } };
const KEYS = {
  arrowright: (ev) => go(ev.shiftKey ? 10 : 1), arrowleft: (ev) => go(ev.shiftKey ? -10 : -1),
  c: (ev) => mark(1, one(ev)), o: (ev) => mark(0, one(ev)), u: (ev) => mark(-1, one(ev)),
  n: () => episode(1), p: () => episode(-1), s: () => save(), " ": () => play(),
};
const BUTTONS = {
  "prev-episode": () => episode(-1), "back-10": () => go(-10), back: () => go(-1), play: () => play(),
  forward: () => go(1), "forward-10": () => go(10), "next-episode": () => episode(1),
  closed: (ev) => mark(1, one(ev)), open: (ev) => mark(0, one(ev)), unlabel: (ev) => mark(-1, one(ev)),
  save: () => save(),
};
for (const [id, action] of Object.entries(BUTTONS)) {
  $(id).addEventListener("click", (ev) => { ev.currentTarget.blur(); action(ev); });  // keys stay the page's
}
$("only").addEventListener("change", (ev) => ev.currentTarget.blur());
document.addEventListener("keydown", (ev) => {
  const action = KEYS[ev.key.toLowerCase()];
  if (!action || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  ev.preventDefault();
  if (ev.repeat && ev.key === " ") return;  // a held space plays once, not on and off
  action(ev);
});
$("strip").addEventListener("click", (ev) => {
  i = Math.floor(ev.offsetX / ev.currentTarget.clientWidth * labels.length);
  show();
});
addEventListener("beforeunload", (ev) => { if (Object.keys(edits).some(dirty)) ev.preventDefault(); });
api("/api/episodes").then((body) => {
  episodes = body.episodes;
  fps = body.fps || fps;
  document.title = `lmls label ${body.dataset}`;
  load(body.start);
});
</script></body></html>
"""
