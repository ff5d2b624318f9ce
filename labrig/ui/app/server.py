"""The app's local HTTP server: Python's standard ``http.server`` (threaded), a JSON API and the page's assets,
which ship in this package (``labrig/ui/app/static``; nothing from a CDN).

Security: it binds to 127.0.0.1 unless told otherwise; a random token in the printed URL is required on every
request (the page moves it into a SameSite=Strict cookie on first load, so image requests carry it); the Host
header must name the bound address (against DNS rebinding); only the package's assets and the opened
image's views are served; every request body is validated (bad JSON or out-of-range values: 400 with a
message, never a traceback).

API (JSON unless said):

``GET /api/info``
    The image, its prepared state (skin, noise, ICA and policy basis, the default), the skin's density
    scatter on the plane orthogonal to (1, 1, 1), the ICA history.
``GET /api/view?name=diffuse|skin``
    A fixed view, binary (see :func:`pack_views`).
``POST /api/render`` ``{"basis": {"melanin": [R,G,B], "hemoglobin": [R,G,B]}, "edit": {...}, "level": 0|1,
"views": [...]}``
    The maps of the basis and the edited preview, binary, with their numbers.
``POST /api/check`` ``{"basis": ...}``
    The physical check, condition and angles to the ICA and default vectors.
``POST /api/region`` ``{"region": [r0, r1, c0, c1]}``
    ICA on that region of the skin; the run, and the history.
``POST /api/export`` ``{"basis": ..., "edit": ..., "name": "out.png"}``
    The full-resolution edit written next to the basis JSON (``labrig translucency --basis FILE`` reads it) and
    a sidecar JSON with the settings and the command that reproduces the export.
``POST /api/save-basis`` ``{"basis": ..., "name": "basis.json"}``
    The basis JSON alone.
"""

from __future__ import annotations

import http.server
import importlib.resources
import json
import math
import os
import secrets
import socket
import struct
import sys
import threading
import time
import traceback
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qs, urlparse

import numpy as np

from labrig.errors import LabrigError
from labrig.ui.app.state import AppState, EditSettings, angle_deg, check_vector, plane_from_vector, unit3

__all__ = ["AppServer", "make_server", "pack_views", "to_srgb8", "ASSETS"]

#: The assets the page needs, served from the package by name only.
ASSETS = {"index.html": "text/html; charset=utf-8", "app.js": "text/javascript; charset=utf-8",
          "app.css": "text/css; charset=utf-8"}

MAX_BODY = 1 << 20
COOKIE = "labrig_app_token"

_SRGB_LUT = None


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> 8-bit sRGB codes (IEC 61966-2-1 curve) through a 16384-entry table."""
    global _SRGB_LUT
    if _SRGB_LUT is None:
        v = np.linspace(0.0, 1.0, 16384)
        s = np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)  # IEC 61966-2-1, eq. for sRGB'
        _SRGB_LUT = np.round(s * 255.0).astype(np.uint8)
    idx = np.clip(np.nan_to_num(linear) * 16383.0 + 0.5, 0, 16383).astype(np.int32)
    return _SRGB_LUT[idx]


def _rgba(rgb8: np.ndarray) -> np.ndarray:
    h, w = rgb8.shape[:2]
    out = np.empty((h, w, 4), dtype=np.uint8)
    out[..., :3] = rgb8
    out[..., 3] = 255
    return out


def _gray(a: np.ndarray, on: np.ndarray, lo: float, hi: float) -> np.ndarray:
    g = np.clip((a - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    rgb = np.repeat((g * 255.0 + 0.5).astype(np.uint8)[..., None], 3, axis=2)
    rgb[~on] = (28, 30, 44)
    return rgb


def pack_views(header: dict[str, Any], views: list[tuple[str, np.ndarray, dict[str, Any]]]) -> bytes:
    """``uint32 LE n`` + ``n`` bytes of JSON header + the views' RGBA bytes, in order; the header lists
    each view's name, width, height, byte offset (after the header) and where it goes (``x``, ``y``: its
    top-left column and row in its preview level, of ``factor`` full-resolution pixels per pixel)."""
    meta, off, blobs = [], 0, []
    for name, rgba, where in views:
        b = np.ascontiguousarray(rgba).tobytes()
        meta.append({"name": name, "width": int(rgba.shape[1]), "height": int(rgba.shape[0]), "offset": off,
                     "x": 0, "y": 0, "factor": 1, **where})
        off += len(b)
        blobs.append(b)
    head = json.dumps({**header, "views": meta}, allow_nan=False).encode()
    head += b" " * (-(len(head) + 4) % 4)
    return struct.pack("<I", len(head)) + head + b"".join(blobs)


def _finite(x: Any) -> Any:
    """JSON-safe: NaN and Inf as None."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


class BadRequest(Exception):
    pass


class AppServer:
    """The app's state and the request handling around one :class:`AppState`."""

    def __init__(self, state: AppState, *, out_dir: str, token: str | None = None, host: str = "127.0.0.1") -> None:
        self.state = state
        self.out_dir = out_dir
        self.token = token or secrets.token_urlsafe(24)
        self.host = host
        self.port = 0
        self.bench_results: list[Any] = []
        self.bench_event = threading.Event()

    # ---------------------------------------------------------------- helpers
    def basis(self, body: dict) -> tuple[np.ndarray, np.ndarray]:
        b = body.get("basis")
        if not isinstance(b, dict):
            raise BadRequest('"basis" must be {"melanin": [R, G, B], "hemoglobin": [R, G, B]}')
        try:
            return unit3(b.get("melanin"), "basis.melanin"), unit3(b.get("hemoglobin"), "basis.hemoglobin")
        except LabrigError as err:
            raise BadRequest(str(err)) from None

    def edit(self, body: dict) -> EditSettings:
        try:
            return EditSettings.from_mapping(body.get("edit", {}))
        except LabrigError as err:
            raise BadRequest(str(err)) from None

    def check(self, bm: np.ndarray, bh: np.ndarray) -> dict[str, Any]:
        st = self.state
        ica = st.runs[-1]
        out = check_vector(bm, bh)
        out["to_default_deg"] = {"melanin": angle_deg(bm, st.default.melanin), "hemoglobin": angle_deg(bh, st.default.hemoglobin)}
        if ica.melanin is not None and ica.hemoglobin is not None:
            out["to_ica_deg"] = {"melanin": angle_deg(bm, np.array(ica.melanin)),
                                 "hemoglobin": angle_deg(bh, np.array(ica.hemoglobin))}
        out["plane"] = {"melanin": plane_from_vector(bm), "hemoglobin": plane_from_vector(bh)}
        return out

    def _name(self, body: dict, key: str, default: str, exts: tuple[str, ...]) -> str:
        name = body.get(key, default)
        if not isinstance(name, str) or not name or os.path.basename(name) != name or name.startswith("."):
            raise BadRequest(f'"{key}" must be a plain file name (no folder), e.g. {default}')
        if not name.lower().endswith(exts):
            raise BadRequest(f'"{key}" must end with one of {", ".join(exts)}')
        return os.path.join(self.out_dir, name)

    # ---------------------------------------------------------------- routes
    def get_info(self) -> dict[str, Any]:
        info = self.state.info()
        info["out_dir"] = self.out_dir
        return _finite(info)

    def get_view(self, name: str) -> bytes:
        lv = self.state.levels[0]
        where = {"factor": lv.factor}
        if name == "diffuse":
            return pack_views({}, [("diffuse", _rgba(to_srgb8(lv.prep.rgb)), where)])
        if name == "skin":
            g = (np.clip(lv.prep.skin.weight, 0, 1) * 255 + 0.5).astype(np.uint8)
            return pack_views({}, [("skin", _rgba(np.repeat(g[..., None], 3, axis=2)), where)])
        raise BadRequest(f"no view {name!r}: diffuse or skin")

    def post_render(self, body: dict) -> bytes:
        bm, bh = self.basis(body)
        e = self.edit(body)
        level = body.get("level", 0)
        if level not in (0, 1):
            raise BadRequest('"level" must be 0 (about 1 MP) or 1 (about 0.25 MP)')
        want = body.get("views", ["edited", "melanin", "hemoglobin", "shading"])
        if not (isinstance(want, list) and set(want) <= {"edited", "melanin", "hemoglobin", "shading"}):
            raise BadRequest('"views" must list some of edited, melanin, hemoglobin, shading')
        st = self.state
        t0 = time.perf_counter()
        views: list[tuple[str, np.ndarray, dict[str, Any]]] = []
        ranges: dict[str, list[float]] = {}
        stats: dict[str, dict[str, float]] = {}
        mlv = body.get("map_level", 0)
        if mlv not in (0, 1):
            raise BadRequest('"map_level" must be 0 or 1')
        if any(v != "edited" for v in want):
            maps = st.maps(mlv, bm, bh)
            mv = st.levels[mlv]
            r0, r1, c0, c1 = mv.box
            on = mv.on[r0:r1, c0:c1]
            where = {"x": c0, "y": r0, "factor": mv.factor}
            for k in ("melanin", "hemoglobin", "shading"):
                if k in want:
                    vals = maps[k][on]
                    lo, hi = (float(v) for v in np.percentile(vals, [1, 99])) if vals.size else (0.0, 1.0)
                    ranges[k] = [lo, hi]
                    stats[k] = {"mean": float(vals.mean()) if vals.size else 0.0,
                                "std": float(vals.std()) if vals.size else 0.0}
                    views.append((k, _rgba(_gray(maps[k], on, lo, hi)), where))
        t_maps = time.perf_counter() - t0
        if "edited" in want:
            try:
                img = st.preview(level, bm, bh, e)
            except LabrigError as err:
                raise BadRequest(f"the edit failed: {err}") from None
            ev = st.levels[level]
            views.insert(0, ("edited", _rgba(to_srgb8(img)), {"x": ev.box[2], "y": ev.box[0], "factor": ev.factor}))
        t_all = time.perf_counter() - t0
        header = {"level": level, "map_level": mlv, "factor": st.levels[level].factor, "ranges": ranges, "stats": stats,
                  "check": self.check(bm, bh), "server_ms": {"maps": 1e3 * t_maps, "total": 1e3 * t_all}}
        return pack_views(_finite(header), views)

    def post_check(self, body: dict) -> dict[str, Any]:
        bm, bh = self.basis(body)
        return _finite(self.check(bm, bh))

    def post_region(self, body: dict) -> dict[str, Any]:
        r = body.get("region")
        if not (isinstance(r, list) and len(r) == 4 and all(isinstance(v, int) and not isinstance(v, bool)
                                                            for v in r)):
            raise BadRequest('"region" must be four integers [r0, r1, c0, c1] (rows, columns; end exclusive)')
        try:
            run = self.state.region_ica(tuple(r))  # type: ignore[arg-type]
        except LabrigError as err:
            raise BadRequest(str(err)) from None
        return _finite({"run": run.as_dict(), "runs": [x.as_dict() for x in self.state.runs]})

    def basis_json(self, bm: np.ndarray, bh: np.ndarray) -> dict[str, Any]:
        return {"melanin": [float(v) for v in bm / np.linalg.norm(bm)],
                "hemoglobin": [float(v) for v in bh / np.linalg.norm(bh)]}

    def post_save_basis(self, body: dict) -> dict[str, Any]:
        bm, bh = self.basis(body)
        path = self._name(body, "name", "basis.json", (".json",))
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(self.basis_json(bm, bh), fh, indent=1)
        return {"basis": path}

    def post_export(self, body: dict) -> dict[str, Any]:
        from labrig.imageio import write_image

        bm, bh = self.basis(body)
        e = self.edit(body)
        st = self.state
        out = self._name(body, "name", "app-export.png", (".png", ".tif", ".tiff", ".jpg", ".jpeg"))
        if os.path.abspath(out) == os.path.abspath(st.path):
            raise BadRequest("the export would replace the input; choose another name")
        stem = os.path.splitext(out)[0]
        basis_path, sidecar = stem + ".basis.json", stem + ".json"
        saved = self.basis_json(bm, bh)
        with open(basis_path, "w", encoding="utf-8") as fh:
            json.dump(saved, fh, indent=1)
        # the vectors exactly as --basis FILE reads them back
        rbm, rbh = np.array(saved["melanin"]), np.array(saved["hemoglobin"])
        t0 = time.perf_counter()
        try:
            image = st.export_array(rbm, rbh, e)
        except LabrigError as err:
            raise BadRequest(f"the edit failed: {err}") from None
        enc = st.output_encoding(out)
        rep = write_image(out, image, encoding=enc, pixel_mm=st.pixel_mm,
                          metadata=None if st.img is None else st.img.metadata)
        cmd = ["labrig", "translucency", st.path, "-o", out, "--source-psf", st.source_text,
               "--pixel-mm", repr(st.pixel_mm), "--basis", basis_path, *e.cli_args()]
        if st.sample is not None:
            cmd += ["--sample", st.sample]
        if st.extinction is not None:
            cmd += ["--extinction", repr(st.extinction)]
        info = {"input": st.path, "output": out, "basis": saved, "basis_file": basis_path,
                "edit": _finite(vars(e)) if hasattr(e, "__dict__") else None, "source_psf": st.source_text,
                "pixel_mm": st.pixel_mm, "region_runs": [r.as_dict() for r in st.runs],
                "command": cmd, "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        from labrig import __version__

        info["labrig_version"] = __version__
        with open(sidecar, "w", encoding="utf-8") as fh:
            json.dump(_finite(info), fh, indent=1)
        return _finite({"output": out, "basis": saved, "basis_file": basis_path, "sidecar": sidecar, "command": cmd,
                        "seconds": time.perf_counter() - t0, "clipped_low": rep.n_below_zero,
                        "clipped_high": rep.n_above_one})

    def post_bench(self, body: dict) -> dict[str, Any]:
        self.bench_results.append(body)
        self.bench_event.set()
        return {"ok": True}


def _asset(name: str) -> bytes:
    return importlib.resources.files("labrig.ui.app").joinpath("static", name).read_bytes()


def make_handler(app: AppServer) -> type[http.server.BaseHTTPRequestHandler]:
    class Handler(http.server.BaseHTTPRequestHandler):
        server_version = "labrig-app"
        protocol_version = "HTTP/1.1"

        def log_message(self, format: str, *args: Any) -> None:  # quiet: the terminal is the user's
            pass

        def setup(self) -> None:
            super().setup()
            # headers and body go out in separate writes: without TCP_NODELAY, Nagle's algorithm holds the
            # body's last segment until the browser's delayed ACK (up to 40 ms on Linux) on a kept-alive connection
            self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

        def _send(self, code: int, body: bytes, ctype: str, extra: dict[str, str] | None = None) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("Content-Security-Policy", "default-src 'self'; img-src 'self' data: blob:")
            for k, v in (extra or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def _json(self, code: int, obj: Any, extra: dict[str, str] | None = None) -> None:
            self._send(code, json.dumps(obj, allow_nan=False).encode(), "application/json", extra)

        def _error(self, code: int, msg: str) -> None:
            self._json(code, {"error": msg})

        def _allowed_host(self) -> bool:
            host = (self.headers.get("Host") or "").strip().lower()
            names = {f"127.0.0.1:{app.port}", f"localhost:{app.port}", f"{app.host}:{app.port}".lower(),
                     f"[::1]:{app.port}"}
            return host in names

        def _token_ok(self, query: dict[str, list[str]]) -> bool:
            given: str | None = (query.get("token") or [""])[0] or self.headers.get("X-Labrig-Token")
            if not given:
                c = SimpleCookie()
                try:
                    c.load(self.headers.get("Cookie") or "")
                except Exception:
                    return False
                given = c[COOKIE].value if COOKIE in c else None
            return bool(given) and secrets.compare_digest(str(given), app.token)

        def _handle(self, method: str) -> None:
            try:
                if not self._allowed_host():
                    return self._error(403, "the Host header does not name this app's address")
                url = urlparse(self.path)
                query = parse_qs(url.query)
                if not self._token_ok(query):
                    return self._error(403, "a valid token is required: open the URL the app printed")
                path = url.path
                if method == "GET" and path in ("/", "/index.html"):
                    cookie = f"{COOKIE}={app.token}; Path=/; HttpOnly; SameSite=Strict"
                    return self._send(200, _asset("index.html"), ASSETS["index.html"], {"Set-Cookie": cookie})
                if method == "GET" and path.startswith("/static/"):
                    name = path[len("/static/"):]
                    if name not in ASSETS:
                        return self._error(404, f"no asset {name!r}")
                    return self._send(200, _asset(name), ASSETS[name])
                if method == "GET" and path == "/api/info":
                    return self._json(200, app.get_info())
                if method == "GET" and path == "/api/view":
                    return self._send(200, app.get_view((query.get("name") or [""])[0]), "application/octet-stream")
                routes = {"/api/render": app.post_render, "/api/check": app.post_check,
                          "/api/region": app.post_region, "/api/export": app.post_export,
                          "/api/save-basis": app.post_save_basis, "/api/bench": app.post_bench}
                if path in routes:
                    if method != "POST":
                        return self._error(405, f"{path} takes POST")
                    body = self._body()
                    result = routes[path](body)
                    if isinstance(result, bytes):
                        return self._send(200, result, "application/octet-stream")
                    return self._json(200, result)
                return self._error(404, f"no such page {path!r}")
            except BadRequest as err:
                return self._error(400, str(err))
            except LabrigError as err:
                return self._error(400, str(err))
            except OSError as err:
                return self._error(500, f"{err.strerror or err} ({err.filename or 'a file'})")
            except Exception as err:  # never a traceback to the page; the terminal gets it
                traceback.print_exc(file=sys.stderr)
                return self._error(500, f"internal error: {type(err).__name__}: {err}")

        def _body(self) -> dict:
            try:
                n = int(self.headers.get("Content-Length") or 0)
            except ValueError:
                raise BadRequest("bad Content-Length") from None
            if n > MAX_BODY:
                raise BadRequest(f"the request body is larger than {MAX_BODY} bytes")
            raw = self.rfile.read(n) if n > 0 else b""
            try:
                body = json.loads(raw.decode("utf-8") or "{}")
            except (UnicodeDecodeError, json.JSONDecodeError) as err:
                raise BadRequest(f"the request body is not valid JSON: {err}") from None
            if not isinstance(body, dict):
                raise BadRequest("the request body must be a JSON object")
            return body

        def do_GET(self) -> None:
            self._handle("GET")

        def do_POST(self) -> None:
            self._handle("POST")

    return Handler


class _Server(http.server.ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True


def make_server(app: AppServer, port: int = 0) -> http.server.ThreadingHTTPServer:
    """Bind (port 0: any free one) and return the server; ``app.port`` is set to the bound port."""
    srv = _Server((app.host, port), make_handler(app))
    app.port = int(srv.server_address[1])
    return srv


def url_of(app: AppServer) -> str:
    host = app.host if ":" not in app.host else f"[{app.host}]"
    return f"http://{host}:{app.port}/?token={app.token}"
